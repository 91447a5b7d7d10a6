"""Stream admission at real-time capacity (``service.capacity``): the rule, the self-benchmark,
and the engine refusing the stream past it."""

from __future__ import annotations

import grpc
import pytest

from modiff.v1 import modiff_pb2_grpc as pb_grpc
from model.runtime.samplers import SamplerSpec
from service.capacity import capacity_from_step_times, measure_capacity, measure_step_times
from service_support import chunk, generate_body, sample_value, stream_start


def test_the_rule_is_the_largest_load_whose_step_fits_the_budget():
    # 20 fps, K = 4: N streams start ceil(N / 4) steps a frame period; budget 0.51 of 50 ms = 25.5 ms.
    step_s = {1: 0.004, 2: 0.006, 4: 0.010, 8: 0.020, 16: 0.040}
    # T(8) = 20 ms fits, T(10) = 25 ms (interpolated) fits, T(11) = 27.5 ms does not: N = 40.
    assert capacity_from_step_times(step_s, 20.0, 4, 0.51, limit=64) == 40
    assert capacity_from_step_times(step_s, 20.0, 4, 0.51, limit=12) == 12  # max_streams caps it
    assert capacity_from_step_times(step_s, 20.0, 1, 0.51, limit=64) == 10  # one frame a step: 4x the steps
    assert capacity_from_step_times({1: 0.030, 2: 0.05}, 20.0, 4, 0.51, limit=64) == 0  # not even one
    # beyond the largest batch measured: the last slope (2.5 ms a row)
    assert capacity_from_step_times({4: 0.010, 8: 0.020}, 20.0, 4, 0.51, limit=100) == 40


def test_the_self_benchmark_times_real_steps(loaded_bundle):
    m = loaded_bundle.manifest
    t = measure_step_times(loaded_bundle, SamplerSpec("ddim", 20), 4, [1, 8])
    assert set(t) == {1, 8} and t[1] > 0 and t[8] > 0  # (which is larger is timing, not asserted: the machine may be busy)
    cap = measure_capacity(loaded_bundle, SamplerSpec("ddim", 20), 4, load_target=0.51, limit=48)
    assert 1 <= cap.streams <= 48 and cap.source == "self-benchmark" and 1 in cap.step_ms
    step = {b: ms / 1e3 for b, ms in cap.step_ms.items()}
    assert cap.streams == max(1, capacity_from_step_times(step, m.fps, 4, 0.5, 48))


async def test_the_engine_measures_its_capacity_at_start_and_publishes_it(http_app):
    async with http_app(stream_capacity=0, max_streams=16) as (app, client):
        engine = app.state.engine
        assert engine.capacity.source == "self-benchmark" and 1 <= engine.capacity.streams <= 16
        limits = (await client.get("/model")).json()["limits"]
        assert limits["stream_capacity"] == engine.capacity.streams and limits["max_streams"] == 16
        assert limits["stream_frames_per_step"] == engine.stream_frames_per_step
        assert sample_value(engine.metrics, "modiff_stream_capacity") == engine.capacity.streams


async def test_streams_past_the_capacity_are_refused_at_start(grpc_app):
    """stream_capacity = 2 (below max_streams): the third stream is refused at its start message
    with RESOURCE_EXHAUSTED and a retry hint; once one ends, a new one is admitted."""
    async with grpc_app(stream_capacity=2, max_streams=8, retry_after_s=2) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2)
        calls = []
        for _ in range(2):
            call = stub.StreamGenerate()
            await call.write(stream_start(body))
            assert dict(await call.initial_metadata())["modiff-admission"] == "admitted"
            calls.append(call)
        third = stub.StreamGenerate()
        await third.write(stream_start(body))
        assert dict(await third.initial_metadata())["modiff-admission"] == "refused"
        assert await third.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "real-time capacity" in await third.details() and "retry after 2 s" in await third.details()
        assert ("retry-after", "2") in tuple(await third.trailing_metadata())
        await calls[0].write(chunk(body["controls"]))
        await calls[0].done_writing()
        assert len([m async for m in calls[0]]) == 2
        fourth = stub.StreamGenerate()
        await fourth.write(stream_start(body))
        assert dict(await fourth.initial_metadata())["modiff-admission"] == "admitted"
        for call in (calls[1], fourth):
            call.cancel()


@pytest.mark.parametrize("value", [0, 3])
def test_capacity_settings_are_validated(make_settings, value):
    s = make_settings(stream_capacity=value, stream_load_target=0.4)
    assert s.stream_capacity == value and s.stream_load_target == 0.4
    with pytest.raises(ValueError):
        make_settings(stream_load_target=0.0)
