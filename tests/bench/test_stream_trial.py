"""``bench.streams.grpc_trial``, the stream benchmark's load client (a second process), against a live
server (tests/bench/conftest.py)."""

from __future__ import annotations

import httpx


def test_bench_streams_load_client_measures_admitted_and_refused_streams(live):
    """``bench.streams.grpc_trial``: the load client in a second process against the live server, one
    stream past the capacity: every admitted stream's frames with latencies, the refusal counted
    with its code and retry-after, the server's CPU per frame. No verdict on speed."""
    from bench.streams import grpc_trial

    capacity = int(httpx.get(live.url + "/model", timeout=10).json()["limits"]["stream_capacity"])
    r = grpc_trial(live, capacity + 1, 2.0, 4)
    assert (r["pattern"], r["admitted"], r["refused"], r["errors"]) == ("chunk4", capacity, 1, 0), r
    assert r["refused_codes"] == ["RESOURCE_EXHAUSTED"] and r["refused_without_retry_after"] == 0
    assert r["frames"] == r["expected"] == capacity * 40
    assert 0 <= r["p50_ms"] <= r["p99_ms"] <= r["max_ms"] and r["server_cpu_ms_per_frame"] > 0
    assert all(v == 0 for v in live.wait_gauges_zero().values())
