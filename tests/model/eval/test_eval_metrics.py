"""Metrics on constructed motion whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from model.eval import metrics as M
from model.runtime.trajectory import frame_states
from model.skeleton import CMU21, HUMANOID3D

FPS = 20.0
SK = HUMANOID3D  # 15 joints, heels (11, 5), metres


def rest_pose(skeleton=SK) -> np.ndarray:
    """A fixed pose (J, 3) in metres with non-degenerate bones, heels on the floor."""
    rng = np.random.default_rng(0)
    pos = np.zeros((skeleton.num_joints, 3))
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            pos[j] = pos[p] + rng.normal(0.0, 0.2, 3)
    pos[:, 1] += 1.0
    for h in skeleton.heels:
        pos[h, 1] = 0.0
    return pos


def sequence(frames: int, skeleton=SK) -> np.ndarray:
    """(T, J, 3) copies of the rest pose."""
    return np.repeat(rest_pose(skeleton)[None], frames, axis=0)


def flat(pos: np.ndarray) -> np.ndarray:
    return pos.reshape(pos.shape[:-2] + (-1,))


# --- world placement ---------------------------------------------------------------------------


def test_world_placement_follows_the_contract():
    # Turn left by 90 degrees at frame 1, then walk forward: forward is now +X in the world.
    controls = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, np.pi / 2], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    tr = frame_states(controls)
    np.testing.assert_allclose(tr[:, :2], [[0, 0], [0, 1], [0, 1], [1, 1]], atol=1e-12)
    np.testing.assert_allclose(tr[:, 2], [0, 0, np.pi / 2, np.pi / 2])
    # Local +x (the character's left) maps to world (cos h, -sin h): at frame 3, (0, -1) + root.
    world = M.world_positions(np.array([[1.0, 0.5, 0.0]] * 4), controls)
    np.testing.assert_allclose(world[3, 0], [1.0, 0.5, 0.0], atol=1e-6)
    batched = M.world_positions(np.zeros((2, 3, 4, 3)), np.zeros((2, 3, 4, 3)))
    assert batched.shape == (2, 3, 4, 1, 3)


def test_world_speed_of_a_static_pose_is_the_root_speed():
    t = 30
    poses = flat(sequence(t))
    controls = np.tile([0.0, 0.02, 0.03], (t, 1))  # 2 cm per frame while turning
    speeds = M.heel_speeds(M.world_positions(poses, controls), SK, FPS)
    # A heel off the root's axis moves on a circle: speed = |R(h)(dx, dz) + rotation of offset|,
    # constant over time; for a heel at the root's ground point it is exactly 40 cm/s.
    assert np.ptp(speeds, axis=0).max() < 1e-3  # cm/s
    centred = sequence(t)
    centred[:, SK.heels, 0] = 0.0
    centred[:, SK.heels, 2] = 0.0
    speeds = M.heel_speeds(M.world_positions(flat(centred), controls), SK, FPS)
    np.testing.assert_allclose(speeds, 40.0, rtol=1e-5)


# --- footsteps ---------------------------------------------------------------------------------


def stepping_heel(k: int, stop: int = 5, move: int = 4, speed_cm_s: float = 50.0) -> np.ndarray:
    """Speeds (T', 1) of a heel that moves, stops k times for ``stop`` samples each, and moves."""
    pattern = [speed_cm_s] * move
    for _ in range(k):
        pattern += [0.0] * stop + [speed_cm_s] * move
    return np.array(pattern)[:, None]


@pytest.mark.parametrize("k", [0, 1, 3, 7])
def test_a_heel_that_stops_k_times_gives_k_footsteps(k):
    speeds = stepping_heel(k)[None]  # (1, T', 1)
    summary = M.footstep_analysis(speeds, FPS, v_tols=np.arange(1.0, 41.0))
    if k == 0:
        assert summary.f_est == 0 and np.isnan(summary.v_tol95)
        return
    assert summary.f_est == k
    assert summary.v_tol95 == 1.0
    assert summary.mu == pytest.approx(5 / FPS)
    assert summary.sigma == pytest.approx(0.0)


def test_footsteps_through_world_placement():
    # Poses move a heel in the local frame while the root stands: three stops, each holding the
    # heel at one place for 7 frames (the last moving frame and 6 still ones).
    speed = 0.025  # metres per frame = 50 cm/s
    z, zs = 0.0, []
    for segment in ["m"] * 3 + ["s"] * 6 + ["m"] * 3 + ["s"] * 6 + ["m"] * 3 + ["s"] * 6 + ["m"] * 3:
        z += speed if segment == "m" else 0.0
        zs.append(z)
    pos = sequence(len(zs))
    pos[:, SK.heels[0], 2] = zs
    pos[:, SK.heels[1], 2] = np.arange(len(zs)) * speed  # the other heel never stops
    world = M.world_positions(flat(pos)[None], np.zeros((1, len(zs), 3)))
    speeds = M.heel_speeds(world, SK, FPS)
    summary = M.footstep_analysis(speeds, FPS)
    assert summary.f_est == 3
    assert summary.per_clip.tolist() == [3]
    assert summary.mu == pytest.approx(6 / FPS)  # 7 equal positions = 6 zero-speed samples


def test_footsteps_are_summed_over_clips_and_heels():
    pad = np.full((9, 1), 50.0)  # clip 2 moves for one more stop's worth of samples
    speeds = np.stack([np.concatenate([stepping_heel(2), stepping_heel(2)], axis=1),
                       np.concatenate([np.vstack([stepping_heel(1), pad])] * 2, axis=1)])
    summary = M.footstep_analysis(speeds, FPS)
    assert summary.f_est == 6
    assert summary.per_clip.tolist() == [4, 2]


def test_min_frames_drops_short_contacts_and_edges_count_without_duration():
    # contact at the start (edge), a 1-sample blip, a 3-sample stop, contact at the end (edge).
    s = np.array([0, 0, 50, 50, 0, 50, 50, 0, 0, 0, 50, 50, 0, 0], float)[None, :, None]
    one = M.footstep_sweep(s, FPS, v_tols=[10.0], min_frames=1)
    assert one.counts.tolist() == [[4]]
    np.testing.assert_allclose(sorted(one.durations[0]), [1 / FPS, 3 / FPS])
    two = M.footstep_sweep(s, FPS, v_tols=[10.0], min_frames=2)
    assert two.counts.tolist() == [[3]]
    np.testing.assert_allclose(two.durations[0], [3 / FPS])
    with pytest.raises(ValueError):
        M.footstep_sweep(s, FPS, v_tols=[10.0], min_frames=0)


def test_contact_is_strictly_below_the_tolerance():
    s = np.array([50, 5, 5, 50], float)[None, :, None]
    assert M.footstep_sweep(s, FPS, v_tols=[5.0, 5.5]).counts.tolist() == [[0], [1]]


def test_v_tol95_on_a_constructed_sweep():
    v = np.arange(1.0, 11.0)
    totals = np.array([0, 10, 50, 90, 94, 96, 100, 98, 80, 60])
    assert M.v_tol_at_fraction(v, totals) == 6.0  # first total >= 95 (95% of the max, 100)
    assert M.v_tol_at_fraction(v, totals, 0.9) == 4.0  # 90 >= 90 counts: "reaches"
    assert np.isnan(M.v_tol_at_fraction(v, np.zeros(10)))


def test_footstep_count_rises_then_merges_over_the_sweep():
    # Slow phases at 3 cm/s separated by 20 cm/s: caught from v_tol 4, merged into one from 21.
    s = np.array([30, 3, 3, 20, 3, 3, 20, 3, 3, 30], float)[None, :, None]
    sweep = M.footstep_sweep(s, FPS, v_tols=[2.0, 4.0, 21.0, 40.0])
    assert sweep.totals.tolist() == [0, 3, 1, 1]


# --- bone lengths ------------------------------------------------------------------------------


@pytest.mark.parametrize("skeleton", [SK, CMU21])
def test_constant_skeleton_has_zero_bone_error(skeleton):
    pos = sequence(12, skeleton)[None]
    ref = M.reference_bone_lengths(flat(pos), skeleton)
    # Rigid motion of the whole skeleton keeps every length.
    moved = pos + np.linspace(0, 1, 12)[None, :, None, None]
    rmse, per_bone = M.bone_length_errors(flat(moved), ref, skeleton)
    assert rmse == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(per_bone, 0.0, atol=1e-9)


def test_a_bone_stretched_by_d_gives_rmse_d():
    recorded = sequence(10)[None]
    ref = M.reference_bone_lengths(flat(recorded), SK)
    generated = recorded.copy()
    # Stretch the forearm (elbow -> wrist) by 3 cm along its own direction.
    elbow, wrist = 13, 14
    direction = generated[0, :, wrist] - generated[0, :, elbow]
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    generated[0, :, wrist] += 0.03 * direction
    rmse, per_bone = M.bone_length_errors(flat(generated), ref, SK)
    b = [child for _, child in SK.bones()].index(wrist)
    assert per_bone[b] == pytest.approx(3.0)
    assert np.delete(per_bone, b) == pytest.approx(0.0, abs=1e-9)
    n_bones = len(SK.bones())
    assert rmse == pytest.approx(3.0 / np.sqrt(n_bones))
    only = np.zeros(n_bones, bool)
    only[b] = True
    assert M.bone_length_errors(flat(generated), ref, SK, bones=only)[0] == pytest.approx(3.0)


# --- reconstruction ----------------------------------------------------------------------------


def test_masked_rmse_counts_only_the_filled_values():
    target = np.zeros((2, 5, 6))
    pred = target.copy()
    mask = np.zeros_like(target, bool)
    mask[:, :, 3:] = True
    pred[mask] = 0.02  # 2 cm on every filled value
    pred[~mask] = 5.0  # ignored
    assert M.masked_rmse(pred, target, mask, 100.0) == pytest.approx(2.0)
    assert np.isnan(M.masked_rmse(pred, target, np.zeros_like(mask), 100.0))


def test_right_arm_joints_and_their_bones():
    assert M.right_arm_joints(HUMANOID3D) == [6, 7, 8]
    assert M.right_arm_joints(CMU21) == [17, 18, 19, 20]
    mask = M.bones_touching(HUMANOID3D, [6, 7, 8])
    assert [c for (_, c), m in zip(HUMANOID3D.bones(), mask) if m] == [6, 7, 8]


# --- skating and diversity ---------------------------------------------------------------------


def test_a_sliding_planted_foot_skates_at_its_speed():
    t = 20
    pos = sequence(t)
    pos[:, SK.heels[0], 2] += np.arange(t) * 0.01  # planted heel slides 1 cm/frame = 20 cm/s
    pos[:, SK.heels[1], 1] = 0.3  # the other heel is in the air and moves fast
    pos[:, SK.heels[1], 0] += np.arange(t) * 0.1
    world = M.world_positions(flat(pos)[None], np.zeros((1, t, 3)))
    assert M.foot_skate(world, SK, FPS) == pytest.approx(20.0)
    still = M.world_positions(flat(sequence(t))[None], np.zeros((1, t, 3)))
    assert M.foot_skate(still, SK, FPS) == pytest.approx(0.0)


def test_diversity():
    base = flat(sequence(8))[None]  # (1, T, P)
    same = np.stack([base, base, base])
    assert M.diversity(same, 100.0) == pytest.approx(0.0)
    shifted = base.copy().reshape(1, 8, -1, 3)
    shifted[..., 0] += 0.05  # every joint 5 cm away
    two = np.stack([base, flat(shifted)])
    assert M.diversity(two, 100.0) == pytest.approx(5.0)
    assert np.isnan(M.diversity(base[None], 100.0))


def test_mean_std_ignores_missing():
    assert M.mean_std([1.0, 3.0, float("nan"), None]) == (2.0, 1.0)
    assert all(np.isnan(M.mean_std([])))
