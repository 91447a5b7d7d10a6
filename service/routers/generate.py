"""``POST /generate``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from service.bvh_export import MEDIA_TYPE, attachment_headers, generation_bvh
from service.routers.deps import BVH_RESPONSE, ERROR_RESPONSES, cancel_on_disconnect, get_engine, read_json, require_api_key
from service.schemas import GenerateRequest, GenerateResponse, parse_request

router = APIRouter(tags=["generation"], dependencies=[Depends(require_api_key)])


@router.post(
    "/generate",
    response_model=GenerateResponse,
    responses={**ERROR_RESPONSES, **BVH_RESPONSE},
    summary="Synthesize frames that follow the history under the given controls",
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/GenerateRequest"}}}}},
)
async def generate(request: Request) -> JSONResponse | PlainTextResponse:
    """One frame per control; only the last ``history_frames`` history frames are used."""
    engine = get_engine(request)
    engine.require_ready()
    req = parse_request(GenerateRequest, await read_json(request), engine.limits)
    result = await cancel_on_disconnect(request, engine.generate(req.spec))
    if req.format == "bvh":
        spec = req.spec
        text = await asyncio.to_thread(generation_bvh, engine.bundle.manifest, spec.history_poses,
                                       spec.history_controls, result.frames, result.trajectory)
        return PlainTextResponse(text, media_type=MEDIA_TYPE, headers=attachment_headers(result.session_id, result.seed))
    return JSONResponse({
        "session_id": result.session_id,
        "frames": result.frames.tolist(),
        "trajectory": result.trajectory.tolist(),
        "seed": result.seed,
        "sampler": result.sampler.to_dict(),
        "model": engine.model_ref(),
    })

