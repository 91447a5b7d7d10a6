"""BVH export (model.runtime.joint_rotations, model.runtime.bvh_writer), read back by an
independent reader (bvhio) and by our own (model.data.bvh, what `modiff prepare` reads)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.prepare import add_arguments, run
from model.data.readers import read_take
from model.runtime.bvh_writer import LEG_ORDER, EULER_ORDER, euler_angles, export_bvh, rotation_orders
from model.runtime.joint_rotations import fit_offsets, solve_rotations
from model.runtime.quaternions import forward_kinematics, qaxis, qmul, qnormalize
from model.runtime.trajectory import frame_states, generation_trajectory, history_trajectory, integrate
from model.skeleton import CMU21, HUMANOID3D, Skeleton
from tests.fixtures.bvh import bvhio_positions

bvhio = pytest.importorskip("bvhio")

REPO = Path(__file__).resolve().parents[3]
PREPARED = {"humanoid3d": REPO / "data/prepared/humanoid3d.npz", "cmu21": REPO / "data/prepared/cmu21.npz"}


def load_clips(name: str) -> tuple[Skeleton, np.ndarray, float]:
    with np.load(PREPARED[name], allow_pickle=False) as z:
        return Skeleton.from_dict(json.loads(str(z["skeleton"]))), z["clips"].astype(np.float64), float(z["fps"])


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def direction_steps(world: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(N - 1,) the largest angle (degrees) any bone's world direction turns by between frames."""
    b = np.asarray(skeleton.bones())
    v = world[:, b[:, 1]] - world[:, b[:, 0]]
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((v[1:] * v[:-1]).sum(-1), -1, 1))).max(axis=1)


def rotation_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The geodesic angle (degrees) between the rotations of unit quaternions a and b (..., 4)."""
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)))


# --------------------------------------------------------------------------- Euler angles


@pytest.mark.parametrize("order", [EULER_ORDER, LEG_ORDER, "XYZ", "YXZ"])
def test_euler_angles_compose_back_to_the_rotation_in_file_order(order):
    rng = np.random.default_rng(3)
    q = qnormalize(rng.normal(size=(200, 4)))
    # gimbal-locked rotations too: the middle angle at +-90 degrees
    lock = qmul(qmul(qaxis(order[0], rng.uniform(-3, 3, 20)), qaxis(order[1], np.full(20, np.pi / 2))),
                qaxis(order[2], rng.uniform(-3, 3, 20)))
    q = np.concatenate([q, lock, -lock])[:, None]  # (T, 1, 4)
    e = euler_angles(q, order)
    back = qmul(qmul(qaxis(order[0], e[..., 0]), qaxis(order[1], e[..., 1])), qaxis(order[2], e[..., 2]))
    assert rotation_degrees(back, q).max() < 1e-5


def test_euler_angles_are_unwrapped_in_time():
    # a root spinning three full turns: the channel keeps growing instead of jumping at +-180
    yaw = np.linspace(0, 6 * np.pi, 300)
    e = np.degrees(euler_angles(qaxis("y", yaw)[:, None], EULER_ORDER))[:, 0]
    assert np.abs(np.diff(e, axis=0)).max() < 4.0
    assert e[-1, 2] - e[0, 2] == pytest.approx(3 * 360, abs=1e-6)


def test_legs_put_the_knee_bend_off_the_gimbal_axis():
    orders = rotation_orders(HUMANOID3D)
    for j in ("left_hip", "left_knee", "right_ankle"):
        assert orders[HUMANOID3D.joints.index(j)] == LEG_ORDER
    assert orders[0] == orders[HUMANOID3D.joints.index("left_elbow")] == EULER_ORDER
    # a knee bent by 120 degrees about x is far from a gimbal lock in the leg order
    e = np.degrees(euler_angles(qaxis("x", np.radians([120.0]))[:, None], LEG_ORDER))[0, 0]
    assert e == pytest.approx([120.0, 0.0, 0.0], abs=1e-6)


# --------------------------------------------------------------------------- the rest pose


@pytest.mark.parametrize("name", ["humanoid3d", "cmu21"])
def test_rest_pose_is_a_t_pose_facing_forward_with_the_measured_bone_lengths(name):
    sk, clips, _ = load_clips(name)
    P = sk.pose_dim
    world = clip_world(clips[0], P, sk)
    off = fit_offsets(sk, world)
    lengths = np.linalg.norm(world[:, [c for _, c in sk.bones()]] - world[:, [p for p, _ in sk.bones()]], axis=-1)
    assert np.linalg.norm(off[[c for _, c in sk.bones()]], axis=-1) == pytest.approx(np.median(lengths, 0), abs=0.01)
    rest = forward_kinematics(list(sk.parents), off, np.tile([1.0, 0, 0, 0], (1, sk.num_joints, 1)), np.zeros((1, 3)))[0]
    (lh, rh), (ls, rs) = sk.hips, sk.shoulders
    assert rest[lh, 0] > 0 > rest[rh, 0] and rest[ls, 0] > 0 > rest[rs, 0]  # the character's left is +x
    heel = sk.heels[0]
    assert rest[heel, 1] < rest[lh, 1] - 0.6  # legs straight down
    assert rest[heel, [0, 2]] == pytest.approx(rest[lh, [0, 2]], abs=1e-9)
    hand = next(j for j, p in enumerate(sk.parents) if p == next(c for c, q in enumerate(sk.parents) if q == ls))
    assert rest[hand, 1] == pytest.approx(rest[ls, 1], abs=1e-9) and rest[hand, 0] > rest[ls, 0] + 0.3  # arms out


def clip_world(clip: np.ndarray, P: int, sk: Skeleton) -> np.ndarray:
    from model.runtime.trajectory import to_world

    return to_world(clip[:, :P], frame_states(clip[:, P:])).astype(np.float64).reshape(len(clip), -1, 3)


# --------------------------------------------------------------------------- recorded clips, read back by bvhio


def test_recorded_humanoid3d_clips_come_back_within_1_cm_through_bvhio(tmp_path):
    sk, clips, fps = load_clips("humanoid3d")
    P = sk.pose_dim
    worst = 0.0
    for i in range(0, len(clips), 8):  # 16 clips of every source and speed
        clip = clips[i]
        ex = export_bvh(sk, fps, clip[:, :P], frame_states(clip[:, P:]))
        got, frame_time = bvhio_positions(write(tmp_path, f"c{i}.bvh", ex.text), sk.joints)
        assert frame_time == pytest.approx(1.0 / fps)
        assert got.shape == ex.world.shape
        worst = max(worst, float(np.abs(got / sk.unit_cm - ex.world).max()))
    assert worst * sk.unit_cm <= 1.0, f"max joint error {worst * sk.unit_cm:.3f} cm"


def test_recorded_cmu21_clips_come_back_within_the_data_rigidity_through_bvhio(tmp_path):
    """cmu21 leaves out CMU's LowerBack, Neck and collar joints, so its pelvis and chest groups are not
    rigid in the data: two joints of the Neck1 group change their distance by more than 4 cm, and then
    no rigid skeleton of these 21 joints can stay within 1 cm of all of them in both frames. What the
    export must do: bvhio agrees with our kinematics, the root is exact, and the error is what the
    flexing allows (mean 0.28 cm, 90 % of joint-frames within 1 cm)."""
    sk, clips, fps = load_clips("cmu21")
    P = sk.pose_dim
    errors, flex = [], 0.0
    group = [11, 12, 13, 17]  # Neck1, Head, LeftArm, RightArm
    for i, clip in enumerate(clips):
        ex = export_bvh(sk, fps, clip[:, :P], frame_states(clip[:, P:]))
        got, _ = bvhio_positions(write(tmp_path, f"c{i}.bvh", ex.text), sk.joints)
        assert np.abs(got / sk.unit_cm - ex.posed).max() < 1e-5  # bvhio's kinematics agree with ours
        errors.append(np.linalg.norm(got / sk.unit_cm - ex.world, axis=-1) * sk.unit_cm)
        assert np.abs(ex.posed[:, 0] - ex.world[:, 0]).max() < 1e-6  # the root (the trajectory) is exact
        d = np.linalg.norm(ex.world[:, group, None] - ex.world[:, None, group], axis=-1) * sk.unit_cm
        flex = max(flex, float((d.max(0) - d.min(0)).max()))
    assert flex > 4.0
    e = np.concatenate(errors)
    assert e.mean() <= 0.5 and np.percentile(e, 90) <= 1.0, (e.mean(), np.percentile(e, 90), e.max())


# --------------------------------------------------------------------------- our own reader (modiff prepare)


@pytest.mark.parametrize("name", ["humanoid3d", "cmu21"])
def test_the_file_round_trips_through_our_reader(tmp_path, name):
    sk, clips, fps = load_clips(name)
    P = sk.pose_dim
    clip = clips[1]
    ex = export_bvh(sk, fps, clip[:, :P], frame_states(clip[:, P:]))
    take = read_take(write(tmp_path, "take.bvh", ex.text), sk, fps, units="auto")
    assert "units cm" in take.notes[0]
    assert take.positions.shape == ex.posed.shape
    assert np.abs(take.positions - ex.posed).max() < 1e-5  # metres: the file's own positions, to 1e-3 cm


def test_modiff_prepare_reads_an_exported_humanoid3d_take(tmp_path):
    import argparse

    sk, clips, fps = load_clips("humanoid3d")
    P = sk.pose_dim
    long = np.concatenate([clips[0], clips[1]])  # 160 frames: enough for one 80-frame clip
    ex = export_bvh(sk, fps, long[:, :P], frame_states(long[:, P:]))
    src = write(tmp_path, "walk.bvh", ex.text)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "walk.npz"
    assert run(parser.parse_args([str(src), "--skeleton", "humanoid3d", "--out", str(out)])) == 0
    with np.load(out, allow_pickle=False) as z:
        prepared = z["clips"]
        assert json.loads(str(z["skeleton"]))["name"] == "humanoid3d"
    pos = prepared[..., :P].reshape(len(prepared), 80, -1, 3)
    b = np.asarray(sk.bones())
    lengths = np.linalg.norm(pos[:, :, b[:, 1]] - pos[:, :, b[:, 0]], axis=-1)
    assert lengths == pytest.approx(np.broadcast_to(np.linalg.norm(ex.offsets[b[:, 1]], axis=-1), lengths.shape), abs=1e-5)


# --------------------------------------------------------------------------- continuity


def test_rotations_of_every_recorded_humanoid3d_clip_are_finite_and_continuous():
    sk, clips, fps = load_clips("humanoid3d")
    P = sk.pose_dim
    worst_q = worst_e = 0.0
    for clip in clips:
        ex = export_bvh(sk, fps, clip[:, :P], frame_states(clip[:, P:]))
        _, q = solve_rotations(sk, ex.offsets, ex.world)
        assert np.isfinite(q).all() and np.isfinite(ex.euler).all()
        worst_q = max(worst_q, float(rotation_degrees(q[1:], q[:-1]).max()))
        worst_e = max(worst_e, float(np.abs(np.diff(ex.euler, axis=0)).max()))
    # the fastest bone of these clips turns by about 40 degrees in a frame; a twist flip would be ~180
    assert worst_q < 45.0 and worst_e < 45.0, (worst_q, worst_e)


def test_cmu21_rotations_turn_no_faster_than_the_data():
    """The cmu21 take is fast (a hand turns by up to 114 degrees per frame), so the bound is relative:
    no joint's rotation may step by more than twice the fastest bone of that frame, plus 10 degrees."""
    sk, clips, fps = load_clips("cmu21")
    P = sk.pose_dim
    for clip in clips:
        ex = export_bvh(sk, fps, clip[:, :P], frame_states(clip[:, P:]))
        _, q = solve_rotations(sk, ex.offsets, ex.world)
        steps = rotation_degrees(q[1:], q[:-1]).max(axis=1)
        assert np.isfinite(ex.euler).all()
        assert (steps <= 2 * direction_steps(ex.world, sk) + 10.0).all()


def synthetic_leg_take(n: int = 120) -> np.ndarray:
    """humanoid3d in its rest pose, the left leg swinging with a knee that straightens and hyperextends
    by a few degrees (the bend plane's measured normal flips sign there), the left arm straight and
    circling forward: the two cases where a naive twist flips by 180 degrees."""
    sk = HUMANOID3D
    off = np.zeros((sk.num_joints, 3))
    o = {"chest": (0, .24, 0), "neck": (0, .22, 0), "left_hip": (.09, -.02, 0), "right_hip": (-.09, -.02, 0),
         "left_knee": (0, -.42, 0), "right_knee": (0, -.42, 0), "left_ankle": (0, -.41, 0), "right_ankle": (0, -.41, 0),
         "left_shoulder": (.18, .2, 0), "right_shoulder": (-.18, .2, 0), "left_elbow": (.27, 0, 0),
         "right_elbow": (-.27, 0, 0), "left_wrist": (.26, 0, 0), "right_wrist": (-.26, 0, 0)}
    for name, v in o.items():
        off[sk.joints.index(name)] = v
    t = np.linspace(0, 2 * np.pi, n)
    q = np.tile([1.0, 0, 0, 0], (n, sk.num_joints, 1))
    q[:, sk.joints.index("left_hip")] = qaxis("x", -0.5 * np.sin(t))
    q[:, sk.joints.index("left_knee")] = qaxis("x", 0.3 * np.sin(2 * t) + 0.05)  # -14 .. +20 degrees
    q[:, sk.joints.index("left_shoulder")] = qmul(qaxis("z", -1.2 * np.ones(n)), qaxis("y", -t))  # a cone
    return forward_kinematics(list(sk.parents), off, q, np.tile([0, 0.9, 0], (n, 1)))


def test_no_twist_flip_through_a_straight_or_hyperextended_knee_and_a_circling_straight_arm():
    world = synthetic_leg_take()
    sk = HUMANOID3D
    off = fit_offsets(sk, world)
    _, q = solve_rotations(sk, off, world)
    steps = rotation_degrees(q[1:], q[:-1])  # (N - 1, J)
    data = direction_steps(world, sk)  # about 3 degrees per frame
    assert data.max() < 6.0
    assert steps.max() < 10.0, {sk.joints[j]: float(steps[:, j].max()) for j in range(sk.num_joints)}
    posed = forward_kinematics(list(sk.parents), off, q, world[:, 0])
    assert np.abs(posed - world).max() < 1e-9


# --------------------------------------------------------------------------- generated motion


def test_generated_clip_error_is_bounded_by_its_own_bone_length_error():
    """Each bone is aimed from its posed parent at the generated child, so along a chain the BVH's joint
    error grows by at most that bone's length error: |e_child| <= |e_parent| + |L_generated - L_rigid|."""
    from model.runtime.bundle import load_bundle
    from model.runtime.synthesis import generate

    bundle = load_bundle(REPO / "modiff/bundles/default")
    m = bundle.manifest
    sk, clips, fps = load_clips("humanoid3d")
    P = sk.pose_dim
    T_h = m.history_frames
    hist = clips[3, :T_h]
    controls = np.tile([0.0, 0.06, 0.05], (40, 1)).astype(np.float32)
    res = generate(bundle, hist[:, :P].astype(np.float32), hist[:, P:].astype(np.float32), controls, seed=5)
    poses = np.concatenate([hist[:, :P], res.frames])
    path = np.concatenate([history_trajectory(hist[:, P:]), res.trajectory])
    observed = np.zeros((len(poses), sk.num_joints), bool)
    observed[:T_h] = True
    ex = export_bvh(sk, m.fps, poses, path, observed)
    err = ex.position_error()
    assert err[:T_h].max() < 1e-4  # the recorded history comes back exactly
    b = np.asarray(sk.bones())
    length_error = np.abs(np.linalg.norm(ex.world[:, b[:, 1]] - ex.world[:, b[:, 0]], axis=-1)
                          - np.linalg.norm(ex.offsets[b[:, 1]], axis=-1))  # (N, B)
    children = [[c for c in range(sk.num_joints) if sk.parents[c] == j] for j in range(sk.num_joints)]
    for k, (p, c) in enumerate(b):
        if len(children[p]) == 1:
            assert (err[:, c] <= err[:, p] + length_error[:, k] + 1e-6).all(), sk.joints[c]
    assert np.linalg.norm(ex.posed[:, b[:, 1]] - ex.posed[:, b[:, 0]], axis=-1) == pytest.approx(
        np.broadcast_to(np.linalg.norm(ex.offsets[b[:, 1]], axis=-1), (len(poses), len(b))), abs=1e-9)


# --------------------------------------------------------------------------- trajectories and input checks


def test_history_trajectory_ends_at_the_origin_and_continues_into_the_generation():
    rng = np.random.default_rng(0)
    controls = np.column_stack([rng.normal(0, 0.01, 12), rng.uniform(0.02, 0.06, 12), rng.normal(0, 0.1, 12)])
    hist = history_trajectory(controls[:10])
    gen = generation_trajectory(controls[9], controls[10:])
    assert hist[-1] == pytest.approx([0, 0, 0], abs=1e-7)
    full = np.concatenate([hist, gen])
    # every step of the joined path is the integration of its frame's control
    for t in range(len(full) - 1):
        step = integrate(controls[t:t + 1], start=tuple(full[t]))[0]
        assert step == pytest.approx(full[t + 1], abs=1e-5)


def test_export_rejects_shapes_that_do_not_fit_the_skeleton_and_non_finite_values():
    poses = np.zeros((4, CMU21.pose_dim))
    with pytest.raises(ValueError, match=r"expected poses \(N, 63\)"):
        export_bvh(CMU21, 20.0, poses[:, :-3], np.zeros((4, 3)))
    with pytest.raises(ValueError, match="trajectory"):
        export_bvh(CMU21, 20.0, poses, np.zeros((3, 3)))
    bad = poses.copy()
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match="finite"):
        export_bvh(CMU21, 20.0, bad, np.zeros((4, 3)))


# --------------------------------------------------------------------------- the CLI


def test_cli_writes_bvh_when_out_ends_in_bvh(tmp_path):
    from modiff.cli import main

    sk, clips, fps = load_clips("humanoid3d")
    P, T_h = sk.pose_dim, 10
    clip = str(PREPARED["humanoid3d"]) + ":2"
    out = tmp_path / "turn.bvh"
    assert main(["generate", "--history", clip, "--controls", "walk:6,turn-left", "--frames", "12",
                 "--sampler", "ddim", "--steps", "2", "--out", str(out)]) == 0
    take = read_take(out, sk, fps)
    assert take.num_frames == T_h + 12
    history = clip_world(clips[2][:T_h], P, sk)  # placed from frame 0; the file ends its history at the origin
    got = take.positions[:T_h]
    # the same motion up to a rigid move on the ground: all pairwise joint distances agree
    d = lambda w: np.linalg.norm(w[:, :, None] - w[:, None], axis=-1)  # noqa: E731
    assert np.abs(d(got) - d(history)).max() < 1e-4
    assert np.abs(got[-1, 0, [0, 2]]).max() < 1e-6  # the last history frame's root is at the origin
    rec = tmp_path / "rec.bvh"
    assert main(["reconstruct", "--input", clip, "--missing", "right-arm@0-20", "--sampler", "ddim", "--steps", "2",
                 "--out", str(rec)]) == 0
    take = read_take(rec, sk, fps)
    assert take.num_frames == 80
    observed = [j for j in range(sk.num_joints) if j not in (6, 7, 8)]  # right shoulder, elbow, wrist
    truth = clip_world(clips[2], P, sk)
    assert np.abs(take.positions[:, observed] - truth[:, observed]).max() < 0.01
