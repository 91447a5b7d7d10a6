"""``POST /bvh``: frames the client holds, as a BVH file (the demo page's "download BVH")."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from service.routers.deps import BVH_MEDIA_TYPE, ERROR_RESPONSES, bvh_headers, get_engine
from service.routers.route import WorkRoute
from service.schemas.export import BvhRequest

router = APIRouter(tags=["export"], route_class=WorkRoute, strict_content_type=False)

_BVH_ONLY = {200: {"description": "the take as a BVH file (centimetres, y up)",
                   "content": {"text/plain": {"schema": {"type": "string"}}}}}
# The errors are JSON (ErrorBody) though the answer is text: stated per status, since a "model"
# entry would be documented under the route's own media type.
_JSON_ERRORS = {status: {"description": r["description"],
                         "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
                for status, r in ERROR_RESPONSES.items()}


@router.post("/bvh", response_class=PlainTextResponse, responses={**_JSON_ERRORS, **_BVH_ONLY},
             summary="Convert frames you hold (a stream's take) to a BVH file")
async def bvh(body: BvhRequest, request: Request) -> PlainTextResponse:
    """``frames`` and ``trajectory`` as ``/generate`` returns them or a stream sends them (``pose``,
    ``root``); the answer is the skeleton's BVH, bone offsets fitted to all frames. No model call."""
    model = get_engine(request).model(body.model)
    spec = body.to_spec(model.limits)
    text = await asyncio.to_thread(model.take_bvh, spec.frames, spec.trajectory)
    return PlainTextResponse(text, media_type=BVH_MEDIA_TYPE, headers=bvh_headers(spec.session_id))
