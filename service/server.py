"""Run the HTTP server (uvicorn) and the gRPC server (grpc.aio) on one asyncio loop, one engine.

Start: both servers bind first, so ``/healthz`` answers while the model loads (``/readyz`` and
gRPC health say not ready); then the engine loads and warms the bundle and flips readiness. A
bundle that cannot be loaded stops everything with exit code 2 and a message naming the file.

Stop (SIGTERM or SIGINT): readiness and gRPC health flip to not-serving first, new work gets 503 /
UNAVAILABLE, work in flight has ``shutdown_grace_s`` to finish, then both servers stop and the
engine ends; exit code 0. A second signal cuts the grace short.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time

import uvicorn

from service.runtime_api import BundleError
from service.app import create_app
from service.engine import Engine
from service.grpc_server import create_grpc_server
from service.settings import Settings

log = logging.getLogger(__name__)


class _UvicornServer(uvicorn.Server):
    """uvicorn without its own signal handling: ``serve_forever`` owns SIGTERM / SIGINT."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield

    async def startup(self, sockets=None) -> None:
        # uvicorn ends a failed bind (a port in use) with sys.exit(3), which asyncio would let out of
        # the event loop as a traceback; turn it into an error of this task (serve_forever logs it).
        try:
            await super().startup(sockets)
        except SystemExit:
            raise OSError("the HTTP server could not bind its address") from None


async def serve_forever(settings: Settings, ready_event: asyncio.Event | None = None,
                        stop_event: asyncio.Event | None = None) -> int:
    """Serve until SIGTERM / SIGINT (or ``stop_event``); returns the process exit code.

    Args:
        settings: the service settings (host, ports, bundle, limits, grace).
        ready_event: set once both servers listen and the model is warm (tests).
        stop_event: setting it starts the graceful shutdown, like SIGTERM (tests).
    Returns:
        0 after a graceful stop, 2 when the bundle cannot be loaded, 1 when a port cannot be bound.
    """
    loop = asyncio.get_running_loop()
    stop = stop_event or asyncio.Event()
    signals = 0

    def on_signal(sig: signal.Signals) -> None:
        nonlocal signals
        signals += 1
        log.info("received %s%s", sig.name, "" if signals == 1 else " again: stopping now")
        stop.set()
        if signals > 1:
            http.force_exit = True

    engine = Engine(settings)
    app = create_app(settings, engine)
    try:
        grpc_server = create_grpc_server(engine, settings)
    except OSError as e:
        log.error("%s", e)
        return 1
    config = uvicorn.Config(
        app, host=settings.host, port=settings.http_port, lifespan="on", log_config=None,
        ssl_certfile=str(settings.tls_cert) if settings.tls_enabled() else None,
        ssl_keyfile=str(settings.tls_key) if settings.tls_enabled() else None,
        timeout_graceful_shutdown=max(int(settings.shutdown_grace_s), 1),
        limit_concurrency=None, timeout_keep_alive=5,
    )
    http = _UvicornServer(config)
    installed = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, on_signal, sig)
            installed.append(sig)

    await grpc_server.start()
    http_task = asyncio.create_task(http.serve(), name="uvicorn")
    while not http.started and not http_task.done():
        await asyncio.sleep(0.01)
    if http_task.done():  # uvicorn could not start (a port in use, say); it has logged why
        await grpc_server.stop(0)
        with contextlib.suppress(BaseException):
            http_task.result()
        log.error("the HTTP server did not start on %s:%d", settings.host, settings.http_port)
        return 1
    log.info("listening: HTTP %s:%d, gRPC %s:%d%s", settings.host, _http_port(http, settings), settings.host,
             grpc_server.port, " (TLS)" if settings.tls_enabled() else "")
    code = 0
    try:
        try:
            await engine.start()
        except BundleError as e:
            path = getattr(e, "bundle_path", None)  # set for a named bundle that cannot load
            if path is not None:
                log.error("cannot load the bundle %s: %s", path, e)
            else:
                log.error("cannot serve the models: %s", e)
            code = 2
            stop.set()
        if ready_event is not None and code == 0:
            ready_event.set()
        await stop.wait()
    finally:
        await _shutdown(engine, http, http_task, grpc_server, settings)
        for sig in installed:
            loop.remove_signal_handler(sig)
    return code


def _http_port(http: uvicorn.Server, settings: Settings) -> int:
    for server in getattr(http, "servers", []):
        for sock in server.sockets:
            return int(sock.getsockname()[1])
    return settings.http_port


async def _shutdown(engine: Engine, http: uvicorn.Server, http_task: asyncio.Task, grpc_server, settings: Settings) -> None:
    """Not-ready first, drain within the grace period, then stop both servers and the engine."""
    t0 = time.monotonic()
    engine.begin_drain()
    idle = await engine.wait_idle(settings.shutdown_grace_s)
    left = max(settings.shutdown_grace_s - (time.monotonic() - t0), 0.0)
    if not idle:
        # End what is left through the engine, so every client still gets a whole answer (503 /
        # UNAVAILABLE) instead of a connection cut mid-request (uvicorn's bare 500).
        log.warning("grace period over with %d requests in flight: ending them with UNAVAILABLE", engine.inflight)
        await engine.stop()
        await engine.wait_idle(1.0)
    http.should_exit = True
    await grpc_server.stop(left if idle else 0.5)
    with contextlib.suppress(asyncio.CancelledError, Exception):
        await asyncio.wait_for(http_task, timeout=left + 2.0)
    await engine.stop()
    log.info("stopped after %.2f s", time.monotonic() - t0)
