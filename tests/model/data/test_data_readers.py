"""Readers on the real clips: BVH mapping and units, DeepMimic FK and loop tiling, MoGlow npz, prepare."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from model.data import bvh as bvh_mod
from model.data.bvh import BvhError, map_joints, parse_bvh, read_bvh
from model.data.clips import slice_clips
from model.data.dataset import load_prepared
from model.data.deepmimic import (
    HUMANOID3D_CHARACTER,
    frames_to_rotations,
    load_character,
    load_frames,
    read_deepmimic,
)
from model.data.bvh import UNITS
from model.data.dataset import PreparedData, save_prepared
from model.data.moglow import MoGlowError, controls_from_moglow, controls_to_moglow, read_moglow
from model.data.prepare import add_arguments, find_sources, run
from model.data.representation import to_representation
from model.runtime.trajectory import frame_states
from model.data.rotations import forward_kinematics
from model.skeleton import CMU21, HUMANOID3D

MOCAP = Path(__file__).resolve().parents[3] / "data" / "mocap"
BVH_131 = MOCAP / "cmu_bvh" / "131_01.bvh"
BVH_08 = MOCAP / "cmu_bvh" / "08_01_trimmed.bvh"
WALK = MOCAP / "deepmimic" / "humanoid3d_long_walk1.txt"
TURN_LEFT = MOCAP / "pybullet_walker" / "turn_left0.txt"
TURN_RIGHT = MOCAP / "pybullet_walker" / "turn_right0.txt"


def bone_lengths(positions: np.ndarray, skeleton) -> np.ndarray:
    """(T, bones) distance between each joint and its parent."""
    return np.stack([np.linalg.norm(positions[:, j] - positions[:, p], axis=-1) for p, j in skeleton.bones()], axis=1)


# --- BVH -------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [BVH_131, BVH_08])
def test_bvh_maps_every_cmu21_joint_to_a_distinct_source_joint(path):
    b = parse_bvh(path)
    index = map_joints(b, CMU21)
    assert len(index) == CMU21.num_joints and len(set(index)) == CMU21.num_joints
    names = [b.names[i] for i in index]
    # left joints map to left-side source joints (x > 0 at rest for CMU-style skeletons)
    rest = forward_kinematics(b.parents, b.offsets, np.tile([1.0, 0, 0, 0], (1, len(b.names), 1)), np.zeros((1, 3)))[0]
    for left, right in CMU21.pairs:
        assert rest[index[left], 0] > rest[index[right], 0], (names[left], names[right])


def test_bvh_toe_falls_back_to_end_site_when_absent():
    names = [parse_bvh(BVH_08).names[i] for i in map_joints(parse_bvh(BVH_08))]
    assert names[CMU21.joints.index("LeftToeBase")] == "lFoot/End Site"
    assert names[CMU21.joints.index("RightToeBase")] == "rFoot/End Site"
    names = [parse_bvh(BVH_131).names[i] for i in map_joints(parse_bvh(BVH_131))]
    assert names[CMU21.joints.index("LeftToeBase")] == "LeftToe"


@pytest.mark.parametrize("path, unit", [(BVH_131, "cmu"), (BVH_08, "cm")])
def test_bvh_units_detected_from_leg_length(path, unit):
    take = read_bvh(path)
    assert any(n.startswith(f"units {unit} ") for n in take.notes)
    legs = bone_lengths(take.positions, CMU21)[0]
    leg = legs[CMU21.joints.index("LeftLeg") - 1] + legs[CMU21.joints.index("LeftFoot") - 1]
    assert 0.6 < leg < 1.1  # an adult's thigh + shin, in metres
    height = take.positions[:, :, 1].max() - take.positions[:, :, 1].min()
    assert 1.3 < height < 2.0


def test_bvh_explicit_units_scale_positions():
    auto = read_bvh(BVH_131)
    cm = read_bvh(BVH_131, units="cm")
    np.testing.assert_allclose(cm.positions * (0.056444 / 0.01), auto.positions, atol=1e-9)
    with pytest.raises(BvhError, match="unknown units"):
        read_bvh(BVH_131, units="furlong")


@pytest.mark.parametrize("path", [BVH_131, BVH_08])
def test_bvh_resampling_keeps_rigid_bones_exact_and_hits_source_frames(path):
    b = parse_bvh(path)
    index = map_joints(b)
    root, quats = bvh_mod.local_rotations(b)
    scale = bvh_mod.detect_scale(b, index)[1]
    src = forward_kinematics(b.parents, b.offsets * scale, quats, root * scale)[:, index]  # (F, 21, 3) at 120 fps
    take = read_bvh(path)  # 20 fps
    step = round(1.0 / (b.frame_time * 20.0))  # 6: every 6th source frame is an output frame
    np.testing.assert_allclose(take.positions, src[::step][: take.num_frames], atol=1e-6)
    src_len, out_len = bone_lengths(src, CMU21), bone_lengths(take.positions, CMU21)
    rigid = src_len.std(axis=0) < 1e-9  # bones that are one offset in the source hierarchy
    assert rigid.sum() >= 12  # legs, forearms, hands at least: the check is not vacuous
    np.testing.assert_allclose(out_len[:, rigid], np.broadcast_to(src_len[0, rigid], out_len[:, rigid].shape), atol=1e-9)


def write_bvh_without(tmp_path: Path, drop: str) -> Path:
    """A copy of 08_01 whose joint `drop` is renamed beyond recognition."""
    text = BVH_08.read_text().replace(f"JOINT {drop}\n", "JOINT mystery\n").replace(f"JOINT {drop}\r\n", "JOINT mystery\r\n")
    assert "JOINT mystery" in text
    out = tmp_path / "broken.bvh"
    out.write_text(text)
    return out


def test_bvh_unmappable_joint_error_names_file_and_joint(tmp_path):
    path = write_bvh_without(tmp_path, "lShin")
    with pytest.raises(BvhError) as e:
        read_bvh(path)
    assert "broken.bvh" in str(e.value) and "'LeftLeg'" in str(e.value)


def test_bvh_missing_toe_without_end_site_is_an_error(tmp_path):
    # remove the End Site below lFoot: the toe then has neither a joint nor an End Site
    text = BVH_08.read_text()
    start = text.index("JOINT lFoot")
    end_site = text.index("End Site", start)
    close = text.index("}", end_site)
    path = tmp_path / "notoe.bvh"
    path.write_text(text[:end_site] + text[close + 1 :])
    with pytest.raises(BvhError, match=r"notoe\.bvh.*'LeftToeBase'.*End Site"):
        read_bvh(path)


def test_bvh_malformed_file_error(tmp_path):
    path = tmp_path / "junk.bvh"
    hierarchy = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n}\n"
    path.write_text(hierarchy + "MOTION\nFrames: 2\nFrame Time: 0.1\n1 2 3\n")  # 3 numbers for 2 frames
    with pytest.raises(BvhError, match="junk.bvh"):
        parse_bvh(path)
    with pytest.raises(BvhError, match="nothere.bvh"):
        parse_bvh(tmp_path / "nothere.bvh")


# --- DeepMimic -------------------------------------------------------------------------------


def test_builtin_character_matches_the_character_file():
    c = load_character(MOCAP / "skeletons" / "deepmimic_humanoid3d.txt")
    assert c.names == HUMANOID3D_CHARACTER.names == HUMANOID3D.joints
    assert c.parents == HUMANOID3D_CHARACTER.parents == HUMANOID3D.parents
    assert c.types == HUMANOID3D_CHARACTER.types
    np.testing.assert_array_equal(c.offsets, HUMANOID3D_CHARACTER.offsets)


@pytest.mark.parametrize("path", [WALK, TURN_RIGHT])
def test_deepmimic_bone_lengths_equal_character_offsets(path):
    take = read_deepmimic(path)
    lengths = bone_lengths(take.positions, HUMANOID3D)  # (T, 14)
    expected = np.array([np.linalg.norm(HUMANOID3D_CHARACTER.offsets[j]) for _, j in HUMANOID3D.bones()])
    np.testing.assert_allclose(lengths, np.broadcast_to(expected, lengths.shape), atol=1e-9)


def test_deepmimic_resampling_hits_source_frames():
    frames, _ = load_frames(WALK)  # 120 fps (durations written 0.008333)
    times, root, quats = frames_to_rotations(frames, HUMANOID3D_CHARACTER)
    src = forward_kinematics(list(HUMANOID3D_CHARACTER.parents), HUMANOID3D_CHARACTER.offsets, quats, root)
    take = read_deepmimic(WALK)
    np.testing.assert_allclose(times[6], 0.05, atol=1e-12)  # durations snapped to 1/120 s
    np.testing.assert_allclose(take.positions, src[::6][: take.num_frames], atol=1e-9)


def test_deepmimic_revolute_knee_bends_about_local_z():
    # a bent knee moves the ankle forward/back (character x), never sideways (character z)
    frames, _ = load_frames(WALK)
    times, root, quats = frames_to_rotations(frames[:1], HUMANOID3D_CHARACTER)
    quats[:] = [1.0, 0, 0, 0]
    knee = HUMANOID3D.joints.index("right_knee")
    quats[0, knee] = [np.cos(0.5), 0, 0, np.sin(0.5)]  # 1 rad about z
    p = forward_kinematics(list(HUMANOID3D_CHARACTER.parents), HUMANOID3D_CHARACTER.offsets, quats, np.zeros((1, 3)))[0]
    ankle = p[knee + 1] - p[knee]
    assert abs(ankle[2]) < 1e-12 and abs(ankle[0]) > 0.3


def joint_speed(positions: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(positions, axis=0), axis=-1).max(axis=1)  # (T-1,) fastest joint


@pytest.mark.parametrize("path", [TURN_LEFT, TURN_RIGHT, MOCAP / "deepmimic" / "humanoid3d_walk.txt"])
def test_looped_cycle_tiles_into_a_smooth_longer_take(path):
    single = read_deepmimic(path, loop_seconds=0)
    tiled = read_deepmimic(path, loop_seconds=12.0)
    assert single.seconds < 2 and tiled.seconds >= 12.0
    # the first cycle's path is unchanged (up to the spread seam correction of the pose)
    np.testing.assert_allclose(tiled.positions[: single.num_frames - 1, 0, [0, 2]], single.positions[:-1, 0, [0, 2]], atol=1e-9)
    # no jump at the seams: joints never move faster than within a single cycle (plus a margin)
    assert joint_speed(tiled.positions).max() < 1.25 * joint_speed(single.positions).max()
    # the heading change per cycle is kept: the tiled turn is `cycles` times one cycle's turn
    rep_single = to_representation(single.positions, HUMANOID3D, 20.0, sigma_s=0.0)
    rep_tiled = to_representation(tiled.positions, HUMANOID3D, 20.0)
    per_cycle = rep_single.controls[:-1, 2].sum()
    total = rep_tiled.controls[:-1, 2].sum()
    cycles = int(next(n for n in tiled.notes if "tiled" in n).split()[-1][:-1])
    assert abs(total - per_cycle * cycles) < 0.35 * abs(per_cycle) * cycles + 0.2


def test_turn_files_turn_the_right_way():
    left = to_representation(read_deepmimic(TURN_LEFT).positions, HUMANOID3D, 20.0)
    right = to_representation(read_deepmimic(TURN_RIGHT).positions, HUMANOID3D, 20.0)
    assert left.controls[:, 2].sum() > 1.0  # dr > 0 turns left
    assert right.controls[:, 2].sum() < -1.0
    assert left.controls[:, 1].mean() > 0.02 and right.controls[:, 1].mean() > 0.02  # walking forward


def test_deepmimic_bad_file_error(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text(json.dumps({"Loop": "none", "Frames": [[0.1] * 10, [0.1] * 10]}))
    with pytest.raises(ValueError, match=r"bad\.txt.*44 numbers"):
        read_deepmimic(bad)


# --- MoGlow npz ------------------------------------------------------------------------------


def moglow_layout(rep, scale: float = UNITS["cmu"]) -> np.ndarray:
    """(T, 66) in the published MoGlow layout, written from the published playback
    (StyleGestures visualization/plot_animation.py): rot = Ry(-dr_t) rot; pos += rot (dx_t, 0, dz_t).

    So dr_t = h_t - h_{t+1} and (dx_t, dz_t) is the step t -> t+1 in frame t+1's heading, in CMU units.
    """
    h, root = rep.heading, rep.root_xz
    step = root[1:] - root[:-1]  # (T-1, 2) world steps, metres
    c, s = np.cos(h[1:]), np.sin(h[1:])
    dx, dz = step[:, 0] * c - step[:, 1] * s, step[:, 0] * s + step[:, 1] * c  # R(h_{t+1})^-1 step
    vel = np.stack([dx / scale, dz / scale, h[:-1] - h[1:]], -1)
    vel = np.concatenate([vel, vel[-1:]])  # the last frame repeats, as ours does
    return np.concatenate([rep.poses / scale, vel], -1)


def moglow_playback(clip: np.ndarray) -> np.ndarray:
    """World root (X, Z) per frame of a MoGlow-layout clip (T, 66), the published playback's way."""
    heading, pos, out = 0.0, np.zeros(2), []
    for dx, dz, dr in clip[:, -3:]:
        out.append(pos.copy())
        heading -= dr  # rot = R.from_rotvec([0, -dr, 0]) * rot
        c, s = np.cos(heading), np.sin(heading)
        pos = pos + [dx * c + dz * s, -dx * s + dz * c]  # rot.apply([dx, 0, dz]) with the updated heading
    return np.asarray(out)


def test_moglow_npz_in_the_published_layout_reads_as_metres_and_frame_t_controls(tmp_path):
    take = read_bvh(BVH_131)
    rep = to_representation(take.positions, CMU21, 20.0)
    assert np.abs(rep.controls[:, 2]).max() > 0.02  # the take turns, so the heading convention matters
    layout = moglow_layout(rep)  # (T, 66), CMU units
    clips, starts = slice_clips(layout[:, :63], layout[:, 63:], 120, 60)  # MoGlow-like 6 s clips, (N, 120, 66)
    path = tmp_path / "moglow.npz"
    np.savez(path, clips=clips)
    out, index, start = read_moglow(path, CMU21, length=120, hop=60)  # units detected from the leg: cmu
    assert out.shape == clips.shape
    np.testing.assert_array_equal(index, np.arange(len(clips)))
    ours, _ = slice_clips(rep.poses, rep.controls, 120, 60)
    np.testing.assert_allclose(out[..., :63], ours[..., :63], atol=1e-5)  # metres
    np.testing.assert_allclose(out[..., 63:], ours[..., 63:], atol=1e-6)  # [dx, dz, dr] of CONTRACTS
    # integrating the converted controls (CONTRACTS) retraces the published playback's path
    for k in range(len(clips)):
        root = frame_states(out[k, :, 63:])[:, :2]
        np.testing.assert_allclose(root, moglow_playback(clips[k]) * UNITS["cmu"], atol=1e-5)
    # bone lengths in cm come out as the BVH's
    bones = [(p, j) for j, p in enumerate(CMU21.parents) if p >= 0]
    def lengths(poses):
        p = poses.reshape(-1, 21, 3)
        return np.array([np.linalg.norm(p[:, j] - p[:, q], axis=-1).mean() for q, j in bones])
    np.testing.assert_allclose(lengths(out[..., :63]) * CMU21.unit_cm, lengths(ours[..., :63]) * 100.0, rtol=1e-5)
    assert 35 < lengths(out[..., :63])[1] * CMU21.unit_cm < 50  # a thigh in cm
    # an explicit unit wins over detection; a wrong one is visible in the leg length
    inch, _, _ = read_moglow(path, CMU21, length=120, hop=60, units="inch")
    np.testing.assert_allclose(inch[..., :63], clips[..., :63] * 0.0254, rtol=1e-5)
    # longer clips are cut again into 80-frame windows taken every 40 frames
    out80, index80, start80 = read_moglow(path, CMU21)
    assert out80.shape == (2 * len(clips), 80, 66)
    np.testing.assert_allclose(out80[1], out[0, 40:120], atol=1e-6)
    assert start80.tolist() == [0, 40] * len(clips)


def test_moglow_control_conversion_inverts():
    c = np.random.default_rng(0).normal(size=(50, 3)) * [0.05, 0.1, 0.2]
    np.testing.assert_allclose(controls_from_moglow(controls_to_moglow(c)), c, atol=1e-12)


def test_a_prepared_file_keeps_its_convention_and_takes_the_unit_from_its_skeleton(tmp_path):
    take = read_bvh(BVH_131)
    rep = to_representation(take.positions, CMU21, 20.0)
    ours, _ = slice_clips(rep.poses, rep.controls, 80, 40)
    path = tmp_path / "prepared.npz"
    save_prepared(path, PreparedData(ours, CMU21, 20.0, np.array(["a"] * len(ours)), np.zeros(len(ours), int),
                                     np.arange(len(ours)) * 40))
    out, _, _ = read_moglow(path, CMU21)
    np.testing.assert_allclose(out, ours, atol=1e-6)
    cm = dataclasses.replace(CMU21, unit_cm=1.0)  # a skeleton in cm: positions and (dx, dz) scaled, dr not
    scaled = ours.copy()
    scaled[..., :65] *= 100.0
    save_prepared(path, PreparedData(scaled, cm, 20.0, np.array(["a"] * len(ours)), np.zeros(len(ours), int),
                                     np.arange(len(ours)) * 40))
    out_cm, _, _ = read_moglow(path, CMU21)
    np.testing.assert_allclose(out_cm, ours, atol=1e-5)


def test_moglow_npz_wrong_width_is_an_error(tmp_path):
    path = tmp_path / "wide.npz"
    np.savez(path, clips=np.zeros((2, 80, 70), np.float32))
    with pytest.raises(MoGlowError, match=r"wide\.npz.*\(N, F, 66\)"):
        read_moglow(path, CMU21)
    np.savez(tmp_path / "nokey.npz", motion=np.zeros(3))
    with pytest.raises(MoGlowError, match="no 'clips'"):
        read_moglow(tmp_path / "nokey.npz")


# --- modiff prepare --------------------------------------------------------------------------


def prepare_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_prepare_writes_the_contract_file(tmp_path):
    out = tmp_path / "h.npz"
    walk = MOCAP / "deepmimic" / "humanoid3d_walk.txt"
    assert run(prepare_args(str(TURN_LEFT), str(walk), "--skeleton", "humanoid3d", "--out", str(out), "--licence", "MIT")) == 0
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == {"clips", "skeleton", "fps", "source", "segment", "start", "licence"}
        assert str(z["licence"]) == "MIT"
        assert z["clips"].dtype == np.float32 and z["clips"].shape[1:] == (80, 48)
        assert json.loads(str(z["skeleton"]))["name"] == "humanoid3d" and float(z["fps"]) == 20.0
        assert set(z["source"].tolist()) == {"turn_left0.txt", "humanoid3d_walk.txt"}
        assert all("/" not in s for s in z["source"].tolist())
        assert sorted(set(z["segment"].tolist())) == [0, 1]
        for seg in (0, 1):
            assert z["start"][z["segment"] == seg].tolist() == [0, 40, 80, 120, 160]
    assert len(load_prepared(out).clips) == 10


def test_prepare_mixes_bvh_and_moglow_and_numbers_segments(tmp_path):
    moglow = tmp_path / "m.npz"
    layout = moglow_layout(to_representation(read_bvh(BVH_131).positions, CMU21, 20.0))
    np.savez(moglow, clips=slice_clips(layout[:, :63], layout[:, 63:], 80, 40)[0][:3].astype(np.float32))
    out = tmp_path / "c.npz"
    assert run(prepare_args(str(BVH_131), str(moglow), "--skeleton", "cmu21", "--out", str(out))) == 0
    data = load_prepared(out)
    assert data.licence == ""
    with np.load(out, allow_pickle=False) as z:
        assert "licence" not in z.files  # only written when given
    assert len(data.clips) == 3 + 3
    assert data.segment.tolist() == [0, 0, 0, 1, 2, 3]


def test_prepare_errors(tmp_path, caplog):
    out = tmp_path / "x.npz"
    assert run(prepare_args(str(BVH_131), "--skeleton", "humanoid3d", "--out", str(out))) == 2
    assert "131_01.bvh" in caplog.text and "cmu21" in caplog.text
    broken = write_bvh_without(tmp_path, "lShin")
    assert run(prepare_args(str(broken), "--skeleton", "cmu21", "--out", str(out))) == 2
    assert "broken.bvh" in caplog.text and "'LeftLeg'" in caplog.text
    assert run(prepare_args(str(tmp_path / "missing.bvh"), "--skeleton", "cmu21", "--out", str(out))) == 2
    assert run(prepare_args(str(MOCAP / "PROVENANCE.md"), "--skeleton", "cmu21", "--out", str(out))) == 2
    assert "unsupported file type" in caplog.text
    assert not out.exists()


def test_find_sources_skips_non_motion_files_in_directories():
    found = find_sources([MOCAP / "deepmimic", MOCAP / "pybullet_walker"])
    assert len(found) == 13 and all(f.suffix == ".txt" for f in found)
    assert not any("skeletons" in str(f) for f in found)
