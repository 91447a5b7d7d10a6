"""Build the grpc.aio server: MotionService, standard health, reflection, interceptors, TLS.

The health service reports NOT_SERVING until the engine is ready and again from the moment it
starts draining (``Engine.on_serving_change``), for the overall server ("") and for
``modiff.v1.MotionService``.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from modiff.v1 import modiff_pb2, modiff_pb2_grpc
from service.engine import Engine
from service.grpc_interceptors import AuthInterceptor, ErrorInterceptor
from service.grpc_servicer import MotionServicer
from service.settings import Settings

log = logging.getLogger(__name__)

SERVICE_NAME = modiff_pb2.DESCRIPTOR.services_by_name["MotionService"].full_name


@dataclass
class GrpcServer:
    """A built (not yet started) server and the port it is bound to."""

    server: grpc.aio.Server
    port: int
    health: health.aio.HealthServicer

    async def start(self) -> None:
        """Start serving (the engine may still be loading: health says NOT_SERVING until ready)."""
        await self.server.start()

    async def stop(self, grace_s: float) -> None:
        """Stop taking calls and give running ones ``grace_s`` seconds before cancelling them."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)


def create_grpc_server(engine: Engine, settings: Settings, host: str | None = None, port: int | None = None) -> GrpcServer:
    """Build the gRPC server over ``engine`` and bind it.

    Args:
        engine: the shared engine.
        settings: limits (message size), API key, TLS files.
        host, port: override settings.host / settings.grpc_port (port 0: any free port).
    Returns:
        GrpcServer with the bound port. Call ``await .start()`` inside the running loop.
    """
    options = [
        ("grpc.max_receive_message_length", settings.max_body_bytes),
        ("grpc.max_send_message_length", max(settings.max_body_bytes, 64 << 20)),
        ("grpc.so_reuseport", 0),
    ]
    server = grpc.aio.server(
        interceptors=[ErrorInterceptor(engine.metrics), AuthInterceptor(settings.api_key_bytes())],
        options=options,
        maximum_concurrent_rpcs=settings.max_active_jobs + settings.max_queue + settings.max_streams + 16,
    )
    modiff_pb2_grpc.add_MotionServiceServicer_to_server(MotionServicer(engine), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server)

    async def publish() -> None:
        # Reads the engine's state when it runs, so tasks finishing out of order still converge.
        status = health_pb2.HealthCheckResponse.SERVING if engine.ready else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await health_servicer.set(name, status)

    pending: set[asyncio.Task] = set()  # strong references until each publish is done

    def serving_changed(serving: bool) -> None:
        task = asyncio.get_running_loop().create_task(publish())
        pending.add(task)
        task.add_done_callback(pending.discard)

    engine.on_serving_change(serving_changed)

    address = f"{host if host is not None else settings.host}:{settings.grpc_port if port is None else port}"
    try:
        if settings.tls_enabled():
            creds = grpc.ssl_server_credentials([(settings.tls_key.read_bytes(), settings.tls_cert.read_bytes())])
            bound = server.add_secure_port(address, creds)
        else:
            bound = server.add_insecure_port(address)
    except RuntimeError:  # grpcio >= 1.6x raises where older releases returned 0
        bound = 0
    if bound == 0:
        raise OSError(f"gRPC: cannot bind {address} (in use? set --grpc-port or MODIFF_GRPC_PORT)")
    return GrpcServer(server, bound, health_servicer)
