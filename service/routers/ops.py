"""Operations endpoints: ``/healthz`` (liveness), ``/readyz`` (readiness), ``/metrics``. No auth."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from service.metrics import CONTENT_TYPE
from service.routers.deps import get_engine

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="Liveness: 200 while the process serves")
async def healthz() -> dict:
    """Always 200 while the event loop answers."""
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: 200 once the model is loaded and warm, 503 before and while draining")
async def readyz(request: Request) -> JSONResponse:
    """200 ``{"status": "ready"}`` or 503 with ``Retry-After`` and the engine's state."""
    engine = get_engine(request)
    if engine.ready:
        return JSONResponse({"status": "ready", "model": engine.model_ref()})
    return JSONResponse({"status": engine.state}, status_code=503,
                        headers={"Retry-After": str(request.app.state.settings.retry_after_s)})


def metrics_router() -> APIRouter:
    """``GET /metrics`` (added only when metrics are enabled)."""
    r = APIRouter(tags=["operations"])

    @r.get("/metrics", summary="Prometheus text exposition (series prefixed modiff_)",
           response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
    async def metrics(request: Request) -> Response:
        return Response(request.app.state.metrics.exposition(), media_type=CONTENT_TYPE)

    return r
