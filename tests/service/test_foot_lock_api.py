"""The planted-foot lock over the API, on the shipped default bundle (a real walking model: the
analytic test bundle's frames never stand on the floor): ``foot_lock`` on /generate and StreamStart,
the bundle's choice when absent, GET /model and GetModelInfo say it, a stream locks each frame as
it goes out and gets the same frames as the request."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.dataset import load_prepared
from model.eval.metrics import foot_skate
from model.runtime.bundle import load_bundle, shipped_bundle
from model.runtime.trajectory import to_world
from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from service_support import chunk, frames_of, generate_pb, stream_start

ROOT = Path(__file__).resolve().parents[2]
FRAMES = 24


@pytest.fixture(scope="module")
def default_bundle():
    return load_bundle(shipped_bundle("default"), intra_threads=1)


@pytest.fixture(scope="module")
def walking_body(default_bundle):
    """A held-back walk's first 10 frames as history and its next controls: heels touch the floor."""
    from model.eval.protocol import test_indices

    data = load_prepared(ROOT / "data" / "prepared" / "humanoid3d.npz")
    P, T_h = default_bundle.manifest.pose_dim, default_bundle.manifest.history_frames
    clip = data.clips[test_indices(data.segment)[0]]
    return {
        "session_id": "walker-1", "seed": 3, "sampler": {"name": "ddim", "steps": 4},
        "history": {"poses": clip[:T_h, :P].tolist(), "controls": clip[:T_h, P:].tolist()},
        "controls": clip[T_h:T_h + FRAMES, P:].tolist(),
    }


def _leg_joints(sk) -> set[int]:
    return {j for heel in sk.heels for j in (heel, sk.parents[heel])}


async def test_foot_lock_pins_heels_and_touches_only_the_legs(http_app, default_bundle, walking_body):
    m = default_bundle.manifest
    sk = m.skeleton
    async with http_app(loaded=default_bundle) as (_, client):
        info = (await client.get("/model")).json()
        raw = (await client.post("/generate", json={**walking_body, "foot_lock": False})).json()
        locked = (await client.post("/generate", json={**walking_body, "foot_lock": True})).json()
        absent = (await client.post("/generate", json=walking_body)).json()
        bad = await client.post("/generate", json={**walking_body, "foot_lock": "yes"})
    assert bad.status_code == 422 and "foot_lock" in bad.text
    assert info["foot_lock"] == (None if m.foot_lock is None else m.foot_lock.to_dict())
    assert absent["frames"] == (locked if m.foot_lock is not None else raw)["frames"]  # the bundle's choice
    raw_f, lock_f = (np.array(r["frames"], np.float32).reshape(FRAMES, -1, 3) for r in (raw, locked))
    assert raw["trajectory"] == locked["trajectory"]  # the root is never moved
    other = [j for j in range(sk.num_joints) if j not in _leg_joints(sk)]
    np.testing.assert_array_equal(lock_f[:, other], raw_f[:, other])
    assert np.abs(lock_f - raw_f).max() > 1e-3  # it did pin something
    traj = np.array(raw["trajectory"])
    skate = {name: foot_skate(to_world(f.reshape(FRAMES, -1), traj).reshape(1, FRAMES, -1, 3), sk, m.fps)
             for name, f in (("raw", raw_f), ("locked", lock_f))}  # heel speed on the floor, cm/s
    assert skate["locked"] < 0.5 * skate["raw"], skate


async def test_a_locked_stream_gets_the_requests_frames(grpc_app, default_bundle, walking_body):
    """The lock is causal: applied to each frame as the stream sends it, it gives exactly the unary
    request's frames (all controls in one chunk, one frame a step, no prefetch: the request's
    schedule, so the network's frames are the same)."""
    async with grpc_app(loaded=default_bundle, stream_frames_per_step=0, stream_prefetch=False) as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        info = await stub.GetModelInfo(pb.GetModelInfoRequest())
        assert info.foot_lock == (default_bundle.manifest.foot_lock is not None)
        for lock in (True, False):
            req = generate_pb(walking_body)
            req.foot_lock = lock
            unary = await stub.Generate(req)
            start = stream_start(walking_body)
            start.start.foot_lock = lock

            async def messages():
                yield start
                yield chunk(walking_body["controls"])
            out = [msg async for msg in stub.StreamGenerate(messages())]
            np.testing.assert_array_equal(frames_of(msg.pose for msg in out), frames_of(unary.frames))
            if lock:
                locked = frames_of(unary.frames)
            else:
                assert np.abs(frames_of(unary.frames) - locked).max() > 1e-3


async def test_the_lock_runs_on_the_batchers_worker_thread(http_app, default_bundle, walking_body, monkeypatch):
    """The lock is the generation job's stage: a request's and a stream's frames are locked on the
    batcher's worker thread, never on the event loop, and the stream hands out what it gave."""
    import threading

    from model.runtime.footlock import FootLock
    from service.schemas.generate import GenerateRequest
    from service.schemas.stream import StreamStartIn

    threads: set[str] = set()
    step = FootLock.step

    def spy(self, *args, **kw):
        threads.add(threading.current_thread().name)
        return step(self, *args, **kw)

    monkeypatch.setattr(FootLock, "step", spy)
    async with http_app(loaded=default_bundle, stream_frames_per_step=4) as (app, _):
        engine = app.state.engine
        limits = engine.model().limits
        unary = await engine.generate(GenerateRequest.model_validate({**walking_body, "foot_lock": True}).to_spec(limits))
        start = {k: v for k, v in walking_body.items() if k != "controls"}
        spec = StreamStartIn.model_validate({**start, "foot_lock": True}).to_spec(limits)
        async with engine.open_stream(spec) as stream:
            assert stream.foot_lock
            frames = stream.frames()
            got = []
            for c in walking_body["controls"]:  # one control at a time, each frame read before the next
                stream.push(np.array([c], np.float32))
                got.append(await frames.__anext__())
            stream.close_input()
            got += [f async for f in frames]
    assert threads == {"modiff-batcher"}, threads
    assert [f.index for f in got] == list(range(FRAMES))
    np.testing.assert_array_equal(np.stack([f.root for f in got]), unary.trajectory)  # the same roots
