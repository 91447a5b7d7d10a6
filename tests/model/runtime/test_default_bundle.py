"""The shipped default bundle: it loads, was trained on permissive data only, and walks where it is
steered (through the torch-free runtime, as `modiff generate` and the service run it)."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from model.data.dataset import load_prepared
from model.runtime.bundle import load_bundle
from model.runtime.cli import named_controls
from model.runtime.synthesis import generate
from model.runtime.trajectory import to_world

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = Path(str(resources.files("modiff").joinpath("bundles")))
BUNDLE = SHIPPED / "default"
DATA = ROOT / "data" / "prepared" / "humanoid3d.npz"


@pytest.fixture(scope="module", params=["default", "default-int8"])
def bundle(request):
    """Both shipped bundles must meet every property here (the int8 variant is a serving option)."""
    return load_bundle(SHIPPED / request.param)


def test_manifest_describes_a_permissive_humanoid3d_model(bundle):
    m = json.loads((BUNDLE / "manifest.json").read_text())
    assert m["skeleton"]["name"] == "humanoid3d"
    sources = " ".join(m["training"]["data"] if isinstance(m["training"]["data"], list) else [str(m["training"]["data"])])
    assert "sie_" not in sources and "noncommercial" not in sources
    assert (BUNDLE / "MODEL_CARD.md").is_file()
    assert bundle.manifest.history_frames == 10


def _facing(world: np.ndarray, skel) -> np.ndarray:
    """World yaw of the body per frame from the hips-and-shoulders across vector (CONTRACTS)."""
    (lh, rh), (ls, rs) = skel.hips, skel.shoulders
    across = (world[:, lh] - world[:, rh]) + (world[:, ls] - world[:, rs])  # (F, 3)
    fwd = np.cross(across, np.array([0.0, 1.0, 0.0]))
    return np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))


def _steer(bundle, name: str, frames: int, seed: int):
    data = load_prepared(DATA)
    clip = data.clips[0]
    P = bundle.manifest.pose_dim
    T_h = bundle.manifest.history_frames
    controls = named_controls(name, frames, bundle.manifest, start=clip[T_h - 1, P:])
    res = generate(bundle, clip[:T_h, :P], clip[:T_h, P:], controls, seed=seed)
    return res, to_world(res.frames, res.trajectory)


@pytest.mark.parametrize("name,sign", [("turn-left", 1.0), ("turn-right", -1.0)])
def test_generated_body_turns_the_way_it_is_steered(bundle, name, sign):
    frames = 60  # 3 s: at the calibrated 39 degrees/s the command turns by about 1.8 rad after its ramp
    res, world = _steer(bundle, name, frames, seed=3)
    skel = bundle.manifest.skeleton
    assert np.isfinite(res.frames).all()
    facing = _facing(world.reshape(frames, skel.num_joints, 3), skel)
    turned = facing[-5:].mean() - facing[:5].mean()
    commanded = res.trajectory[-1, 2] - res.trajectory[0, 2]
    assert sign * commanded > 1.5  # the command itself turns the right way
    # the generated body follows it: it turns the same way, by at least half of the command
    assert sign * turned > 0.5 * abs(commanded)


def test_generated_walk_moves_forward_on_the_floor_with_rigid_bones(bundle):
    # Foot contact quality (skating) of this short CPU run is measured, not asserted: see the
    # model card. What must hold: the body advances, the feet stay on the floor, bones stay rigid.
    frames = 60
    res, world = _steer(bundle, "walk", frames, seed=5)
    skel = bundle.manifest.skeleton
    w = world.reshape(frames, skel.num_joints, 3)
    heading = res.trajectory[0, 2]
    forward = np.array([np.sin(heading), np.cos(heading)])
    advance = (w[-1, 0, [0, 2]] - w[0, 0, [0, 2]]) @ forward
    assert advance > 1.0  # metres in 3 s of walking
    heels_y = w[:, list(skel.heels), 1]  # (F, 2)
    assert heels_y.min() < 0.05 and heels_y.max() < 0.6  # on the floor, never flying off
    local = res.frames.reshape(frames, skel.num_joints, 3)
    clip = load_prepared(DATA).clips[0, :, : bundle.manifest.pose_dim].reshape(-1, skel.num_joints, 3)
    bones = np.array(skel.bones())
    gen_len = np.linalg.norm(local[:, bones[:, 1]] - local[:, bones[:, 0]], axis=-1)  # (F, B)
    ref_len = np.linalg.norm(clip[:, bones[:, 1]] - clip[:, bones[:, 0]], axis=-1).mean(0)  # (B,)
    rmse_cm = np.sqrt(((gen_len - ref_len) ** 2).mean()) * skel.unit_cm
    assert rmse_cm < 6.0


@pytest.fixture(scope="module")
def test_split_rollouts(bundle):
    """The evaluation's 36 rollouts (12 held-back clips x 3 seeds) at the bundle's default setting:
    (recorded clips (12, T, P + 3), generated frames (36, F, P), controls of the generated frames (36, F, 3))."""
    from model.eval.protocol import row_seeds, test_indices
    from model.runtime.synthesis import generate_many

    data = load_prepared(DATA)
    idx = test_indices(data.segment)
    assert len(idx) >= 12
    idx = idx[:12]
    m = bundle.manifest
    P, T_h = m.pose_dim, m.history_frames
    clips = data.clips[idx]  # (12, T, P + 3)
    seeds = row_seeds(idx, 3)  # (3, 12), the evaluation's seeds
    hist = [c[:T_h, :P] for c in clips] * 3
    hctl = [c[:T_h, P:] for c in clips] * 3
    ctl = [c[T_h:, P:] for c in clips] * 3
    out = generate_many(bundle, hist, hctl, ctl, seeds=[int(s) for s in seeds.reshape(-1)])
    return clips, np.stack([r.frames for r in out]), np.stack(ctl)


def test_no_generated_frame_stretches_a_bone_on_the_test_split(bundle, test_split_rollouts):
    """The frame-level bar, at the default sampler: over 12 held-back clips x 3 seeds, no
    generated frame has a bone more than 15% off its recorded length (worst frames, not means).

    The eps-model under deterministic DDIM fails this on particular noise draws at any step
    count (40% of frames off, worst 2.8x; docs/EVALUATION.md, "Why DDIM broke bones")."""
    from model.eval.metrics import frame_bone_errors, reference_bone_lengths

    clips, gen, _ = test_split_rollouts
    m = bundle.manifest
    P = m.pose_dim
    skel = m.skeleton
    ref = np.tile(reference_bone_lengths(clips[:, :, :P], skel), (3, 1))  # (36, B) cm
    err, bone = frame_bone_errors(gen, ref, skel)  # (36, F): each frame's worst relative bone error
    row, frame = np.unravel_index(np.argmax(err), err.shape)
    assert err.max() <= 0.15, (f"{(err > 0.15).mean():.1%} of frames have a bone > 15% off; worst "
                               f"{err.max():.2f} at row {row} frame {frame} bone {bone[row, frame]}")


def test_served_feet_skate_no_more_than_the_recording_on_the_test_split(bundle, test_split_rollouts):
    """Skating at the served setting (the manifest's foot lock included): mean heel speed while the
    heel is on the floor (below 2.5 cm) at most the recorded clips' (6.7 cm/s), where the target
    allows 2x; the network alone measures 11-12 cm/s (docs/eval/default), the lock brings it to about 2-3."""
    from model.eval.metrics import foot_skate, world_positions

    clips, gen, ctl = test_split_rollouts
    m = bundle.manifest
    T_h, P = m.history_frames, m.pose_dim
    recorded = foot_skate(world_positions(clips[:, T_h:, :P], clips[:, T_h:, P:]), m.skeleton, m.fps)
    generated = foot_skate(world_positions(gen, ctl), m.skeleton, m.fps)
    assert generated <= recorded, f"skating {generated:.1f} cm/s against {recorded:.1f} recorded"


def test_served_footsteps_match_the_recording_on_the_test_split(bundle, test_split_rollouts):
    """The footstep targets at the served setting, each seed's 12 clips measured as `modiff eval`
    measures them: v_tol^95 at most twice the recording's, and f_est within 15% of it. A lock that
    holds planted heels frozen fails both (v_tol^95 8-12, f_est -32%): a frozen heel makes each
    stance one footstep at any tolerance, where recorded heels roll at 1-4 cm/s."""
    from model.eval.metrics import reference_bone_lengths
    from model.eval.protocol import Protocol, measure_motion

    clips, gen, _ = test_split_rollouts
    m = bundle.manifest
    T_h, P = m.history_frames, m.pose_dim
    reference = reference_bone_lengths(clips[:, :, :P], m.skeleton)

    def footsteps(poses):  # the generated (or recorded) frames after each clip's recorded history
        full = np.concatenate([clips[:, :T_h, :P], poses], axis=1)
        return measure_motion(full, clips[:, :, P:], T_h, reference, m.skeleton, m.fps, Protocol())[1]

    recorded = footsteps(clips[:, T_h:, :P])
    assert (recorded.f_est, recorded.v_tol95) == (152, 3.0)  # the evaluation's recorded row
    for seed in range(3):
        rows = slice(12 * seed, 12 * (seed + 1))
        served = footsteps(gen[rows])
        assert served.v_tol95 <= 2 * recorded.v_tol95, f"seed {seed}: v_tol^95 {served.v_tol95:g} cm/s"
        assert abs(served.f_est / recorded.f_est - 1) <= 0.15, f"seed {seed}: f_est {served.f_est} against 152"
