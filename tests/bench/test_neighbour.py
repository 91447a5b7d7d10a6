"""``bench.neighbour``'s arithmetic on a made-up client record: latencies per phase (a stream's
first second left out), frames over the budget, one-second bins."""

from __future__ import annotations

import pytest

from bench.neighbour import BUDGET_MS, FPS, _binned, _latencies, summarise


def _stream(k: int, start_s: float, seconds: float, late_from: float, late_to: float, late_ms: float) -> dict:
    n = int(seconds * FPS)
    sent = [start_s + i / FPS for i in range(n)]
    recv = [t + (late_ms if late_from <= t < late_to else 2.0) / 1e3 for t in sent]
    return {"stream": k, "start_s": start_s, "refused": False, "code": "OK", "sent": sent, "recv": recv,
            "frames": list(range(n))}  # the server counts a stream's frames from its start


def test_latencies_pair_each_frame_with_its_control():
    rec = _stream(0, 2.0, 3.0, 10.0, 11.0, 0.0)  # a stream that started 2 s in
    lat = _latencies(rec)
    assert len(lat) == 60 and lat[0][0] == pytest.approx(2.0) and all(ms == pytest.approx(2.0) for _, ms in lat)


def test_a_late_joiner_is_timed_from_its_own_controls():
    res = {"streams": [_stream(0, 16.0, 10.0, 20.0, 21.0, 150.0)]}
    rows = {r["phase"]: r for r in summarise(res, {"during": (10.0, 25.0), "after": (25.0, 40.0)})}
    assert rows["during"]["frames"] == 8 * 20 and rows["during"]["frames_over_budget"] == 20
    assert rows["during"]["p50_ms"] == pytest.approx(2.0) and rows["after"]["frames"] == 20


def test_phases_split_by_send_time_and_count_frames_over_the_budget():
    res = {"streams": [_stream(0, 0.0, 30.0, 10.0, 12.0, 150.0), _stream(1, 0.0, 30.0, 40.0, 41.0, 150.0)]}
    rows = {r["phase"]: r for r in summarise(res, {"before": (0.0, 10.0), "during": (10.0, 20.0), "after": (20.0, 30.0)})}
    assert rows["before"]["frames"] == 2 * 9 * 20  # each stream's first second is warm-up
    assert rows["before"]["frames_over_budget"] == 0 and rows["before"]["p99_ms"] == pytest.approx(2.0)
    assert rows["during"]["frames_over_budget"] == 40  # stream 0's two slow seconds
    assert rows["during"]["worst_stream_p99_ms"] == pytest.approx(150.0) and rows["during"]["p50_ms"] == pytest.approx(2.0)
    assert rows["after"]["streams"] == 2 and rows["after"]["frames_over_budget"] == 0
    assert 150.0 > BUDGET_MS


def test_one_second_bins():
    res = {"streams": [_stream(0, 0.0, 5.0, 3.0, 4.0, 80.0)]}
    bins = _binned(res, 5.0)
    assert [b["t"] for b in bins] == [0, 1, 2, 3, 4] and all(b["frames"] == 20 for b in bins)
    assert bins[3]["p99_ms"] == pytest.approx(80.0) and bins[2]["p99_ms"] == pytest.approx(2.0)
