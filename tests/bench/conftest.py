"""Fixtures of the benchmark code's tests: a live ``modiff serve`` (``tests.fixtures.live``) on
the analytic test bundle, for the stream benchmark's load client (bench.streams.grpc_trial)."""

from __future__ import annotations

import pytest

from tests.fixtures.service import service_bundle_dir  # noqa: F401  (a shared fixture)


@pytest.fixture(scope="module")
def live(service_bundle_dir, tmp_path_factory):  # noqa: F811
    """A running ``modiff serve`` admitting 4 streams; at the end it must exit 0 with no traceback."""
    from tests.fixtures.live import Server

    server = Server(service_bundle_dir, env={"MODIFF_MAX_STREAMS": 4, "MODIFF_STREAM_CAPACITY": 4},
                    log_path=tmp_path_factory.mktemp("live") / "serve.log").start()
    yield server
    code, text = server.stop(), server.log_text()
    assert code == 0 and "Traceback" not in text, text[-3000:]
