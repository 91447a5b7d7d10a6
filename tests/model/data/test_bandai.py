"""The Bandai Namco locomotion takes: 6-channel joints, name mapping, units, hand tips, labels, prepare.

The fixtures (tests/fixtures/bandai/, CC BY-NC 4.0, LICENSE beside them) are three real takes
trimmed to 20 frames at 30 fps. Expected values come from the fixtures' own text (offsets and
channel columns read by the small parser below) or from bvhio, an independent BVH reader.
"""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from model.data import prepare as prepare_mod
from model.data.bvh import HAND_TIP_FRACTION, BvhError, map_joints, parse_bvh, read_bvh
from model.data.dataset import load_prepared
from model.data.prepare import add_arguments, run
from model.data.readers import ReaderError, take_labels
from model.data.representation import to_representation
from model.skeleton import CMU21
from tests.fixtures.bvh import bvhio_positions

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "bandai"
WALK = FIXTURES / "dataset-2_walk_normal_001.bvh"
RUN = FIXTURES / "dataset-2_run_elderly_003.bvh"
TURN = FIXTURES / "dataset-2_walk-turn-left_feminine_005.bvh"
CMU_BVH = Path(__file__).resolve().parents[3] / "data" / "mocap" / "cmu_bvh" / "131_01.bvh"
SOURCE_FRAMES = 20  # every fixture: 20 frames at 30 fps
CM = 0.01

# the mapping the brief fixes (cmu21 joint -> Bandai joint)
EXPECTED = {
    "Hips": "Hips", "Spine": "Spine", "Spine1": "Chest", "Neck1": "Neck", "Head": "Head",
    "LeftUpLeg": "UpperLeg_L", "LeftLeg": "LowerLeg_L", "LeftFoot": "Foot_L", "LeftToeBase": "Toes_L",
    "RightUpLeg": "UpperLeg_R", "RightLeg": "LowerLeg_R", "RightFoot": "Foot_R", "RightToeBase": "Toes_R",
    "LeftArm": "UpperArm_L", "LeftForeArm": "LowerArm_L", "LeftHand": "Hand_L", "LeftHandIndex1": "Hand_L/End Site",
    "RightArm": "UpperArm_R", "RightForeArm": "LowerArm_R", "RightHand": "Hand_R", "RightHandIndex1": "Hand_R/End Site",
}


# --- an independent look at the fixture text -------------------------------------------------


def joint_offsets(path: Path) -> dict[str, np.ndarray]:
    """OFFSET of every ROOT/JOINT by name (End Sites skipped), straight from the text."""
    out, current = {}, None
    for line in path.read_text().split("MOTION")[0].splitlines():
        words = line.split()
        if words[:1] in (["ROOT"], ["JOINT"]):
            current = words[1]
        elif words[:1] == ["End"]:
            current = None
        elif words[:1] == ["OFFSET"] and current is not None:
            out[current] = np.array([float(v) for v in words[1:4]])
    return out


def joint_order(path: Path) -> list[str]:
    return re.findall(r"(?:ROOT|JOINT)\s+(\S+)", path.read_text().split("MOTION")[0])


def motion_rows(path: Path) -> np.ndarray:
    """(F, 6 * joints) motion values."""
    lines = [ln for ln in path.read_text().split("MOTION")[1].strip().splitlines() if ln.strip()]
    return np.array([[float(v) for v in ln.split()] for ln in lines[2:]])


def channel_columns(path: Path, joint: str) -> slice:
    """Columns of a joint's 6 channels (Xposition Yposition Zposition Zrotation Xrotation Yrotation)."""
    k = joint_order(path).index(joint)
    return slice(6 * k, 6 * k + 6)


def write_with_motion(path: Path, out: Path, rows: np.ndarray) -> Path:
    head = path.read_text().split("MOTION")[0]
    body = "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in rows)
    out.write_text(f"{head}MOTION\nFrames:\t{len(rows)}\nFrame Time:\t0.0333333\n{body}")
    return out


def cmu(name: str) -> int:
    return CMU21.joints.index(name)


def descendants(skeleton, root: int) -> set[int]:
    out = {root}
    for j, p in enumerate(skeleton.parents):
        if p in out:
            out.add(j)
    return out


# --- reading ---------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [WALK, RUN, TURN])
def test_bandai_joint_names_map_onto_cmu21_and_collars_are_skipped(path):
    b = parse_bvh(path)
    names = {j: b.names[i] for j, i in zip(CMU21.joints, map_joints(b))}
    assert names == EXPECTED
    assert not {"Shoulder_L", "Shoulder_R", "joint_Root"} & set(names.values())


def test_bandai_left_joints_are_on_the_characters_left():
    take = read_bvh(WALK)
    rep = to_representation(take.positions, CMU21, take.fps)
    local = rep.poses.reshape(len(rep.poses), CMU21.num_joints, 3)  # the character's left is +x
    for left, right in CMU21.pairs:
        assert local[:, left, 0].mean() > local[:, right, 0].mean(), CMU21.joints[left]


@pytest.mark.parametrize("path", [WALK, RUN, TURN])
def test_bandai_positions_agree_with_an_independent_reader(path):
    b = parse_bvh(path)
    index = map_joints(b)
    joints = [k for k, i in enumerate(index) if not b.is_end_site(i)]
    ref, frame_time = bvhio_positions(path, [b.names[index[k]] for k in joints])  # (F, 19, 3) in cm
    take = read_bvh(path, fps=30.0)  # no resampling
    assert take.num_frames == SOURCE_FRAMES and abs(frame_time - 1 / 30) < 1e-6
    np.testing.assert_allclose(take.positions[:, joints], ref * CM, atol=1e-5)


def test_bandai_hips_channels_are_the_world_path_and_its_offset_is_unused():
    rows = motion_rows(WALK)
    hips = rows[:, channel_columns(WALK, "Hips")][:, :3]  # (F, 3) cm
    assert np.abs(rows[:, channel_columns(WALK, "joint_Root")]).max() == 0.0  # the root stays at the origin
    assert np.linalg.norm(joint_offsets(WALK)["Hips"] - hips[0]) > 10.0  # the OFFSET is not the path
    take = read_bvh(WALK, fps=30.0)
    np.testing.assert_allclose(take.positions[:, cmu("Hips")], hips * CM, atol=1e-9)


def test_a_non_root_translation_channel_moves_the_joint_and_its_descendants(tmp_path):
    rows = motion_rows(WALK)
    spine = channel_columns(WALK, "Spine")
    offset = joint_offsets(WALK)["Spine"]
    np.testing.assert_allclose(rows[:, spine][:, :3], np.broadcast_to(offset, (len(rows), 3)), atol=1e-4)
    moved = rows.copy()
    moved[:, spine.start + 1] += 10.0  # Spine's Yposition: 10 cm further along Hips' local y
    path = write_with_motion(WALK, tmp_path / "dataset-2_walk_normal_999.bvh", moved)
    before, after = read_bvh(WALK, fps=30.0).positions, read_bvh(path, fps=30.0).positions
    shift = after - before  # (F, 21, 3)
    upper = sorted(descendants(CMU21, cmu("Spine")))
    lower = sorted(set(range(CMU21.num_joints)) - set(upper))
    np.testing.assert_allclose(np.linalg.norm(shift[:, upper], axis=-1), 0.10, atol=1e-6)
    np.testing.assert_allclose(shift[:, upper], np.broadcast_to(shift[:, upper[:1]], shift[:, upper].shape), atol=1e-6)
    np.testing.assert_allclose(shift[:, lower], 0.0, atol=1e-9)
    b = parse_bvh(path)  # and bvhio agrees on the moved file
    index = map_joints(b)
    joints = [k for k, i in enumerate(index) if not b.is_end_site(i)]
    ref, _ = bvhio_positions(path, [b.names[index[k]] for k in joints])
    np.testing.assert_allclose(after[:, joints], ref * CM, atol=1e-5)


def test_bandai_units_are_detected_as_centimetres():
    take = read_bvh(WALK)
    assert any(n.startswith("units cm ") for n in take.notes)
    off = joint_offsets(WALK)
    p = take.positions
    for side, name in (("L", "Left"), ("R", "Right")):
        knee, ankle, hip = (p[:, cmu(f"{name}{j}")] for j in ("Leg", "Foot", "UpLeg"))
        leg = np.linalg.norm(knee - hip, axis=-1) + np.linalg.norm(ankle - knee, axis=-1)
        expected = (np.linalg.norm(off[f"LowerLeg_{side}"]) + np.linalg.norm(off[f"Foot_{side}"])) * CM
        np.testing.assert_allclose(leg, expected, atol=1e-6)
        assert 0.75 < expected < 0.85
    assert 0.8 < p[:, cmu("Hips"), 1].mean() < 1.0  # hips about 93 cm up in the file


def test_bandai_30_fps_becomes_20_fps_on_the_source_frames():
    at30, at20 = read_bvh(WALK, fps=30.0), read_bvh(WALK)
    duration = (SOURCE_FRAMES - 1) / 30.0
    assert at20.fps == 20.0 and at20.num_frames == int(np.floor(duration * 20.0 + 1e-9)) + 1 == 13
    # t = 0, 0.1, 0.2 ... s are source frames 0, 3, 6 ... and output frames 0, 2, 4 ...
    np.testing.assert_allclose(at20.positions[::2], at30.positions[::3], atol=1e-6)
    # in between, a rigid bone keeps its length exactly (slerped rotations)
    for p, j in CMU21.bones():
        if CMU21.joints[j] in ("LeftLeg", "LeftFoot", "RightForeArm", "RightHand"):
            length = np.linalg.norm(at20.positions[:, j] - at20.positions[:, p], axis=-1)
            np.testing.assert_allclose(length, length[0], atol=1e-9)


def test_bandai_hand_tip_is_past_the_wrist_and_turns_with_it(tmp_path):
    off = joint_offsets(WALK)
    for side, name in (("L", "Left"), ("R", "Right")):
        take = read_bvh(WALK, fps=30.0)
        hand, elbow, tip = (take.positions[:, cmu(f"{name}{j}")] for j in ("Hand", "ForeArm", "HandIndex1"))
        length = np.linalg.norm(tip - hand, axis=-1)
        np.testing.assert_allclose(length, HAND_TIP_FRACTION * np.linalg.norm(off[f"Hand_{side}"]) * CM, atol=1e-9)
        assert length.min() > 0.05  # a real bone, not a point on the wrist
        forearm = (hand - elbow) / np.linalg.norm(hand - elbow, axis=-1, keepdims=True)
        bend = np.degrees(np.arccos(np.clip(((tip - hand) / length[:, None] * forearm).sum(-1), -1, 1)))
        assert bend.max() > 1.0  # the recorded wrist rotation turns the tip off the forearm line
        # with the wrist's rotation channels zeroed, the tip continues the forearm
        rows = motion_rows(WALK)
        cols = channel_columns(WALK, f"Hand_{side}")
        rows[:, cols.start + 3 : cols.stop] = 0.0
        copy = write_with_motion(WALK, tmp_path / f"dataset-2_walk_normal_90{side == 'L':d}.bvh", rows)
        straight = read_bvh(copy, fps=30.0)
        h, e, t = (straight.positions[:, cmu(f"{name}{j}")] for j in ("Hand", "ForeArm", "HandIndex1"))
        np.testing.assert_allclose(t - h, HAND_TIP_FRACTION * (h - e), atol=2e-6)


# --- labels ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name, content, style", [
    ("dataset-2_walk_normal_001.bvh", "walk", "normal"),
    ("dataset-2_walk-turn-right_exhausted_037.bvh", "walk-turn-right", "exhausted"),
    ("dataset-2_run_youthful_100.bvh", "run", "youthful"),
])
def test_bandai_labels_come_from_the_file_name(name, content, style):
    labels = take_labels(Path("/some/dir") / name)
    assert (labels.content, labels.style) == (content, style)


@pytest.mark.parametrize("name, why", [
    ("dataset-2_jump_normal_001.bvh", "unknown Bandai content 'jump'"),
    ("dataset-2_walk_sleepy_001.bvh", "unknown Bandai style 'sleepy'"),
    ("dataset-2_walk_normal.bvh", "must be dataset-2_"),
    ("dataset-2_wave-left-hand_normal_001.bvh", "unknown Bandai content"),
])
def test_bad_bandai_names_are_rejected_naming_the_file(name, why):
    with pytest.raises(ReaderError) as e:
        take_labels(Path("/data") / name)
    assert name in str(e.value) and why in str(e.value)


def test_other_files_have_no_labels():
    assert take_labels(CMU_BVH) is None and take_labels("walk_normal_001.bvh") is None


# --- modiff prepare --------------------------------------------------------------------------


def prepare_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_prepare_records_style_and_content_per_clip(tmp_path):
    out = tmp_path / "bandai.npz"
    assert run(prepare_args(str(FIXTURES), "--skeleton", "cmu21", "--out", str(out), "--clip-seconds", "0.5",
                            "--licence", "CC BY-NC 4.0")) == 0
    with np.load(out, allow_pickle=False) as z:
        assert {"style", "content"} <= set(z.files) and z["clips"].shape[1:] == (10, CMU21.pose_dim + 3)
    data = load_prepared(out)
    assert data.licence == "CC BY-NC 4.0" and sorted(set(data.source)) == sorted(p.name for p in (WALK, RUN, TURN))
    for src, style, content in zip(data.source, data.style, data.content):
        _, c, s, _ = src[: -len(".bvh")].split("_")  # dataset-2 _ content _ style _ id
        assert (content, style) == (c, s)
    # one segment per take
    seg_of = {src: set(data.segment[data.source == src].tolist()) for src in set(data.source)}
    assert all(len(s) == 1 for s in seg_of.values()) and len(set.union(*seg_of.values())) == 3
    # 13 frames at 20 fps, 10-frame clips every 5 frames: one clip per take
    assert len(data.clips) == 3 and (data.start == 0).all()
    # labels follow the clips through subset
    run_only = data.subset(np.flatnonzero(data.source == RUN.name))
    assert run_only.style.tolist() == ["elderly"] and run_only.content.tolist() == ["run"]


def test_prepare_tail_clip_ends_at_the_take_end(tmp_path):
    out = tmp_path / "tail.npz"
    argv = (str(WALK), "--skeleton", "cmu21", "--out", str(out), "--clip-seconds", "0.5", "--tail-clip")
    assert run(prepare_args(*argv)) == 0
    data = load_prepared(out)
    assert data.start.tolist() == [0, 13 - 10]  # the regular clip [0, 10) misses frames 10..12
    take = read_bvh(WALK)
    rep = to_representation(take.positions, CMU21, take.fps)
    np.testing.assert_allclose(data.clips[1, :, : CMU21.pose_dim], rep.poses[3:13], atol=1e-6)


def test_prepare_default_clip_length_is_unchanged():
    args = prepare_args("x.bvh", "--skeleton", "cmu21", "--out", "y.npz")
    assert args.clip_seconds == 4.0 and args.tail_clip is False
    with pytest.raises(SystemExit):
        prepare_args("x.bvh", "--skeleton", "cmu21", "--out", "y.npz", "--clip-seconds", "0")


def test_prepare_refuses_to_mix_labelled_and_unlabelled_sources(tmp_path, caplog):
    out = tmp_path / "mixed.npz"
    with caplog.at_level(logging.ERROR):
        assert run(prepare_args(str(WALK), str(CMU_BVH), "--skeleton", "cmu21", "--out", str(out))) == 2
    assert "131_01.bvh" in caplog.text and WALK.name in caplog.text and "labels" in caplog.text
    assert not out.exists()


def _broken(tmp_path: Path, kind: str) -> Path:
    """A copy of the walk fixture broken one way; named like a Bandai take unless the name is the fault."""
    text = WALK.read_text()
    ids = {"channels": 801, "short": 802, "joint": 803, "row": 804, "declared": 805}
    out = tmp_path / ("dataset-2_hop_normal_001.bvh" if kind == "name" else f"dataset-2_walk_normal_{ids[kind]}.bvh")
    if kind == "channels":  # Hand_L declares 6 channels but lists 5
        start = text.index("JOINT Hand_L")
        text = text[:start] + text[start:].replace(" Yrotation", "", 1)
    elif kind == "declared":  # Hand_L declares 5 channels but lists 6
        start = text.index("JOINT Hand_L")
        text = text[:start] + text[start:].replace("CHANNELS 6", "CHANNELS 5", 1)
    elif kind == "short":  # MOTION truncated: the last 3 frames are missing
        text = "\n".join(text.rstrip("\n").split("\n")[:-3]) + "\n"
    elif kind == "joint":  # no lower leg any more
        text = text.replace("JOINT LowerLeg_L", "JOINT Shin_Left")
    elif kind == "row":  # one frame line loses a value
        lines = text.rstrip("\n").split("\n")
        lines[-5] = lines[-5].rsplit(" ", 1)[0]
        text = "\n".join(lines) + "\n"
    out.write_text(text)
    return out


@pytest.mark.parametrize("kind, why", [
    ("name", "unknown Bandai content 'hop'"),
    ("channels", "joint 'Hand_L': wrong channel count"),
    ("declared", "joint 'Hand_L': wrong channel count: 'Yrotation' follows its CHANNELS list"),
    ("short", "truncated MOTION"),
    ("joint", "cannot map cmu21 joint 'LeftLeg'"),
    ("row", "frame 15 has 131 values but the hierarchy declares 132 channels"),
])
def test_bad_bandai_files_fail_naming_the_file_and_leave_no_output(tmp_path, caplog, kind, why):
    bad = _broken(tmp_path, kind)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "bandai.npz"
    with caplog.at_level(logging.ERROR):
        assert run(prepare_args(str(WALK), str(bad), "--skeleton", "cmu21", "--out", str(out))) == 2
    assert bad.name in caplog.text and why in caplog.text, caplog.text
    assert list(out_dir.iterdir()) == []
    if kind != "name":
        with pytest.raises(BvhError, match=re.escape(bad.name)):
            read_bvh(bad)


def test_a_failed_write_leaves_no_partial_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    out = tmp_path / "bandai.npz"
    assert run(prepare_args(str(WALK), "--skeleton", "cmu21", "--out", str(out), "--clip-seconds", "0.5")) == 0
    before = out.read_bytes()

    def half_write(path, data):
        Path(path).write_bytes(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(prepare_mod, "save_prepared", half_write)
    assert run(prepare_args(str(FIXTURES), "--skeleton", "cmu21", "--out", str(out), "--clip-seconds", "0.5")) == 2
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["bandai.npz"]


def test_a_tail_clip_on_a_take_cut_into_blocks_shares_no_frame_with_another_segment(tmp_path):
    walk = Path(__file__).resolve().parents[3] / "data" / "mocap" / "deepmimic" / "humanoid3d_long_walk1.txt"
    out = tmp_path / "walk.npz"
    assert run(prepare_args(str(walk), "--skeleton", "humanoid3d", "--out", str(out), "--clip-seconds", "2",
                            "--tail-clip", "--block-clips", "3")) == 0
    data = load_prepared(out)
    F = data.clips.shape[1]
    from model.data.deepmimic import read_deepmimic

    frames = read_deepmimic(walk).num_frames
    assert data.start.max() + F == frames  # the tail clip ends on the take's last frame
    assert len(np.unique(data.segment)) > 2
    for a in range(len(data.clips)):
        for b in range(len(data.clips)):
            if data.segment[a] != data.segment[b]:
                assert data.start[a] + F <= data.start[b] or data.start[b] + F <= data.start[a]
