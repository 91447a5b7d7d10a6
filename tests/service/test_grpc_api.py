"""The gRPC API on an in-process grpc.aio server: unary calls, streaming, errors, health, reflection."""

from __future__ import annotations

import asyncio
import math

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from service_support import (
    SLOW_SAMPLER, chunk, frames_of, generate_body, generate_pb, sample_value, stream_start, varied, wait_until,
)

P = 45


async def _code(call) -> tuple[grpc.StatusCode, str]:
    try:
        await call
    except grpc.aio.AioRpcError as e:
        return e.code(), e.details()
    raise AssertionError("the call succeeded")


async def _admitted_stream(stub, body, **kwargs):
    """A stream opened as docs/API.md asks of a client: the start message, then, once admitted,
    its controls, and no half-close (so only a deadline or the idle timeout ends it). A write
    still in flight when the call ends is reported by grpc as INTERNAL, not the server's status."""
    call = stub.StreamGenerate(**kwargs)
    await call.write(stream_start(body))
    assert dict(await call.initial_metadata())["modiff-admission"] == "admitted"
    await call.write(chunk(body["controls"]))
    return call


async def _stream_code(call) -> tuple[grpc.StatusCode, str, list]:
    got = []
    try:
        async for message in call:
            got.append(message)
    except grpc.aio.AioRpcError as e:
        return e.code(), e.details(), got
    raise AssertionError("the stream succeeded")


async def test_unary_generate_matches_rest(grpc_app, http_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=8, sampler={"name": "ddim", "steps": 6}, turn=0.1)
        r = await stub.Generate(generate_pb(body))
        assert len(r.frames) == 8 and all(len(f.values) == P for f in r.frames)
        assert r.seed == 7 and r.sampler.name == "ddim" and r.sampler.steps == 6
        assert r.model.name == "analytic-humanoid3d" and r.session_id == "test-1"
        traj = np.array([[s.x, s.z, s.heading] for s in r.trajectory])
        async with http_app() as (_, client):
            rest = (await client.post("/generate", json=body)).json()
        np.testing.assert_array_equal(frames_of(r.frames), np.array(rest["frames"], np.float32))
        np.testing.assert_allclose(traj, rest["trajectory"], rtol=1e-6)
        # Without a seed the session id decides, as over REST.
        no_seed = generate_pb({k: v for k, v in body.items() if k != "seed"})
        a, b = await stub.Generate(no_seed), await stub.Generate(no_seed)
        assert a.seed == b.seed != 7 and frames_of(a.frames).tolist() == frames_of(b.frames).tolist()


async def test_model_info_and_reconstruct(grpc_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        info = await stub.GetModelInfo(pb.GetModelInfoRequest())
        rest = engine.model_info()
        assert info.name == rest["name"] and list(info.joints) == rest["skeleton"]["joints"]
        assert list(info.parents) == rest["skeleton"]["parents"] and info.pose_dim == P
        assert info.history_frames == 10 and info.horizon_frames == 10 and info.diffusion_steps == 100
        assert info.default_sampler.name == "ddim" and info.default_sampler.steps == 20
        example = engine.example_reconstruct_request(frames=20)
        req = pb.ReconstructRequest(
            session_id="clip-3", method="paper", seed=1, sampler=pb.Sampler(name="ddim", steps=4),
            poses=[pb.Pose(values=[math.nan if v is None else v for v in p]) for p in example["poses"]],
            controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in example["controls"]])
        r = await stub.Reconstruct(req)
        poses = frames_of(r.poses)
        filled = np.array([list(m.joints) for m in r.filled])
        assert poses.shape == (20, P) and filled.shape == (20, 15) and np.isfinite(poses).all()
        given = frames_of(req.poses)
        observed = ~np.isnan(given)
        np.testing.assert_array_equal(poses[observed], given[observed])
        assert (filled == np.isnan(given).reshape(20, 15, 3).any(axis=2)).all()
        req.ClearField("poses")
        req.poses.extend([pb.Pose(values=[math.nan] * P)] * 20)
        code, details = await _code(stub.Reconstruct(req))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and details.startswith("poses: expected at least one observed")


async def test_invalid_arguments(grpc_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        good = generate_pb(generate_body(engine, frames=2))
        cases = []
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.history.poses[3].values.pop()
        cases.append((r, f"history.poses[3]: expected {P} numbers, got {P - 1}"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.controls[1].dz = math.inf
        cases.append((r, "controls[1][1]: expected a finite float32 number, got inf"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.history.poses[0].values[0] = math.nan  # NaN is "missing" only in Reconstruct
        cases.append((r, "history.poses[0][0]: expected a finite float32 number, got nan"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.session_id = "bad id!"
        cases.append((r, "session_id: expected 1-128 characters from [A-Za-z0-9._:-], got 'bad id!' (7 characters)"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.sampler.name, r.sampler.steps = "plms", 10
        cases.append((r, "sampler.name: expected one of ['ddpm', 'ddim'], got 'plms'"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        r.seed = 2**60
        cases.append((r, f"seed: expected an integer in [0, 2^53), got {2**60}"))
        r = pb.GenerateRequest()
        r.CopyFrom(good)
        del r.controls[:]
        cases.append((r, "controls: expected 1 to 600 frames, got 0"))
        for request, message in cases:
            code, details = await _code(stub.Generate(request))
            assert (code, details) == (grpc.StatusCode.INVALID_ARGUMENT, message)
        # the interceptor counts a call once its status is out: the last one may still be counting
        await wait_until(lambda: sample_value(engine.metrics, "modiff_requests_total", {
            "transport": "grpc", "endpoint": "Generate", "outcome": "INVALID_ARGUMENT"}) >= len(cases))
        assert sample_value(engine.metrics, "modiff_requests_total", {
            "transport": "grpc", "endpoint": "Generate", "outcome": "INVALID_ARGUMENT",
            "model": "analytic-humanoid3d"}) == len(cases)


async def _lockstep(stub, body, controls):
    """Send one control, wait for its frame, send the next: a joystick at the frame rate."""
    queue: asyncio.Queue = asyncio.Queue()

    async def requests():
        yield stream_start(body)
        for c in controls:
            yield chunk([c])
            await queue.get()  # the frame for this control arrived

    frames = []
    async for message in stub.StreamGenerate(requests()):
        assert message.index == len(frames)
        frames.append(message)
        queue.put_nowait(None)
    return frames


async def test_stream_one_at_a_time_and_in_chunks(grpc_app):
    # one frame per step, as the unary request (the bundle's frames_per_step), and no prefetch (a
    # step starts when its control is in, as for the request): the same frames
    async with grpc_app(stream_frames_per_step=0, stream_prefetch=False) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=12, sampler={"name": "ddpm", "steps": 6}, turn=0.05)
        controls = body["controls"]
        unary = await stub.Generate(generate_pb(body))

        # All controls in one chunk before anything is generated: exactly the unary frames.
        async def one_chunk():
            yield stream_start(body)
            yield chunk(controls)
        out = [m async for m in stub.StreamGenerate(one_chunk())]
        assert [m.index for m in out] == list(range(12))
        np.testing.assert_array_equal(frames_of(m.pose for m in out), frames_of(unary.frames))
        roots = np.array([[m.root.x, m.root.z, m.root.heading] for m in out])
        np.testing.assert_allclose(roots, [[s.x, s.z, s.heading] for s in unary.trajectory], rtol=1e-6, atol=1e-7)

        # Chunks of uneven sizes: one frame per control, in order.
        async def chunks():
            yield stream_start(body)
            for lo, hi in ((0, 1), (1, 4), (4, 5), (5, 12)):
                yield chunk(controls[lo:hi])
                await asyncio.sleep(0.01)
        out = [m async for m in stub.StreamGenerate(chunks())]
        assert [m.index for m in out] == list(range(12)) and all(len(m.pose.values) == P for m in out)

        # One at a time, each sent after the previous frame: reproducible, and its own look-ahead.
        a = await _lockstep(stub, body, controls)
        b = await _lockstep(stub, body, controls)
        assert len(a) == 12
        np.testing.assert_array_equal(frames_of(m.pose for m in a), frames_of(m.pose for m in b))


async def test_stream_lookahead_holds_frames_until_their_future_controls(grpc_app):
    """``start.lookahead = 1``: frame j waits for control j + 1; the frames are the runtime's own
    (one frame per step: the hold policy's own test is ``test_stream_holds_the_last_control...``)."""
    from model.runtime.rollout import GenerationJob, run_to_completion
    from model.runtime.samplers import SamplerSpec

    async with grpc_app(stream_frames_per_step=0) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=6, sampler={"name": "ddim", "steps": 4}, turn=0.1)
        controls = body["controls"]
        ref = GenerationJob(engine.bundle.manifest, np.array(body["history"]["poses"], np.float32),
                            np.array(body["history"]["controls"], np.float32), np.zeros((0, 3), np.float32),
                            seed=body["seed"], sampler=SamplerSpec("ddim", 4), streaming=True, lookahead=1)
        call = stub.StreamGenerate()
        start = stream_start(body)
        start.start.lookahead = 1
        await call.write(start)
        got: list = []
        read = asyncio.ensure_future(call.read())  # one read in flight at a time
        held = 0
        for c in controls:
            await call.write(chunk([c]))
            ref.push_controls(np.array([c], np.float32))
            run_to_completion(engine.bundle, [ref])
            if ref.frames_done == len(got):  # the reference holds the next frame: so must the service
                done, _ = await asyncio.wait({read}, timeout=0.3)
                assert not done, f"frame {len(got)} came before control {len(got) + 1}"
                held += 1
            while len(got) < ref.frames_done:
                got.append(await asyncio.wait_for(read, 30))
                read = asyncio.ensure_future(call.read())
        assert held >= 1 and len(got) == 5  # frame 5 waits for a control that never comes ...
        await call.done_writing()  # ... until the half-close
        got.append(await asyncio.wait_for(read, 30))
        assert await call.read() == grpc.aio.EOF
        ref.close()
        run_to_completion(engine.bundle, [ref])
        assert [m.index for m in got] == list(range(6))
        np.testing.assert_allclose(frames_of(m.pose for m in got), ref.frames, rtol=1e-6, atol=1e-6)
        # Without a look-ahead, frame 0 comes as soon as control 0 is in.
        call = stub.StreamGenerate()
        await call.write(stream_start(body))
        await call.write(chunk(controls[:1]))
        assert (await asyncio.wait_for(call.read(), 30)).index == 0
        await call.done_writing()


@pytest.mark.parametrize("k,prefetch", [(1, False), (4, False), (1, True), (4, True)])
async def test_stream_controls_change_mid_stream(grpc_app, k, prefetch):
    """A joystick's control changes at frame 5. The root turns at once; the poses follow from the
    next autoregressive step on: with ``stream_frames_per_step = k`` a step commits k frames (the
    last control held for those whose control has not come), so the first changed pose is the
    first step boundary at or after frame 5, at most k - 1 frames late; with the prefetch (the
    default) a step starts one frame early, so the boundary after frame 5, at most k frames late
    (docs/API.md, "Streams")."""
    async with grpc_app(stream_frames_per_step=k, stream_prefetch=prefetch) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=1, sampler={"name": "ddim", "steps": 5})
        walk, turn = [0.0, 0.06, 0.0], [0.0, 0.03, 0.3]
        straight = await _lockstep(stub, body, [walk] * 12)
        turning = await _lockstep(stub, body, [walk] * 5 + [turn] * 7)
        assert [m.index for m in turning] == list(range(12))  # one frame per control, in order
        s, t = frames_of(m.pose for m in straight), frames_of(m.pose for m in turning)
        boundary = -(-5 // k) * k  # the first step starting at or after frame 5: no earlier step can see control 5
        # A step starts once its first frame's control is in, or with the prefetch once the one
        # before it is; a step starting at frame 5 itself then may or may not have control 5 (it
        # races the client's next write), so the change is certain from the step after it.
        changed = boundary + k if prefetch and boundary == 5 else boundary
        assert changed - 5 <= k - 1 + prefetch
        np.testing.assert_array_equal(s[:boundary], t[:boundary])  # the same until that step
        assert np.abs(s[changed] - t[changed]).max() > 1e-3  # then the new control steers the motion
        heading = [m.root.heading for m in turning]
        assert heading[5] == pytest.approx(0.0, abs=1e-6)  # frame 5 reached under control 4 (walk)
        assert heading[6] == pytest.approx(0.3, rel=1e-5) and heading[9] == pytest.approx(1.2, rel=1e-5)


async def test_stream_half_close_sends_the_rest(grpc_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=30, sampler={"name": "ddim", "steps": 10})
        call = stub.StreamGenerate()
        await call.write(stream_start(body))
        await call.write(chunk(body["controls"]))
        await call.done_writing()  # half-close at once: all 30 frames still come
        out = [m async for m in call]
        assert len(out) == 30 and await call.code() == grpc.StatusCode.OK


async def test_stream_invalid_messages(grpc_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=3)

        async def no_start():
            yield chunk(body["controls"])

        async def empty():
            return
            yield

        async def second_start():
            yield stream_start(body)
            yield chunk(body["controls"][:1])
            yield stream_start(body)

        async def bad_control():
            yield stream_start(body)
            yield chunk([[0.0, math.nan, 0.0]])

        async def bad_history():
            start = stream_start(body)
            start.start.history.poses[2].values.append(1.0)
            yield start

        async def empty_chunk():
            yield stream_start(body)
            yield pb.StreamRequest(controls=pb.ControlChunk())

        async def bad_lookahead():
            start = stream_start(body)
            start.start.lookahead = 10  # T_p = 10
            yield start

        expected = {
            no_start: "start: expected the first message to be start, got controls",
            empty: "start: expected a start message first, got none",
            second_start: "message 2: expected controls after start, got start",
            bad_control: "controls.controls[0][1]: expected a finite float32 number, got nan",
            bad_history: f"start.history.poses[2]: expected {P} numbers, got {P + 1}",
            empty_chunk: "message 1: controls.controls: expected at least one control, got 0",
            bad_lookahead: ("start.lookahead: expected an integer in [0, 9] (future controls awaited before each "
                            "frame, below the model's horizon of 10 frames), got 10"),
        }
        for gen, message in expected.items():
            code, details, _ = await _stream_code(stub.StreamGenerate(gen()))
            assert (code, details) == (grpc.StatusCode.INVALID_ARGUMENT, message), gen.__name__
        await wait_until(lambda: engine.stats().batch == (0, 0) and engine.stats().streams == 0)


async def test_capacity_resource_exhausted(grpc_app):
    async with grpc_app(max_streams=1, max_active_jobs=1, max_queue=0, retry_after_s=2) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2)
        first = stub.StreamGenerate()
        await first.write(stream_start(body))
        await wait_until(lambda: engine.stats().streams == 1)
        code, details, _ = await _stream_code(stub.StreamGenerate(iter([stream_start(body)])))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "streams" in details
        call = stub.Generate(generate_pb(body))
        code, details = await _code(call)
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED  # the stream holds the only slot
        assert ("retry-after", "2") in tuple(await call.trailing_metadata())
        first.cancel()
        await wait_until(lambda: engine.stats().streams == 0 and engine.stats().batch == (0, 0))
        assert len((await stub.Generate(generate_pb(body))).frames) == 2


async def test_the_handshake_says_admitted_or_refused_in_initial_metadata(grpc_app):
    """docs/API.md "Streams": initial metadata answers the start message; a client that waits for
    it before writing learns of a refusal without writing a control."""
    async with grpc_app(max_streams=1, retry_after_s=3, stream_frames_per_step=4) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2)
        first = stub.StreamGenerate()
        await first.write(stream_start(body))
        meta = dict(await asyncio.wait_for(first.initial_metadata(), 10))
        assert meta["modiff-admission"] == "admitted" and meta["modiff-frames-per-step"] == "4"
        second = stub.StreamGenerate()
        await second.write(stream_start(body))
        assert dict(await asyncio.wait_for(second.initial_metadata(), 10))["modiff-admission"] == "refused"
        assert await second.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # it wrote no control
        assert ("retry-after", "3") in tuple(await second.trailing_metadata())
        await first.write(chunk(body["controls"]))
        await first.done_writing()
        assert len([m async for m in first]) == 2 and await first.code() == grpc.StatusCode.OK


@pytest.mark.parametrize("half_close", [True, False])
async def test_a_refused_client_that_writes_at_once_learns_resource_exhausted(grpc_app, half_close):
    """A client that writes its controls right after the start, without waiting for the
    handshake, still gets RESOURCE_EXHAUSTED and never a client-side INTERNAL ("Failed
    execute_batch", a write in flight as the call ends): the refused call drains its writes first.
    Without that drain this client saw INTERNAL in 16 of 60 tries."""
    async with grpc_app(max_streams=0) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=20)
        outcomes = []
        for i in range(12):
            call = stub.StreamGenerate()
            try:
                await call.write(stream_start(body))
                for c in body["controls"]:
                    await call.write(chunk([c]))
                    await asyncio.sleep(0.002 * (i % 3))
                if half_close:
                    await call.done_writing()
            except asyncio.InvalidStateError:  # the call ended (refused) before this write: fine
                pass
            except grpc.aio.AioRpcError as e:
                outcomes.append(f"write raised {e.code().name}")
                continue
            outcomes.append((await call.code()).name)
        assert outcomes == ["RESOURCE_EXHAUSTED"] * 12


async def test_pending_controls_are_bounded(grpc_app):
    async with grpc_app(max_stream_pending=20) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=1, sampler=SLOW_SAMPLER)

        async def flood():
            yield stream_start(body)
            yield chunk([body["controls"][0]] * 21)
        code, details, _ = await _stream_code(stub.StreamGenerate(flood()))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "more than 20 control frames" in details


async def test_deadline_and_cancel_free_the_slot(grpc_app):
    async with grpc_app(max_active_jobs=1, max_queue=0) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        slow = generate_pb(generate_body(engine, frames=300, sampler=SLOW_SAMPLER))
        code, _ = await _code(stub.Generate(slow, timeout=0.3))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED
        await wait_until(lambda: engine.stats().batch == (0, 0) and engine.inflight == 0, timeout=2)
        call = stub.Generate(slow)
        await wait_until(lambda: engine.stats().batch == (1, 0))
        call.cancel()
        await wait_until(lambda: engine.stats().batch == (0, 0) and engine.inflight == 0, timeout=2)
        # A stream with a deadline ends with DEADLINE_EXCEEDED too, and frees its slot.
        # The deadline leaves time for the writes and the 3 frames; the stream then waits for more
        # controls, and the deadline ends it there.
        body = generate_body(engine, frames=3, sampler=SLOW_SAMPLER)
        code, _, got = await _stream_code(await _admitted_stream(stub, body, timeout=1.0))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED and len(got) == 3
        await wait_until(lambda: engine.stats().streams == 0 and engine.stats().batch == (0, 0), timeout=2)


async def test_idle_stream_times_out(grpc_app):
    # long enough that the controls are in before it, on a loaded machine too
    async with grpc_app(stream_idle_timeout_s=1.0) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        body = generate_body(engine, frames=2, sampler={"name": "ddim", "steps": 2})
        code, details, got = await _stream_code(await _admitted_stream(stub, body))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED and "idle" in details and len(got) == 2
        await wait_until(lambda: engine.stats().streams == 0)


@pytest.mark.parametrize("key_on", [True, False])
async def test_auth(grpc_app, key_on):
    key = "grpc-key"
    async with grpc_app(api_key=key if key_on else None) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        request = generate_pb(generate_body(engine, frames=1))
        health = health_pb2_grpc.HealthStub(channel)
        assert (await health.Check(health_pb2.HealthCheckRequest())).status == health_pb2.HealthCheckResponse.SERVING
        if not key_on:
            assert len((await stub.Generate(request)).frames) == 1
            return
        for metadata in ((), (("authorization", "Bearer nope"),), (("authorization", key),)):
            code, _ = await _code(stub.Generate(request, metadata=metadata))
            assert code == grpc.StatusCode.UNAUTHENTICATED
        code, _, _ = await _stream_code(stub.StreamGenerate(iter([stream_start(generate_body(engine))])))
        assert code == grpc.StatusCode.UNAUTHENTICATED
        good = (("authorization", f"Bearer {key}"),)
        assert len((await stub.Generate(request, metadata=good)).frames) == 1
        assert (await stub.GetModelInfo(pb.GetModelInfoRequest(), metadata=good)).pose_dim == P


async def test_health_follows_readiness_and_drain(grpc_app):
    async with grpc_app(start_engine=False) as (engine, channel):
        health = health_pb2_grpc.HealthStub(channel)
        stub = pb_grpc.MotionServiceStub(channel)
        service = "modiff.v1.MotionService"
        status = health_pb2.HealthCheckResponse
        await asyncio.sleep(0.01)
        for name in ("", service):
            assert (await health.Check(health_pb2.HealthCheckRequest(service=name))).status == status.NOT_SERVING
        code, _ = await _code(stub.GetModelInfo(pb.GetModelInfoRequest()))
        assert code == grpc.StatusCode.UNAVAILABLE
        await engine.start()
        await wait_until(lambda: engine.ready)
        await asyncio.sleep(0.01)
        assert (await health.Check(health_pb2.HealthCheckRequest(service=service))).status == status.SERVING
        engine.begin_drain()
        await asyncio.sleep(0.01)
        assert (await health.Check(health_pb2.HealthCheckRequest(service=""))).status == status.NOT_SERVING
        code, _ = await _code(stub.Generate(generate_pb(generate_body(engine))))
        assert code == grpc.StatusCode.UNAVAILABLE


async def test_reflection_lists_the_services(grpc_app):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    async with grpc_app() as (engine, channel):
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)

        async def ask():
            yield reflection_pb2.ServerReflectionRequest(list_services="")
        async for response in stub.ServerReflectionInfo(ask()):
            names = {s.name for s in response.list_services_response.service}
            assert {"modiff.v1.MotionService", "grpc.health.v1.Health"} <= names
            break


async def test_concurrent_grpc_calls_are_batched(grpc_app):
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        base = generate_body(engine, frames=6, sampler={"name": "ddpm", "steps": 8})
        bodies = [varied(base, k) for k in range(5)]
        together = await asyncio.gather(*(stub.Generate(generate_pb(b)) for b in bodies))
        calls = sample_value(engine.metrics, "modiff_batch_size_count", {"graph": "decoder"})
        rows = sample_value(engine.metrics, "modiff_batch_size_sum", {"graph": "decoder"})
        assert rows / calls > 1.5
        for t, b in zip(together, bodies):
            alone = await stub.Generate(generate_pb(b))
            np.testing.assert_allclose(frames_of(t.frames), frames_of(alone.frames), rtol=0, atol=1e-5)
