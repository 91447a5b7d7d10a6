"""``"format": "bvh"`` on POST /generate and /reconstruct and ``format``/``bvh`` on gRPC, read back by bvhio."""

from __future__ import annotations

import json
from pathlib import Path

import grpc
import numpy as np
import pytest

from model.runtime.trajectory import frame_states, history_trajectory, to_world
from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from service.bvh_export import generation_bvh
from service_support import bvh_positions, generate_pb

bvhio = pytest.importorskip("bvhio")

CLIPS = Path(__file__).resolve().parents[2] / "data/prepared/humanoid3d.npz"


def recorded_clip() -> np.ndarray:
    """A recorded humanoid3d clip (80, 48), float32: its bones are rigid."""
    with np.load(CLIPS, allow_pickle=False) as z:
        return z["clips"][5].astype(np.float32)


def generate_body(engine, frames: int = 12, **extra) -> dict:
    m = engine.bundle.manifest
    clip = recorded_clip()
    T_h, P = m.history_frames, m.pose_dim
    body = {"session_id": "take-1", "history": {"poses": clip[:T_h, :P].tolist(), "controls": clip[:T_h, P:].tolist()},
            "controls": clip[T_h:T_h + frames, P:].tolist(), "seed": 3, "sampler": {"name": "ddim", "steps": 4}}
    body.update(extra)
    return body


async def test_generate_bvh_is_the_history_then_the_json_frames(http_app, tmp_path):
    async with http_app() as (app, client):
        engine = app.state.engine
        m = engine.bundle.manifest
        body = generate_body(engine)
        plain = (await client.post("/generate", json=body)).json()
        r = await client.post("/generate", json={**body, "format": "bvh"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        assert r.headers["content-disposition"] == 'attachment; filename="take-1.bvh"'
        assert r.headers["x-modiff-seed"] == "3"
        text = r.text
    T_h = m.history_frames
    got, frame_time = bvh_positions(text, m.skeleton.joints, tmp_path)
    assert frame_time == pytest.approx(1.0 / m.fps) and got.shape == (T_h + 12, m.skeleton.num_joints, 3)
    hist = np.asarray(body["history"]["poses"], np.float32)
    hist_c = np.asarray(body["history"]["controls"], np.float32)
    world_hist = to_world(hist, history_trajectory(hist_c)).reshape(T_h, -1, 3)
    assert np.abs(got[:T_h] - world_hist).max() <= 0.01  # recorded history: within 1 cm (in fact 1e-6 m)
    assert np.abs(got[:T_h] - world_hist).max() < 1e-5
    # the generated part is the JSON answer's frames on its trajectory, as the runtime converts them
    frames = np.asarray(plain["frames"], np.float32)
    trajectory = np.asarray(plain["trajectory"], np.float32)
    assert text == generation_bvh(m, hist, hist_c, frames, trajectory)
    world = to_world(frames, trajectory).reshape(len(frames), -1, 3)
    assert np.isfinite(got).all() and np.linalg.norm(got[T_h:, 0] - world[:, 0], axis=-1).max() < 1e-5  # root


async def test_reconstruct_bvh_keeps_the_observed_joints(http_app, tmp_path):
    async with http_app() as (app, client):
        engine = app.state.engine
        m = engine.bundle.manifest
        clip = recorded_clip()[:30]
        P, sk = m.pose_dim, m.skeleton
        arm = [sk.joints.index(n) for n in ("right_elbow", "right_wrist")]
        poses = clip[:, :P].tolist()
        for f in range(10, 20):
            for j in arm:
                poses[f][3 * j:3 * j + 3] = [None] * 3
        body = {"session_id": "clip-9", "poses": poses, "controls": clip[:, P:].tolist(), "seed": 1,
                "sampler": {"name": "ddim", "steps": 3}, "format": "bvh"}
        r = await client.post("/reconstruct", json=body)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        assert r.headers["content-disposition"] == 'attachment; filename="clip-9.bvh"'
    got, _ = bvh_positions(r.text, sk.joints, tmp_path)
    truth = to_world(clip[:, :P], frame_states(clip[:, P:])).reshape(30, -1, 3)
    observed = np.ones((30, sk.num_joints), bool)
    observed[10:20, arm] = False
    assert got.shape == truth.shape and np.isfinite(got).all()
    assert np.linalg.norm(got - truth, axis=-1)[observed].max() <= 0.01  # observed joints within 1 cm


async def test_json_stays_the_default_and_an_unknown_format_is_a_422(http_app):
    async with http_app() as (app, client):
        engine = app.state.engine
        r = await client.post("/generate", json=generate_body(engine, frames=2))
        assert r.status_code == 200 and r.headers["content-type"] == "application/json" and "frames" in r.json()
        r = await client.post("/generate", json=generate_body(engine, frames=2, format="fbx"))
        assert r.status_code == 422 and r.json()["message"] == "format: expected one of ['json', 'bvh'], got 'fbx'"
        rec = json.loads(json.dumps(engine.example_reconstruct_request()))
        r = await client.post("/reconstruct", json={**rec, "format": 7})
        assert r.status_code == 422 and r.json()["message"].startswith("format: expected a string")
        spec = (await client.get("/openapi.json")).json()
        content = spec["paths"]["/generate"]["post"]["responses"]["200"]["content"]
        assert set(content) == {"application/json", "text/plain"}


async def test_grpc_format_bvh_adds_the_same_file_to_the_response(grpc_app, http_app):
    async with http_app() as (app, client):
        body = generate_body(app.state.engine)
        rest_text = (await client.post("/generate", json={**body, "format": "bvh"})).text
    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        plain = await stub.Generate(generate_pb(body))
        assert plain.bvh == "" and len(plain.frames) == 12
        req = generate_pb(body)
        req.format = "bvh"
        with_bvh = await stub.Generate(req)
        assert with_bvh.bvh == rest_text and len(with_bvh.frames) == 12
        req.format = "fbx"
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await stub.Generate(req)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details() == "format: expected one of ['json', 'bvh'], got 'fbx'"
        rec = engine.example_reconstruct_request()
        nan = float("nan")
        request = pb.ReconstructRequest(
            session_id="clip-3", poses=[pb.Pose(values=[nan if v is None else v for v in p]) for p in rec["poses"]],
            controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in rec["controls"]], seed=1, format="bvh")
        request.sampler.name, request.sampler.steps = "ddim", 2
        answer = await stub.Reconstruct(request)
        assert answer.bvh.startswith("HIERARCHY\nROOT root\n")
        assert f"Frames: {len(rec['poses'])}\n" in answer.bvh


async def test_post_bvh_converts_frames_the_client_holds(http_app, tmp_path):
    """A stream's take as the demo page posts it: a recorded clip's poses on its root states come
    back within 1 cm under bvhio's forward kinematics (recorded bones are rigid)."""
    async with http_app() as (app, client):
        m = app.state.engine.bundle.manifest
        clip = recorded_clip()
        P = m.pose_dim
        trajectory = frame_states(clip[:, P:])
        body = {"session_id": "demo-take", "frames": clip[:, :P].tolist(), "trajectory": trajectory.tolist()}
        r = await client.post("/bvh", json=body)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        assert r.headers["content-disposition"] == 'attachment; filename="demo-take.bvh"'
        assert "x-modiff-seed" not in r.headers  # nothing was sampled
        spec = (await client.get("/openapi.json")).json()
        assert set(spec["paths"]["/bvh"]["post"]["responses"]["200"]["content"]) == {"text/plain"}
    got, frame_time = bvh_positions(r.text, m.skeleton.joints, tmp_path)
    truth = to_world(clip[:, :P], trajectory).reshape(len(clip), -1, 3)
    assert frame_time == pytest.approx(1.0 / m.fps) and got.shape == truth.shape
    assert np.linalg.norm(got - truth, axis=-1).max() <= 0.01


@pytest.mark.parametrize("change,message", [
    (lambda b: b["frames"][2].pop(), "frames[2]: expected {P} numbers, got {P1}"),
    (lambda b: b["trajectory"].pop(), "trajectory: expected 4 rows (one per frame), got 3"),
    (lambda b: b["trajectory"][1].append(0.0), "trajectory[1]: expected 3 numbers, got 4"),
    (lambda b: b.update(frames=[], trajectory=[]), "frames: expected 1 to 12000 frames, got 0"),
    (lambda b: b.update(session_id="a b"), "session_id: expected 1-128 characters from [A-Za-z0-9._:-], got 'a b' (3 characters)"),
])
async def test_post_bvh_names_the_bad_field(http_app, change, message):
    async with http_app() as (app, client):
        P = app.state.engine.bundle.manifest.pose_dim
        clip = recorded_clip()[:4]
        body = {"frames": clip[:, :P].tolist(), "trajectory": frame_states(clip[:, P:]).tolist()}
        change(body)
        r = await client.post("/bvh", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["message"] == message.format(P=P, P1=P - 1)
