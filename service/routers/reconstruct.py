"""``POST /reconstruct``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse

from service.routers.deps import ERROR_RESPONSES, cancel_on_disconnect, get_engine, read_json, require_api_key
from service.schemas import ReconstructRequest, ReconstructResponse, parse_request

router = APIRouter(tags=["reconstruction"], dependencies=[Depends(require_api_key)])


@router.post(
    "/reconstruct",
    response_model=ReconstructResponse,
    responses=ERROR_RESPONSES,
    summary="Fill missing joints and frames of a motion",
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/ReconstructRequest"}}}}},
)
async def reconstruct(request: Request) -> JSONResponse:
    """A joint is missing where any of its three values is null; observed values come back unchanged."""
    engine = get_engine(request)
    engine.require_ready()
    req = parse_request(ReconstructRequest, await read_json(request), engine.limits)
    result = await cancel_on_disconnect(request, engine.reconstruct(req.spec))
    return JSONResponse({
        "session_id": result.session_id,
        "poses": result.poses.tolist(),
        "filled": result.filled.tolist(),
        "seed": result.seed,
        "sampler": result.sampler.to_dict(),
        "model": engine.model_ref(),
    })
