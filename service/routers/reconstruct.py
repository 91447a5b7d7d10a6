"""``POST /reconstruct``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from service.routers.deps import (
    BVH_MEDIA_TYPE, BVH_RESPONSE, ERROR_RESPONSES, bvh_headers, cancel_on_disconnect, get_engine,
)
from service.routers.route import WorkRoute
from service.schemas.common import ModelRef, SamplerOut
from service.schemas.reconstruct import ReconstructRequest, ReconstructResponse

router = APIRouter(tags=["reconstruction"], route_class=WorkRoute, strict_content_type=False)


@router.post("/reconstruct", response_model=ReconstructResponse, responses={**ERROR_RESPONSES, **BVH_RESPONSE},
             summary="Fill missing joints and frames of a motion")
async def reconstruct(body: ReconstructRequest, request: Request) -> ReconstructResponse | PlainTextResponse:
    """A joint is missing where any of its three values is null; observed values come back unchanged.
    ``"format": "bvh"`` answers the completed motion as a BVH file (text/plain)."""
    engine = get_engine(request)
    model = engine.model(body.model)
    spec = body.to_spec(model.limits)
    result = await cancel_on_disconnect(request, engine.reconstruct(spec))
    if body.format == "bvh":
        text = await asyncio.to_thread(model.reconstruction_bvh, result.poses, spec.controls, result.filled)
        return PlainTextResponse(text, media_type=BVH_MEDIA_TYPE, headers=bvh_headers(result.session_id, result.seed))
    return ReconstructResponse(
        session_id=result.session_id, poses=result.poses.tolist(), filled=result.filled.tolist(),
        seed=result.seed, sampler=SamplerOut(**result.sampler.to_dict()), model=ModelRef(**model.ref()),
    )
