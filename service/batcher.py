"""Continuous batching at the level of diffusion steps: the one thread that runs model calls.

Each iteration of the worker loop polls every ticket (expire, admit up to ``max_active``, feed
stream controls, retire), then calls the runtime's ``tick(bundle, jobs)`` over the runnable jobs
of all tickets, generations, streams and reconstruction rounds alike, in chunks of at most
``max_rows``: one encoder call for the jobs starting an autoregressive step and one decoder call
for every denoising job, whatever its diffusion step. The frames the jobs give out (with their
roots, and the foot lock where a job locks: the runtime's stage, so it runs here, never on the
event loop), at a tick or when a stream's control lets its job give out a frame it generated
ahead, go back to the event loop at once (``Ticket.emit``); a ticket leaves as soon as it is done, and a cancelled, expired or
failed one leaves at once. ``stop()`` ends everything left with NotReady (503 / UNAVAILABLE).

The worker thread is the only thread that touches a ``GenerationJob``; the event loop talks to
it through ``Ticket`` fields guarded by the batcher's condition variable.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from model.runtime.rollout import GenerationJob, Phase, TickResult
from service.admission import Decision, StreamAdmission
from service.errors import CapacityExceeded, DeadlineExceeded, InternalError, NotReady, ServiceError
from service.tickets import Event, Failed, Frames, StreamTicket, Ticket

log = logging.getLogger(__name__)

TickFn = Callable[[object, Sequence[GenerationJob]], TickResult]

class Slots:
    """The request slots every model's batcher draws from: ``capacity`` tickets in all (running or
    waiting), so several models on one machine are admitted together, not each as if alone."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._used = 0
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Take a slot; False when all are taken."""
        with self._lock:
            if self._used >= self.capacity:
                return False
            self._used += 1
            return True

    def give_back(self) -> None:
        with self._lock:
            self._used -= 1

    @property
    def used(self) -> int:
        return self._used


@dataclass(frozen=True)
class BatcherStats:
    """What the batcher holds now: tickets in the batch and tickets waiting for a slot."""

    active: int
    waiting: int

class Batcher:
    """The worker thread and its bounded sets of active and waiting tickets.

    Args:
        bundle: what ``tick`` runs the models with (an instrumented ``Bundle``).
        tick: ``model.runtime.rollout.tick``: (bundle, jobs) -> {job: raw frames (n, P)} given out
            (a ``TickResult``, with their roots).
        max_active: tickets in the batch at once (streams and reconstructions included).
        max_queue: tickets waiting for a slot; one more is refused with CapacityExceeded.
        slots: the slots shared with other models' batchers (default: max_active + max_queue of its own).
        max_rows: rows per model call; more runnable jobs are ticked in several chunks.
        retry_after_s: the Retry-After given with CapacityExceeded and NotReady.
        on_frames: called in the worker with the number of generated frames sent out by a tick or a poll.
        on_gauges: called with (active, waiting) after each change.
        finish_steps_first: while jobs are denoising, up to this many ticks in a row run only the
            decoder for them: a started step finishes in its decoder calls while the encoder calls
            of new steps wait (and batch together), at most this many ticks (a job with a long
            sampler cannot hold the others back); 0: every tick runs the encoder for starters beside
            the decoder.
        admission: the model's live stream limit (``service.admission``): told how long the
            worker works and, through the stream tickets, how late their frames are; every window
            its decision is applied here (frames per step of the streams, the newest ended).
        probe: reruns the self-benchmark on this thread when ``admission`` asks an idle worker to
            (returns the streams it measured and a description, or None: not now).
        on_ended: called with the number of streams the ladder ended.
    """

    def __init__(self, bundle, tick: TickFn, *, max_active: int, max_queue: int, max_rows: int,
                 retry_after_s: int = 1, on_frames: Callable[[int], None] | None = None,
                 on_gauges: Callable[[int, int], None] | None = None, slots: Slots | None = None,
                 finish_steps_first: int = 4, admission: StreamAdmission | None = None,
                 probe: Callable[[], tuple[int, str]] | None = None,
                 on_ended: Callable[[int], None] | None = None) -> None:
        self.bundle = bundle
        self.tick = tick
        self.max_active, self.max_queue, self.max_rows = max_active, max_queue, max_rows
        self.retry_after_s = retry_after_s
        self.on_frames = on_frames or (lambda n: None)
        self.on_gauges = on_gauges or (lambda a, w: None)
        self.slots = slots or Slots(max_active + max_queue)
        self.finish_steps_first = finish_steps_first
        self._encoders_held = 0  # ticks in a row that ran the decoder only, encoder calls waiting
        self.admission = admission
        self.probe = probe
        self.on_ended = on_ended or (lambda n: None)
        self._cond = threading.Condition()
        self._active: list[Ticket] = []
        self._waiting: deque[Ticket] = deque()
        self._stopping = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ event-loop side

    def start(self) -> None:
        """Start the worker thread."""
        self._thread = threading.Thread(target=self._run, name="modiff-batcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """End whatever is left with NotReady (503 / UNAVAILABLE), stop the worker thread and wait for it."""
        with self._cond:
            self._stopping = True
            for t in list(self._active) + list(self._waiting):
                self._finish(t, Failed(NotReady("the service is shutting down", self.retry_after_s)))
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    def submit(self, ticket: Ticket) -> None:
        """Queue a ticket; it joins the batch at the next tick with a free slot.

        Raises CapacityExceeded when ``max_active`` tickets run and ``max_queue`` wait already,
        NotReady once stopping.
        """
        with self._cond:
            if self._stopping:
                raise NotReady("the service is shutting down", self.retry_after_s)
            if not self.slots.take():
                raise CapacityExceeded(
                    f"at capacity: {self.slots.used} jobs running or waiting ({len(self._active)} running and "
                    f"{len(self._waiting)} waiting for this model)", self.retry_after_s,
                )
            ticket.holds_slot = True
            self._waiting.append(ticket)
            self._gauges()
            self._cond.notify()

    def push_controls(self, ticket: StreamTicket, controls: np.ndarray,
                      styles: tuple[tuple[int, str], ...] = ()) -> None:
        """Hand a stream more control frames (raw, (k, C)) and the style changes they start
        ((offset into them, style name)); the worker passes them to its job."""
        with self._cond:
            if ticket.finished:
                return
            ticket.pending.append((controls, tuple(styles), time.monotonic()))
            self._cond.notify()

    def close_input(self, ticket: StreamTicket) -> None:
        """The stream's client half-closed: finish the frames it has controls for, then done."""
        with self._cond:
            ticket.close_requested = True
            self._cond.notify()

    def cancel(self, ticket: Ticket, error: ServiceError | None = None) -> None:
        """Drop a ticket now (client gone, deadline, or ``error`` to send it); its slot is free on return."""
        with self._cond:
            if not ticket.finished:
                self._finish(ticket, None if error is None else Failed(error))
                self._cond.notify()

    def stats(self) -> BatcherStats:
        """Tickets in the batch and waiting, now."""
        with self._cond:
            return BatcherStats(len(self._active), len(self._waiting))

    # ------------------------------------------------------------------ worker side

    def _finish(self, t: Ticket, end: Event | None) -> None:
        """Take a ticket out (lock held) and send it its ending event (none when cancelled)."""
        t.finished = True
        if t.holds_slot:
            t.holds_slot = False
            self.slots.give_back()
        if t in self._active:
            self._active.remove(t)
        else:
            try:
                self._waiting.remove(t)
            except ValueError:
                pass
        if end is not None:
            t.emit(end)
        self._gauges()

    def _gauges(self) -> None:
        self.on_gauges(len(self._active), len(self._waiting))

    def _housekeeping(self, now: float) -> float | None:
        """Expire, admit, poll and retire tickets (lock held); returns seconds to the next due time."""
        next_due: float | None = None

        def due(at: float | None) -> None:
            nonlocal next_due
            if at is not None:
                next_due = at if next_due is None else min(next_due, at)

        for t in list(self._active) + list(self._waiting):
            if t.deadline is not None and now >= t.deadline:
                self._finish(t, Failed(DeadlineExceeded("deadline exceeded before the work was done")))
            else:
                due(t.deadline)
        admitted = False
        while self._waiting and len(self._active) < self.max_active:
            t = self._waiting.popleft()
            if self.admission is not None and isinstance(t, StreamTicket):
                t.set_frames_per_step(self.admission.frames_per_step)  # joins at the ladder's frames per step
            self._active.append(t)
            admitted = True
        if admitted:
            self._gauges()
        sent = 0
        for t in list(self._active):
            try:
                events, at = t.poll(now)
            except Exception:  # a runtime refusal here is a bug on our side, not the client's
                log.exception("polling a ticket failed (%s)", t.label)
                events, at = [Failed(InternalError("the request could not go on"))], None
            sent += self._send(t, events)
            due(at)
        if sent:
            self.on_frames(sent)
        return None if next_due is None else max(next_due - now, 0.0)

    def _send(self, t: Ticket, events: list[Event]) -> int:
        """Emit a ticket's frames, finish it on an ending event (lock held); returns the frames sent."""
        frames = 0
        for event in events:
            if isinstance(event, Frames):
                frames += len(event.frames)
                t.emit(event)
            else:
                self._finish(t, event)
        return frames

    def _streams(self) -> list[StreamTicket]:
        return [t for t in list(self._active) + list(self._waiting) if isinstance(t, StreamTicket)]

    def _control(self) -> None:
        """Close the admission window when it is due and apply its decision (lock held)."""
        a = self.admission
        if a is None or a.due() > 0:
            return
        streams = self._streams()
        decision: Decision | None = a.control(len(streams))
        if decision is None:
            return
        for t in streams:
            t.set_frames_per_step(decision.frames_per_step)
        newest = sorted(streams, key=lambda t: t.admitted_at, reverse=True)[:decision.end]
        for t in newest:
            log.warning("ending stream %s: the machine cannot serve it in real time any more", t.label)
            self._finish(t, Failed(CapacityExceeded(
                "stream ended: this server can no longer serve every open stream in real time (the newest are "
                f"ended first); retry after {self.retry_after_s} s", self.retry_after_s)))
        if newest:
            self.on_ended(len(newest))

    def _runnable(self) -> list[tuple[Ticket, GenerationJob]]:
        runnable = [(t, j) for t in self._active for j in t.jobs()]
        if self._encoders_held < self.finish_steps_first:
            denoising = [(t, j) for t, j in runnable if j.phase is Phase.DENOISE]
            if denoising and len(denoising) < len(runnable):
                self._encoders_held += 1
                return denoising
        self._encoders_held = 0
        return runnable

    def _run(self) -> None:
        a = self.admission
        busy_from = time.perf_counter()
        while True:
            probe = False
            with self._cond:
                while True:
                    if self._stopping:
                        return
                    wait = self._housekeeping(time.monotonic())
                    self._control()
                    runnable = self._runnable()
                    if runnable:
                        break
                    if a is not None:
                        a.note_idle(not self._active and not self._waiting)
                        if self.probe is not None and a.probe_due():
                            probe = True
                            break
                        wait = a.due() if wait is None else min(wait, a.due())
                        a.observe_busy(time.perf_counter() - busy_from)
                    self._cond.wait(wait)
                    busy_from = time.perf_counter()
            if probe:
                self._probe()
                busy_from = time.perf_counter()
                continue
            if a is not None:
                a.note_idle(False)
            for start in range(0, len(runnable), self.max_rows):
                self._tick_chunk(runnable[start:start + self.max_rows])
            if a is not None:
                now = time.perf_counter()
                a.observe_busy(now - busy_from)
                busy_from = now

    def _probe(self) -> None:
        """The idle self-benchmark (this thread runs every model call of the model)."""
        try:
            result = self.probe()
        except Exception:
            log.exception("the idle self-benchmark failed")
            return
        if result is None:  # not now (another model is measuring the machine)
            return
        streams, detail = result
        with self._cond:
            if not self._streams():  # a stream that arrived meanwhile is measured live instead
                self.admission.set_probe(streams, detail)

    def _tick_chunk(self, chunk: list[tuple[Ticket, GenerationJob]]) -> None:
        tickets = list(dict.fromkeys(t for t, _ in chunk))  # each once, in order
        try:
            given = self.tick(self.bundle, [j for _, j in chunk])
        except Exception:
            log.exception("tick failed for %d jobs", len(chunk))
            with self._cond:
                for t in tickets:
                    if not t.finished:
                        self._finish(t, Failed(InternalError("the model failed on this request")))
            return
        total = 0
        with self._cond:
            for t in tickets:
                if t.finished:
                    continue
                try:
                    events = t.collect(given)
                except Exception:
                    log.exception("collecting a tick's results failed (%s)", t.label)
                    events = [Failed(InternalError("the model failed on this request"))]
                total += self._send(t, events)
        if total:
            self.on_frames(total)
