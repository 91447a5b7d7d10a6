"""Metrics on constructed motion whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from model.eval import metrics as M
from model.runtime.trajectory import frame_states
from model.skeleton import CMU21, HUMANOID3D
from tests.fixtures.poses import random_rest_pose

FPS = 20.0
SK = HUMANOID3D  # 15 joints, heels (11, 5), metres


def rest_pose(skeleton=SK) -> np.ndarray:
    """A fixed pose (J, 3) in metres with non-degenerate bones, heels on the floor."""
    pos = random_rest_pose(skeleton, seed=0, std=0.2)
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


# --- frames: relative bone errors --------------------------------------------------------------


def test_frames_with_a_bone_off_and_the_worst_frame():
    pos = sequence(10)  # (T, J, 3), every bone at its reference length
    reference = M.bone_lengths(pos[0], SK)  # (B,)
    wrist, elbow = SK.joints.index("left_wrist"), SK.joints.index("left_elbow")
    bone = SK.bones().index((elbow, wrist))
    forearm = pos[:, wrist] - pos[:, elbow]
    pos[3, wrist] = pos[3, elbow] + 1.2 * forearm[3]  # 20% long: off
    pos[7, wrist] = pos[7, elbow] + 0.5 * forearm[7]  # 50% short: off, the worst
    pos[8, wrist] = pos[8, elbow] + 1.1 * forearm[8]  # 10% long: not off
    err, which = M.frame_bone_errors(flat(pos)[None], reference[None], SK)
    assert err.shape == (1, 10)
    np.testing.assert_allclose(err[0], [0, 0, 0, 0.2, 0, 0, 0, 0.5, 0.1, 0], atol=1e-9)
    assert which[0, 3] == which[0, 7] == bone
    summary = M.bone_frame_summary(err)
    assert summary["bones_off_15"] == pytest.approx(0.2)  # 2 of 10 frames
    assert summary["bone_worst"] == pytest.approx(0.5)
    assert M.worst_frames(err, 3) == [(0, 7), (0, 3), (0, 8)]


@pytest.mark.parametrize("curve, peaked", [
    (np.arange(1, 41), False),  # still rising at the sweep's end
    (np.r_[np.arange(1, 38), [40, 40, 40]], False),  # first reaches its maximum at 38 of 40
    (np.r_[np.arange(1, 21), np.arange(20, 0, -1)], True),  # rises then merges
    (np.full(40, 7), True),  # flat from the start: planted heels exactly still
    (np.r_[np.arange(1, 31), np.full(10, 30)], True),  # a plateau over the last quarter
    (np.zeros(40), False),  # no footstep at all
])
def test_a_curve_that_has_not_peaked_is_flagged(curve, peaked):
    assert M.curve_peaked(curve) is peaked
    summary = M.footstep_analysis(np.zeros((1, 3, 2)), FPS)  # a real summary carries the flag
    assert summary.to_dict()["peaked"] is True  # heels still: 2 footsteps at every tolerance


# --- foot skating under the field's definitions --------------------------------------------------


def walking_toes(frames: int, root_cm: float, toe_a: tuple[float, float], toe_b: tuple[float, float],
                 lift_cm: float = 0.0) -> np.ndarray:
    """(T, J, 3) world positions: the root moves root_cm per frame along z; toe (heights, cm per
    frame) of each humanoid3d toe as given; the whole motion lifted by lift_cm."""
    pos = sequence(frames)
    t = np.arange(frames)[:, None]
    pos[:, :, 2] += t * root_cm / 100.0
    for toe, (height, per_frame) in zip(SK.toes, (toe_a, toe_b)):
        pos[:, toe, 1] = height / 100.0
        pos[:, toe, 2] = t[:, 0] * per_frame / 100.0
    pos[:, :, 1] += lift_cm / 100.0
    return pos


def test_camdm_skate_is_contact_toe_displacement_over_root_displacement():
    # Toe A on the floor sliding 0.5 cm per frame, toe B 10 cm up moving 5 cm; root 2 cm per frame.
    world = walking_toes(20, 2.0, (0.0, 0.5), (10.0, 5.0))
    assert M.skate_camdm(world, SK) == pytest.approx(0.25)
    # Grounded on the lowest toe: lifting the whole motion by 20 cm changes nothing.
    assert M.skate_camdm(walking_toes(20, 2.0, (0.0, 0.5), (10.0, 5.0), lift_cm=20.0), SK) == pytest.approx(0.25)
    # Both toes well above the lowest toe's 1 cm: B at 0, A at 3 cm -> only B counts.
    assert M.skate_camdm(walking_toes(20, 2.0, (3.0, 0.5), (0.0, 5.0)), SK) == pytest.approx(2.5)


def test_gmd_skating_ratio_needs_low_feet_and_speed_now_and_over_five_frames():
    frames = 30
    world = walking_toes(frames, 1.0, (2.0, 0.0), (20.0, 0.0))  # toe A low and still, toe B high
    toe = SK.toes[0]
    # Toe A slides at 1 m/s (5 cm per frame at 20 fps) over speed samples 5..14: ten samples.
    for t in range(6, frames):
        world[t, toe, 2] = world[t - 1, toe, 2] + (0.05 if 5 <= t - 1 < 15 else 0.0)
    assert M.skate_gmd(world, SK, FPS) == pytest.approx(10 / 29)  # edges: 5-frame mean 60 cm/s > 50
    # The same slide 6 cm up is not on the ground.
    high = world.copy()
    high[:, toe, 1] = 0.06
    assert M.skate_gmd(high, SK, FPS) == 0.0
    # One fast sample alone: its 5-frame mean is 20 cm/s, below 0.5 m/s.
    spike = walking_toes(frames, 1.0, (2.0, 0.0), (20.0, 0.0))
    spike[11:, toe, 2] += 0.05
    assert M.skate_gmd(spike, SK, FPS) == 0.0


def test_dart_skate_weights_displacement_by_height():
    # Toe A on the floor (weight 1) moves 1 cm per frame; toe B at 1.5 cm (weight 2 - 2^0.5) 2 cm.
    world = walking_toes(10, 1.0, (0.0, 1.0), (1.5, 2.0))
    expected = (1.0 + 2.0 * (2.0 - 2.0**0.5)) / 2 * FPS / 100.0  # m/s
    assert M.skate_dart(world, SK, FPS) == pytest.approx(expected)
    assert M.skate_dart(walking_toes(10, 1.0, (3.0, 1.0), (5.0, 2.0)), SK, FPS) == pytest.approx(0.0)  # >= 3 cm


def test_jerk_of_a_cubic_motion():
    c = 0.002  # metres: every joint moves by c t^3 along x (t in frames)
    pos = sequence(12)
    pos[..., 0] += c * np.arange(12)[:, None] ** 3
    assert M.jerk(pos, SK.unit_cm, FPS) == pytest.approx(6 * c * FPS**3)  # third difference of t^3 is 6
    assert np.isnan(M.jerk(pos[:3], SK.unit_cm, FPS))


# --- footstep rate over time -------------------------------------------------------------------


def periodic_speeds(samples: int, period: int = 10, stance: int = 6, offset: int = 3, stop: int | None = None):
    """(1, samples, 2) heel speeds (cm/s): 0 for ``stance`` samples of every period (starting at
    ``offset`` + k * period), 100 otherwise; from ``stop`` on, 100 (the feet slide: no contact)."""
    t = np.arange(samples)
    s = np.where((t - offset) % period < stance, 0.0, 100.0)
    if stop is not None:
        s[stop:] = 100.0
    return np.stack([s, np.roll(s, period // 2)], axis=-1)[None]


def test_footstep_onsets_leave_out_a_run_cut_by_the_start():
    s = periodic_speeds(40, offset=0)  # heel 0 in contact at sample 0: that run began earlier
    onsets = M.footstep_onsets(s, 5.0)
    assert onsets[0, :, 0].nonzero()[0].tolist() == [10, 20, 30]
    assert onsets[0, :, 1].nonzero()[0].tolist() == [5, 15, 25, 35]
    assert M.footstep_rate(onsets, FPS) == pytest.approx(7 / 2.0)  # 7 footsteps in 40 samples = 2 s


def test_stance_rate_ignores_one_frame_dips():
    """A recorded heel that dips below v_tol for single frames inside its stance counts each dip
    as a footstep at v_tol^95, but only the whole stance as one."""
    speeds = np.full((1, 40, 1), 20.0)
    for start in (5, 25):  # two stances of 8 frames at 5 cm/s, each with 3 one-frame dips to 0.5
        speeds[0, start:start + 8, 0] = 5.0
        speeds[0, [start + 1, start + 3, start + 5], 0] = 0.5
    dips = M.footstep_onsets(speeds, 1.0)
    stances = M.footstep_onsets(speeds, M.STANCE_V_TOL_CM_S, M.STANCE_MIN_FRAMES)
    assert dips.sum() == 6 and stances.sum() == 2


def test_windowed_footstep_rate_sees_the_gait_stop():
    steady = M.footstep_onsets(periodic_speeds(400), 5.0)
    starts, rates = M.windowed_footstep_rate(steady, FPS, window_s=4.0, step_s=1.0)
    assert starts.tolist() == [float(s) for s in range(17)]  # 4 s windows in 20 s, every second
    np.testing.assert_allclose(rates, 4.0)  # 2 heels x 1 footstep per 10 frames at 20 fps
    stopped = M.footstep_onsets(periodic_speeds(400, stop=200), 5.0)
    _, rates = M.windowed_footstep_rate(stopped, FPS, 4.0, 1.0)
    assert rates[0, :7].tolist() == [4.0] * 7  # windows ending by 10 s
    assert rates[0, 7] == pytest.approx(3.0)  # 7..11 s: 12 footsteps in 4 s
    assert rates[0, 10:].tolist() == [0.0] * 7  # from 10 s on, nothing
