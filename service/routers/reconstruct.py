"""``POST /reconstruct``."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.routers.deps import ERROR_RESPONSES, cancel_on_disconnect, get_engine
from service.routers.route import WorkRoute
from service.schemas import ModelRef, ReconstructRequest, ReconstructResponse, SamplerOut

router = APIRouter(tags=["reconstruction"], route_class=WorkRoute, strict_content_type=False)


@router.post("/reconstruct", response_model=ReconstructResponse, responses=ERROR_RESPONSES,
             summary="Fill missing joints and frames of a motion")
async def reconstruct(body: ReconstructRequest, request: Request) -> ReconstructResponse:
    """A joint is missing where any of its three values is null; observed values come back unchanged."""
    engine = get_engine(request)
    result = await cancel_on_disconnect(request, engine.reconstruct(body.to_spec(engine.limits)))
    return ReconstructResponse(
        session_id=result.session_id, poses=result.poses.tolist(), filled=result.filled.tolist(),
        seed=result.seed, sampler=SamplerOut(**result.sampler.to_dict()), model=ModelRef(**engine.model_ref()),
    )
