"""Trajectory integration and world placement (CONTRACTS / API conventions)."""

import math

import numpy as np
import pytest

from model.runtime.trajectory import (
    RootTrack,
    controls_from_states,
    frame_states,
    generation_trajectory,
    integrate,
    reverse_controls,
    step_back,
    to_world,
    wrap_angle,
)


def test_straight_walk_goes_along_plus_z():
    st = integrate(np.tile([0.0, 0.1, 0.0], (5, 1)))
    np.testing.assert_allclose(st[:, 1], [0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(st[:, [0, 2]], 0.0)


def test_lateral_step_goes_towards_plus_x_which_is_left():
    st = integrate(np.array([[0.2, 0.0, 0.0]]))
    np.testing.assert_allclose(st[0], [0.2, 0.0, 0.0])


def test_positive_dr_turns_towards_plus_x():
    st = integrate(np.array([[0.0, 0.0, math.pi / 2], [0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(st[-1, :2], [1.0, 0.0], atol=1e-12)  # facing (sin h, cos h) = +x


def test_constant_turn_is_a_circle_of_the_expected_radius():
    v, w, n = 0.05, 0.04, 400
    st = integrate(np.tile([0.0, v, w], (n, 1)))
    pts = np.concatenate([[[0.0, 0.0]], st[:, :2]])
    R = v / (2 * math.sin(w / 2))  # circumradius of the polygon of chords of length v, angle w
    # Centre: equidistant from three points.
    (ax, az), (bx, bz), (cx, cz) = pts[0], pts[50], pts[120]
    d = 2 * (ax * (bz - cz) + bx * (cz - az) + cx * (az - bz))
    ux = ((ax**2 + az**2) * (bz - cz) + (bx**2 + bz**2) * (cz - az) + (cx**2 + cz**2) * (az - bz)) / d
    uz = ((ax**2 + az**2) * (cx - bx) + (bx**2 + bz**2) * (ax - cx) + (cx**2 + cz**2) * (bx - ax)) / d
    np.testing.assert_allclose(np.hypot(pts[:, 0] - ux, pts[:, 1] - uz), R, rtol=1e-9)
    assert ux > 0 and abs(uz) < R  # a left turn circles a centre on the +x side
    assert ux == pytest.approx(R * math.cos(w / 2), rel=1e-9)


def test_generation_trajectory_starts_with_the_last_history_control():
    last = np.array([0.0, 0.1, 0.2])
    ctl = np.array([[0.1, 0.0, 0.0], [0.0, 0.3, 0.0], [9.0, 9.0, 9.0]])
    tr = generation_trajectory(last, ctl)
    assert tr.shape == (3, 3) and tr.dtype == np.float32
    np.testing.assert_allclose(tr[0], [0.0, 0.1, 0.2], atol=1e-7)
    c, s = math.cos(0.2), math.sin(0.2)
    np.testing.assert_allclose(tr[1], [0.1 * c, 0.1 - 0.1 * s, 0.2], atol=1e-7)  # R(h)·(0.1, 0)
    np.testing.assert_allclose(tr[2], [0.1 * c + 0.3 * s, 0.1 - 0.1 * s + 0.3 * c, 0.2], atol=1e-6)  # last unused


def test_controls_from_states_inverts_integrate():
    rng = np.random.default_rng(0)
    ctl = rng.normal(0, [0.02, 0.06, 0.05], size=(50, 3))
    st = np.concatenate([[[0.0, 0.0, 0.0]], integrate(ctl)])
    np.testing.assert_allclose(controls_from_states(st), ctl, atol=1e-12)


def test_to_world_rotates_and_translates():
    pose = np.array([[0.0, 1.0, 1.0, 1.0, 0.5, 0.0]])  # joint 0 ahead, joint 1 to the left
    tr = np.array([[2.0, 3.0, math.pi / 2]])
    w = to_world(pose, tr)
    np.testing.assert_allclose(w[0, :3], [3.0, 1.0, 3.0], atol=1e-6)  # ahead = +x when facing +x
    np.testing.assert_allclose(w[0, 3:], [2.0, 0.5, 2.0], atol=1e-6)  # left of +x-facing = -z


def test_agrees_with_the_data_representation():
    """The data pipeline derives controls from world motion; integrating them must retrace it."""
    from model.data.representation import controls_from_path

    rng = np.random.default_rng(1)
    heading = np.cumsum(rng.normal(0, 0.05, 40))
    heading -= heading[0]
    steps = rng.normal(0, 0.05, (39, 2))
    root = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
    ctl = controls_from_path(root, heading)
    st = integrate(ctl[:-1])  # frames 1..39
    np.testing.assert_allclose(st[:, :2], root[1:], atol=1e-12)
    np.testing.assert_allclose(st[:, 2], heading[1:], atol=1e-12)
    np.testing.assert_allclose(frame_states(ctl), np.concatenate([[[0.0, 0.0, 0.0]], st]), atol=1e-15)


def test_frame_states_start_where_told_and_ignore_the_last_control():
    ctl = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, math.pi / 2], [5.0, 5.0, 5.0]])
    st = frame_states(ctl, (1.0, 2.0, 0.0))
    np.testing.assert_allclose(st, [[1.0, 2.0, 0.0], [1.0, 3.0, 0.0], [1.0, 3.0, math.pi / 2]], atol=1e-12)
    assert frame_states(np.zeros((0, 3))).shape == (0, 3)


def test_step_back_undoes_a_step():
    rng = np.random.default_rng(3)
    c = rng.normal(0, [0.05, 0.1, 0.3], size=(20, 3))
    for u in c:
        there = integrate(u[None], (0.4, -0.2, 0.7))[-1]
        back = integrate(step_back(u)[None], tuple(there))[-1]
        np.testing.assert_allclose(back, [0.4, -0.2, 0.7], atol=1e-12)


def test_reversed_controls_retrace_the_path_backwards():
    rng = np.random.default_rng(2)
    controls = rng.normal(0, [0.02, 0.06, 0.1], size=(30, 3))
    path = frame_states(controls)  # (30, 3)
    rev = reverse_controls(controls)
    assert rev.shape == (30, 3)
    np.testing.assert_array_equal(rev[-1], rev[-2])  # the clip convention: the last repeats
    back = frame_states(rev, tuple(path[-1]))
    np.testing.assert_allclose(back[:, :2], path[::-1, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - path[::-1, 2]), 0.0, atol=1e-12)
    # Reversing twice restores every control but the last (which the clip convention repeats).
    np.testing.assert_allclose(reverse_controls(reverse_controls(controls))[:-1], controls[:-1], atol=1e-12)
    batched = reverse_controls(np.stack([controls, 2 * controls]))  # (..., n, 3) too
    np.testing.assert_allclose(batched[0], rev)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([0.0, 3 * math.pi, -3.5 * math.pi])), [0.0, -math.pi, 0.5 * math.pi])


@pytest.mark.parametrize("chunks", [[1], [4], [3, 1, 7], [60]])
def test_root_track_gives_the_generation_trajectory_bit_for_bit_in_any_chunks(chunks):
    """A job takes its roots a step (or a pushed control) at a time: the same sums as the whole
    trajectory at once, so a stream's roots are a request's; past the controls the last is held."""
    rng = np.random.default_rng(4)
    last, ctl = rng.normal(0, 0.1, 3).astype(np.float32), rng.normal(0, 0.1, (60, 3)).astype(np.float32)
    whole = generation_trajectory(last, ctl)
    track, got, i = RootTrack(last), [], 0
    for c in np.array_split(ctl, 6):  # controls arrive in parts; every root they make known is taken
        track.push(c)
        while track.known:
            got.append(track.take(min(chunks[i % len(chunks)], track.known)))
            i += 1
    got = np.concatenate(got)[:60]  # the 61st root (after the last control) is past the request
    assert got.dtype == np.float32 and got.tobytes() == whole.tobytes()
    held = RootTrack(last)
    held.push(ctl[:2])
    more = held.take(5, hold=True)  # frames 3 and 4 repeat control 1
    np.testing.assert_array_equal(more, generation_trajectory(last, np.concatenate([ctl[:2], ctl[1:2].repeat(3, 0)])))
    with pytest.raises(AssertionError, match="known"):
        RootTrack(last).take(2)
