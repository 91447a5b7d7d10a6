"""The HTTP app: ``create_app(settings)`` builds it; its lifespan loads and warms the model.

Nothing happens at import. The app's routes are thin adapters over ``service.engine.Engine``:
FastAPI validates the typed body (``service.schemas``), the route turns it into a spec, awaits
the engine and returns a response model. Errors from anywhere become ``{"code", "message",
"errors"}`` JSON bodies with the right status; bad input never gives a 500, and no error body
carries a stack trace or a path. ``/docs`` serves Swagger UI from the installed
``fastapi-offline`` package, never from a CDN.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.engine import Engine
from service.errors import CapacityExceeded, NotReady, ServiceError, Unauthenticated, error_body
from service.metrics import Metrics
from service.middleware import BodyLimitMiddleware, MetricsMiddleware
from service.routers import demo, export, generate, model, ops, reconstruct, stream_ws
from service.schemas.validation import format_pydantic_errors
from service.settings import Settings

log = logging.getLogger(__name__)

API_VERSION = "1.0.0"
DESCRIPTION = """MoDiff: autoregressive diffusion for controllable human motion.

`POST /generate` synthesizes frames that follow a history of poses under per-frame controls
`[dx, dz, dr]`; `POST /reconstruct` fills missing joints and frames. `GET /model` gives the
skeleton, the window sizes (`history_frames`, `horizon_frames`), `pose_dim` and the limits.
The same engine serves gRPC (`modiff.v1.MotionService`, with bidirectional streaming) and the
WebSocket `/v1/stream` (the same stream as JSON messages); `GET /demo` is a browser page that steers
a character live over it.
"""


def _error(status: int, code: str, message: str, errors: list[str] | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message, errors), status_code=status, headers=headers)


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """Build the FastAPI app.

    Args:
        settings: the service settings (default: read from ``MODIFF_*``).
        engine: an engine shared with the gRPC server (``modiff serve``); by default the app
            makes its own and its lifespan starts and stops it.
    Returns:
        The app; the model loads when its lifespan starts, and ``/readyz`` turns 200 after warm-up.
    """
    settings = settings or Settings()
    owns_engine = engine is None
    engine = engine or Engine(settings, Metrics())

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if not owns_engine:  # ``modiff serve`` starts and stops the shared engine itself
            yield
            return
        await engine.start()  # raises BundleError on a bad bundle
        try:
            yield
        finally:
            engine.begin_drain()
            await engine.wait_idle(settings.shutdown_grace_s)
            await engine.stop()

    app = FastAPIOffline(
        title="modiff", version=API_VERSION, description=DESCRIPTION, lifespan=lifespan,
        docs_url="/docs", redoc_url=None, static_url="/docs/static",
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.metrics = engine.metrics
    app.state.api_key = settings.api_key_bytes()

    app.include_router(generate.router)
    app.include_router(reconstruct.router)
    app.include_router(export.router)
    app.include_router(model.router)
    app.include_router(ops.router)
    app.include_router(stream_ws.router)
    app.include_router(demo.demo_router())
    if settings.metrics_enabled:
        app.include_router(ops.metrics_router())

    # Outermost last: metrics see every answer, 413s included.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=engine.metrics)

    _install_error_handlers(app, settings)
    app.openapi = lambda: _openapi(app, engine)
    return app


def _install_error_handlers(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> JSONResponse:
        headers = {}
        if isinstance(exc, (CapacityExceeded, NotReady)):
            headers["Retry-After"] = str(exc.retry_after_s)
        if isinstance(exc, Unauthenticated):
            headers["WWW-Authenticate"] = "Bearer"
        if exc.http_status >= 500 and not isinstance(exc, NotReady):
            log.warning("%s %s: %s", request.method, request.url.path, exc.message)
        errors = getattr(exc, "errors", None)
        return _error(exc.http_status, exc.code, exc.message, errors, headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        lines = format_pydantic_errors(list(exc.errors()))
        return _error(422, "invalid_argument", lines[0] if lines else "invalid request", lines)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _error(exc.status_code, code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal", "internal error")


def _openapi(app: FastAPI, engine: Engine) -> dict:
    """FastAPI's generated document, plus (once the model is loaded) an example request body for
    this model on each POST route, so that "Try it out" in /docs works as shown."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    if engine.limits is None:
        return doc  # not cached: the examples come with the model
    schemas = doc["components"]["schemas"]
    for path, name, example in (("/generate", "GenerateRequest", engine.example_generate_request()),
                                ("/reconstruct", "ReconstructRequest", engine.example_reconstruct_request())):
        schemas[name]["examples"] = [example]
        doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["example"] = example
    app.openapi_schema = doc
    return doc
