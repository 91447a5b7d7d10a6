"""gRPC misuse against a live server: each call ends with the right status and frees its slot.

Already covered in tests/service/test_grpc_api.py (not repeated): controls before start, an empty
stream, start twice, NaN in a control chunk, a wrong history pose length, an empty chunk, too many
pending controls, deadlines, cancel, idle streams. Here: a message over the size limit, NaN and
infinity where a value is required in every message kind, wrong pose lengths in Generate and
Reconstruct, a client that never reads, a client that disconnects mid-stream, and one that stops
sending without half-closing.
"""

from __future__ import annotations

import asyncio
import time
import contextlib
import math

import numpy as np

import grpc
import pytest

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from reliability_support import LIVE_ENV, MAX_BODY, P, TRIED, assert_clean_error, assert_healthy, example_generate
from service_support import chunk, generate_pb, stream_start

PENDING = LIVE_ENV["MODIFF_MAX_STREAM_PENDING"]


@pytest.fixture(scope="module")
def body(live):
    return example_generate(live.url, frames=3)


async def _status(call) -> tuple[grpc.StatusCode, str, int]:
    got = 0
    try:
        async for _ in call:
            got += 1
    except grpc.aio.AioRpcError as e:
        return e.code(), e.details(), got
    return await call.code(), await call.details(), got


async def test_oversized_message_is_refused_before_any_work(live, body):
    big = generate_pb(body)
    big.history.poses.extend([pb.Pose(values=[0.1] * P)] * (MAX_BODY // 150))
    assert big.ByteSize() > MAX_BODY
    async with grpc.aio.insecure_channel(live.grpc_target, options=[("grpc.max_send_message_length", 64 << 20)]) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await stub.Generate(big, timeout=10)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        # The same in a stream: an oversized control chunk ends the call.
        huge_chunk = pb.StreamRequest(controls=pb.ControlChunk(controls=[pb.Control(dx=0.01, dz=0.05, dr=0.01)] * (MAX_BODY // 10)))
        assert huge_chunk.ByteSize() > MAX_BODY

        async def requests():
            yield stream_start(body)
            yield huge_chunk
        code, _, _ = await _status(stub.StreamGenerate(requests(), timeout=10))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
        TRIED["grpc/misuse/oversized_message"] += 2
    assert_healthy(live.url)


NON_FINITE = [math.nan, math.inf, -math.inf]


async def test_non_finite_where_a_value_is_required(live, body):
    async with grpc.aio.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        for v in NON_FINITE:
            for where in ("history.poses", "history.controls", "controls"):
                req = generate_pb(body)
                if where == "history.poses":
                    req.history.poses[4].values[7] = v
                    field = "history.poses[4][7]"
                elif where == "history.controls":
                    req.history.controls[2].dz = v
                    field = "history.controls[2][1]"
                else:
                    req.controls[1].dr = v
                    field = "controls[1][2]"
                with pytest.raises(grpc.aio.AioRpcError) as e:
                    await stub.Generate(req, timeout=10)
                assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
                assert e.value.details().startswith(f"{field}: expected a finite float32 number"), e.value.details()
                TRIED["grpc/misuse/non_finite_required"] += 1
            # In a stream's start history and in its controls.
            start = stream_start(body)
            start.start.history.controls[0].dx = v
            code, details, _ = await _status(stub.StreamGenerate(iter([start]), timeout=10))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and details.startswith("start.history.controls[0][0]"), details
            code, details, _ = await _status(stub.StreamGenerate(iter([stream_start(body), chunk([[0.0, 0.05, v]])]), timeout=10))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and details.startswith("controls.controls[0][2]"), details
            # Reconstruct: NaN marks a missing value in poses, but never in controls; infinity nowhere.
            rec = pb.ReconstructRequest(session_id="r-1", poses=list(req.history.poses), controls=list(req.history.controls))
            rec.poses[4].values[7] = 0.0
            rec.controls[3].dx = v
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Reconstruct(rec, timeout=10)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith("controls[3][0]")
            TRIED["grpc/misuse/non_finite_required"] += 3
    assert_healthy(live.url)


async def test_wrong_pose_lengths(live, body):
    async with grpc.aio.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        for n in (0, 1, P - 1, P + 1, 3 * P):
            req = generate_pb(body)
            del req.history.poses[6].values[:]
            req.history.poses[6].values.extend([0.1] * n)
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Generate(req, timeout=10)
            assert (e.value.code(), e.value.details()) == (grpc.StatusCode.INVALID_ARGUMENT, f"history.poses[6]: expected {P} numbers, got {n}")
            rec = pb.ReconstructRequest(session_id="r-2", poses=list(req.history.poses), controls=list(req.history.controls))
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Reconstruct(rec, timeout=10)
            assert (e.value.code(), e.value.details()) == (grpc.StatusCode.INVALID_ARGUMENT, f"poses[6]: expected {P} numbers, got {n}")
            assert_clean_error(e.value.details())
            TRIED["grpc/misuse/wrong_pose_length"] += 2
    assert_healthy(live.url)


def _exhausted_streams(url: str) -> float:
    import httpx

    from tests.fixtures.live import parse_metrics

    m = parse_metrics(httpx.get(url + "/metrics", timeout=10).text)
    return sum(v for k, v in m.items() if k.startswith("modiff_requests_total{") and 'endpoint="StreamGenerate"' in k
               and 'outcome="RESOURCE_EXHAUSTED"' in k and 'transport="grpc"' in k)


async def test_client_that_never_reads(live, body):
    """It keeps sending controls and never reads a frame: the server keeps at most
    max_stream_pending frames for it, then ends the call with RESOURCE_EXHAUSTED and frees the slot.
    (The client itself may see its next write fail instead: it never reads the status.) The
    stream asks for DDPM over all 100 steps, so that its frames are made slower than it asks for
    them (a stream whose frames keep up leaves them in grpc's own flow-control window)."""
    c = body["controls"][0]
    before = _exhausted_streams(live.url)
    async with grpc.aio.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        call = stub.StreamGenerate(timeout=30)
        await call.write(stream_start({**body, "sampler": {"name": "ddpm", "steps": 100}}))
        with contextlib.suppress(asyncio.InvalidStateError, grpc.aio.AioRpcError):
            # 20 controls, then 780 more: however many frames of the first 20 the server has made
            # and handed to grpc, the second message alone passes max_stream_pending (50). (40
            # chunks of 20, 50 ms apart, left it to timing whether the bound or the deadline came first.)
            await call.write(chunk([c] * 20))
            await asyncio.sleep(0.05)
            await call.write(chunk([c] * 780))
        # The server ends the call; the client, which never reads, may not see that status before
        # its deadline (grpc queues it behind the frames the client has not read), so the
        # server's own count of the outcome is what is checked, bounded in time.
        deadline = time.monotonic() + 20
        while _exhausted_streams(live.url) < before + 1 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        assert _exhausted_streams(live.url) == before + 1
        TRIED["grpc/misuse/never_reads"] += 1
        call.cancel()
    assert_healthy(live.url)  # the slot is free again


async def test_unread_frames_are_bounded_in_the_engine(service_bundle_dir):
    """Regression: max_stream_pending counted only controls not yet generated, so a client that
    never read could make the server buffer every frame it asked for. Frames generated but not
    taken count now too."""
    from service.engine import Engine
    from service.errors import CapacityExceeded
    from service.metrics import Metrics
    from service.schemas.stream import StreamStartIn
    from service.schemas.validation import parse_request
    from service_support import build_settings, sample_value, wait_until

    engine = Engine(build_settings(service_bundle_dir, max_stream_pending=10), Metrics())
    await engine.start()
    try:
        example = engine.example_generate_request()
        start = {k: example[k] for k in ("session_id", "history", "seed", "sampler")}
        spec = parse_request(StreamStartIn, start, engine.limits)
        control = np.asarray(example["controls"][:1], np.float32)
        async with engine.open_stream(spec) as stream:
            stream.push(np.repeat(control, 8, axis=0))
            await wait_until(lambda: sample_value(engine.metrics, "modiff_frames_generated_total") >= 8)  # generated, none read
            with pytest.raises(CapacityExceeded, match="more than 10 control frames"):
                stream.push(np.repeat(control, 3, axis=0))
            frames = stream.frames()
            for _ in range(8):
                await frames.__anext__()
            stream.push(np.repeat(control, 3, axis=0))  # read: room again
            stream.close_input()
            assert len([f async for f in frames]) == 3
        await wait_until(lambda: engine.stats().batch == (0, 0) and engine.stats().streams == 0)
    finally:
        engine.begin_drain()
        await engine.stop()


async def test_client_disconnects_mid_stream(live, body):
    c = body["controls"][0]
    for _ in range(3):
        ch = grpc.aio.insecure_channel(live.grpc_target)
        stub = pb_grpc.MotionServiceStub(ch)
        call = stub.StreamGenerate(timeout=30)
        await call.write(stream_start(body))
        await call.write(chunk([c] * 5))
        got = 0
        async for _ in call:
            got += 1
            if got == 2:
                break
        await ch.close(grace=None)  # the connection goes away mid-stream
        TRIED["grpc/misuse/disconnect_mid_stream"] += 1
    assert_healthy(live.url)


async def test_client_that_stops_sending_without_half_close(live, body):
    """No half-close and no more controls: the idle timeout ends it (DEADLINE_EXCEEDED), slot freed."""
    async with grpc.aio.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        call = stub.StreamGenerate(timeout=30)
        await call.write(stream_start(body))
        await call.write(chunk(body["controls"][:2]))
        code, details, got = await asyncio.wait_for(_status(call), 20)
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED and "idle" in details and got == 2
        TRIED["grpc/misuse/silent_client"] += 1
    assert_healthy(live.url)


async def test_deadline_shorter_than_the_work(live, body):
    slow = generate_pb(body)
    del slow.controls[:]
    slow.controls.extend([pb.Control(dx=0.0, dz=0.05, dr=0.0)] * 40)
    slow.sampler.name, slow.sampler.steps = "ddpm", 100
    async with grpc.aio.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        for timeout in (0.05, 0.2):
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Generate(slow, timeout=timeout)
            assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            TRIED["grpc/misuse/deadline"] += 1
    assert_healthy(live.url)
