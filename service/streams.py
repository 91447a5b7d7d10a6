"""An open StreamGenerate on the engine: push controls, read frames in order, half-close.

One frame per control, in order. Under the hold policy (``model.runtime.rollout``) the worker
commits a step's ``frames_per_step`` frames when the step's first control is there, and its job
gives each out, with its root and, when the stream locks feet, its planted heels pinned, once the
control before it is in (``GenerationJob``: the lock runs there, on the worker thread). Here a
frame given out waits until its own control has arrived and goes out the moment it is pushed (no
model call); those past a half-close are dropped.

What a stream holds is bounded: the controls received whose frames the client has not read
yet (at most ``max_stream_pending``, checked here, once), at most a step of frames generated
ahead and the job's own windows; nothing grows with the stream's length.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import AsyncIterator

import numpy as np

from service.batcher import Batcher
from service.errors import CapacityExceeded, ServiceError
from service.schemas.generate import GenerateSpec
from service.tickets import ControlsArrived, Done, Failed, Frames, StreamTicket


@dataclass(frozen=True)
class StreamFrame:
    """One frame of a stream as it goes out: its index (from 0), pose (P,) and root (x, z, heading)."""

    index: int
    pose: np.ndarray
    root: np.ndarray


class GenerationStream:
    """The event-loop side of one stream; ``Engine.open_stream`` makes it."""

    def __init__(self, batcher: Batcher, ticket: StreamTicket, spec: GenerateSpec, seed: int,
                 max_pending: int, retry_after_s: int, foot_lock: bool = False) -> None:
        self._batcher = batcher
        self._ticket = ticket
        self.session_id = spec.session_id
        self.seed = seed
        self.sampler = spec.sampler
        self.foot_lock = foot_lock  # whether the frames come with planted heels pinned (the job's lock)
        self._max_pending, self._retry_after_s = max_pending, retry_after_s
        self._unread = 0  # controls received whose frames have not gone out yet
        self._ahead: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (pose, root) given out, control not here yet
        self._index = 0

    @property
    def pending(self) -> int:
        """Control frames received whose generated frame the client has not been given yet."""
        return self._unread

    def push(self, controls: np.ndarray, styles: tuple[tuple[int, str], ...] = ()) -> None:
        """Append validated raw controls (k, C), each answered by one frame in order, and the style
        changes they start ((offset into them, style name), checked against the model's styles).

        Raises CapacityExceeded when more than ``max_stream_pending`` would be waiting: to be
        generated, or generated and not yet taken by the client (one that never reads cannot make
        the server buffer its frames without bound).
        """
        if len(controls) == 0:
            return
        if self._unread + len(controls) > self._max_pending:
            raise CapacityExceeded(
                f"controls: more than {self._max_pending} control frames are waiting to be generated or read; "
                "read frames before sending more", self._retry_after_s)
        self._batcher.push_controls(self._ticket, controls, styles)
        self._unread += len(controls)
        if self._ahead:  # frames generated ahead can go now
            self._ticket.events.put_nowait(ControlsArrived())

    def close_input(self) -> None:
        """No more controls: the frames already asked for still come, then the stream ends."""
        self._batcher.close_input(self._ticket)

    def fail(self, error: ServiceError) -> None:
        """End the stream with ``error`` (e.g. an invalid message): out of the batch, frames() raises."""
        self._batcher.cancel(self._ticket)
        self._ticket.events.put_nowait(Failed(error))

    async def frames(self) -> AsyncIterator[StreamFrame]:
        """Yield each frame once the worker gave it out and its control is here; ends after the
        half-close is served.

        Raises DeadlineExceeded (deadline or idle timeout), InternalError, or NotReady when the
        engine stops under it.
        """
        while True:
            event = await self._ticket.next_event()
            if isinstance(event, Frames):
                self._ahead.extend(zip(event.frames, event.roots))
            elif isinstance(event, Failed):
                raise event.error
            while self._ahead and self._unread:  # a frame goes out once its control is here
                pose, root = self._ahead.popleft()
                self._unread -= 1
                yield StreamFrame(self._index, pose, root)
                self._index += 1
            if isinstance(event, Done):
                return  # frames generated past the half-close (held controls) are dropped
