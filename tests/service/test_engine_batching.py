"""Continuous batching: concurrent requests share model calls, and each gets the frames it would alone."""

from __future__ import annotations

import asyncio

import numpy as np

from model.runtime.synthesis import generate as runtime_generate
from service.engine import Engine
from service.metrics import Metrics
from service.schemas.generate import GenerateRequest
from service.schemas.stream import StreamStartIn
from service.schemas.validation import parse_request
from service_support import generate_body, sample_value, varied, wait_until

# onnxruntime's kernels are not batch-invariant to the last bit (a row's result may differ by an
# ulp with the batch size: 2.4e-7 measured on the analytic encoder at batch 8 vs 1), so "the same
# frames batched or alone" holds to float32 rounding. Alone (or with max_batch_rows = 1) it is
# bit-exact, and equal to model.runtime.synthesis.generate.
BATCH_ATOL = 1e-5


def _spec(engine, body):
    return parse_request(GenerateRequest, body, engine.limits)


async def _engine(settings, bundle) -> Engine:
    engine = Engine(settings, Metrics(), bundle=bundle)
    await engine.start()
    return engine


async def test_concurrent_requests_are_batched_and_match_alone(make_settings, loaded_bundle):
    engine = await _engine(make_settings(), loaded_bundle)
    base = generate_body(engine, frames=12, sampler={"name": "ddpm", "steps": 10})
    bodies = [varied(base, k) for k in range(6)]
    bodies += [{**varied(base, 10 + k), "sampler": {"name": "ddim", "steps": 7}} for k in range(3)]  # mixed samplers
    try:
        together = await asyncio.gather(*(engine.generate(_spec(engine, b)) for b in bodies))
        m = engine.metrics
        for model in ("encoder", "decoder"):
            calls = sample_value(m, "modiff_batch_size_count", {"graph": model})
            rows = sample_value(m, "modiff_batch_size_sum", {"graph": model})
            singles = sample_value(m, "modiff_batch_size_bucket", {"graph": model, "le": "1.0"})
            assert calls > 0 and rows / calls > 1.5 and singles < calls, (model, calls, rows, singles)
        steps = sum(12 * b["sampler"]["steps"] for b in bodies)
        assert sample_value(m, "modiff_diffusion_steps_total") == steps
        assert sample_value(m, "modiff_frames_generated_total") == 12 * len(bodies)
        alone = [await engine.generate(_spec(engine, b)) for b in bodies]  # one at a time
        for t, a, b in zip(together, alone, bodies):
            np.testing.assert_allclose(t.frames, a.frames, rtol=0, atol=BATCH_ATOL)
            ref = runtime_generate(loaded_bundle, np.array(b["history"]["poses"]), np.array(b["history"]["controls"]),
                                   np.array(b["controls"]), seed=b["seed"], sampler=b["sampler"])
            np.testing.assert_array_equal(a.frames, ref.frames)  # alone: bit-exact with the runtime
        again = [await engine.generate(_spec(engine, b)) for b in bodies]
        for a, b in zip(alone, again):
            np.testing.assert_array_equal(a.frames, b.frames)
    finally:
        await engine.stop()


async def test_one_row_per_call_is_bit_exact_under_load(make_settings, loaded_bundle):
    """max_batch_rows = 1 trades batching for bit-exact frames whatever else runs."""
    engine = await _engine(make_settings(max_batch_rows=1), loaded_bundle)
    base = generate_body(engine, frames=6, sampler={"name": "ddpm", "steps": 8})
    bodies = [varied(base, k) for k in range(4)]
    try:
        together = await asyncio.gather(*(engine.generate(_spec(engine, b)) for b in bodies))
        assert sample_value(engine.metrics, "modiff_batch_size_bucket", {"graph": "decoder", "le": "1.0"}) == \
            sample_value(engine.metrics, "modiff_batch_size_count", {"graph": "decoder"})
        for t, b in zip(together, bodies):
            ref = runtime_generate(loaded_bundle, np.array(b["history"]["poses"]), np.array(b["history"]["controls"]),
                                   np.array(b["controls"]), seed=b["seed"], sampler=b["sampler"])
            np.testing.assert_array_equal(t.frames, ref.frames)
    finally:
        await engine.stop()


async def test_rows_per_call_are_bounded(make_settings, loaded_bundle):
    engine = await _engine(make_settings(max_batch_rows=2), loaded_bundle)
    base = generate_body(engine, frames=4, sampler={"name": "ddim", "steps": 5})
    try:
        results = await asyncio.gather(*(engine.generate(_spec(engine, varied(base, k))) for k in range(7)))
        assert all(r.frames.shape == (4, 45) for r in results)
        for model in ("encoder", "decoder"):
            calls = sample_value(engine.metrics, "modiff_batch_size_count", {"graph": model})
            at_most_2 = sample_value(engine.metrics, "modiff_batch_size_bucket", {"graph": model, "le": "2.0"})
            assert calls > 0 and at_most_2 == calls
            assert sample_value(engine.metrics, "modiff_batch_size_bucket", {"graph": model, "le": "1.0"}) < calls
    finally:
        await engine.stop()


async def test_a_job_joins_a_running_batch_and_leaves_when_done(make_settings, loaded_bundle):
    engine = await _engine(make_settings(), loaded_bundle)
    long = generate_body(engine, frames=40, sampler={"name": "ddpm", "steps": 20})
    short = generate_body(engine, frames=2, sampler={"name": "ddim", "steps": 3}, session_id="short")
    try:
        long_task = asyncio.create_task(engine.generate(_spec(engine, long)))
        while sample_value(engine.metrics, "modiff_frames_generated_total") < 3:
            await asyncio.sleep(0.002)
        short_result = await engine.generate(_spec(engine, short))  # joins mid-rollout
        assert not long_task.done()  # the short job left first
        long_result = await long_task
        assert short_result.frames.shape == (2, 45) and long_result.frames.shape == (40, 45)
        # Rows at different diffusion steps shared decoder calls while both ran.
        assert sample_value(engine.metrics, "modiff_batch_size_bucket", {"graph": "decoder", "le": "1.0"}) < \
            sample_value(engine.metrics, "modiff_batch_size_count", {"graph": "decoder"})
        alone = await engine.generate(_spec(engine, short))
        np.testing.assert_allclose(short_result.frames, alone.frames, rtol=0, atol=BATCH_ATOL)
    finally:
        await engine.stop()


async def test_gauges_follow_the_queue_and_return_to_zero(make_settings, loaded_bundle):
    """Deterministic: two streams without controls hold both slots (a starved stream keeps its
    slot and runs nothing), so four generations must wait; the gauges read exactly that, and
    zero once the streams close and the generations are done."""
    engine = await _engine(make_settings(max_active_jobs=2, max_queue=8), loaded_bundle)
    base = generate_body(engine, frames=5, sampler={"name": "ddim", "steps": 4})
    start = parse_request(StreamStartIn, {k: base[k] for k in ("session_id", "history", "seed")}, engine.limits)
    m = engine.metrics
    try:
        async with engine.open_stream(start), engine.open_stream(start):
            await wait_until(lambda: engine.stats().batch == (2, 0))
            tasks = [asyncio.create_task(engine.generate(_spec(engine, varied(base, k)))) for k in range(4)]
            await wait_until(lambda: engine.stats().batch == (2, 4))
            assert sample_value(m, "modiff_active_jobs") == 2 and sample_value(m, "modiff_queue_depth") == 4
            assert sample_value(m, "modiff_active_streams") == 2
            assert not any(t.done() for t in tasks)
        results = await asyncio.gather(*tasks)
        assert all(r.frames.shape == (5, 45) for r in results)
        assert engine.stats().batch == (0, 0) and engine.stats().streams == 0
        for gauge in ("modiff_queue_depth", "modiff_active_jobs", "modiff_active_streams"):
            assert sample_value(m, gauge) == 0, gauge
        assert engine.inflight == 0
    finally:
        await engine.stop()


async def test_a_frame_generated_ahead_goes_out_when_the_poll_hands_its_job_the_control(loaded_bundle):
    """Under the hold policy a step commits frames ahead of their controls; the job gives each out
    (with its root, and the lock when it locks) once the control before it is in, so the ticket's
    poll sends it at once, before the next tick's model calls."""
    from model.runtime.rollout import GenerationJob, tick
    from model.runtime.samplers import SamplerSpec
    from service.tickets import Frames, StreamTicket

    m = loaded_bundle.manifest
    hist = np.zeros((m.history_frames, m.pose_dim), np.float32)
    hctl = np.tile(np.array([0.0, 0.05, 0.0], np.float32), (m.history_frames, 1))
    job = GenerationJob(m, hist, hctl, streaming=True, frames_per_step=4, seed=1, sampler=SamplerSpec("ddim", 2),
                        keep_frames=False)
    ticket = StreamTicket(job)
    ticket.pending.append((hctl[:1], (), 0.0))
    events, _ = ticket.poll(0.0)
    assert events == []  # frame 0 is not generated yet
    given = 0
    while job.runnable:  # one step: frames 0-3, of which 0 and 1 have their roots
        given += len(tick(loaded_bundle, [job]).get(job, []))
    assert job.frames_done == 4 and given == 2
    ticket.pending.append((hctl[:2], (), 0.0))  # controls 1 and 2: frames 2 and 3 can go
    events, _ = ticket.poll(0.0)
    assert [type(e) for e in events] == [Frames] and events[0].frames.shape[0] == 2
    assert events[0].roots.shape == (2, 3) and not job.runnable  # no model call was needed
