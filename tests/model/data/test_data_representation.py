"""The MoGlow representation on real takes: floor, facing, controls that integrate to the root path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.representation import controls_from_path, facing_heading, gaussian_filter1d, to_representation
from model.runtime.trajectory import frame_states, rotate, to_world, wrap_angle
from model.skeleton import CMU21, HUMANOID3D

MOCAP = Path(__file__).resolve().parents[3] / "data" / "mocap"
TAKES = {
    "long_walk1": (MOCAP / "deepmimic" / "humanoid3d_long_walk1.txt", HUMANOID3D),
    "turn_right0": (MOCAP / "pybullet_walker" / "turn_right0.txt", HUMANOID3D),
    "131_01": (MOCAP / "cmu_bvh" / "131_01.bvh", CMU21),
}


def test_feet_touch_the_floor(take):
    t, skeleton, rep = take
    local = rep.poses.reshape(len(rep.poses), -1, 3)  # (T, J, 3)
    feet = list(skeleton.heels) + list(skeleton.toes)
    lowest = local[:, feet, 1].min(axis=1)  # (T,)
    assert abs(lowest.min()) < 1e-9  # y = 0 is the lowest heel/toe of the take
    assert lowest.max() < 0.07  # walking: some foot is (near) the ground in every frame
    assert (local[:, :, 1] > -1e-9).all()  # nothing below the floor
    assert local[:, 0, 1].mean() > 0.6  # the hips are well above it


def test_pose_is_root_relative_and_faces_plus_z(take):
    t, skeleton, rep = take
    local = rep.poses.reshape(len(rep.poses), -1, 3)
    np.testing.assert_allclose(local[:, 0, [0, 2]], 0.0, atol=1e-9)  # root on the vertical axis
    lh, rh = skeleton.hips
    ls, rs = skeleton.shoulders
    across = local[:, lh] - local[:, rh] + local[:, ls] - local[:, rs]  # (T, 3): left is +x
    assert (across[:, 0] > 0).mean() > 0.99
    # smoothed facing: the across vector rarely points more than ~30 degrees off +x
    angle = np.degrees(np.arctan2(np.abs(across[:, 2]), across[:, 0]))
    assert np.median(angle) < 15


def test_controls_integrate_to_the_root_path(take):
    t, skeleton, rep = take
    states = frame_states(rep.controls, (*rep.root_xz[0], rep.heading[0]))
    root, heading = states[:, :2], states[:, 2]
    np.testing.assert_allclose(root, t.positions[:, 0, [0, 2]], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(heading - rep.heading), 0.0, atol=1e-9)
    np.testing.assert_array_equal(rep.controls[-1], rep.controls[-2])  # the last frame repeats


def test_poses_and_controls_rebuild_the_world_positions(take):
    t, skeleton, rep = take
    states = frame_states(rep.controls, (*rep.root_xz[0], rep.heading[0]))
    world = to_world(rep.poses, states, dtype=np.float64).reshape(t.positions.shape)
    expected = t.positions - np.array([0.0, rep.floor, 0.0])
    np.testing.assert_allclose(world, expected, atol=1e-9)


def test_control_magnitudes_are_locomotion(take):
    t, skeleton, rep = take
    speed = np.hypot(rep.controls[:, 0], rep.controls[:, 1]) * t.fps  # m/s
    assert speed.max() < 4.0
    assert np.abs(rep.controls[:, 2]).max() * t.fps < np.radians(360)  # < one turn per second
    assert rep.controls[:, 1].mean() > abs(rep.controls[:, 0].mean())  # mostly forward, not sideways


def test_rotate_conventions():
    # facing direction of heading h is (sin h, cos h); local lateral +x is the character's left
    h = 0.3
    np.testing.assert_allclose(rotate(h, 0.0, 1.0), (np.sin(h), np.cos(h)))
    lx, lz = rotate(h, 1.0, 0.0)
    fwd = np.array([np.sin(h), 0.0, np.cos(h)])
    left = np.cross([0.0, 1.0, 0.0], fwd)
    np.testing.assert_allclose((lx, lz), (left[0], left[2]), atol=1e-12)
    # R(-h) undoes R(h)
    np.testing.assert_allclose(rotate(-h, *rotate(h, 0.2, -0.7)), (0.2, -0.7), atol=1e-12)


def synthetic_walker(heading: np.ndarray, speed: float = 0.05) -> np.ndarray:
    """(T, 15, 3) humanoid3d-like stick figure moving forward along its heading."""
    n = len(heading)
    fwd = np.stack([np.sin(heading), np.zeros(n), np.cos(heading)], 1)  # (T, 3)
    left = np.cross([0.0, 1.0, 0.0], fwd)  # (T, 3)
    root = np.concatenate([np.zeros((1, 3)), np.cumsum(fwd[:-1] * speed, axis=0)]) + [0.0, 0.9, 0.0]  # step along h_t
    p = np.repeat(root[:, None], 15, axis=1)
    up = np.array([0.0, 1.0, 0.0])
    for j, (side, height) in {3: (-1, 0), 9: (1, 0), 6: (-2, 0.4), 12: (2, 0.4), 5: (-1, -0.8), 11: (1, -0.8)}.items():
        p[:, j] = root + 0.1 * side * left + height * up
    return p


def test_turning_left_gives_positive_dr_and_straight_path_gives_zero_dr():
    turning = np.linspace(0.0, 1.0, 60)  # heading increases: towards +x, i.e. left
    rep = to_representation(synthetic_walker(turning), HUMANOID3D, 20.0, sigma_s=0.0)
    assert (rep.controls[:, 2] > 0).all()
    np.testing.assert_allclose(rep.controls[:-1, 2], np.diff(turning), atol=1e-9)
    np.testing.assert_allclose(rep.controls[:-1, 0], 0.0, atol=1e-9)  # moving straight ahead
    np.testing.assert_allclose(rep.controls[:-1, 1], 0.05, atol=1e-9)
    straight = to_representation(synthetic_walker(np.full(30, 2.0)), HUMANOID3D, 20.0)
    np.testing.assert_allclose(straight.controls[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(straight.heading, 2.0, atol=1e-12)


def test_controls_wrap_heading_across_pi():
    heading = wrap_angle(np.linspace(3.0, 3.4, 20))  # crosses +pi -> -pi
    path = np.cumsum(np.stack([np.sin(heading), np.cos(heading)], 1) * 0.05, axis=0)
    c = controls_from_path(path, heading)
    np.testing.assert_allclose(c[:-1, 2], 0.4 / 19, atol=1e-12)
    root = frame_states(c, (*path[0], heading[0]))[:, :2]
    np.testing.assert_allclose(root, path, atol=1e-12)


def test_gaussian_filter_matches_scipy_and_keeps_constants():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((50, 2))
    np.testing.assert_allclose(gaussian_filter1d(np.ones((40, 2)) * 3.0, 6.7), 3.0, atol=1e-12)
    smoothed = gaussian_filter1d(x, 2.5)
    assert smoothed.std() < x.std() * 0.5
    ndimage = pytest.importorskip("scipy.ndimage")
    np.testing.assert_allclose(smoothed, ndimage.gaussian_filter1d(x, 2.5, axis=0, mode="nearest"), atol=1e-12)


def test_facing_smoothing_removes_stride_sway():
    t = np.arange(200) / 20.0
    sway = 0.3 * np.sin(2 * np.pi * 1.0 * t)  # hips swinging +-17 degrees at the stride rate
    p = synthetic_walker(sway)
    raw = facing_heading(p, HUMANOID3D, 20.0, sigma_s=0.0)
    smooth = facing_heading(p, HUMANOID3D, 20.0)
    np.testing.assert_allclose(raw, sway, atol=1e-9)
    assert np.abs(smooth[20:-20]).max() < 0.15 * np.abs(sway).max()  # exp(-2 (pi sigma f)^2) = 0.11 at 1 Hz
