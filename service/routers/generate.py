"""``POST /generate``."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.routers.deps import ERROR_RESPONSES, cancel_on_disconnect, get_engine
from service.routers.route import WorkRoute
from service.schemas import GenerateRequest, GenerateResponse, ModelRef, SamplerOut

router = APIRouter(tags=["generation"], route_class=WorkRoute, strict_content_type=False)


@router.post("/generate", response_model=GenerateResponse, responses=ERROR_RESPONSES,
             summary="Synthesize frames that follow the history under the given controls")
async def generate(body: GenerateRequest, request: Request) -> GenerateResponse:
    """One frame per control; only the last ``history_frames`` history frames are used."""
    engine = get_engine(request)
    result = await cancel_on_disconnect(request, engine.generate(body.to_spec(engine.limits)))
    return GenerateResponse(
        session_id=result.session_id, frames=result.frames.tolist(), trajectory=result.trajectory.tolist(),
        seed=result.seed, sampler=SamplerOut(**result.sampler.to_dict()), model=ModelRef(**engine.model_ref()),
    )
