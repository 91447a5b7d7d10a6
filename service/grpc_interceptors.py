"""gRPC server interceptors: error-to-status mapping with metrics, and the API-key check.

``ErrorInterceptor`` (outermost) wraps every handler: a ``ServiceError`` becomes its status code
(INVALID_ARGUMENT, RESOURCE_EXHAUSTED, UNAVAILABLE, DEADLINE_EXCEEDED, UNAUTHENTICATED) with the
error's message, anything else INTERNAL with a generic message (the details go to the log). It
also counts each call by method and final code and times it.

``AuthInterceptor`` checks the ``authorization: Bearer <key>`` metadata on MotionService calls
when a key is configured; health and reflection stay open.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import grpc

from modiff.v1 import modiff_pb2
from service.auth import bearer_ok
from service.errors import CapacityExceeded, NotReady, ServiceError, Unauthenticated
from service.metrics import Metrics, boxed_model, request_model_box

log = logging.getLogger(__name__)

_SERVICE = modiff_pb2.DESCRIPTOR.services_by_name["MotionService"]
SERVICE_PREFIX = f"/{_SERVICE.full_name}/"
MOTION_METHODS = frozenset(m.name for m in _SERVICE.methods)


def _method_label(full_method: str) -> str:
    """'/modiff.v1.MotionService/Generate' -> 'Generate'; other services by service name (bounded)."""
    if full_method.startswith(SERVICE_PREFIX):
        return full_method[len(SERVICE_PREFIX):]
    return full_method.strip("/").split("/")[0] or "unknown"


def _wrap(handler: grpc.RpcMethodHandler, unary_call, stream_call) -> grpc.RpcMethodHandler:
    """A handler of the same kind with its behaviour wrapped.

    MotionService has unary-unary and stream-stream methods only; other kinds (health's
    server-streaming Watch) pass through unchanged.
    """
    if handler.unary_unary:
        return grpc.unary_unary_rpc_method_handler(
            unary_call(handler.unary_unary), request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer)
    if handler.stream_stream:
        return grpc.stream_stream_rpc_method_handler(
            stream_call(handler.stream_stream), request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer)
    return handler


class ErrorInterceptor(grpc.aio.ServerInterceptor):
    """Map exceptions to status codes, and record requests and latency per method."""

    def __init__(self, metrics: Metrics) -> None:
        self.metrics = metrics

    async def _abort(self, context, exc: BaseException) -> None:
        if isinstance(exc, ServiceError):
            code = getattr(grpc.StatusCode, exc.grpc_code)
            if isinstance(exc, (CapacityExceeded, NotReady)):
                context.set_trailing_metadata((("retry-after", str(exc.retry_after_s)),))
            await context.abort(code, exc.message)
        log.exception("unhandled error in a gRPC call", exc_info=exc)
        await context.abort(grpc.StatusCode.INTERNAL, "internal error")

    @contextlib.asynccontextmanager
    async def _guard(self, method: str, context):
        """Map what the handler raises to a status, then count and time the call."""
        start, outcome = time.perf_counter(), None
        with request_model_box() as box:
            try:
                yield
            except grpc.aio.AbortError:  # already a status (context.abort)
                raise
            except asyncio.CancelledError:  # the client cancelled, or its deadline passed
                remaining = context.time_remaining()
                outcome = "DEADLINE_EXCEEDED" if remaining is not None and remaining <= 0 else "CANCELLED"
                raise
            except Exception as exc:
                await self._abort(context, exc)
            finally:
                if outcome is None:
                    code = context.code()
                    outcome = code.name if isinstance(code, grpc.StatusCode) else "OK"
                elapsed, model = time.perf_counter() - start, boxed_model(box)
                self.metrics.requests.labels("grpc", method, outcome, model).inc()
                self.metrics.request_latency.labels("grpc", method, model).observe(elapsed)
                # MotionService calls at INFO (like uvicorn's access log); health probes at DEBUG.
                level = logging.INFO if method in MOTION_METHODS else logging.DEBUG
                log.log(level, "grpc %s %s %s %.3fs", method, model, outcome, elapsed)

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None:
            return None
        method = _method_label(handler_call_details.method)

        def unary(behaviour):
            async def call(request, context):
                async with self._guard(method, context):
                    return await behaviour(request, context)
            return call

        def stream(behaviour):
            async def call(request_iterator, context):
                async with self._guard(method, context):
                    async for response in behaviour(request_iterator, context):
                        yield response
            return call

        return _wrap(handler, unary, stream)


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Require ``authorization: Bearer <key>`` on MotionService calls (constant-time comparison)."""

    def __init__(self, key: bytes | None) -> None:
        self.key = key

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None or self.key is None or not handler_call_details.method.startswith(SERVICE_PREFIX):
            return handler
        metadata = dict(handler_call_details.invocation_metadata or ())
        if bearer_ok(metadata.get("authorization"), self.key):
            return handler
        error = Unauthenticated("authorization: expected metadata 'authorization: Bearer <API key>'")

        def unary(_behaviour):
            async def call(request, context):
                raise error
            return call

        def stream(_behaviour):
            async def call(request_iterator, context):
                raise error
                yield  # an async generator, like the handler it replaces
            return call

        return _wrap(handler, unary, stream)
