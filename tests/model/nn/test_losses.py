"""The training objective's geometric terms, checked against the runtime's world placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.data.dataset import load_prepared
from model.nn.losses import Geometry, geometric_terms
from model.runtime.trajectory import integrate, rotate, to_world

ROOT = Path(__file__).resolve().parents[3]
DATA = ROOT / "data" / "prepared" / "humanoid3d.npz"


def _identity_geometry(J: int, feet=(0,)) -> Geometry:
    return Geometry(np.zeros(3 * J), np.ones(3 * J) / 100.0, [(0, 1)], feet, 100.0)  # normalized = metres * 100 = cm


def test_world_steps_match_the_runtime_placement():
    rng = np.random.default_rng(0)
    T, J = 6, 3
    local = rng.normal(size=(T + 1, J, 3))  # frames 0..T, metres
    ctl = np.c_[rng.normal(0, 0.05, T), rng.normal(0.05, 0.02, T), rng.normal(0, 0.1, T)]  # controls of frames 0..T-1
    traj = np.concatenate([np.zeros((1, 3)), integrate(ctl)])  # (T+1, 3): frame 0 at the origin
    world = to_world(local.reshape(T + 1, -1), traj).reshape(T + 1, J, 3).astype(np.float64)
    dX, dZ = world[1:, :, 0] - world[:-1, :, 0], world[1:, :, 2] - world[:-1, :, 2]
    want_a, want_b = rotate(-traj[:-1, 2:3], dX, dZ)  # into frame t's heading
    geo = _identity_geometry(J)
    cm = torch.tensor(local * 100.0, dtype=torch.float32)
    got = geo.world_steps(cm[None, 1:], cm[None, :1], torch.tensor(ctl, dtype=torch.float32)[None])[0]
    np.testing.assert_allclose(got[..., 0].numpy(), want_a * 100, atol=1e-3)
    np.testing.assert_allclose(got[..., 1].numpy(), want_b * 100, atol=1e-3)


def test_foot_term_is_small_on_recorded_walking_and_large_when_feet_slide():
    d = load_prepared(DATA)
    sk = d.skeleton
    P = sk.pose_dim
    mean, std = d.clips[..., :P].reshape(-1, P).mean(0), d.clips[..., :P].reshape(-1, P).std(0) + 1e-3
    cmean, cstd = d.clips[..., P:].reshape(-1, 3).mean(0), d.clips[..., P:].reshape(-1, 3).std(0) + 1e-3
    geo = Geometry(mean, std, sk.bones(), tuple(sk.heels) + tuple(sk.toes), sk.unit_cm, cmean, cstd)
    clip = torch.tensor(d.clips[:8, :21], dtype=torch.float32)  # 8 recorded windows of 1 + 20 frames
    poses = (clip[..., :P] - torch.tensor(mean, dtype=torch.float32)) / torch.tensor(std, dtype=torch.float32)
    ctl = (clip[..., P:] - torch.tensor(cmean, dtype=torch.float32)) / torch.tensor(cstd, dtype=torch.float32)
    last, fut, steps = poses[:, 0], poses[:, 1:], ctl[:, :20]
    rec = geometric_terms(geo, fut, fut, last, steps)
    assert rec["bone"] < 1e-6 and rec["velocity"] < 1e-6
    frozen = last[:, None].expand_as(fut)  # a pose that never moves in the local frame: the feet ride the root
    slid = geometric_terms(geo, frozen, fut, last, steps)
    assert rec["foot"] < 1.0  # planted recorded feet move under 1 cm per frame in the world (0.5 cm^2 measured)
    assert slid["foot"] > 10 * rec["foot"]
