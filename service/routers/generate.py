"""``POST /generate``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from service.routers.deps import (
    BVH_MEDIA_TYPE, BVH_RESPONSE, ERROR_RESPONSES, bvh_headers, cancel_on_disconnect, get_engine,
)
from service.routers.route import WorkRoute
from service.schemas.common import ModelRef, SamplerOut
from service.schemas.generate import GenerateRequest, GenerateResponse

router = APIRouter(tags=["generation"], route_class=WorkRoute, strict_content_type=False)


@router.post("/generate", response_model=GenerateResponse, responses={**ERROR_RESPONSES, **BVH_RESPONSE},
             summary="Synthesize frames that follow the history under the given controls")
async def generate(body: GenerateRequest, request: Request) -> GenerateResponse | PlainTextResponse:
    """One frame per control; only the last ``history_frames`` history frames are used.
    ``"format": "bvh"`` answers the history and the generated frames as a BVH file (text/plain)."""
    engine = get_engine(request)
    model = engine.model(body.model)
    spec = body.to_spec(model.limits)
    result = await cancel_on_disconnect(request, engine.generate(spec))
    if body.format == "bvh":
        text = await asyncio.to_thread(model.generation_bvh, spec.history_poses, spec.history_controls,
                                       result.frames, result.trajectory)
        return PlainTextResponse(text, media_type=BVH_MEDIA_TYPE, headers=bvh_headers(result.session_id, result.seed))
    return GenerateResponse(
        session_id=result.session_id, frames=result.frames.tolist(), trajectory=result.trajectory.tolist(),
        seed=result.seed, sampler=SamplerOut(**result.sampler.to_dict()), model=ModelRef(**model.ref()),
    )
