"""The REST API in process (httpx + ASGITransport): shapes, lifecycle, limits, auth, cancellation."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from model.runtime.trajectory import generation_trajectory
from service_support import SLOW_SAMPLER, generate_body, sample_value, wait_until

P = 45


async def test_generate_shapes_and_echoes(http_app):
    async with http_app() as (app, client):
        body = generate_body(app.state.engine, frames=7, sampler={"name": "ddim", "steps": 5}, turn=0.05)
        r = await client.post("/generate", json=body)
        assert r.status_code == 200, r.text
        out = r.json()
        assert set(out) == {"session_id", "frames", "trajectory", "seed", "sampler", "model"}
        frames = np.array(out["frames"])
        assert frames.shape == (7, P) and np.isfinite(frames).all()
        expected = generation_trajectory(np.array(body["history"]["controls"][-1]), np.array(body["controls"]))
        np.testing.assert_allclose(out["trajectory"], expected, rtol=1e-6, atol=1e-7)
        assert out["session_id"] == "test-1" and out["seed"] == 7
        assert out["sampler"] == {"name": "ddim", "steps": 5}
        assert out["model"] == {"name": "analytic-humanoid3d", "version": "0.0.1"}


async def test_default_sampler_and_session_seed(http_app):
    from service.engine import seed_for

    async with http_app() as (app, client):
        body = generate_body(app.state.engine, frames=3, seed=None, session_id="player-7")
        a = (await client.post("/generate", json=body)).json()
        b = (await client.post("/generate", json=body)).json()
        assert a["sampler"] == {"name": "ddim", "steps": 20}  # the manifest's default
        assert a["seed"] == seed_for("player-7") and a["frames"] == b["frames"]
        other = (await client.post("/generate", json={**body, "session_id": "player-8"})).json()
        assert other["seed"] != a["seed"] and other["frames"] != a["frames"]
        seeded = (await client.post("/generate", json={**body, "seed": a["seed"], "session_id": "x"})).json()
        assert seeded["frames"] == a["frames"]  # the seed, not the id, decides the frames


def test_seed_for_follows_the_contract():
    import hashlib

    from service.engine import seed_for

    digest = hashlib.sha256(b"player-7").digest()
    assert seed_for("player-7") == int.from_bytes(digest[:8], "big") % 2**53


async def test_model_info(http_app):
    async with http_app() as (app, client):
        info = (await client.get("/model")).json()
        for key in ("name", "version", "skeleton", "fps", "history_frames", "horizon_frames", "pose_dim",
                    "control_dim", "diffusion_steps", "default_sampler", "limits"):
            assert key in info
        assert set(info["skeleton"]) >= {"joints", "parents", "heels", "toes"}
        assert len(info["skeleton"]["joints"]) * 3 == info["pose_dim"] == P
        assert info["history_frames"] == 10 and info["horizon_frames"] == 10 and info["diffusion_steps"] == 100
        assert info["limits"]["max_frames_per_request"] == 600
        assert info["frames_per_step"] == 1 and info["control_sign"].startswith("dr > 0")


async def test_reconstruct_keeps_observed_values(http_app):
    async with http_app() as (app, client):
        body = json.loads(json.dumps(app.state.engine.example_reconstruct_request(frames=24)))
        body["poses"][5] = [None] * P  # a whole missing frame
        body["sampler"] = {"name": "ddim", "steps": 4}
        r = await client.post("/reconstruct", json=body)
        assert r.status_code == 200, r.text
        out = r.json()
        poses, filled = np.array(out["poses"]), np.array(out["filled"])
        assert poses.shape == (24, P) and filled.shape == (24, 15) and np.isfinite(poses).all()
        given = np.array([[np.nan if v is None else v for v in row] for row in body["poses"]], np.float64)
        missing = np.isnan(given).reshape(24, 15, 3).any(axis=2)
        assert (filled == missing).all()
        observed = ~np.isnan(given)
        np.testing.assert_array_equal(poses[observed].astype(np.float32), given[observed].astype(np.float32))
        assert out["sampler"] == {"name": "ddim", "steps": 4} and out["seed"] == 1


async def test_health_ready_and_openapi(http_app):
    async with http_app() as (app, client):
        assert (await client.get("/healthz")).status_code == 200
        r = await client.get("/readyz")
        assert r.status_code == 200 and r.json()["status"] == "ready"
        doc = (await client.get("/openapi.json")).json()
        assert {"/generate", "/reconstruct", "/model", "/healthz", "/readyz", "/metrics"} <= set(doc["paths"])
        schemas = doc["components"]["schemas"]
        assert doc["paths"]["/generate"]["post"]["requestBody"]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/GenerateRequest"}
        for name, path in (("GenerateRequest", "/generate"), ("ReconstructRequest", "/reconstruct")):
            example = schemas[name]["examples"][0]
            r = await client.post(path, json=example)  # the documented example works as written
            assert r.status_code == 200, (name, r.text)
        app.state.engine.begin_drain()
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        r = await client.post("/generate", json=generate_body(app.state.engine))
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert (await client.get("/healthz")).status_code == 200  # alive while draining


async def test_not_ready_before_the_model_is_loaded(make_settings):
    import httpx

    from service.app import create_app

    app = create_app(make_settings())  # lifespan not started: nothing loaded
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
        assert (await client.get("/healthz")).status_code == 200
        r = await client.get("/readyz")
        assert r.status_code == 503 and "retry-after" in r.headers
        r = await client.post("/generate", json={"session_id": "a"})
        assert r.status_code == 503 and r.json()["code"] == "unavailable"
        assert (await client.get("/model")).status_code == 503


async def test_lifespan_loads_warms_and_drains(make_settings):
    import httpx

    from service.app import create_app

    app = create_app(make_settings(warmup=True))
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
            assert (await client.get("/readyz")).status_code == 200
            assert sample_value(app.state.metrics, "modiff_frames_generated_total") == 2  # the warm-up
    assert app.state.engine.state == "stopped"


async def test_body_limit_413(http_app):
    async with http_app(max_body_bytes=4096) as (app, client):
        body = generate_body(app.state.engine, frames=50)
        r = await client.post("/generate", json=body)  # Content-Length over the limit
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
        raw = json.dumps(body).encode()

        async def chunks():  # no Content-Length: counted while it streams
            for i in range(0, len(raw), 1000):
                yield raw[i:i + 1000]

        r = await client.post("/generate", content=chunks())
        assert r.status_code == 413
        small = generate_body(app.state.engine, frames=1)
        small["history"]["poses"] = small["history"]["poses"][:10]
        assert len(json.dumps(small)) < 4096
        assert (await client.post("/generate", json=small)).status_code == 200


@pytest.mark.parametrize("key_on", [True, False])
async def test_api_key(http_app, key_on):
    key = "s3cret-key"
    async with http_app(api_key=key if key_on else None) as (app, client):
        body = generate_body(app.state.engine, frames=1)
        r = await client.post("/generate", json=body)
        if key_on:
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            assert r.json()["code"] == "unauthenticated"
            for bad in ("Bearer wrong", "Basic czNjcmV0LWtleQ==", key, "Bearer "):
                assert (await client.post("/generate", json=body, headers={"Authorization": bad})).status_code == 401
            assert (await client.get("/model")).status_code == 401
            ok = await client.post("/generate", json=body, headers={"Authorization": f"Bearer {key}"})
            assert ok.status_code == 200
            assert (await client.get("/model", headers={"authorization": f"bearer {key}"})).status_code == 200
        else:
            assert r.status_code == 200
        for open_path in ("/healthz", "/readyz", "/metrics"):
            assert (await client.get(open_path)).status_code == 200


async def test_capacity_429_with_retry_after(http_app):
    async with http_app(max_active_jobs=1, max_queue=1, retry_after_s=3) as (app, client):
        engine = app.state.engine
        slow = generate_body(engine, frames=200, sampler=SLOW_SAMPLER)
        first = asyncio.create_task(client.post("/generate", json=slow))
        second = asyncio.create_task(client.post("/generate", json=slow))  # waits in the queue
        await wait_until(lambda: engine.stats().batch == (1, 1))
        r = await client.post("/generate", json=generate_body(engine, frames=1))
        assert r.status_code == 429 and r.headers["retry-after"] == "3" and r.json()["code"] == "resource_exhausted"
        assert sample_value(engine.metrics, "modiff_rejected_total", {"reason": "capacity"}) == 1
        for task in (first, second):
            task.cancel()
        await asyncio.gather(first, second, return_exceptions=True)
        await wait_until(lambda: engine.stats().batch == (0, 0))
        assert (await client.post("/generate", json=generate_body(engine, frames=1))).status_code == 200


async def test_deadline_504_frees_the_slot(http_app):
    async with http_app(request_timeout_s=0.2) as (app, client):
        engine = app.state.engine
        r = await client.post("/generate", json=generate_body(engine, frames=300, sampler=SLOW_SAMPLER))
        assert r.status_code == 504 and r.json()["code"] == "deadline_exceeded"
        assert engine.stats().batch == (0, 0) and engine.inflight == 0


async def test_cancelled_request_frees_its_slot(http_app):
    async with http_app(max_active_jobs=1, max_queue=0) as (app, client):
        engine = app.state.engine
        task = asyncio.create_task(client.post("/generate", json=generate_body(engine, frames=300, sampler=SLOW_SAMPLER)))
        await wait_until(lambda: engine.stats().batch == (1, 0))
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await wait_until(lambda: engine.stats().batch == (0, 0), timeout=1.0)
        assert (await client.post("/generate", json=generate_body(engine, frames=1))).status_code == 200


async def test_client_disconnect_cancels_the_job(http_app):
    """A server-side disconnect (the ASGI ``http.disconnect`` uvicorn sends) ends the job at once."""
    async with http_app(max_active_jobs=1, max_queue=0) as (app, client):
        engine = app.state.engine
        body = json.dumps(generate_body(engine, frames=300, sampler=SLOW_SAMPLER)).encode()
        gone = asyncio.Event()
        sent = []

        async def receive():
            if not sent:
                sent.append(1)
                return {"type": "http.request", "body": body, "more_body": False}
            await gone.wait()
            return {"type": "http.disconnect"}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/generate", "raw_path": b"/generate", "query_string": b"",
                 "root_path": "", "headers": [(b"content-type", b"application/json"),
                                              (b"content-length", str(len(body)).encode())],
                 "client": ("127.0.0.1", 1234), "server": ("modiff.test", 80)}
        call = asyncio.create_task(app(scope, receive, send))
        await wait_until(lambda: engine.stats().batch == (1, 0))
        gone.set()
        await asyncio.wait_for(call, 5)
        assert engine.stats().batch == (0, 0) and engine.inflight == 0
        assert sample_value(engine.metrics, "modiff_requests_total",
                            {"transport": "http", "endpoint": "generate", "outcome": "499"}) == 1


async def test_unknown_routes_are_json(http_app):
    async with http_app() as (app, client):
        r = await client.get("/nowhere")
        assert r.status_code == 404 and r.json()["code"] == "not_found"
        r = await client.get("/generate")
        assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"
