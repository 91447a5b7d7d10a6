"""Helpers shared by the service tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import asyncio
import copy
import json
import socket
import time
from pathlib import Path

import numpy as np

from modiff.v1 import modiff_pb2 as pb

# A rollout long enough to still be running when a test looks at it: 100 DDPM steps per frame.
SLOW_SAMPLER = {"name": "ddpm", "steps": 100}


def build_settings(bundle_dir, **overrides):
    """Settings for tests: the analytic bundle, one onnxruntime thread, no warm-up, small limits."""
    from service.settings import Settings

    values = dict(bundle=bundle_dir, intra_op_threads=1, inter_op_threads=1, warmup=False, host="127.0.0.1",
                  stream_capacity=1000, stream_prefetch=False,  # no self-benchmark; frames not timing-dependent
                  stream_ladder=False, stream_step_phases=False,  # no overload moves on a slow machine; phase 0
                  http_port=0, grpc_port=0, api_key=None, request_timeout_s=30.0, shutdown_grace_s=2.0)
    values.update(overrides)
    return Settings(**values)


def generate_body(engine, frames: int = 6, session_id: str = "test-1", seed: int | None = 7,
                  sampler: dict | None = None, turn: float = 0.0) -> dict:
    """A valid /generate body for the engine's model: mean pose history, walking (and turning)."""
    body = json.loads(json.dumps(engine.example_generate_request(frames=frames)))  # no shared rows
    body["session_id"] = session_id
    body["controls"] = [[c[0], c[1], c[2] + turn] for c in body["controls"]]
    if seed is None:
        body.pop("seed")
    else:
        body["seed"] = seed
    if sampler is None:
        body.pop("sampler")
    else:
        body["sampler"] = sampler
    return body


def varied(body: dict, k: int) -> dict:
    """A copy of a /generate body with different controls (request number k)."""
    out = copy.deepcopy(body)
    out["controls"] = [[c[0] + 0.001 * k, c[1], c[2] + 0.01 * k] for c in out["controls"]]
    return out


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def control_pb(c) -> pb.Control:
    return pb.Control(dx=c[0], dz=c[1], dr=c[2])


def history_pb(body: dict) -> pb.History:
    h = body["history"]
    return pb.History(poses=[pb.Pose(values=p) for p in h["poses"]], controls=[control_pb(c) for c in h["controls"]])


def generate_pb(body: dict) -> pb.GenerateRequest:
    """The gRPC twin of a /generate body."""
    req = pb.GenerateRequest(session_id=body["session_id"], history=history_pb(body),
                             controls=[control_pb(c) for c in body["controls"]])
    if "seed" in body:
        req.seed = body["seed"]
    if body.get("sampler"):
        req.sampler.name, req.sampler.steps = body["sampler"]["name"], body["sampler"]["steps"]
    return req


def stream_start(body: dict) -> pb.StreamRequest:
    start = pb.StreamStart(session_id=body["session_id"], history=history_pb(body))
    if "seed" in body:
        start.seed = body["seed"]
    if body.get("sampler"):
        start.sampler.name, start.sampler.steps = body["sampler"]["name"], body["sampler"]["steps"]
    return pb.StreamRequest(start=start)


def chunk(controls) -> pb.StreamRequest:
    return pb.StreamRequest(controls=pb.ControlChunk(controls=[control_pb(c) for c in controls]))


def frames_of(messages) -> np.ndarray:
    return np.array([list(m.values) for m in messages], np.float32)


async def wait_until(predicate, timeout: float = 10.0, interval: float = 0.005) -> None:
    """Poll ``predicate()`` until true; AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(interval)


def sample_value(metrics, name: str, labels: dict | None = None) -> float:
    """The sum of the samples called ``name`` whose labels include ``labels``, from the engine's own
    registry (0 when there is none): with one model served, its value whatever the ``model`` label."""
    want = labels or {}
    total = 0.0
    for family in metrics.registry.collect():
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in want.items()):
                total += sample.value
    return total


def bvh_positions(text: str, joints, tmp_path: Path) -> tuple[np.ndarray, float]:
    """(F, J, 3) metres by bvhio's forward kinematics, and the file's frame time."""
    from tests.fixtures.bvh import bvhio_positions

    path = tmp_path / "take.bvh"
    path.write_text(text)
    cm, frame_time = bvhio_positions(path, joints)
    return cm / 100.0, frame_time
