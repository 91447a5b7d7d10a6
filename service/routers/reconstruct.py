"""``POST /reconstruct``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from service.bvh_export import MEDIA_TYPE, attachment_headers, reconstruction_bvh
from service.routers.deps import BVH_RESPONSE, ERROR_RESPONSES, cancel_on_disconnect, get_engine, read_json, require_api_key
from service.schemas import ReconstructRequest, ReconstructResponse, parse_request

router = APIRouter(tags=["reconstruction"], dependencies=[Depends(require_api_key)])


@router.post(
    "/reconstruct",
    response_model=ReconstructResponse,
    responses={**ERROR_RESPONSES, **BVH_RESPONSE},
    summary="Fill missing joints and frames of a motion",
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/ReconstructRequest"}}}}},
)
async def reconstruct(request: Request) -> JSONResponse | PlainTextResponse:
    """A joint is missing where any of its three values is null; observed values come back unchanged."""
    engine = get_engine(request)
    engine.require_ready()
    req = parse_request(ReconstructRequest, await read_json(request), engine.limits)
    result = await cancel_on_disconnect(request, engine.reconstruct(req.spec))
    if req.format == "bvh":
        text = await asyncio.to_thread(reconstruction_bvh, engine.bundle.manifest, result.poses, req.spec.controls,
                                       result.filled)
        return PlainTextResponse(text, media_type=MEDIA_TYPE, headers=attachment_headers(result.session_id, result.seed))
    return JSONResponse({
        "session_id": result.session_id,
        "poses": result.poses.tolist(),
        "filled": result.filled.tolist(),
        "seed": result.seed,
        "sampler": result.sampler.to_dict(),
        "model": engine.model_ref(),
    })
