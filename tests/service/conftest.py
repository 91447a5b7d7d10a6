"""Fixtures of the service tests: an analytic bundle, the HTTP app in process, an in-process gRPC server."""

from __future__ import annotations

import contextlib

import grpc
import httpx
import pytest

from service_support import build_settings
from tests.fixtures.service import _no_modiff_env, service_bundle_dir  # noqa: F401  (shared fixtures)


@pytest.fixture(scope="session")
def loaded_bundle(service_bundle_dir):
    """The bundle loaded once (one intra-op thread: the test machine is shared)."""
    from model.runtime.bundle import load_bundle

    return load_bundle(service_bundle_dir, intra_threads=1, inter_threads=1)


@pytest.fixture
def make_settings(service_bundle_dir):
    """Settings for the analytic bundle with test-friendly defaults; keyword arguments override."""

    def make(**overrides):
        return build_settings(service_bundle_dir, **overrides)

    return make


@pytest.fixture
def http_app(make_settings, loaded_bundle):
    """An async context manager factory: ``async with http_app(**settings) as (app, client)``
    (``loaded=`` another loaded bundle, with its directory as the ``bundle`` setting)."""
    from service.app import create_app
    from service.engine import Engine
    from service.metrics import Metrics

    @contextlib.asynccontextmanager
    async def open_app(loaded=None, **overrides):
        settings = make_settings(**({"bundle": loaded.path} if loaded is not None else {}), **overrides)
        engine = Engine(settings, Metrics(), bundle=loaded or loaded_bundle)
        app = create_app(settings, engine)
        await engine.start()
        transport = httpx.ASGITransport(app=app)
        try:
            async with app.router.lifespan_context(app):
                async with httpx.AsyncClient(transport=transport, base_url="http://modiff.test", timeout=30) as client:
                    yield app, client
        finally:
            engine.begin_drain()
            await engine.stop()

    return open_app


class _GrpcEnv(tuple):
    """(engine, channel), plus ``.target`` ("127.0.0.1:PORT") for clients that dial themselves."""

    def __new__(cls, engine, channel, target):
        env = super().__new__(cls, (engine, channel))
        env.target = target
        return env


@pytest.fixture
def grpc_app(make_settings, loaded_bundle):
    """``async with grpc_app(**settings) as (engine, channel)``: the gRPC server on a free loopback port
    (the value also has ``.target``; ``loaded=`` another loaded bundle, as for ``http_app``)."""
    from service.engine import Engine
    from service.grpc_server import create_grpc_server
    from service.metrics import Metrics

    @contextlib.asynccontextmanager
    async def open_server(start_engine: bool = True, loaded=None, **overrides):
        settings = make_settings(**({"bundle": loaded.path} if loaded is not None else {}), **overrides)
        engine = Engine(settings, Metrics(), bundle=loaded or loaded_bundle)
        server = create_grpc_server(engine, settings, host="127.0.0.1", port=0)
        await server.start()
        if start_engine:
            await engine.start()
        target = f"127.0.0.1:{server.port}"
        channel = grpc.aio.insecure_channel(target)
        try:
            yield _GrpcEnv(engine, channel, target)
        finally:
            await channel.close()
            engine.begin_drain()
            await server.stop(0)
            await engine.stop()

    return open_server
