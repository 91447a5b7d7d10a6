"""The typed work items of the batcher, and the events they send back to the event loop.

A ``Ticket`` is one request inside the batcher: which ``GenerationJob``s it has for the next tick
(``jobs``), what its turn between ticks does (``poll``: feed stream controls and send the frames
they let its job give out, expire an idle stream) and what it makes of the frames a tick gave out
(``collect``). Three kinds: a unary
generation, a stream, and a reconstruction (rounds of jobs from
``model.runtime.reconstruction.ReconstructionTask``). Only the batcher's worker thread touches
the jobs; the event loop reads ``Event``s from the ticket's queue.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from model.runtime.reconstruction import ReconstructionTask
from model.runtime.rollout import GenerationJob, Output, Phase, TickResult
from service.errors import DeadlineExceeded, InternalError, ServiceError


@dataclass(frozen=True)
class Frames:
    """Frames a job gave out: raw units (k, P), after the foot lock where it locks, and the root
    (x, z, heading) of each, (k, 3)."""

    frames: np.ndarray
    roots: np.ndarray


@dataclass(frozen=True)
class Done:
    """The ticket finished; ``result`` is a reconstruction's (poses (F, P), filled (F, J)) or None."""

    result: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class Failed:
    """The ticket ended with ``error`` (deadline, shutdown, model failure, invalid stream input)."""

    error: ServiceError


@dataclass(frozen=True)
class ControlsArrived:
    """Put by the event loop itself (``GenerationStream.push``): frames generated ahead may go out."""


Event = Union[Frames, Done, Failed, ControlsArrived]
log = logging.getLogger(__name__)


class Ticket:
    """One request in the batcher, and the queue its events reach the event loop by.

    Create it on the event loop (its ``asyncio.Queue`` belongs to that loop). Subclasses say
    what runs; the batcher calls ``jobs``, ``poll`` and ``collect`` with its lock held.
    """

    def __init__(self, *, deadline: float | None = None, label: str = "") -> None:
        self.deadline = deadline  # time.monotonic() by which the work must be finished
        self.label = label  # for logs only
        self.loop = asyncio.get_running_loop()
        self.events: asyncio.Queue[Event] = asyncio.Queue()
        self.finished = False  # done, failed or cancelled: out of the batcher
        self.holds_slot = False  # one of the batcher's shared slots is taken for it (submit to finish)

    def emit(self, event: Event) -> None:
        """Send an event to the event loop (from any thread)."""
        try:
            self.loop.call_soon_threadsafe(self.events.put_nowait, event)
        except RuntimeError:  # the loop is closed: nobody is listening any more
            pass

    async def next_event(self) -> Event:
        """The next event from the worker (awaits on the event loop)."""
        return await self.events.get()

    def jobs(self) -> list[GenerationJob]:
        """The jobs the next tick should advance (none: nothing to do now)."""
        raise NotImplementedError

    def poll(self, now: float) -> tuple[list[Event], float | None]:
        """Between ticks: (the events it gives now, an ending one last; the next time it must be polled)."""
        return [], None

    def collect(self, given: TickResult) -> list[Event]:
        """After a tick over some of ``jobs()``: the events it gives, an ending one (Done, Failed) last."""
        raise NotImplementedError


def _non_finite(label: str, values: np.ndarray) -> Failed | None:
    if np.all(np.isfinite(values)):
        return None
    log.error("non-finite values from the model (%s)", label)
    return Failed(InternalError("the model produced non-finite values"))


class GenerationTicket(Ticket):
    """A unary generation: one job; its frames go out as each tick gives them out."""

    def __init__(self, job: GenerationJob, **kw) -> None:
        super().__init__(**kw)
        self.job = job

    def jobs(self) -> list[GenerationJob]:
        return [self.job] if self.job.runnable else []

    def poll(self, now: float) -> tuple[list[Event], float | None]:
        return self._events(None), None

    def collect(self, given: TickResult) -> list[Event]:
        frames = given.get(self.job)
        return self._events(None if frames is None else Output(frames, given.roots[self.job]))

    def _events(self, out: Output | None) -> list[Event]:
        """The frames the job gave out (checked finite), then Done once the job is done."""
        events: list[Event] = []
        if out is not None and len(out.frames):
            bad = _non_finite(self.label, out.frames)
            if bad is not None:
                return [bad]
            events.append(Frames(out.frames, out.roots))
        if self.job.done:
            events.append(Done())
        return events


class StreamTicket(GenerationTicket):
    """A stream: controls arrive from the event loop (``pending``), handed to the job between ticks;
    a control may let the job give out a frame it generated ahead, which goes out at once.

    ``idle_timeout``: a stream starved of controls for this long ends with DeadlineExceeded.
    ``on_frames``: each time frames go out, ``on_frames(delays)`` is called (worker thread) with
    each frame's delay in seconds after its own control arrived (0 for a frame generated before
    its control: on time, and for the stream's first ``warmup_frames``, at least its first step:
    streams that start together wait for each other's first steps, which is no sign of overload).
    ``max_frames_per_step``: the most frames a step of this stream may commit when the overload
    ladder raises them (``set_frames_per_step``).
    """

    def __init__(self, job: GenerationJob, *, idle_timeout: float | None = None,
                 on_frames: Callable[[list[float]], None] | None = None, max_frames_per_step: int | None = None,
                 warmup_frames: int = 0, **kw) -> None:
        super().__init__(job, **kw)
        self.idle_timeout = idle_timeout
        self.pending: list[tuple[np.ndarray, tuple[tuple[int, str], ...], float]] = []  # raw controls (k, C) not
        # yet handed to the job, each with its style changes (offset into those controls, style name) and arrival
        self.close_requested = False
        self.starved_since: float | None = None
        self.admitted_at = time.monotonic()
        self.base_frames_per_step = job.frames_per_step
        self.max_frames_per_step = max(job.frames_per_step, min(max_frames_per_step or job.T_p, job.T_p))
        self.on_frames = on_frames
        self.warmup_frames = max(int(warmup_frames), job.frames_per_step)  # frames whose delay is not reported (0.0)
        self._arrivals: deque[tuple[int, float]] = deque()  # (end index of a message's controls, arrival time)
        if job.controls_received:
            self._arrivals.append((job.controls_received, self.admitted_at))
        self._out = 0  # frames given out so far

    def set_frames_per_step(self, k: int) -> None:
        """Commit ``k`` frames a step from the next step on, within [its own frames per step,
        ``max_frames_per_step``] (worker thread)."""
        self.job.frames_per_step = max(self.base_frames_per_step, min(k, self.max_frames_per_step))

    def _events(self, out: Output | None) -> list[Event]:
        events = super()._events(out)
        if out is not None and len(out.frames) and self.on_frames is not None:
            self._note_delays(len(out.frames))
        return events

    def _note_delays(self, n: int) -> None:
        now, arrivals = time.monotonic(), self._arrivals
        delays = [0.0] * n  # a frame given out before its control arrived is on time
        for k, i in enumerate(range(self._out, self._out + n)):
            if i < self.warmup_frames:
                continue  # a stream's first frames wait for its first steps, beside every stream starting with it
            while arrivals and arrivals[0][0] <= i:  # controls of earlier frames only
                arrivals.popleft()
            if not arrivals:
                break  # this frame's control is not here yet, nor those of the rest
            delays[k] = now - arrivals[0][1]
        self._out += n
        self.on_frames(delays)

    def poll(self, now: float) -> tuple[list[Event], float | None]:
        job = self.job
        if self.pending:
            self.starved_since = None
            for controls, styles, arrived in self.pending:
                first = job.controls_received  # the frame this message's first control answers
                for offset, name in styles:  # validated against the model's styles at the boundary
                    job.set_style(name, at_frame=first + offset)
                job.push_controls(controls)
                self._arrivals.append((job.controls_received, arrived))
            self.pending.clear()
        if self.close_requested and not job.closed:
            job.close()
        events = self._events(job.take_output())
        if events and not isinstance(events[-1], Frames):  # done, or non-finite frames
            return events, None
        if job.phase is Phase.STARVED and self.idle_timeout is not None:
            self.starved_since = self.starved_since or now
            due = self.starved_since + self.idle_timeout
            if now >= due:
                return events + [Failed(DeadlineExceeded(f"stream idle for {self.idle_timeout:g} s without controls"))], None
            return events, due
        return events, None


class ReconstructionTicket(Ticket):
    """A reconstruction: rounds of jobs (``ReconstructionTask``), batched with everything else;
    it ends with ``Done((poses, filled))`` after its last round."""

    def __init__(self, task: ReconstructionTask, **kw) -> None:
        super().__init__(**kw)
        self.task = task

    def jobs(self) -> list[GenerationJob]:
        return [j for j in self.task.jobs if j.runnable]

    def poll(self, now: float) -> tuple[list[Event], float | None]:
        end = self._settle()
        return ([] if end is None else [end]), None

    def collect(self, given: TickResult) -> list[Event]:
        end = self._settle()
        return [] if end is None else [end]

    def _settle(self) -> Event | None:
        task = self.task
        while not task.finished and all(j.done for j in task.jobs):
            task.advance()
        if not task.finished:
            return None
        r = task.result()
        bad = _non_finite(self.label, r.poses)
        return bad if bad is not None else Done((r.poses, r.filled))
