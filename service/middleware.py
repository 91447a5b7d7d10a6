"""Pure ASGI middleware of the HTTP app: body size limit and request metrics.

Written as plain ASGI (not ``BaseHTTPMiddleware``) so that the app still sees the client's
``http.disconnect`` after the body is read: that is how a generation is cancelled when the
client goes away.
"""

from __future__ import annotations

import asyncio
import json
import time

from service.errors import error_body
from service.metrics import Metrics, boxed_model, request_model_box

# Path -> endpoint label; anything else is "other" (bounded label set).
ENDPOINTS = {
    "/generate": "generate", "/reconstruct": "reconstruct", "/model": "model", "/healthz": "healthz",
    "/readyz": "readyz", "/metrics": "metrics", "/openapi.json": "openapi", "/docs": "docs", "/demo": "demo",
}


async def send_json(send, status: int, body: dict, headers: list[tuple[bytes, bytes]] = ()) -> None:
    """Send a complete JSON response through a raw ASGI ``send``."""
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers]})
    await send({"type": "http.response.body", "body": data})


class BodyLimitMiddleware:
    """Reject bodies over ``max_bytes`` with 413 before anything parses them.

    A declared ``Content-Length`` over the limit is refused at once; otherwise the body is read
    here, chunk by chunk, and refused as soon as it passes the limit (chunked uploads included).
    A body within the limit is replayed to the app, and later ``receive`` calls go to the server
    (so the app can still wait for ``http.disconnect``).
    """

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        too_large = error_body("payload_too_large", f"body: expected at most {self.max_bytes} bytes")
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    return await send_json(send, 400, error_body("bad_request", "Content-Length: expected an integer"))
                if declared > self.max_bytes:
                    return await send_json(send, 413, too_large, [(b"connection", b"close")])
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # nobody to answer
            body = message.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                return await send_json(send, 413, too_large, [(b"connection", b"close")])
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


class MetricsMiddleware:
    """Count every HTTP request by endpoint and status code, and time it to its last byte."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        endpoint = ENDPOINTS.get(scope.get("path", ""), "other")
        status = {"code": 500}
        start = time.perf_counter()

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        with request_model_box() as box:
            try:
                await self.app(scope, receive, send_wrapper)
            except asyncio.CancelledError:
                status["code"] = 499  # the client went away (nginx's code for it)
                raise
            finally:
                model = boxed_model(box)
                self.metrics.requests.labels("http", endpoint, str(status["code"]), model).inc()
                self.metrics.request_latency.labels("http", endpoint, model).observe(time.perf_counter() - start)
