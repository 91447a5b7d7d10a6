"""Reconstruction in the engine: rounds of jobs in the one batcher, sharing its slots, deadlines
and cancellation with generation; an engine that stops answers them 503 at once."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from model.runtime.reconstruction import reconstruct as runtime_reconstruct
from service.errors import DeadlineExceeded, NotReady
from service.schemas.generate import GenerateRequest
from service.schemas.reconstruct import ReconstructRequest
from service.schemas.validation import parse_request
from service_support import SLOW_SAMPLER, generate_body, sample_value, wait_until


def _body(engine, frames=60, steps=100):
    body = json.loads(json.dumps(engine.example_reconstruct_request(frames=frames)))
    body["sampler"] = {"name": "ddpm", "steps": steps}
    return body


async def test_reconstruct_shares_the_batchers_slots_429(http_app):
    async with http_app(max_active_jobs=1, max_queue=0) as (app, client):
        engine = app.state.engine
        slow = asyncio.create_task(client.post("/reconstruct", json=_body(engine)))
        await wait_until(lambda: engine.stats().reconstructions == 1 and engine.stats().batch == (1, 0))
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 429 and "retry-after" in r.headers
        r = await client.post("/generate", json=generate_body(engine, frames=1))  # one pool of slots
        assert r.status_code == 429
        slow.cancel()
        await asyncio.gather(slow, return_exceptions=True)
        await wait_until(lambda: engine.stats().reconstructions == 0 and engine.stats().batch == (0, 0))
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 200


async def test_reconstruct_deadline_takes_it_out_of_the_batch(http_app):
    async with http_app() as (app, client):
        engine = app.state.engine
        slow = parse_request(ReconstructRequest, _body(engine, frames=600), engine.limits)
        with pytest.raises(DeadlineExceeded):
            await engine.reconstruct(slow, timeout_s=0.2)
        # The worker expired it and took it out of the batch before answering: nothing of it runs on.
        assert engine.stats().batch == (0, 0) and engine.stats().reconstructions == 0 and engine.inflight == 0
        r = await client.post("/reconstruct", json=_body(engine, frames=20, steps=2))
        assert r.status_code == 200


async def test_reconstruction_is_batched_with_generation_and_matches_the_runtime(make_settings, loaded_bundle):
    """A reconstruction joins a running generation's batch (their rows share decoder calls) and
    gives what ``model.runtime.reconstruction.reconstruct`` gives alone."""
    from service.engine import Engine
    from service.metrics import Metrics

    engine = Engine(make_settings(), Metrics(), bundle=loaded_bundle)
    await engine.start()
    try:
        long = parse_request(GenerateRequest, generate_body(engine, frames=60, sampler=SLOW_SAMPLER), engine.limits)
        background = asyncio.create_task(engine.generate(long))
        await wait_until(lambda: sample_value(engine.metrics, "modiff_diffusion_steps_total") > 0)
        body = _body(engine, frames=24, steps=3)
        rec = await engine.reconstruct(parse_request(ReconstructRequest, body, engine.limits))
        assert not background.done()  # 6000 decoder rows: it was there for every call of the reconstruction
        m = engine.metrics
        assert sample_value(m, "modiff_batch_size_bucket", {"graph": "decoder", "le": "1.0"}) < \
            sample_value(m, "modiff_batch_size_count", {"graph": "decoder"})
        background.cancel()
        await asyncio.gather(background, return_exceptions=True)
        poses = np.array([[np.nan if v is None else v for v in row] for row in body["poses"]], np.float32)
        ref = runtime_reconstruct(loaded_bundle, poses, np.array(body["controls"], np.float32), method="paper",
                                  seed=body["seed"], sampler=body["sampler"])
        np.testing.assert_array_equal(rec.filled, ref.filled)
        np.testing.assert_allclose(rec.poses, ref.poses, rtol=0, atol=1e-4)  # batch-size ulps, see test_engine_batching
        observed = ~np.isnan(poses)
        np.testing.assert_array_equal(rec.poses[observed], poses[observed])
    finally:
        await engine.stop()


async def test_reconstructions_running_when_the_engine_stops_get_503_at_once(make_settings, loaded_bundle):
    from service.engine import Engine
    from service.metrics import Metrics

    engine = Engine(make_settings(request_timeout_s=600.0), Metrics(), bundle=loaded_bundle)
    await engine.start()
    spec = parse_request(ReconstructRequest, _body(engine, frames=200, steps=100), engine.limits)
    running = [asyncio.create_task(engine.reconstruct(spec)) for _ in range(2)]
    await wait_until(lambda: engine.stats().batch == (2, 0))
    calls = sample_value(engine.metrics, "modiff_batch_size_count", {"graph": "decoder"})
    await wait_until(lambda: sample_value(engine.metrics, "modiff_batch_size_count", {"graph": "decoder"}) > calls)
    await engine.stop()
    done, pending = await asyncio.wait(running, timeout=5)  # far below their 600 s deadline
    assert not pending
    for task in done:
        assert isinstance(task.exception(), NotReady)
    assert engine.stats().reconstructions == 0 and engine.inflight == 0
