"""The live stream limit and the overload ladder (``service.admission``), on a clock the test moves.

Each window is one second: the test says how busy the worker was and how many stream frames were
late, and checks where the limit and the ladder go, and that every move is recorded.
"""

from __future__ import annotations

import pytest

from service.admission import AdmissionConfig, Decision, StreamAdmission, Hooks


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def controller(**config):
    """A controller at limit 20 with 4 frames per step (8 at most), thresholds 75% / 50% busy."""
    clock, moves, limits = Clock(), [], []
    cfg = AdmissionConfig(**{"interval_s": 1.0, "max_limit": 64, "busy_high": 0.75, "busy_low": 0.5, **config})
    hooks = Hooks(limit=lambda limit, reason: limits.append((limit, reason)), ladder=moves.append)
    a = StreamAdmission("m", cfg, frames_per_step=4, max_frames_per_step=8, hooks=hooks, clock=clock)
    a.start(20, "self-benchmark", "start-up self-benchmark: 20")
    return a, clock, moves, limits


def window(a, clock, open_streams, busy, frames=400, late=0, delay=0.01):
    """One second of work: ``busy`` of it working, ``frames`` stream frames of which ``late`` late."""
    a.observe_busy(busy * 1.0)
    a.observe_frames(frames, late, delay)
    clock.t += 1.0
    return a.control(open_streams)


def test_the_limit_starts_from_the_self_benchmark_and_nothing_moves_inside_a_window():
    a, clock, moves, limits = controller()
    assert a.limit == 20 and limits == [(20, "start-up self-benchmark")]
    a.observe_busy(0.99)
    clock.t += 0.5
    assert a.control(20) is None and a.limit == 20  # half a window: nothing decided yet
    assert a.due() == pytest.approx(0.5)


def test_overload_cuts_the_limit_below_the_open_streams_and_stops_admitting():
    a, clock, moves, limits = controller()
    window(a, clock, 20, busy=0.9)  # 90% busy > 75%, once: a burst of streams starting together does that
    assert a.limit == 20 and moves == []
    window(a, clock, 20, busy=0.9)  # twice in a row: overloaded
    assert a.limit == 16  # 0.8 x 20 open
    assert moves == ["not_admitting"] and a.snapshot()["level"] == "not_admitting"
    assert limits[-1] == (16, "overloaded")
    assert "busy 90%" in a.reason
    window(a, clock, 20, busy=0.95)
    assert a.limit == 16  # 0.8 x open again, not compounding below what is open


def test_late_frames_alone_are_overload():
    a, clock, moves, _ = controller()
    window(a, clock, 20, busy=0.3, frames=400, late=20)  # 5% late > 1%, though only 30% busy
    assert a.limit == 16 and a.late == pytest.approx(0.05)


def test_headroom_raises_the_limit_additively_while_it_binds():
    a, clock, _, limits = controller(increase=2)
    window(a, clock, 20, busy=0.3)  # 20 open at the limit 20, nothing late: probe upwards
    assert a.limit == 22 and limits[-1] == (22, "headroom")
    window(a, clock, 20, busy=0.3)  # 20 open, limit 22: still within 2 of it
    assert a.limit == 24
    window(a, clock, 20, busy=0.3)  # 20 open, limit 24: the limit does not bind, no evidence that more fit
    assert a.limit == 24
    window(a, clock, 24, busy=0.6)  # between the thresholds (hysteresis): no move either way
    assert a.limit == 24
    window(a, clock, 24, busy=0.3, late=1)  # one late frame: no headroom (0.25% late: not overload either)
    assert a.limit == 24


def test_bounds_hold():
    a, clock, _, _ = controller(min_limit=3, max_limit=24)
    for _ in range(10):
        window(a, clock, 4, busy=1.0, late=100)
    assert a.limit == 3
    a2, clock2, _, _ = controller(max_limit=24)
    for _ in range(20):
        window(a2, clock2, a2.limit, busy=0.05)
    assert a2.limit == 24  # max_limit


def test_the_ladder_raises_frames_per_step_then_ends_the_newest_streams_then_comes_back():
    a, clock, moves, _ = controller(raise_after=2, end_after=3, restore_after=3)
    assert window(a, clock, 24, busy=1.0, late=200) is None  # stop admitting first
    assert window(a, clock, 24, busy=1.0, late=200) == Decision(8)  # 2 overloaded windows: 4 -> 8 frames a step
    assert moves == ["not_admitting", "raised_frames_per_step"] and a.frames_per_step == 8
    # still overloaded and late at the top (8 = max_frames_per_step): 3 windows, then the newest above the limit end
    decisions = [window(a, clock, 24, busy=1.0, late=200) for _ in range(5)]
    ends = [d for d in decisions if d is not None and d.end]
    assert ends and ends[0].end == 24 - a.limit and ends[0].frames_per_step == 8
    assert "ended_streams" in moves and a.snapshot()["level"] == "ending_streams"
    # the load falls: no more ending; frames per step come back after restore_after calm windows
    assert window(a, clock, a.limit, busy=0.3) is None
    assert a.frames_per_step == 8 and "stopped_ending_streams" in moves
    assert window(a, clock, a.limit, busy=0.6) is None  # above busy_low: not calm, the count starts again
    assert [window(a, clock, a.limit, busy=0.3) for _ in range(3)] == [None, None, Decision(4)]
    assert moves[-1] == "restored_frames_per_step" and a.frames_per_step == 4
    window(a, clock, a.limit, busy=0.3)
    assert a.snapshot()["level"] == "normal" and moves[-1] == "admitting"


def test_without_late_frames_streams_are_never_ended():
    a, clock, moves, _ = controller(raise_after=1, end_after=1)
    for _ in range(10):
        d = window(a, clock, 24, busy=0.99, late=0)
        assert d is None or d.end == 0
    assert "ended_streams" not in moves


def test_a_fixed_limit_stays_but_the_ladder_still_protects_the_streams():
    a, clock, moves, _ = controller(adaptive=False)
    for _ in range(3):
        window(a, clock, 20, busy=1.0, late=100)
    assert a.limit == 20 and a.frames_per_step == 8


def test_no_ladder_when_switched_off():
    a, clock, moves, _ = controller(ladder=False)
    for _ in range(6):
        assert window(a, clock, 20, busy=1.0, late=100) is None
    assert a.frames_per_step == 4 and "raised_frames_per_step" not in moves


def test_an_idle_worker_reruns_the_self_benchmark_and_takes_its_number():
    a, clock, _, limits = controller(probe_idle_s=5.0, probe_every_s=30.0)
    a.note_idle(True)
    clock.t += 4.0
    assert not a.probe_due()  # idle 4 s < 5 s
    clock.t += 27.0
    assert a.probe_due()  # idle 31 s, last measurement 31 s ago
    a.set_probe(40, "ms per step 1: 5.0")
    assert a.limit == 40 and limits[-1] == (40, "idle self-benchmark")  # higher: taken at once
    assert not a.probe_due()  # just measured
    a.set_probe(4, "ms per step 1: 19.6")  # one disturbed measurement does not cut it ...
    assert a.limit == 40
    a.set_probe(12, "ms per step 1: 14.0")  # ... two in a row do, to the higher of the two
    assert a.limit == 12 and limits[-1] == (12, "idle self-benchmark")
    a.note_idle(False)
    clock.t += 100.0
    assert not a.probe_due()  # busy: the live measurement decides
