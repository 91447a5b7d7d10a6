"""Operations endpoints: ``/healthz`` (liveness), ``/readyz`` (readiness), ``/metrics``. No auth."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from service.metrics import CONTENT_TYPE
from service.routers.deps import get_engine
from service.schemas.common import ModelRef
from service.schemas.ops import HealthResponse, ReadyResponse

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=HealthResponse, summary="Liveness: 200 while the process serves")
async def healthz(request: Request) -> HealthResponse:
    """Always 200 while the event loop answers, with each model's live stream limit."""
    return HealthResponse(status="ok", streams=get_engine(request).stream_health())


@router.get("/readyz", response_model=ReadyResponse,
            responses={503: {"model": ReadyResponse, "description": "loading or draining; retry after `Retry-After`"}},
            summary="Readiness: 200 once the model is loaded and warm, 503 before and while draining")
async def readyz(request: Request) -> ReadyResponse | JSONResponse:
    """200 ``{"status": "ready", "model"}`` or 503 with ``Retry-After`` and the engine's state."""
    engine = get_engine(request)
    if engine.ready:
        return ReadyResponse(status="ready", model=ModelRef(**engine.model().ref()))
    body = ReadyResponse(status=engine.state).model_dump(exclude_none=True)
    return JSONResponse(body, status_code=503, headers={"Retry-After": str(request.app.state.settings.retry_after_s)})


def metrics_router() -> APIRouter:
    """``GET /metrics`` (added only when metrics are enabled): Prometheus text, so no JSON model."""
    r = APIRouter(tags=["operations"])

    @r.get("/metrics", summary="Prometheus text exposition (series prefixed modiff_)", response_model=None,
           response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
    async def metrics(request: Request) -> Response:
        return Response(request.app.state.metrics.exposition(), media_type=CONTENT_TYPE)

    return r
