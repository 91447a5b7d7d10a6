"""Stream admission that follows the machine: a live limit per model, and the overload ladder.

The start-up self-benchmark (``service.capacity``) gives the first limit. From then on the
model's batcher thread reports what it actually achieves: the seconds it spends in model calls
(``observe_busy``) and, for every stream frame it gives out, how long after that frame's control
arrived (``observe_frames``). Every ``interval_s`` it calls ``control``, which reads that window:

- **busy**, the share of the window the worker spent working, and **late**, the share of stream
  frames given out more than ``late_s`` after their control. The window is *overloaded* when late
  > ``late_share``, or busy > ``busy_high`` in it and the window before (streams that start
  together saturate the worker for a moment); it has *headroom* when busy < ``busy_low`` and no frame
  was late (the gap between the two is the hysteresis).
- **Limit** (AIMD, late frames as the congestion signal): overloaded with streams open, the limit
  falls to ``decrease`` times what is open (never below ``min_limit``); with headroom, while the
  limit binds (the open streams are within ``increase`` of it), it rises by ``increase`` a window,
  never past ``max_limit``. The busy share alone is a weak signal in a batching worker (more
  streams make bigger batches, which cost less a row: a worker 85% busy can still give every
  frame out on time), so its thresholds sit near saturation, and late frames decide. A worker
  idle for ``probe_idle_s`` reruns the self-benchmark (at most every ``probe_every_s``) and takes
  its number (a lower one only when the one before agrees): a server started beside a busy process recovers its limit once the process ends,
  with no stream to measure.
- **Ladder** (``ladder``): when the machine slows under the streams already admitted, the
  service keeps them real time before it keeps them exact. 1: the limit falls below the open
  streams, so nothing more is admitted; 2: after ``raise_after`` overloaded windows in a row, the
  frames a stream's step commits double (up to ``max_frames_per_step``; each stream's own bound
  applies), so each stream needs half the steps a second (the hold policy: the last control held
  for the frames of a step it has not arrived for); 3: after ``end_after`` more overloaded
  windows with late frames at the highest frames per step, the newest streams above the limit
  end with RESOURCE_EXHAUSTED and a retry-after. Back down the ladder as the load allows: frames
  per step halve again after ``restore_after`` windows in a row with no late frame and the worker
  below ``busy_low`` (and rise again if that makes frames late).

Each move is a log line and a metric (``service.metrics``: ``modiff_stream_limit``,
``modiff_stream_limit_changes_total{reason}``, ``modiff_stream_ladder_total{action}``, ...);
``GET /healthz`` reports the limit and why it last moved (``snapshot``).

Threads: ``observe_*``, ``control`` and ``set_probe`` run on the batcher's worker thread; the event
loop reads ``limit`` (one int) and ``snapshot()``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

log = logging.getLogger(__name__)

LEVELS = ("normal", "not_admitting", "frames_per_step_raised", "ending_streams")


@dataclass(frozen=True)
class AdmissionConfig:
    """The controller's bounds, thresholds and pace (from ``Settings``: ``AdmissionConfig.from_settings``)."""

    adaptive: bool = True  # False: the limit stays where it starts (stream_capacity set by hand)
    ladder: bool = True  # raise frames per step, then end the newest streams, under overload
    interval_s: float = 1.0
    busy_high: float = 0.98
    busy_low: float = 0.9
    late_s: float = 0.05
    late_share: float = 0.01
    min_limit: int = 1
    max_limit: int = 64
    decrease: float = 0.8
    increase: int = 2
    raise_after: int = 2  # overloaded windows in a row before frames per step rise
    end_after: int = 3  # overloaded windows with late frames at the top frames per step before streams end
    restore_after: int = 10  # windows in a row without a late frame before frames per step come back down
    probe_idle_s: float = 5.0  # 0: never rerun the self-benchmark
    probe_every_s: float = 30.0

    @classmethod
    def from_settings(cls, s, fps: float) -> "AdmissionConfig":
        """The settings' values; ``late_s`` defaults to one frame period at ``fps``."""
        interval = s.stream_control_interval_s
        return cls(adaptive=s.stream_capacity == 0 and s.stream_adaptive, ladder=s.stream_ladder,
                   interval_s=interval, busy_high=s.stream_busy_high, busy_low=s.stream_busy_low,
                   late_s=(s.stream_late_ms / 1e3) if s.stream_late_ms else 1.0 / fps, late_share=s.stream_late_share,
                   min_limit=min(s.stream_limit_min, s.max_streams), max_limit=s.max_streams,
                   decrease=s.stream_limit_decrease, increase=s.stream_limit_increase,
                   raise_after=max(1, math.ceil(s.stream_raise_after_s / interval)),
                   end_after=max(1, math.ceil(s.stream_end_after_s / interval)),
                   restore_after=max(1, math.ceil(s.stream_restore_after_s / interval)),
                   probe_idle_s=s.stream_probe_idle_s, probe_every_s=s.stream_probe_every_s)


@dataclass(frozen=True)
class Decision:
    """What the batcher does to its streams after a window: the frames per step they run at (each
    capped by its own bound), and how many of the newest to end."""

    frames_per_step: int
    end: int = 0


@dataclass
class Window:
    """What the worker did since the last control."""

    start: float
    busy_s: float = 0.0
    frames: int = 0
    late: int = 0
    worst_delay_s: float = 0.0


@dataclass
class Hooks:
    """Where a move is recorded (metrics), all optional."""

    limit: Callable[[int, str], None] = lambda limit, reason: None
    ladder: Callable[[str], None] = lambda action: None
    window: Callable[[float, float, int], None] = lambda busy, late, frames_per_step: None


class StreamAdmission:
    """The live stream limit of one model and its overload ladder.

    Args:
        model: the model's name (log lines).
        config: bounds, thresholds, pace.
        frames_per_step: the frames a stream's step commits normally (``ModelWorker.stream_frames_per_step``).
        max_frames_per_step: the most the ladder may raise it to (at most the model's T_p).
        hooks: ``limit(limit, reason)``, ``ladder(action)``, ``window(busy, late, frames_per_step)``.
        clock: ``time.monotonic`` (tests pass their own).
    """

    def __init__(self, model: str, config: AdmissionConfig, frames_per_step: int, max_frames_per_step: int,
                 hooks: Hooks | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.model, self.config = model, config
        self.base_frames_per_step = frames_per_step
        self.max_frames_per_step = max(frames_per_step, max_frames_per_step)
        self.frames_per_step = frames_per_step
        self.hooks = hooks or Hooks()
        self.clock = clock
        self.limit = 0
        self.source = "unset"
        self.reason = "not measured yet"
        self.changed_at = clock()
        self.level = 0
        self.busy = 0.0  # of the last window
        self.late = 0.0
        self._overloaded_run = 0  # overloaded windows in a row
        self._busy_run = 0  # windows in a row with the worker above busy_high
        self._top_run = 0  # ... of them at the highest frames per step, with late frames
        self._calm_run = 0  # windows in a row with no late frame and the worker below busy_low
        now = clock()
        self._window = Window(now)
        self._idle_since: float | None = now
        self._last_probe = now
        self._probe_prev = 0  # the last self-benchmark's streams (``set_probe``)

    # ------------------------------------------------------------------ set-up
    def start(self, limit: int, source: str, reason: str) -> None:
        """The first limit (the self-benchmark's, or the settings')."""
        self.source = source
        self._set_limit(limit, reason)
        self._last_probe = self.clock()
        self._probe_prev = limit  # the start-up measurement counts as the one before the first probe

    # ------------------------------------------------------------------ worker-thread side
    def observe_busy(self, seconds: float) -> None:
        """The worker spent ``seconds`` working (ticks and the polls between them)."""
        self._window.busy_s += seconds

    def observe_frames(self, frames: int, late: int, worst_delay_s: float) -> None:
        """A stream gave out ``frames`` frames, ``late`` of them more than ``late_s`` after their control."""
        w = self._window
        w.frames += frames
        w.late += late
        w.worst_delay_s = max(w.worst_delay_s, worst_delay_s)

    def note_idle(self, idle: bool) -> None:
        """Whether the worker has nothing at all to do now (no ticket active or waiting)."""
        if not idle:
            self._idle_since = None
        elif self._idle_since is None:
            self._idle_since = self.clock()

    def probe_due(self) -> bool:
        """True when an idle worker should rerun the self-benchmark now."""
        c = self.config
        if not c.adaptive or c.probe_idle_s <= 0 or self._idle_since is None:
            return False
        now = self.clock()
        return now - self._idle_since >= c.probe_idle_s and now - self._last_probe >= c.probe_every_s

    def set_probe(self, limit: int, detail: str) -> None:
        """The idle self-benchmark's number (no stream open, nothing to protect). A higher one is
        taken at once; a lower one only as far as the one before it agrees (the higher of the two),
        so a single disturbed measurement does not cut the limit."""
        self._last_probe = self.clock()
        self._window = Window(self._last_probe)
        prev, self._probe_prev = self._probe_prev, limit
        new = limit if limit >= self.limit else max(limit, prev)
        if new != self.limit:
            self._set_limit(new, f"idle self-benchmark: {detail}")

    def due(self) -> float:
        """Seconds until the next ``control`` is due (0: now)."""
        return max(0.0, self._window.start + self.config.interval_s - self.clock())

    def control(self, open_streams: int) -> Decision | None:
        """Close the window if it is over: move the limit and the ladder; the batcher applies the
        returned decision to its streams (None: nothing changed for them)."""
        now = self.clock()
        w, c = self._window, self.config
        elapsed = now - w.start
        if elapsed < c.interval_s:
            return None
        self._window = Window(now)
        self.busy = min(1.0, w.busy_s / elapsed) if elapsed > 0 else 0.0
        self.late = w.late / w.frames if w.frames else 0.0
        self.hooks.window(self.busy, self.late, self.frames_per_step)
        # a saturated worker counts from its second window in a row (a burst of streams starting
        # together saturates one); late frames count at once
        self._busy_run = self._busy_run + 1 if self.busy > c.busy_high else 0
        overloaded = self._busy_run >= 2 or self.late > c.late_share
        headroom = self.busy < c.busy_low and w.late == 0
        if c.adaptive and open_streams:
            if overloaded:
                new = max(c.min_limit, min(self.limit, math.floor(open_streams * c.decrease)))
                if new < self.limit:
                    self._set_limit(new, f"overloaded: worker busy {self.busy:.0%}, {self.late:.1%} of stream "
                                         f"frames late (worst {w.worst_delay_s * 1e3:.0f} ms), {open_streams} streams open")
            elif headroom and self.frames_per_step == self.base_frames_per_step and \
                    open_streams >= self.limit - c.increase:  # the limit binds, and the ladder is down
                new = min(c.max_limit, self.limit + c.increase)
                if new > self.limit:
                    self._set_limit(new, f"headroom: worker busy {self.busy:.0%} with {open_streams} streams open")
        if open_streams and self.limit < open_streams and self.level == 0:
            self._move(1, "not_admitting", f"{open_streams} streams open above the limit {self.limit}")
        return self._ladder(overloaded, w.late > 0, open_streams)

    # ------------------------------------------------------------------ the ladder
    def _ladder(self, overloaded: bool, late: bool, open_streams: int) -> Decision | None:
        c = self.config
        if not c.ladder:
            return None
        if not overloaded or not open_streams:
            self._overloaded_run = self._top_run = 0
            self._calm_run = self._calm_run + 1 if not late and self.busy < c.busy_low else 0
            if self.level == 3:
                self._move(self._raised_level(), "stopped_ending_streams",
                           f"worker busy {self.busy:.0%}, no frame late")
            if self.frames_per_step > self.base_frames_per_step and self._calm_run >= c.restore_after:
                self._calm_run = 0
                self.frames_per_step = max(self.base_frames_per_step, self.frames_per_step // 2)
                self._move(self._raised_level(), "restored_frames_per_step",
                           f"worker busy {self.busy:.0%}: streams back to {self.frames_per_step} frames per step")
                return Decision(self.frames_per_step)
            if self.level and open_streams <= self.limit and self.frames_per_step == self.base_frames_per_step:
                self._move(0, "admitting", f"{open_streams} streams open within the limit {self.limit}")
            return None
        self._overloaded_run += 1
        self._calm_run = 0
        if self._overloaded_run >= c.raise_after and self.frames_per_step < self.max_frames_per_step:
            self._overloaded_run = 0
            self.frames_per_step = min(self.max_frames_per_step, 2 * self.frames_per_step)
            self._move(2, "raised_frames_per_step", f"overloaded (worker busy {self.busy:.0%}, {self.late:.1%} of "
                       f"frames late): streams commit {self.frames_per_step} frames a step")
            return Decision(self.frames_per_step)
        if self.frames_per_step >= self.max_frames_per_step and late:
            self._top_run += 1
            if self._top_run >= c.end_after:
                self._top_run = 0
                end = max(1, open_streams - self.limit)
                self._move(3, "ended_streams", f"still {self.late:.1%} of frames late at {self.frames_per_step} "
                           f"frames per step: ending the {end} newest of {open_streams} streams")
                return Decision(self.frames_per_step, end=end)
        return None

    def _raised_level(self) -> int:
        """The ladder's level below ending streams: 2 while frames per step are raised, else 1."""
        return 2 if self.frames_per_step > self.base_frames_per_step else 1

    def _move(self, level: int, action: str, why: str) -> None:
        self.level = level
        self.hooks.ladder(action)
        (log.warning if action in ("not_admitting", "raised_frames_per_step", "ended_streams") else log.info)(
            "streams of %s: %s (%s)", self.model, action.replace("_", " "), why)

    def _set_limit(self, limit: int, reason: str) -> None:
        c = self.config
        limit = int(min(c.max_limit, max(c.min_limit if c.adaptive else 0, limit)))
        if limit == self.limit and self.reason != "not measured yet":
            return
        old, self.limit, self.reason, self.changed_at = self.limit, limit, reason, self.clock()
        kind = reason.split(":")[0]
        self.hooks.limit(limit, kind)
        log.info("stream limit of %s: %d -> %d (%s)", self.model, old, limit, reason)

    # ------------------------------------------------------------------ reporting
    def snapshot(self) -> dict:
        """What ``GET /healthz`` reports for this model."""
        return {"limit": self.limit, "source": self.source, "adaptive": self.config.adaptive, "reason": self.reason,
                "changed_s_ago": round(self.clock() - self.changed_at, 1), "level": LEVELS[self.level],
                "busy": round(self.busy, 3), "late": round(self.late, 4), "frames_per_step": self.frames_per_step,
                "base_frames_per_step": self.base_frames_per_step}
