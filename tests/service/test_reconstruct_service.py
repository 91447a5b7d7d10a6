"""Reconstruction in the engine: bounded concurrency, deadlines and cancellation stop its thread."""

from __future__ import annotations

import asyncio
import json

from service_support import sample_value, wait_until


def _body(engine, frames=60, steps=100):
    body = json.loads(json.dumps(engine.example_reconstruct_request(frames=frames)))
    body["sampler"] = {"name": "ddpm", "steps": steps}
    return body


async def test_reconstruct_capacity_429(http_app):
    async with http_app(max_reconstructions=1, max_reconstruct_queue=0) as (app, client):
        engine = app.state.engine
        slow = asyncio.create_task(client.post("/reconstruct", json=_body(engine)))
        await wait_until(lambda: engine._recon_count == 1)
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 429 and "retry-after" in r.headers
        slow.cancel()
        await asyncio.gather(slow, return_exceptions=True)
        await wait_until(lambda: engine._recon_count == 0)
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 200


async def test_reconstruct_deadline_stops_the_thread(http_app):
    async with http_app(request_timeout_s=0.3, max_reconstructions=1) as (app, client):
        engine = app.state.engine
        r = await client.post("/reconstruct", json=_body(engine))
        assert r.status_code == 504
        calls = sample_value(engine.metrics, "modiff_batch_size_count", {"model": "decoder"})
        await asyncio.sleep(0.2)
        # The abandoned reconstruction stopped at its next network call: no more decoder calls.
        assert sample_value(engine.metrics, "modiff_batch_size_count", {"model": "decoder"}) - calls <= 1
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 200 and engine._recon_count == 0
