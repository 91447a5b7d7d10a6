"""``GET /model``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from service.routers.deps import get_engine, require_api_key
from service.schemas.model import ModelInfoResponse

router = APIRouter(tags=["model"], dependencies=[Depends(require_api_key)])


@router.get("/model", response_model=ModelInfoResponse, summary="The loaded model: skeleton, windows, sampler, limits")
async def model_info(request: Request) -> ModelInfoResponse:
    """Everything a client needs to build requests: joint names and parents, T_h, T_p, pose_dim, limits."""
    return ModelInfoResponse(**get_engine(request).model_info())
