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

from model.runtime.rollout import GenerationJob, TickResult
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
    """

    def __init__(self, bundle, tick: TickFn, *, max_active: int, max_queue: int, max_rows: int,
                 retry_after_s: int = 1, on_frames: Callable[[int], None] | None = None,
                 on_gauges: Callable[[int, int], None] | None = None, slots: Slots | None = None) -> None:
        self.bundle = bundle
        self.tick = tick
        self.max_active, self.max_queue, self.max_rows = max_active, max_queue, max_rows
        self.retry_after_s = retry_after_s
        self.on_frames = on_frames or (lambda n: None)
        self.on_gauges = on_gauges or (lambda a, w: None)
        self.slots = slots or Slots(max_active + max_queue)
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
            ticket.pending.append((controls, tuple(styles)))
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
            self._active.append(self._waiting.popleft())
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

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stopping:
                        return
                    wait = self._housekeeping(time.monotonic())
                    runnable = [(t, j) for t in self._active for j in t.jobs()]
                    if runnable:
                        break
                    self._cond.wait(wait)
            for start in range(0, len(runnable), self.max_rows):
                self._tick_chunk(runnable[start:start + self.max_rows])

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
