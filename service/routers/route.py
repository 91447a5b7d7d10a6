"""The route class of the POST endpoints that run model work (``/generate``, ``/reconstruct``).

FastAPI reads and decodes a JSON body before it resolves dependencies, so the checks that must
come first run here, in this order: the API key (401), readiness (503: loading or draining) and
the content type (415 for a type other than ``application/json`` or ``+json``; a request without
one is read as JSON, as it always was). The body is then decoded once;
any undecodable body (bad JSON, bad UTF-8, nesting too deep) is the same 422 as every other.
"""

from __future__ import annotations

import email.message
import json
from typing import Any, Callable

from fastapi import Request, Response
from fastapi.routing import APIRoute

from service.errors import UnsupportedMediaType
from service.routers.deps import get_engine, require_api_key


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return True  # no type given: JSON, the only body these routes take
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (subtype == "json" or subtype.endswith("+json"))


class _JSONRequest(Request):
    """A request whose body decodes as JSON once; every decoding failure is a JSONDecodeError
    (FastAPI's 422 ``json_invalid``), never its generic 400."""

    async def json(self) -> Any:
        if not hasattr(self, "_decoded"):
            body = await self.body()
            try:
                self._decoded = json.loads(body)
            except json.JSONDecodeError:
                raise
            except (ValueError, RecursionError):  # UnicodeDecodeError is a ValueError
                raise json.JSONDecodeError("the body is not valid JSON", "", 0) from None
        return self._decoded


class WorkRoute(APIRoute):
    """An ``APIRoute`` that gates the request (auth, readiness, content type) before its body is read.

    Use with ``APIRouter(route_class=WorkRoute, strict_content_type=False)``: the type is checked
    here, so FastAPI reads a body without one as JSON too.
    """

    def get_route_handler(self) -> Callable[[Request], Any]:
        handler = super().get_route_handler()

        async def gated(request: Request) -> Response:
            require_api_key(request)
            get_engine(request).require_ready()
            if not _is_json(request.headers.get("content-type")):
                raise UnsupportedMediaType(
                    f"content-type: expected application/json, got {request.headers['content-type'][:60]!r}")
            return await handler(_JSONRequest(request.scope, request.receive))

        return gated
