"""A stream over the ``/v1/stream`` WebSocket (``websockets``' sync client), for ``RestClient``.

Messages (docs/API.md, "WebSocket"): ``{"start": {...}}``, then ``{"controls": [...]}`` (with
``"style"`` when the caller changes it) and ``{"end": true}``; the server answers ``started``, one
``frame`` per control frame, ``end``, or an ``error`` and a close with code 4000 + its status.
Command segments go as they are: the server ramps them from the stream's last control.
"""

from __future__ import annotations

import json
import threading
from typing import Iterator

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import connect

from modiff.client import errors, inputs
from modiff.client.stream import Stream
from modiff.client.types import Frame, ModelRef, Root, Sampler


def _body(data: bytes):
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return data.decode("utf-8", "replace")


class WebSocketStream(Stream):
    """One ``/v1/stream`` connection; opened, started and admitted by the constructor."""

    def __init__(self, url: str, start: dict, headers: dict, ssl_context=None, open_timeout: float | None = 30.0,
                 deadline_s: float | None = None) -> None:
        super().__init__()
        self.session_id = start["session_id"]
        self._deadline_s, self._expired, self._timer = deadline_s, False, None
        try:
            self._ws = connect(url, additional_headers=headers, open_timeout=open_timeout,
                               **({"ssl": ssl_context} if url.startswith("wss:") and ssl_context else {})).__enter__()
        except InvalidStatus as e:  # refused before the upgrade (a proxy, a wrong path)
            raise errors.from_http(e.response.status_code, _body(e.response.body or b""), e.response.headers) from None
        except TimeoutError:
            raise errors.DeadlineExceeded(f"{url}: no WebSocket opened within {open_timeout} s") from None
        except (OSError, InvalidHandshake) as e:
            raise errors.Unavailable(f"cannot open {url}: {e}") from None
        try:
            try:
                self._ws.send(json.dumps({"start": start}))
            except ConnectionClosed:
                pass  # refused at once (a wrong key): the server's error message is still to read
            first = self._next(open_timeout)
            if first.get("type") == "error":
                raise errors.from_ws(first)
            if first.get("type") != "started":
                raise errors.ModiffError(f"expected the server's started message, got {str(first)[:200]}")
        except BaseException:
            self._ws.close()
            raise
        self.started = first
        if deadline_s is not None:  # the stream's deadline, as gRPC's: past it the connection closes
            self._timer = threading.Timer(deadline_s, self._expire)
            self._timer.daemon = True
            self._timer.start()
        self.session_id = first.get("session_id", self.session_id)
        self.seed = first.get("seed")
        self.sampler = Sampler.of(first.get("sampler"))
        self.model = ModelRef(**first["model"]) if isinstance(first.get("model"), dict) else None
        self.frames_per_step = first.get("frames_per_step")
        self.lookahead = first.get("lookahead")
        self.foot_lock = first.get("foot_lock")

    def _next(self, timeout: float | None = None) -> dict:
        """The next message; the close's error when the connection ends without one."""
        try:
            text = self._ws.recv(timeout)
        except TimeoutError:
            raise errors.DeadlineExceeded(f"no answer from the stream within {timeout} s") from None
        except ConnectionClosed:
            raise self._closed_error() from None
        return json.loads(text)

    def _closed_error(self) -> errors.ModiffError:
        if self._expired:
            return errors.DeadlineExceeded(f"the stream ran past its deadline of {self._deadline_s:g} s")
        return errors.from_ws_close(self._ws.close_code, self._ws.close_reason or "")

    def _expire(self) -> None:
        self._expired = True
        self._ws.close()

    def _send(self, controls, style: str | None) -> None:
        message = {"controls": inputs.controls(controls), **inputs.optional(style=style)}
        try:
            self._ws.send(json.dumps(message))
        except ConnectionClosed:
            raise self._closed_error() from None

    def _half_close(self) -> None:
        try:
            self._ws.send(json.dumps({"end": True}))
        except ConnectionClosed:
            pass  # the server has ended the stream already: frames() tells why

    def _read(self) -> Iterator[Frame]:
        while True:
            msg = self._next()
            kind = msg.get("type")
            if kind == "frame":
                r = msg["root"]
                yield Frame(int(msg["index"]), np.asarray(msg["pose"], np.float32), Root(r["x"], r["z"], r["heading"]))
            elif kind == "end":
                self._cancel()
                return
            elif kind == "error":
                raise errors.from_ws(msg)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._ws.close()
