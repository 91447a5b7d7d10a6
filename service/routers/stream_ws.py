"""``/v1/stream``: the gRPC ``StreamGenerate`` over a WebSocket, for browsers and light clients.

JSON text messages. Client: ``{"start": {...}}`` first (``StreamStart`` as JSON, with ``model`` and
``style`` if wanted; ``history`` may be left out: the model's mean pose, standing), then
``{"controls": [...]}`` (rows ``[dx, dz, dr]`` or command segments ``{"command", "frames", ...,
"style"?}`` that ramp from the stream's last control; ``"style"`` beside ``controls`` changes the
style from the message's first control on), then ``{"end": true}`` (gRPC's half-close). Server: ``started``, one ``frame`` per control frame in
order, ``end``; or one ``error`` naming the field, then a close with code 4000 + the HTTP status.
Same engine calls, limits, validation, auth and metrics as ``grpc_servicer.StreamGenerate``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time

import numpy as np
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from service.auth import bearer_ok
from service.engine import Engine, GenerationStream, ServedModel
from service.errors import Cancelled, CapacityExceeded, InvalidRequest, NotReady, ServiceError, Unauthenticated
from service.schemas.stream import StreamControlsIn, StreamStartIn
from service.metrics import boxed_model, request_model_box
from service.schemas.validation import parse_model

log = logging.getLogger(__name__)

router = APIRouter()

PATH = "/v1/stream"
SUBPROTOCOL = "modiff.v1"  # offered by browsers, which cannot set headers: with "bearer.<key>" beside it
CLOSE_NORMAL = 1000


class MessageTooLarge(ServiceError):
    """A message over ``max_body_bytes`` (HTTP 413; gRPC's RESOURCE_EXHAUSTED for a message too large)."""

    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"


def close_code(error: ServiceError) -> int:
    """The WebSocket close code of an error: 4000 + its HTTP status (4422, 4429, 4401, 4503, ...)."""
    return 4000 + int(error.http_status)


def _key_offered(websocket: WebSocket) -> str | None:
    """``Bearer <key>`` from the Authorization header, else from a ``bearer.<key>`` subprotocol."""
    header = websocket.headers.get("authorization")
    if header:
        return header
    for proto in websocket.scope.get("subprotocols", ()):
        if proto.startswith("bearer."):
            return "Bearer " + proto[len("bearer."):]
    return None


@router.websocket(PATH)
async def stream(websocket: WebSocket) -> None:
    """One stream per connection; see the module docstring and docs/API.md for the messages."""
    engine: Engine = websocket.app.state.engine
    started, outcome = time.perf_counter(), "CANCELLED"
    offered = websocket.scope.get("subprotocols", ())
    await websocket.accept(subprotocol=SUBPROTOCOL if SUBPROTOCOL in offered else None)
    with request_model_box() as box:
        try:
            outcome = await _serve(websocket, engine)
        finally:
            elapsed, model = time.perf_counter() - started, boxed_model(box)
            engine.metrics.requests.labels("ws", "stream", outcome, model).inc()
            engine.metrics.request_latency.labels("ws", "stream", model).observe(elapsed)
            log.info("ws stream %s %s %.3fs", model, outcome, elapsed)


async def _serve(websocket: WebSocket, engine: Engine) -> str:
    """Run one connection's stream; returns its outcome (a gRPC status name)."""
    outcome = "OK"
    try:
        if not bearer_ok(_key_offered(websocket), websocket.app.state.api_key):
            raise Unauthenticated("authorization: expected header 'Authorization: Bearer <API key>' "
                                  "or subprotocol 'bearer.<API key>'")
        await _Session(websocket, engine).run()
    except ServiceError as e:
        outcome = e.grpc_code
        await _send_error(websocket, e)  # nothing is sent once the client has gone
    except (WebSocketDisconnect, OSError, RuntimeError) as e:  # the client went away mid-send
        log.debug("websocket closed by the client: %r", e)
        outcome = "CANCELLED"
    except Exception:
        log.exception("unhandled error in a %s stream", PATH)
        outcome = "INTERNAL"
        await _send_error(websocket, ServiceError("internal error"))
    return outcome


async def _send_error(websocket: WebSocket, error: ServiceError) -> None:
    body = {"type": "error", "code": error.code, "status": error.http_status,
            "message": error.message, "errors": getattr(error, "errors", None) or [error.message]}
    if isinstance(error, (CapacityExceeded, NotReady)):
        body["retry_after_s"] = error.retry_after_s
    with contextlib.suppress(WebSocketDisconnect, OSError, RuntimeError):
        if WebSocketState.CONNECTED == websocket.client_state == websocket.application_state:
            await websocket.send_text(json.dumps(body))
            await websocket.close(close_code(error), error.message.encode()[:120].decode("utf-8", "ignore"))


class _Session:
    """The state of one connection: message count, the last control (commands ramp from it)."""

    def __init__(self, websocket: WebSocket, engine: Engine) -> None:
        self.ws = websocket
        self.engine = engine
        self.model: ServedModel | None = None  # the stream's model, once it starts
        self.count = 0
        self.last_control: np.ndarray | None = None
        self.style: str | None = None  # a styled model's style now (after the last message's changes)

    async def receive(self) -> dict | None:
        """The next message as a JSON object; None when the client closed the connection."""
        message = await self.ws.receive()
        if message["type"] == "websocket.disconnect":
            return None
        self.count += 1
        n = self.count
        data = message.get("text")
        if data is None:
            data = (message.get("bytes") or b"").decode("utf-8", "replace")
        limit = self.engine.settings.max_body_bytes
        if len(data) > limit:
            raise MessageTooLarge(f"message {n}: expected at most {limit} bytes, got {len(data)}")
        try:
            body = json.loads(data)
        except (ValueError, RecursionError):
            raise InvalidRequest(f"message {n}: expected a JSON object (the message is not valid JSON)") from None
        if not isinstance(body, dict) or sorted(body) not in (["start"], ["controls"], ["end"], ["controls", "style"]):
            got = sorted(body) if isinstance(body, dict) else type(body).__name__
            raise InvalidRequest(f"message {n}: expected an object with one key, start, controls or end (controls "
                                 f"may come with style), got {got}")
        return body

    async def run(self) -> None:
        engine = self.engine
        engine.require_ready()
        first = await self.receive()
        if first is None:
            raise Cancelled("the client closed before starting")
        if "start" not in first:
            raise InvalidRequest(f"start: expected the first message to be start, got {next(iter(first))}")
        start = first["start"]
        name = start.get("model") if isinstance(start, dict) else None
        self.model = model = engine.model(name if isinstance(name, str) else None)
        if isinstance(start, dict) and "history" not in start:  # standing, in the model's mean pose
            start = {**start, "history": model.example_generate_request(frames=1)["history"]}
        spec = parse_model(StreamStartIn, start, prefix="start.").to_spec(model.limits)
        self.last_control = spec.history_controls[-1]
        self.style = spec.style or model.limits.default_style
        async with engine.open_stream(spec) as stream:
            await self.ws.send_text(json.dumps({
                "type": "started", "session_id": stream.session_id, "seed": stream.seed,
                "sampler": stream.sampler.to_dict(), "lookahead": engine.stream_lookahead(spec.lookahead),
                "frames_per_step": engine.stream_frames_per_step_of(spec.model), "foot_lock": stream.foot_lock,
                "model": model.ref(), "commands": model.commands(self.style),
                "style": self.style, "styles": list(model.styles),
            }))
            reader = asyncio.create_task(self._read_controls(stream))
            sent = 0
            try:
                async for frame in stream.frames():
                    x, z, h = frame.root.tolist()
                    await self.ws.send_text(json.dumps({
                        "type": "frame", "index": frame.index, "pose": frame.pose.tolist(),
                        "root": {"x": x, "z": z, "heading": h}}))
                    sent += 1
                if reader.done():
                    reader.result()  # re-raises a reading error
            finally:  # after ``end`` the reader still waits, only to notice a disconnect
                reader.cancel()
                if reader.done() and not reader.cancelled():
                    reader.exception()  # retrieved: the same error already ended frames()
        await self.ws.send_text(json.dumps({"type": "end", "frames": sent}))
        await self.ws.close(CLOSE_NORMAL)

    async def _read_controls(self, stream: GenerationStream) -> None:
        """Feed control messages to the stream; ``end`` closes its input; a disconnect cancels it."""
        ended = False
        try:
            while True:
                message = await self.receive()
                if message is None:
                    stream.fail(Cancelled("the client disconnected"))
                    return
                n = self.count
                if ended:
                    raise InvalidRequest(f"message {n}: expected nothing after end, got {next(iter(message))}")
                if "end" in message:
                    stream.close_input()
                    ended = True
                    continue
                if "controls" not in message:
                    raise InvalidRequest(f"message {n}: expected controls or end after start, got start")
                try:
                    rows, styles = parse_model(StreamControlsIn, message).to_spec(
                        self.model.limits, start=self.last_control, style=self.style)
                except InvalidRequest as e:
                    lines = [f"message {n}: {line}" for line in e.errors]
                    raise InvalidRequest(lines[0], lines) from None
                stream.push(rows, styles)
                self.last_control = rows[-1]
                if styles:
                    self.style = styles[-1][1]
        except ServiceError as e:
            stream.fail(e)
            raise
