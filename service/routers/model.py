"""``GET /model`` (the default model), ``GET /v1/models`` and ``GET /v1/models/{name}``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from service.routers.deps import ERROR_RESPONSES, get_engine, require_api_key
from service.schemas.model import ModelInfoResponse, ModelListResponse

router = APIRouter(tags=["model"], dependencies=[Depends(require_api_key)])

_NOT_FOUND = {404: {**ERROR_RESPONSES[422], "description": "no such model; `message` names the served models"}}


@router.get("/model", response_model=ModelInfoResponse, summary="The default model: skeleton, windows, sampler, limits")
async def model_info(request: Request) -> ModelInfoResponse:
    """Everything a client needs to build requests: joint names and parents, T_h, T_p, pose_dim, limits."""
    return ModelInfoResponse(**get_engine(request).model_info())


@router.get("/v1/models", response_model=ModelListResponse, summary="Every model this server serves")
async def models(request: Request) -> ModelListResponse:
    """One object per served model (each as ``GET /model`` describes it), exactly one with ``default`` true;
    ``license`` says which a commercial user may not use."""
    return ModelListResponse(models=[ModelInfoResponse(**m) for m in get_engine(request).models_info()])


@router.get("/v1/models/{name}", response_model=ModelInfoResponse, responses=_NOT_FOUND,
            summary="One served model, by its name or its bundle's name")
async def model_by_name(name: str, request: Request) -> ModelInfoResponse:
    """As ``GET /model`` for the model ``name``; 404 naming the served models for any other name."""
    return ModelInfoResponse(**get_engine(request).model_info(name))
