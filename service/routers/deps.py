"""What the HTTP routes share: the engine, the API-key check, error responses, BVH answers, disconnects."""

from __future__ import annotations

import asyncio
from typing import Any, Awaitable, TypeVar

from fastapi import Request

from service.auth import bearer_ok
from service.engine import Engine
from service.errors import Cancelled, Unauthenticated
from service.schemas.common import ErrorBody

T = TypeVar("T")

BVH_MEDIA_TYPE = "text/plain"  # the media type of every BVH answer

# OpenAPI for the error responses every POST route may give (all with an ErrorBody).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": text} for status, text in (
        (401, "API key missing or wrong (when MODIFF_API_KEY is set)"),
        (413, "body over max_body_bytes"),
        (415, "content type other than application/json"),
        (422, "malformed or inconsistent request; `message` names the field"),
        (429, "at capacity; retry after `Retry-After` seconds"),
        (503, "loading or draining; retry after `Retry-After` seconds"),
        (504, "the request's deadline passed"),
    )
}
# OpenAPI for the 200 answer of a request with "format": "bvh" (beside the JSON response model).
BVH_RESPONSE: dict[int | str, dict[str, Any]] = {
    200: {"description": "JSON by default; with \"format\": \"bvh\", the motion as a BVH file",
          "content": {"text/plain": {"schema": {"type": "string", "description": "a BVH file (centimetres, y up)"}}}},
}


def bvh_headers(session_id: str, seed: int | None = None) -> dict[str, str]:
    """HTTP headers of a BVH answer: a download file name and the seed (the JSON body's ``seed``), if any."""
    headers = {"Content-Disposition": f'attachment; filename="{session_id}.bvh"'}
    if seed is not None:
        headers["X-Modiff-Seed"] = str(seed)
    return headers


def get_engine(request: Request) -> Engine:
    """The app's engine (FastAPI dependency)."""
    return request.app.state.engine


def require_api_key(request: Request) -> None:
    """FastAPI dependency: 401 unless auth is off or ``Authorization: Bearer <key>`` matches."""
    if not bearer_ok(request.headers.get("authorization"), request.app.state.api_key):
        raise Unauthenticated("authorization: expected 'Bearer <API key>'")


async def cancel_on_disconnect(request: Request, work: Awaitable[T]) -> T:
    """Await ``work``, cancelling it as soon as the client disconnects (its slot frees at once)."""
    task = asyncio.ensure_future(work)

    async def disconnected() -> None:
        while True:
            message = await request.receive()
            if message["type"] == "http.disconnect":
                return

    watcher = asyncio.ensure_future(disconnected())
    try:
        done, _ = await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task in done:
        return task.result()
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass
    raise Cancelled("the client disconnected")
