"""A server started beside a busy process measures a low stream limit, and recovers it once the
process ends (``service.admission``: an idle worker reruns its self-benchmark).

The busy process is four spinning processes per core, started before the server: its start-up
self-benchmark then times each autoregressive step on a small share of a core, and admits few
streams. They end; with nothing to measure live (no stream open), the idle self-benchmark runs
after ``stream_probe_idle_s`` and the limit goes back up to what the quiet machine serves. Both
limits are read from ``GET /healthz``, which says why the limit moved.
"""

from __future__ import annotations

import os
import time

import httpx
import pytest

from tests.fixtures.live import REPO, Server, spinners


def _streams(server: Server) -> dict:
    return httpx.get(server.url + "/healthz", timeout=10).json()["streams"][0]


@pytest.mark.slow
def test_a_server_started_beside_a_busy_process_recovers_its_stream_limit():
    env = {"MODIFF_BUNDLES": "default", "MODIFF_STREAM_CAPACITY": 0, "MODIFF_MAX_STREAMS": 256, "MODIFF_WARMUP": "false",
           "MODIFF_STREAM_PROBE_IDLE_S": 1.0, "MODIFF_STREAM_PROBE_EVERY_S": 2.0}
    spinning = spinners(4 * (os.cpu_count() or 1))
    try:
        server = Server(REPO / "modiff" / "bundles" / "default", env=env).start(timeout=300.0)
        busy = _streams(server)
    except BaseException:
        for p in spinning:
            p.kill()
        raise
    with server:
        for p in spinning:
            p.kill()
            p.wait()
        assert busy["source"] == "self-benchmark" and busy["adaptive"] and busy["reason"].startswith("start-up")
        deadline, now = time.monotonic() + 90.0, busy
        while time.monotonic() < deadline:
            now = _streams(server)
            if now["limit"] >= 2 * busy["limit"]:
                break
            time.sleep(0.5)
        assert now["limit"] >= 2 * busy["limit"], (busy, now)  # a quiet core serves several times the streams
        assert now["reason"].startswith("idle self-benchmark"), now
        metrics = httpx.get(server.url + "/metrics", timeout=10).text
        assert 'modiff_stream_limit_changes_total{model="modiff-humanoid3d-cpu",reason="idle self-benchmark"}' in metrics
        assert f'modiff_stream_capacity{{model="modiff-humanoid3d-cpu"}} {float(now["limit"])}' in metrics or \
            now["limit"] != _streams(server)["limit"]  # the gauge is the live limit (unless it moved again meanwhile)
