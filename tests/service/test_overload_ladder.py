"""The overload ladder end to end (``service.admission`` through the batcher and gRPC): streams
whose frames go out late get their frames per step raised within their own bound, and, when that
cannot help, the newest is ended first with RESOURCE_EXHAUSTED and a retry-after.

Lateness is made certain rather than timed: with the prefetch off a frame is generated after its
control arrives, so with ``stream_late_ms`` at 1 microsecond every frame is late, and every
admission window is overloaded.
"""

from __future__ import annotations

import asyncio
import time

import grpc
import numpy as np
import pytest

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from model.runtime.bundle import Manifest
from model.runtime.rollout import GenerationJob
from service.admission import Decision
from service.batcher import Batcher
from service.tickets import StreamTicket
from service_support import chunk, generate_body, sample_value, stream_start

ALWAYS_LATE = dict(stream_ladder=True, stream_late_ms=0.001, stream_late_share=0.0, stream_control_interval_s=0.1,
                   stream_raise_after_s=0.1, stream_end_after_s=0.2)


async def _drive(stub, body, max_frames_per_step=None, seconds=20.0):
    """A stream sending a control every 20 ms while reading; returns (code, details, trailing, frames, end time)."""
    call = stub.StreamGenerate()
    start = stream_start(body)
    if max_frames_per_step is not None:
        start.start.max_frames_per_step = max_frames_per_step
    await call.write(start)
    assert dict(await call.initial_metadata())["modiff-admission"] == "admitted"
    control = body["controls"][0]

    async def write():
        try:
            for _ in range(int(seconds / 0.02)):
                await call.write(chunk([control]))
                await asyncio.sleep(0.02)
            await call.done_writing()
        except (grpc.aio.AioRpcError, asyncio.InvalidStateError):
            pass  # the call ended under us: the reader has its status

    writer = asyncio.ensure_future(write())
    frames = 0
    try:
        async for _ in call:
            frames += 1
    except grpc.aio.AioRpcError:
        pass
    writer.cancel()
    return (await call.code(), await call.details(), dict(await call.trailing_metadata()), frames, time.monotonic())


async def test_late_streams_end_newest_first_with_resource_exhausted_and_retry_after(grpc_app):
    """No stream may raise its frames per step (bound 4 = the server's): the ladder goes straight
    to ending, the newest first, each with RESOURCE_EXHAUSTED, its reason and retry-after."""
    async with grpc_app(stream_capacity=8, max_streams=8, retry_after_s=3, stream_frames_per_step=4,
                        stream_max_frames_per_step=4, **ALWAYS_LATE) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2)
        older = asyncio.ensure_future(_drive(stub, body))
        await asyncio.sleep(0.05)
        newer = asyncio.ensure_future(_drive(stub, {**body, "session_id": "test-2"}))
        (code_o, details_o, meta_o, frames_o, end_o), (code_n, details_n, meta_n, frames_n, end_n) = \
            await asyncio.wait_for(asyncio.gather(older, newer), 30)
        for code, details, meta in ((code_o, details_o, meta_o), (code_n, details_n, meta_n)):
            if code == grpc.StatusCode.INTERNAL:
                # grpcio's asyncio client overwrites the server's status with its own when a write of
                # the client's is in flight as the call ends (grpc/grpc#36066): the server's status
                # is counted below either way
                assert details == "Internal error from Core"
                continue
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED, details
            assert "stream ended" in details and "in real time" in details and "retry after 3 s" in details
            assert meta.get("retry-after") == "3"
        assert end_n < end_o  # the newest went first
        assert frames_n > 0 and frames_o > 0  # both were served before the ladder ended them
        m = engine.metrics
        assert sample_value(m, "modiff_requests_total", {"transport": "grpc", "endpoint": "StreamGenerate",
                                                         "outcome": "RESOURCE_EXHAUSTED"}) == 2
        assert sample_value(m, "modiff_streams_ended_overload_total") == 2
        assert sample_value(m, "modiff_stream_ladder_total", {"action": "ended_streams"}) >= 2
        assert sample_value(m, "modiff_stream_ladder_total", {"action": "raised_frames_per_step"}) == 0
        assert engine.stats().streams == 0


async def test_the_ladder_raises_frames_per_step_and_every_frame_still_comes(grpc_app):
    """Late frames raise the model's streams to 8 frames a step (healthz, metrics); the stream
    whose steps changed mid-stream and one that joined with its own bound of 4 get every frame,
    in order, and end OK (the bound itself: ``test_a_decision_reaches_each_stream_within_its_bound``)."""
    async with grpc_app(stream_capacity=8, max_streams=8, stream_frames_per_step=4, stream_max_frames_per_step=8,
                        **{**ALWAYS_LATE, "stream_end_after_s": 3600.0}) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2)
        raised = asyncio.ensure_future(_drive(stub, body, seconds=4.0))
        deadline = time.monotonic() + 3.0  # its first second is not counted: then every window is late
        while time.monotonic() < deadline and engine.stream_health()[0]["frames_per_step"] != 8:
            await asyncio.sleep(0.02)
        health = engine.stream_health()[0]
        assert health["frames_per_step"] == 8 and health["level"] == "frames_per_step_raised"
        bound = asyncio.ensure_future(_drive(stub, {**body, "session_id": "test-2"}, max_frames_per_step=4, seconds=1.0))
        (code_r, _, _, frames_r, _), (code_b, _, _, frames_b, _) = await asyncio.wait_for(asyncio.gather(raised, bound), 30)
        assert code_r == code_b == grpc.StatusCode.OK and frames_r == 200 and frames_b == 50
        assert sample_value(engine.metrics, "modiff_stream_ladder_total", {"action": "raised_frames_per_step"}) == 1
        assert sample_value(engine.metrics, "modiff_stream_frames_per_step") == 8


def test_a_decision_reaches_each_stream_within_its_bound(loaded_bundle):
    """The batcher applies a window's decision on its own thread: every stream's job commits the
    decided frames per step, capped by the stream's bound and floored at its own."""

    class Deciding:
        frames_per_step = 4

        def __init__(self):
            self.decided = False

        def due(self):
            return 0.0

        def control(self, open_streams):
            if self.decided or open_streams < 2:
                return None
            self.decided, self.frames_per_step = True, 8
            return Decision(8)

        def observe_busy(self, *a):
            pass

        def note_idle(self, idle):
            pass

        def probe_due(self):
            return False

    m: Manifest = loaded_bundle.manifest

    async def run():
        hp = np.tile(m.normalization.pose_mean, (m.history_frames, 1)).astype(np.float32)
        hc = np.tile(m.normalization.control_mean, (m.history_frames, 1)).astype(np.float32)
        jobs = [GenerationJob(m, hp, hc, seed=i, streaming=True, frames_per_step=4, keep_frames=False) for i in range(2)]
        tickets = [StreamTicket(jobs[0]), StreamTicket(jobs[1], max_frames_per_step=6)]
        from model.runtime.rollout import tick

        batcher = Batcher(loaded_bundle, tick, max_active=4, max_queue=4, max_rows=8, admission=Deciding())
        batcher.start()
        try:
            for t in tickets:
                batcher.submit(t)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and [j.frames_per_step for j in jobs] != [8, 6]:
                await asyncio.sleep(0.01)
            assert [j.frames_per_step for j in jobs] == [8, 6]
        finally:
            batcher.stop()

    asyncio.run(run())


@pytest.mark.parametrize("value", [0, 11])
async def test_max_frames_per_step_is_checked_at_the_start(grpc_app, value):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        call = stub.StreamGenerate()
        start = stream_start(generate_body(engine, frames=2))
        start.start.max_frames_per_step = value
        await call.write(start)
        assert await call.code() == grpc.StatusCode.INVALID_ARGUMENT
        details = await call.details()
        assert "start.max_frames_per_step" in details and f"[1, {engine.limits.horizon_frames}]" in details


def test_pb_start_has_the_field():
    assert pb.StreamStart(max_frames_per_step=3).HasField("max_frames_per_step")


def test_one_idle_self_benchmark_at_a_time_on_the_machine(make_settings, loaded_bundle):
    """Two models measuring at once would each time the other's load: while one model's idle
    self-benchmark holds the engine's lock, another's is skipped (and retried when idle again)."""
    import threading

    from service.batcher import Slots
    from service.metrics import Metrics
    from service.model_worker import ModelWorker

    s, lock = make_settings(max_streams=8), threading.Lock()
    worker = ModelWorker(loaded_bundle, s, Metrics(), Slots(8), default=True, probe_lock=lock)
    with lock:  # another model is measuring
        assert worker._probe() is None
    streams, detail = worker._probe()
    assert 1 <= streams <= 8 and detail.startswith("ms per step by batch rows 1: ")
    assert not lock.locked()
