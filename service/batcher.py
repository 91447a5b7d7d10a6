"""Continuous batching at the level of diffusion steps: one worker thread ticks every active job.

Each iteration of the worker loop admits waiting jobs (up to ``max_active``), hands new stream
controls to their jobs, then calls the runtime's ``tick(bundle, jobs)`` over the runnable jobs in
chunks of at most ``max_rows``: one encoder call for the jobs starting an autoregressive step and
one decoder call for every denoising job, whatever its diffusion step. Committed frames go back
to the event loop at once (``loop.call_soon_threadsafe``); a job leaves the batch as soon as its
last frame is out, and a cancelled or expired job leaves at once.

The worker thread is the only thread that touches a ``GenerationJob``; other threads talk to it
through ``Ticket`` fields guarded by the batcher's condition variable.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from service.errors import CapacityExceeded, DeadlineExceeded, InternalError, NotReady, ServiceError

log = logging.getLogger(__name__)

TickFn = Callable[[Any, Sequence[Any]], Mapping[Any, np.ndarray]]


class Ticket:
    """One generation job inside the batcher, and the queue its results reach the event loop by.

    Create it on the event loop (its ``asyncio.Queue`` belongs to that loop). Events are
    ``("frames", ndarray (k, P))``, ``("done", None)`` and ``("error", ServiceError)``.
    """

    def __init__(self, job: Any, *, stream: bool = False, deadline: float | None = None,
                 idle_timeout: float | None = None, label: str = "") -> None:
        self.job = job
        self.stream = stream
        self.deadline = deadline  # time.monotonic() by which the job must be finished
        self.idle_timeout = idle_timeout  # a stream starved for this long ends
        self.label = label  # for logs only
        self.loop = asyncio.get_running_loop()
        self.events: asyncio.Queue = asyncio.Queue()
        self.pending: list[np.ndarray] = []  # stream controls not yet handed to the job
        self.pending_frames = 0
        self.close_requested = False
        self.finished = False  # done, failed or cancelled: out of the batcher
        self.starved_since: float | None = None

    def _emit(self, kind: str, value: Any = None) -> None:
        try:
            self.loop.call_soon_threadsafe(self.events.put_nowait, (kind, value))
        except RuntimeError:  # the loop is closed: nobody is listening any more
            pass

    async def next_event(self) -> tuple[str, Any]:
        """The next event from the worker (awaits on the event loop)."""
        return await self.events.get()


def _is_done(job) -> bool:
    return job.phase == "done"


def _is_runnable(job) -> bool:
    return job.phase not in ("done", "starved")


class Batcher:
    """The worker thread and its bounded sets of active and waiting tickets.

    Args:
        bundle: what ``tick`` runs the models with (an instrumented ``Bundle``).
        tick: ``model.runtime.rollout.tick``: (bundle, jobs) -> {job: raw frames (n, P)} committed.
        max_active: jobs in the batch at once (streams included).
        max_queue: jobs waiting for a slot; one more is refused with CapacityExceeded.
        max_rows: rows per model call; more runnable jobs are ticked in several chunks.
        retry_after_s: the Retry-After given with CapacityExceeded.
        on_frames: called in the worker with the number of frames committed by a tick.
        on_gauges: called in the worker with (active, waiting) after each change.
    """

    def __init__(self, bundle: Any, tick: TickFn, *, max_active: int, max_queue: int, max_rows: int,
                 retry_after_s: int = 1, on_frames: Callable[[int], None] | None = None,
                 on_gauges: Callable[[int, int], None] | None = None) -> None:
        self.bundle = bundle
        self.tick = tick
        self.max_active, self.max_queue, self.max_rows = max_active, max_queue, max_rows
        self.retry_after_s = retry_after_s
        self.on_frames = on_frames or (lambda n: None)
        self.on_gauges = on_gauges or (lambda a, w: None)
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
                self._finish(t, "error", NotReady("the service is shutting down", self.retry_after_s))
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    def submit(self, ticket: Ticket) -> None:
        """Queue a ticket; it joins the batch at the next tick with a free slot.

        Raises CapacityExceeded when ``max_active`` jobs run and ``max_queue`` wait already.
        """
        with self._cond:
            if self._stopping:
                raise NotReady("the service is shutting down", self.retry_after_s)
            if len(self._active) + len(self._waiting) >= self.max_active + self.max_queue:
                raise CapacityExceeded(
                    f"at capacity: {len(self._active)} jobs running and {len(self._waiting)} waiting",
                    self.retry_after_s,
                )
            self._waiting.append(ticket)
            self._gauges()
            self._cond.notify()

    def push_controls(self, ticket: Ticket, controls: np.ndarray, max_pending: int) -> None:
        """Hand a stream more control frames (raw, (k, 3)); the worker passes them to the job.

        Raises CapacityExceeded when the stream would have more than ``max_pending`` frames
        waiting to be generated.
        """
        with self._cond:
            if ticket.finished:
                return
            if ticket.pending_frames + len(controls) > max_pending:
                raise CapacityExceeded(
                    f"controls: more than {max_pending} control frames are waiting to be generated; "
                    "wait for frames before sending more", self.retry_after_s,
                )
            ticket.pending.append(controls)
            ticket.pending_frames += len(controls)
            ticket.starved_since = None
            self._cond.notify()

    def close_input(self, ticket: Ticket) -> None:
        """The stream's client half-closed: finish the frames it has controls for, then done."""
        with self._cond:
            ticket.close_requested = True
            self._cond.notify()

    def cancel(self, ticket: Ticket) -> None:
        """Drop a ticket now (client gone or deadline); its slot is free when this returns."""
        with self._cond:
            if not ticket.finished:
                self._finish(ticket, None)
                self._cond.notify()

    def counts(self) -> tuple[int, int]:
        """(active, waiting)."""
        with self._cond:
            return len(self._active), len(self._waiting)

    # ------------------------------------------------------------------ worker side

    def _finish(self, t: Ticket, kind: str | None, value: Any = None) -> None:
        """Take a ticket out (lock held) and tell its listener how it ended."""
        t.finished = True
        if t in self._active:
            self._active.remove(t)
        else:
            try:
                self._waiting.remove(t)
            except ValueError:
                pass
        if kind is not None:
            t._emit(kind, value)
        self._gauges()

    def _gauges(self) -> None:
        self.on_gauges(len(self._active), len(self._waiting))

    def _housekeeping(self, now: float) -> float | None:
        """Expire, admit, feed and retire tickets (lock held); returns seconds to the next deadline."""
        next_due: float | None = None
        for t in list(self._active) + list(self._waiting):
            if t.deadline is not None and now >= t.deadline:
                self._finish(t, "error", DeadlineExceeded("deadline exceeded before the frames were ready"))
                continue
            if t.deadline is not None:
                next_due = min(next_due or t.deadline, t.deadline)
        while self._waiting and len(self._active) < self.max_active:
            self._active.append(self._waiting.popleft())
            self._gauges()
        for t in list(self._active):
            job = t.job
            try:
                for controls in t.pending:
                    job.push_controls(controls)
                t.pending.clear()
                if t.close_requested and not getattr(job, "closed", False):
                    job.close()
            except ServiceError as e:
                self._finish(t, "error", e)
                continue
            except Exception:  # the runtime refused the controls: a bug on our side, not the client's
                log.exception("feeding controls to a stream failed (%s)", t.label)
                self._finish(t, "error", InternalError("the stream could not take these controls"))
                continue
            if _is_done(job):
                self._finish(t, "done")
            elif t.stream and job.phase == "starved" and t.idle_timeout is not None:
                t.starved_since = t.starved_since or now
                idle_due = t.starved_since + t.idle_timeout
                if now >= idle_due:
                    self._finish(t, "error", DeadlineExceeded(f"stream idle for {t.idle_timeout:g} s without controls"))
                else:
                    next_due = min(next_due or idle_due, idle_due)
        return None if next_due is None else max(next_due - now, 0.0)

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stopping:
                        return
                    wait = self._housekeeping(time.monotonic())
                    runnable = [t for t in self._active if _is_runnable(t.job)]
                    if runnable:
                        break
                    self._cond.wait(wait)
            for start in range(0, len(runnable), self.max_rows):
                self._tick_chunk(runnable[start:start + self.max_rows])

    def _tick_chunk(self, chunk: list[Ticket]) -> None:
        try:
            committed = self.tick(self.bundle, [t.job for t in chunk])
        except Exception:
            log.exception("tick failed for %d jobs", len(chunk))
            with self._cond:
                for t in chunk:
                    if not t.finished:
                        self._finish(t, "error", InternalError("the model failed on this request"))
            return
        total = 0
        with self._cond:
            for t in chunk:
                frames = committed.get(t.job)
                if t.finished or frames is None or len(frames) == 0:
                    continue
                if not np.all(np.isfinite(frames)):
                    log.error("non-finite frames from the model (%s)", t.label)
                    self._finish(t, "error", InternalError("the model produced non-finite values"))
                    continue
                total += len(frames)
                t.pending_frames = max(t.pending_frames - len(frames), 0)
                t._emit("frames", frames)
                if _is_done(t.job):
                    self._finish(t, "done")
        if total:
            self.on_frames(total)
