"""Slicing, mirroring, time reversal, splits and normalization, checked on real takes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.clips import augment, clip_starts, mirror_clips, reverse_clips, slice_clips, split, split_segments
from model.runtime.normalization import Normalization
from model.data.representation import to_representation
from model.runtime.trajectory import frame_states, wrap_angle
from model.skeleton import CMU21, HUMANOID3D

MOCAP = Path(__file__).resolve().parents[3] / "data" / "mocap"
TAKES = {
    "turn_left0": (MOCAP / "pybullet_walker" / "turn_left0.txt", HUMANOID3D),
    "long_walk2": (MOCAP / "deepmimic" / "humanoid3d_long_walk2.txt", HUMANOID3D),
    "131_01": (MOCAP / "cmu_bvh" / "131_01.bvh", CMU21),
}


def integrate_controls(controls, origin, heading0):
    """Root path (T, 2) and headings (T,) of a clip's frames from its controls."""
    states = frame_states(controls, (origin[0], origin[1], heading0))
    return states[:, :2], states[:, 2]


def as_clip(rep) -> np.ndarray:
    """The whole take as one clip (T, P + 3)."""
    return np.concatenate([rep.poses, rep.controls], axis=1)


# --- slicing ---------------------------------------------------------------------------------


@pytest.mark.parametrize("frames, expected", [(79, 0), (80, 1), (119, 1), (120, 2), (656, 15), (1322, 32)])
def test_clip_counts(frames, expected):
    assert len(clip_starts(frames, 80, 40)) == expected


def test_slicing_overlap_and_last_frame_control(take):
    t, skeleton, rep = take
    clips, starts = slice_clips(rep.poses, rep.controls)
    P = skeleton.pose_dim
    assert clips.shape == (len(starts), 80, P + 3) and clips.dtype == np.float32
    assert len(starts) == (t.num_frames - 80) // 40 + 1
    np.testing.assert_array_equal(starts, 40 * np.arange(len(starts)))
    for k in range(1, len(clips)):  # 50 % overlap: the second half of a clip starts the next
        np.testing.assert_array_equal(clips[k - 1, 40:, :P], clips[k, :40, :P])
    for clip, s in zip(clips, starts):
        np.testing.assert_allclose(clip[:, :P], rep.poses[s : s + 80], atol=1e-6)
        np.testing.assert_allclose(clip[:-1, P:], rep.controls[s : s + 79], atol=1e-6)
        np.testing.assert_array_equal(clip[-1, P:], clip[-2, P:])  # no successor inside the clip
        # each clip's controls integrate to its piece of the take's root path
        root, _ = integrate_controls(clip[:, P:], rep.root_xz[s], rep.heading[s])
        np.testing.assert_allclose(root, rep.root_xz[s : s + 80], atol=1e-4)  # float32 clip values


# --- mirroring -------------------------------------------------------------------------------


def test_mirror_twice_is_identity(take):
    t, skeleton, rep = take
    clip = as_clip(rep)
    once = mirror_clips(clip, skeleton)
    assert not np.allclose(once, clip)
    np.testing.assert_array_equal(mirror_clips(once, skeleton), clip)


def test_mirror_integrates_to_the_mirrored_path(take):
    t, skeleton, rep = take
    P = skeleton.pose_dim
    mirrored = mirror_clips(as_clip(rep), skeleton)
    root, heading = integrate_controls(mirrored[:, P:], (-rep.root_xz[0, 0], rep.root_xz[0, 1]), -rep.heading[0])
    np.testing.assert_allclose(root[:, 0], -rep.root_xz[:, 0], atol=1e-9)  # X -> -X
    np.testing.assert_allclose(root[:, 1], rep.root_xz[:, 1], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(heading + rep.heading), 0.0, atol=1e-9)


def test_mirror_equals_converting_the_mirrored_capture(take):
    t, skeleton, rep = take
    world = t.positions[:, skeleton.mirror_permutation()] * np.array([-1.0, 1.0, 1.0])  # (T, J, 3)
    direct = as_clip(to_representation(world, skeleton, t.fps))
    np.testing.assert_allclose(mirror_clips(as_clip(rep), skeleton), direct, atol=1e-9)


# --- time reversal ---------------------------------------------------------------------------


def test_reversed_controls_integrate_to_the_reversed_path(take):
    t, skeleton, rep = take
    P = skeleton.pose_dim
    reversed_ = reverse_clips(as_clip(rep), P)
    np.testing.assert_array_equal(reversed_[:, :P], rep.poses[::-1])
    root, heading = integrate_controls(reversed_[:, P:], rep.root_xz[-1], rep.heading[-1])
    np.testing.assert_allclose(root, rep.root_xz[::-1], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(heading - rep.heading[::-1]), 0.0, atol=1e-9)
    # and it is not the naive "reverse the rows and negate": that drifts off the path
    naive = -as_clip(rep)[::-1, P:]
    drift, _ = integrate_controls(naive, rep.root_xz[-1], rep.heading[-1])
    assert np.abs(drift - rep.root_xz[::-1]).max() > 1e-3


def test_reverse_equals_converting_the_reversed_capture(take):
    t, skeleton, rep = take
    direct = as_clip(to_representation(t.positions[::-1], skeleton, t.fps))
    np.testing.assert_allclose(reverse_clips(as_clip(rep), skeleton.pose_dim), direct, atol=1e-9)


def test_reverse_twice_is_identity_and_commutes_with_mirror(take):
    t, skeleton, rep = take
    clips, _ = slice_clips(rep.poses, rep.controls)
    clips = clips.astype(np.float64)
    P = skeleton.pose_dim
    np.testing.assert_allclose(reverse_clips(reverse_clips(clips, P), P), clips, atol=1e-12)
    np.testing.assert_allclose(
        reverse_clips(mirror_clips(clips, skeleton), P), mirror_clips(reverse_clips(clips, P), skeleton), atol=1e-12
    )


def test_augment_layout(take):
    t, skeleton, rep = take
    clips, _ = slice_clips(rep.poses, rep.controls)
    P = skeleton.pose_dim
    out = augment(clips, skeleton)
    n = len(clips)
    assert out.shape == (4 * n,) + clips.shape[1:]
    np.testing.assert_array_equal(out[:n], clips)
    np.testing.assert_array_equal(out[n : 2 * n], mirror_clips(clips, skeleton))
    np.testing.assert_array_equal(out[2 * n : 3 * n], reverse_clips(clips, P))
    np.testing.assert_array_equal(out[3 * n :], reverse_clips(mirror_clips(clips, skeleton), P))
    assert augment(clips, skeleton, mirror=False, reverse=False).shape == clips.shape
    assert len(augment(clips, skeleton, reverse=False)) == 2 * n
    # mirroring balances the data: mean lateral velocity and turn rate cancel
    np.testing.assert_allclose(out[: 2 * n, :, [P, P + 2]].mean(axis=(0, 1)), 0.0, atol=1e-6)


# --- splits ----------------------------------------------------------------------------------


SEGMENTS = np.repeat(np.arange(13), [5, 15, 11, 5, 5, 32, 32, 5, 5, 5, 5, 5, 5])  # humanoid3d.npz


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_split_is_by_segment_disjoint_and_deterministic(seed):
    train, val, test = split(SEGMENTS, (0.8, 0.1, 0.1), seed)
    assert len(train) + len(val) + len(test) == len(SEGMENTS)
    assert np.array_equal(np.sort(np.concatenate([train, val, test])), np.arange(len(SEGMENTS)))
    parts = [set(SEGMENTS[p]) for p in (train, val, test)]
    assert not (parts[0] & parts[1]) and not (parts[0] & parts[2]) and not (parts[1] & parts[2])
    assert all(parts)  # every part gets at least one segment
    assert len(test) <= 0.1 * len(SEGMENTS) + 5 and len(val) <= 0.1 * len(SEGMENTS) + 5
    again = split(SEGMENTS, (0.8, 0.1, 0.1), seed)
    assert all(np.array_equal(a, b) for a, b in zip((train, val, test), again))


def test_split_seeds_differ_and_degenerate_cases():
    tests = {tuple(split(SEGMENTS, (0.8, 0.1, 0.1), s)[2]) for s in range(6)}
    assert len(tests) > 1
    train, val, test = split(np.zeros(3, int), (0.8, 0.1, 0.1), 0)  # one segment: all training
    assert len(train) == 3 and len(val) == len(test) == 0
    with pytest.raises(ValueError):
        split(SEGMENTS, (0.5, 0.1, 0.1))


def test_split_segments_holds_back_the_same_segments_as_split():
    train, held = split_segments(SEGMENTS, 0.15, 0)
    _, val, _ = split(SEGMENTS, (0.85, 0.15, 0.0), 0)
    _, _, test = split(SEGMENTS, (0.85, 0.0, 0.15), 0)
    np.testing.assert_array_equal(held, val)
    np.testing.assert_array_equal(held, test)
    assert not set(SEGMENTS[train]) & set(SEGMENTS[held])


# --- normalization ---------------------------------------------------------------------------


def test_normalization_round_trip_and_statistics(take):
    t, skeleton, rep = take
    clips, _ = slice_clips(rep.poses, rep.controls)
    data = augment(clips, skeleton)
    P = skeleton.pose_dim
    norm = Normalization.fit(data, P)
    assert norm.pose_mean.shape == (P,) and norm.control_std.shape == (3,)
    assert all(getattr(norm, k).dtype == np.float32 for k in ("pose_mean", "pose_std", "control_mean", "control_std"))
    z = norm.normalize_clips(data)
    flat = z.reshape(-1, P + 3)
    varying = np.concatenate([norm.pose_std, norm.control_std]) > 1e-3
    np.testing.assert_allclose(flat.mean(0)[varying], 0.0, atol=1e-3)
    np.testing.assert_allclose(flat.std(0)[varying], 1.0, atol=1e-3)
    np.testing.assert_allclose(norm.denormalize_clips(z), data, atol=1e-4)
    np.testing.assert_allclose(norm.denormalize_pose(norm.normalize_pose(data[..., :P])), data[..., :P], atol=1e-4)
    back = Normalization.from_dict(json.loads(json.dumps(norm.to_dict())))
    for k in ("pose_mean", "pose_std", "control_mean", "control_std"):
        np.testing.assert_array_equal(getattr(back, k), getattr(norm, k))


def test_normalization_floors_std():
    clips = np.zeros((2, 10, 9), np.float32)
    clips[..., 0] = 5.0  # constant pose dimension
    norm = Normalization.fit(clips, 6)
    assert np.all(norm.pose_std == np.float32(1e-3)) and np.all(norm.control_std == np.float32(1e-3))
    assert np.isfinite(norm.normalize_clips(clips)).all()
    assert norm.pose_mean[0] == 5.0


def test_runtime_trajectory_integrates_our_controls_to_the_same_path(take):
    trajectory = pytest.importorskip("model.runtime.trajectory")
    t, skeleton, rep = take
    P = skeleton.pose_dim
    start = (rep.root_xz[0, 0], rep.root_xz[0, 1], rep.heading[0])
    states = trajectory.integrate(as_clip(rep)[:-1, P:], start)  # (T-1, 3): after each control
    np.testing.assert_allclose(states[:, :2], rep.root_xz[1:], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(states[:, 2] - rep.heading[1:]), 0.0, atol=1e-9)
