"""An open stream, whatever carries it (``/v1/stream`` WebSocket or gRPC ``StreamGenerate``).

``client.stream(...)`` returns one once the server admitted it (the handshake), or raises the
server's refusal (``ResourceExhausted`` with ``retry_after_s`` at capacity). Then ``send`` controls
at any pace, from any one thread, while another (or the same, between sends) reads the frames:
the server answers each control frame with one frame, in order. ``end()`` half-closes: the
frames asked for still come, then iteration stops. Leaving the ``with`` block (or ``close()``)
before the end cancels the stream.
"""

from __future__ import annotations

from typing import Iterator

from modiff.client.types import Frame, ModelRef, Sampler


class Stream:
    """Base of both transports' streams; what the handshake told is in the attributes.

    Attributes:
        session_id: the stream's session id.
        seed: the seed in force (the WebSocket's ``started`` says it; over gRPC only when given).
        sampler: the sampler in force (WebSocket), else None.
        model: the model streaming (WebSocket), else None.
        frames_per_step: frames one autoregressive step commits (both transports say it).
        lookahead: the look-ahead in force, -1 for the prefetch (WebSocket), else None.
        foot_lock: whether the planted-foot lock is on (WebSocket), else None.
        started: the raw handshake: the WebSocket's ``started`` message, gRPC's initial metadata.
        received: frames read so far.
    """

    session_id: str
    seed: int | None = None
    sampler: Sampler | None = None
    model: ModelRef | None = None
    frames_per_step: int | None = None
    lookahead: int | None = None
    foot_lock: bool | None = None

    def __init__(self) -> None:
        self.started: dict = {}
        self.received = 0
        self._ended = False
        self._closed = False

    # --------------------------------------------------------------- what a transport provides

    def _send(self, controls, style: str | None) -> None:
        raise NotImplementedError

    def _half_close(self) -> None:
        raise NotImplementedError

    def _read(self) -> Iterator[Frame]:
        """The server's frames until its end; raises the server's error."""
        raise NotImplementedError

    def _cancel(self) -> None:
        raise NotImplementedError

    # --------------------------------------------------------------- the API

    def send(self, controls, style: str | None = None) -> None:
        """Send control frames: rows ``[dx, dz, dr]`` (array-like (k, 3)) or command segments
        (dicts or ``Command``; they ramp from the stream's last control). ``style`` changes the
        stream's style from the first of these controls on (a model with styles)."""
        if self._ended or self._closed:
            raise RuntimeError("send() after end() or close(): the stream takes no more controls")
        self._send(controls, style)

    def end(self) -> None:
        """No more controls (the half-close): the frames of the controls sent still come."""
        if not (self._ended or self._closed):
            self._ended = True
            self._half_close()

    def frames(self) -> Iterator[Frame]:
        """The frames as the server sends them, one per control frame, in order, until the end."""
        for frame in self._read():
            self.received += 1
            yield frame

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def close(self) -> None:
        """Cancel the stream (if it is still open) and free its connection."""
        if not self._closed:
            self._closed = True
            self._cancel()

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
