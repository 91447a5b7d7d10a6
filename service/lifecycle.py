"""The engine's lifecycle: created -> loading -> ready -> draining -> stopped, and work in flight.

Readiness listeners (the gRPC health service, the ``modiff_ready`` gauge) hear every flip of
``ready``; ``wait_idle`` is how a drain waits for the requests in flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Callable

STATES = ("created", "loading", "ready", "draining", "stopped")


class Lifecycle:
    """The state and the count of requests in flight."""

    def __init__(self) -> None:
        self.state = "created"
        self.inflight = 0
        self._listeners: list[Callable[[bool], None]] = []

    @property
    def ready(self) -> bool:
        """True while the model is loaded and warm and the service is not draining."""
        return self.state == "ready"

    @property
    def closing(self) -> bool:
        """True once draining or stopped."""
        return self.state in ("draining", "stopped")

    def on_serving_change(self, callback: Callable[[bool], None]) -> None:
        """Call ``callback(ready)`` now and whenever readiness flips."""
        self._listeners.append(callback)
        callback(self.ready)

    def set(self, state: str) -> None:
        """Move to ``state``, telling the listeners when readiness flips."""
        assert state in STATES, state
        was = self.ready
        self.state = state
        if was != self.ready:
            for cb in self._listeners:
                cb(self.ready)

    @contextlib.contextmanager
    def in_flight(self):
        """Count a request as in flight for the duration of the block."""
        self.inflight += 1
        try:
            yield
        finally:
            self.inflight -= 1

    async def wait_idle(self, timeout_s: float) -> bool:
        """Wait until nothing is in flight or ``timeout_s`` passes; True when idle."""
        deadline = time.monotonic() + timeout_s
        while self.inflight and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return self.inflight == 0
