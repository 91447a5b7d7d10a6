"""An open StreamGenerate on the engine: push controls, read frames in order, half-close.

One frame per control, in order. Under the hold policy (``model.runtime.rollout``) the worker
commits a step's ``frames_per_step`` frames when the step's first control is there; the frames
whose controls have not arrived yet wait here and go out the moment their control is pushed (no
model call, no trip through the worker), and those past a half-close are dropped.

What a stream holds is bounded: the controls received whose frames the client has not read
yet (at most ``max_stream_pending``, checked here, once), at most a step of frames generated
ahead, the root state and the job's own windows; nothing grows with the stream's length.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import AsyncIterator

import numpy as np

from model.runtime.footlock import FootLock
from model.runtime.trajectory import integrate
from service.batcher import Batcher
from service.errors import CapacityExceeded, ServiceError
from service.schemas.generate import GenerateSpec
from service.tickets import ControlsArrived, Done, Failed, Frames, StreamTicket


@dataclass(frozen=True)
class StreamFrame:
    """One committed frame of a stream: its index (from 0), pose (P,) and root (x, z, heading)."""

    index: int
    pose: np.ndarray
    root: np.ndarray


class GenerationStream:
    """The event-loop side of one stream; ``Engine.open_stream`` makes it."""

    def __init__(self, batcher: Batcher, ticket: StreamTicket, spec: GenerateSpec, seed: int,
                 max_pending: int, retry_after_s: int, foot_lock: FootLock | None = None) -> None:
        self._batcher = batcher
        self._ticket = ticket
        self.session_id = spec.session_id
        self.seed = seed
        self.sampler = spec.sampler
        self._max_pending, self._retry_after_s = max_pending, retry_after_s
        self._root = np.zeros(3, np.float64)  # (x, z, heading) at the last frame given out
        self._step = np.asarray(spec.history_controls[-1], np.float32)  # moves the root into the next frame
        self._unread: deque[np.ndarray] = deque()  # controls received, their frames not given out yet
        self._ahead: deque[np.ndarray] = deque()  # frames committed, their controls not received yet
        self._index = 0
        self._lock = foot_lock  # pins planted heels of each frame as it goes out (causal)

    @property
    def foot_lock(self) -> bool:
        """Whether this stream's frames go out with planted heels pinned."""
        return self._lock is not None

    @property
    def pending(self) -> int:
        """Control frames received whose generated frame the client has not been given yet."""
        return len(self._unread)

    def push(self, controls: np.ndarray) -> None:
        """Append validated raw controls (k, C), each answered by one frame in order.

        Raises CapacityExceeded when more than ``max_stream_pending`` would be waiting: to be
        generated, or generated and not yet taken by the client (one that never reads cannot make
        the server buffer its frames without bound).
        """
        if len(controls) == 0:
            return
        if len(self._unread) + len(controls) > self._max_pending:
            raise CapacityExceeded(
                f"controls: more than {self._max_pending} control frames are waiting to be generated or read; "
                "read frames before sending more", self._retry_after_s)
        self._batcher.push_controls(self._ticket, controls)
        self._unread.extend(controls)
        if self._ahead:  # frames generated ahead can go now
            self._ticket.events.put_nowait(ControlsArrived())

    def close_input(self) -> None:
        """No more controls: the frames already asked for still come, then the stream ends."""
        self._batcher.close_input(self._ticket)

    def fail(self, error: ServiceError) -> None:
        """End the stream with ``error`` (e.g. an invalid message): out of the batch, frames() raises."""
        self._batcher.cancel(self._ticket)
        self._ticket.events.put_nowait(Failed(error))

    def _next_root(self) -> np.ndarray:
        self._root = integrate(self._step[None], start=tuple(self._root))[-1]
        if self._unread:
            self._step = self._unread.popleft()  # this frame's control moves the root into the next
        return np.asarray(self._root, np.float32)

    async def frames(self) -> AsyncIterator[StreamFrame]:
        """Yield each frame the moment the worker commits it; ends after the half-close is served.

        Raises DeadlineExceeded (deadline or idle timeout), InternalError, or NotReady when the
        engine stops under it.
        """
        while True:
            event = await self._ticket.next_event()
            if isinstance(event, Frames):
                self._ahead.extend(event.frames)
            elif isinstance(event, Failed):
                raise event.error
            while self._ahead and self._unread:  # a frame goes out once its control is here
                pose, root = self._ahead.popleft(), self._next_root()
                yield StreamFrame(self._index, pose if self._lock is None else self._lock.step(pose, root), root)
                self._index += 1
            if isinstance(event, Done):
                return  # frames generated past the half-close (held controls) are dropped
