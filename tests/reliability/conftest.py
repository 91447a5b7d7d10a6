"""Fixtures of the reliability tests: one live ``modiff serve`` (a subprocess on free loopback ports,
started by ``tests.fixtures.live.Server``) shared by the bad-input, fuzzing, misuse and limit tests, and the
helpers of ``tests/service`` (``service_support``) on the path."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "service"))  # service_support: request builders of the service tests
sys.path.insert(0, str(HERE))

from reliability_support import LIVE_ENV, TRIED  # noqa: E402
from tests.fixtures.service import _no_modiff_env, service_bundle_dir  # noqa: E402, F401  (shared fixtures)


@pytest.fixture(scope="session")
def live(service_bundle_dir, tmp_path_factory):
    """A running ``modiff serve`` (limits in ``LIVE_ENV``); at the end it must drain and exit 0
    with no traceback in its log."""
    from tests.fixtures.live import Server

    server = Server(service_bundle_dir, env=LIVE_ENV, log_path=tmp_path_factory.mktemp("live") / "serve.log").start()
    yield server
    code = server.stop()
    text = server.log_text()
    assert code == 0, text[-3000:]
    assert "Traceback" not in text, text[-5000:]


def pytest_sessionfinish(session, exitstatus):
    """With MODIFF_RELIABILITY_COUNTS=FILE, write how many bad inputs of each kind were tried."""
    target = os.environ.get("MODIFF_RELIABILITY_COUNTS")
    if target and TRIED:
        Path(target).write_text(json.dumps(dict(sorted(TRIED.items())), indent=2) + "\n")
