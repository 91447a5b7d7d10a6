"""BVH reader: any CMU-style hierarchy mapped onto the 21-joint `cmu21` skeleton.

Joints are matched by name through `ALIASES` (case-insensitive, first alias present wins), which
covers the CMU names (LeftUpLeg, ...), the cgspeed 3dsMax-friendly names (LHipJoint/LeftHip/
LeftKnee/LeftAnkle/LeftToe, LeftCollar/LeftShoulder/LeftElbow/LeftWrist/LFingers), the cgspeed
Daz-friendly names (hip/abdomen/chest/neck/head, lThigh/lShin/lFoot, lShldr/lForeArm/lHand/
lIndex1) and the Bandai Namco Research Motiondataset names (Hips, Spine, Chest, Neck, Head,
UpperLeg_L/LowerLeg_L/Foot_L/Toes_L, UpperArm_L/LowerArm_L/Hand_L and the _R side; its collars
Shoulder_L/R and its ground-projection root joint_Root are not cmu21 joints and only take part in
forward kinematics). A toe or hand tip that has no joint of its own is taken from the End Site
below the foot or hand. The file is assumed y up.

Position channels: a joint with Xposition/Yposition/Zposition channels (the root, and in the
Bandai files every joint) takes its per-frame local translation from them; they replace the
OFFSET (components without a channel keep the OFFSET's value; the root's OFFSET is ignored, as
in every BVH reader). Bandai files check this: Spine's channels equal its OFFSET, Hips' channels
carry the world path while the static joint_Root stays at the origin, and Hips' OFFSET differs
from file to file but is never used.

Hand tips from a zero End Site (`HAND_TIP_FRACTION`): the Bandai files end every chain with an
End Site of OFFSET 0 0 0, which would put the hand tip on the wrist (a zero-length bone). When the
End Site standing for a hand tip has a zero offset, the tip is placed along the hand's rest
direction (the direction of the hand joint's own offset from the lower arm) at
HAND_TIP_FRACTION (0.4) of the lower-arm length (the length of that offset), in the hand's frame,
so it rotates with the wrist: for Bandai 0.4 x 22.3 cm = 8.9 cm, about wrist to index knuckle (the
Daz lIndex1 tip of 08_01 sits at 0.41 of its forearm, the CMU LeftHandIndex1 of 131_01 at 0.20).
A toe End Site with a zero offset is an error (a toe on the ankle breaks the floor and footsteps).

Units (`units`): "cmu" (x 0.056444, the CMU FAQ's (1/0.45)*2.54/100), "cm", "m", "mm", "inch",
a number (metres per file unit), or "auto" (default): the candidate unit that makes the leg
(hip-knee plus knee-ankle offsets) closest to 0.85 m. This picks "cmu" for the cgspeed CMU
conversions (leg ~14 units) and "cm" for the cm-scale GANimator 08_01 file (leg ~82 units) and
the Bandai takes (leg 80 units).

Rotations are converted to quaternions and slerp-resampled before forward kinematics, so bone
lengths stay exact at the output frame rate; translations from position channels are resampled
linearly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.motion import Take
from model.data.rotations import forward_kinematics, qaxis, qmul, resample, snap_frame_time
from model.skeleton import CMU21, Skeleton

UNITS = {"cmu": 0.056444, "cm": 0.01, "m": 1.0, "mm": 0.001, "inch": 0.0254}
TYPICAL_LEG_M = 0.85  # hip-knee + knee-ankle of an adult, for units="auto"
HAND_TIP_FRACTION = 0.4  # a hand tip from a zero End Site: this fraction of the lower arm past the wrist
ZERO_OFFSET = 1e-9  # an End Site offset shorter than this (file units) counts as zero
CHANNEL_NAMES = {f"{a}{kind}" for a in "XYZ" for kind in ("position", "rotation")}

_LEFT = {
    "Hips": ["Hips", "hip", "pelvis", "root"],
    "LeftUpLeg": ["LeftUpLeg", "LeftHip", "lThigh", "LeftThigh", "LeftUpperLeg", "UpperLeg_L"],
    "LeftLeg": ["LeftLeg", "LeftKnee", "lShin", "LeftShin", "LeftLowerLeg", "LowerLeg_L"],
    "LeftFoot": ["LeftFoot", "LeftAnkle", "lFoot", "Foot_L"],
    "LeftToeBase": ["LeftToeBase", "LeftToe", "lToe", "LeftToes", "lToes", "Toes_L"],
    # order matters: "Chest" is the first vertebra in cgspeed-3dsMax files but "chest" is the
    # upper one in Daz files (which also have "abdomen"), so Spine1 tries Chest2 before chest.
    # Bandai files have Spine and Chest (no Chest2/abdomen): Spine -> Spine, Chest -> Spine1.
    "Spine": ["Spine", "abdomen", "Chest"],
    "Spine1": ["Spine1", "Chest2", "chest", "Spine2"],
    "Neck1": ["Neck1", "Neck"],
    "Head": ["Head"],
    # "LeftShoulder" is the collar in CMU files (with LeftArm present) but the upper arm in
    # cgspeed-3dsMax files (with LeftCollar): LeftArm is tried first. The Bandai collar
    # "Shoulder_L" matches no alias (it is skipped); its upper arm is "UpperArm_L".
    "LeftArm": ["LeftArm", "lShldr", "LeftUpArm", "LeftShoulder", "UpperArm_L"],
    "LeftForeArm": ["LeftForeArm", "LeftElbow", "lForeArm", "LeftLowArm", "LowerArm_L"],
    "LeftHand": ["LeftHand", "LeftWrist", "lHand", "Hand_L"],
    "LeftHandIndex1": ["LeftHandIndex1", "LFingers", "lIndex1", "LeftFingerBase", "LeftHandIndex"],
}
# cmu21 joint -> the cmu21 joint whose End Site stands in for it when it has no joint of its own
END_SITE_FALLBACK = {
    "LeftToeBase": "LeftFoot",
    "RightToeBase": "RightFoot",
    "LeftHandIndex1": "LeftHand",
    "RightHandIndex1": "RightHand",
}


# the cmu21 hand tips; a zero End Site standing for one is placed by HAND_TIP_FRACTION
HAND_TIPS = ("LeftHandIndex1", "RightHandIndex1")


def _right(name: str) -> str:
    """The right-side name of a left-side joint name (Left.../LF.../lXxx prefix or ..._L suffix)."""
    if name.startswith("Left"):
        return "Right" + name[4:]
    if name.startswith("LF"):
        return "RF" + name[2:]
    if name[:1] == "l" and name[1:2].isupper():
        return "r" + name[1:]
    if name.endswith("_L"):
        return name[:-2] + "_R"
    return name


ALIASES: dict[str, list[str]] = dict(_LEFT)
ALIASES.update({_right(k): [_right(a) for a in v] for k, v in _LEFT.items() if k.startswith("Left")})


class BvhError(ValueError):
    """A BVH file that cannot be read or mapped; the message names the file."""


@dataclass
class Bvh:
    """A parsed BVH file. End Sites are joints too, named '<parent>/End Site', with no channels.

    names, parents: per joint (parents before children). offsets: (J, 3) in file units.
    channels: per joint, the channel names in file order. frame_time: seconds.
    motion: (F, C) channel values, columns in joint order then channel order.
    """

    path: str
    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[list[str]]
    frame_time: float
    motion: np.ndarray

    def is_end_site(self, j: int) -> bool:
        return self.names[j].endswith("/End Site")


def parse_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file (hierarchy and motion). Raises BvhError naming the file on bad input.

    Checked: every CHANNELS line lists exactly its declared number of known channel names
    (Xposition ... Zrotation, each once), and the MOTION section holds `Frames` frames of the
    hierarchy's channel count (a truncated section or a frame line of the wrong length names the
    frame).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise BvhError(f"{path}: cannot read ({e.strerror})") from None
    head, sep, body = text.partition("MOTION")
    if not sep:
        raise BvhError(f"{path}: not a BVH file (no MOTION section)")
    tokens = head.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise BvhError(f"{path}: not a BVH file (does not start with HIERARCHY)")
    try:
        names, parents, offsets, channels = _parse_hierarchy(path, tokens)
        n_frames, frame_time, motion = _parse_motion(path, body, sum(len(c) for c in channels))
    except (IndexError, ValueError) as e:
        if isinstance(e, BvhError):
            raise
        raise BvhError(f"{path}: malformed BVH ({e})") from None
    return Bvh(str(path), names, parents, np.array(offsets), channels, frame_time, motion)


def _parse_hierarchy(path: Path, tokens: list[str]) -> tuple[list[str], list[int], list[list[float]], list[list[str]]]:
    """Joint names, parents, offsets and channel names from the HIERARCHY tokens (after 'HIERARCHY')."""
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = 1
    while i < len(tokens):
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            i += 2
        elif tok == "End":  # "End Site"
            names.append(f"{names[stack[-1]]}/End Site")
            i += 2
        else:
            if tok == "{":
                j = len(names) - 1
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
                stack.append(j)
            elif tok == "}":
                stack.pop()
            elif tok == "OFFSET":
                offsets[stack[-1]] = [float(v) for v in tokens[i + 1 : i + 4]]
                i += 3
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[stack[-1]] = _check_channels(path, names[stack[-1]], n, tokens[i + 2 : i + 2 + n])
                i += 1 + n
            elif tok in CHANNEL_NAMES:
                raise BvhError(
                    f"{path}: joint {names[stack[-1]]!r}: wrong channel count: {tok!r} follows its CHANNELS list"
                )
            else:
                raise BvhError(f"{path}: unexpected token {tok!r} in HIERARCHY")
            i += 1
    return names, parents, offsets, channels


def _check_channels(path: Path, joint: str, declared: int, listed: list[str]) -> list[str]:
    """The channel names of one CHANNELS line, or BvhError when they do not match the declared count."""
    if len(listed) != declared or any(c not in CHANNEL_NAMES for c in listed) or len(set(listed)) != len(listed):
        raise BvhError(
            f"{path}: joint {joint!r}: wrong channel count: CHANNELS {declared} is followed by {listed} "
            f"(expected {declared} distinct names of Xposition ... Zrotation)"
        )
    return listed


def _parse_motion(path: Path, body: str, n_channels: int) -> tuple[int, float, np.ndarray]:
    """(frames, frame time, motion (F, C)) of the text after 'MOTION'."""
    lines = [ln for ln in body.strip().splitlines() if ln.strip()]
    if len(lines) < 2 or not lines[0].lower().startswith("frames") or not lines[1].lower().startswith("frame time"):
        raise BvhError(f"{path}: MOTION section must start with 'Frames:' and 'Frame Time:' lines")
    n_frames = int(lines[0].split(":")[1])
    frame_time = float(lines[1].split(":")[1])
    if n_channels == 0:
        raise BvhError(f"{path}: the hierarchy declares no channels")
    if frame_time <= 0:
        raise BvhError(f"{path}: frame time must be positive, got {frame_time}")
    rows = [ln.split() for ln in lines[2:]]
    if len(rows) == n_frames:  # one line per frame (every exporter we know): name a bad line
        for k, row in enumerate(rows):
            if len(row) != n_channels:
                raise BvhError(
                    f"{path}: frame {k} has {len(row)} values but the hierarchy declares {n_channels} channels"
                )
    values = np.array([v for row in rows for v in row], dtype=np.float64)
    if values.size < n_frames * n_channels:
        raise BvhError(
            f"{path}: truncated MOTION: 'Frames: {n_frames}' x {n_channels} channels needs {n_frames * n_channels} "
            f"values, the file has {values.size} ({values.size // n_channels} whole frames)"
        )
    if values.size != n_frames * n_channels:
        raise BvhError(f"{path}: expected {n_frames} frames x {n_channels} channels, got {values.size} numbers")
    motion = values.reshape(n_frames, n_channels)
    bad = np.flatnonzero(~np.isfinite(motion).all(axis=1))
    if len(bad):
        raise BvhError(f"{path}: frame {bad[0]} has a non-finite value ({len(bad)} such frames)")
    return n_frames, frame_time, motion


def map_joints(bvh: Bvh, skeleton: Skeleton = CMU21) -> list[int]:
    """Index of the BVH joint (or End Site) standing for each skeleton joint, in skeleton order.

    Raises BvhError naming the file and the first skeleton joint that cannot be mapped.
    """
    lower = {}
    for j, n in enumerate(bvh.names):
        if not bvh.is_end_site(j):
            lower.setdefault(n.lower(), j)
    found: dict[str, int] = {}
    for name in skeleton.joints:
        aliases = ALIASES.get(name, [name])
        for a in aliases:
            if a.lower() in lower:
                found[name] = lower[a.lower()]
                break
        else:
            host = END_SITE_FALLBACK.get(name)
            end = None
            if host is not None and host in found:
                ends = [j for j, p in enumerate(bvh.parents) if p == found[host] and bvh.is_end_site(j)]
                end = ends[0] if len(ends) == 1 else None
            if end is None:
                hint = f" and {bvh.names[found[host]]!r} has no single End Site" if host in found else ""
                raise BvhError(
                    f"{bvh.path}: cannot map {skeleton.name} joint {name!r}: none of {aliases} is in the file{hint}"
                )
            found[name] = end
    index = [found[n] for n in skeleton.joints]
    if len(set(index)) != len(index):
        dup = [n for n in skeleton.joints if index.count(found[n]) > 1]
        raise BvhError(f"{bvh.path}: {skeleton.name} joints {dup} map to the same BVH joint")
    return index


def local_rotations(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """Root translation (F, 3) in file units and local rotations (F, J, 4) from the channels.

    Rotation channels compose in file order (R = R_first R_second R_third, the BVH convention).
    The translations of other joints with position channels are in `local_transforms`.
    """
    translations, quats = local_transforms(bvh)
    return translations[:, 0].copy(), quats


def local_transforms(bvh: Bvh, offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local translations (F, J, 3) in file units and local rotations (F, J, 4).

    A joint's translation is its offset (`offsets`, default the file's OFFSETs), with each
    component that has a position channel replaced by that channel's value per frame; the root's
    offset is ignored (0 where it has no position channel). Rotation channels compose in file
    order (R = R_first R_second R_third, the BVH convention).
    """
    offsets = bvh.offsets if offsets is None else offsets
    n_frames = bvh.motion.shape[0]
    translations = np.broadcast_to(offsets, (n_frames,) + offsets.shape).copy()  # (F, J, 3)
    roots = [j for j, p in enumerate(bvh.parents) if p < 0]
    translations[:, roots] = 0.0
    quats = np.zeros((n_frames, len(bvh.names), 4))  # (F, J, 4)
    quats[..., 0] = 1.0
    col = 0
    for j, chans in enumerate(bvh.channels):
        for c in chans:
            values = bvh.motion[:, col]  # (F,)
            col += 1
            axis = c[0].lower()
            if c.endswith("rotation"):
                quats[:, j] = qmul(quats[:, j], qaxis(axis, np.radians(values)))
            else:
                translations[:, j, "xyz".index(axis)] = values
    return translations, quats


def tip_offsets(bvh: Bvh, index: list[int], skeleton: Skeleton = CMU21) -> tuple[np.ndarray, list[str]]:
    """The file's offsets (J, 3) with zero End Sites standing for hand tips filled (module docstring).

    A hand tip's zero End Site gets HAND_TIP_FRACTION x the hand joint's own offset (the lower
    arm, wrist to elbow reversed), in the hand's frame. Returns the offsets and a note per change.
    Raises BvhError when a toe's End Site is zero or a hand has a zero offset itself.
    """
    offsets = bvh.offsets.copy()
    notes = []
    for k, name in enumerate(skeleton.joints):
        j = index[k]
        if not bvh.is_end_site(j) or np.linalg.norm(offsets[j]) > ZERO_OFFSET:
            continue
        host = bvh.parents[j]
        if name not in HAND_TIPS:
            raise BvhError(
                f"{bvh.path}: {skeleton.name} joint {name!r} is the End Site of {bvh.names[host]!r}, "
                f"whose OFFSET is 0 0 0 (a zero-length bone)"
            )
        if np.linalg.norm(offsets[host]) <= ZERO_OFFSET:
            raise BvhError(f"{bvh.path}: {bvh.names[host]!r} has a zero OFFSET: cannot place the hand tip {name!r}")
        offsets[j] = HAND_TIP_FRACTION * offsets[host]
        notes.append(f"{name} from a zero End Site: {HAND_TIP_FRACTION:g} x lower arm along {bvh.names[host]}")
    return offsets, notes


def detect_scale(bvh: Bvh, index: list[int], skeleton: Skeleton = CMU21) -> tuple[str, float]:
    """(unit name, metres per file unit) making the leg length closest to TYPICAL_LEG_M.

    The leg is the skeleton's left knee and ankle offsets (the hip joint's child and grandchild).
    """
    knee = next((j for j, p in enumerate(skeleton.parents) if p == skeleton.hips[0]), None)
    ankle = next((j for j, p in enumerate(skeleton.parents) if knee is not None and p == knee), None)
    if ankle is None:
        raise BvhError(f"{bvh.path}: skeleton {skeleton.name} has no hip-knee-ankle chain, cannot detect units (pass units=...)")
    leg = np.linalg.norm(bvh.offsets[index[knee]]) + np.linalg.norm(bvh.offsets[index[ankle]])
    if leg <= 0:
        raise BvhError(f"{bvh.path}: zero leg length, cannot detect units (pass units=...)")
    unit = min(UNITS, key=lambda u: abs(np.log(leg * UNITS[u] / TYPICAL_LEG_M)))
    return unit, UNITS[unit]


def read_bvh(path: str | Path, skeleton: Skeleton = CMU21, fps: float = 20.0, units: str | float = "auto") -> Take:
    """Read a BVH file as a Take of `skeleton` joint positions (metres, y up) at `fps`.

    Args:
        path: the .bvh file.
        skeleton: target skeleton (joints matched through ALIASES, or by their own names); cmu21.
        fps: output frame rate (rotations slerp-resampled, translations of joints with position
            channels linearly interpolated, before forward kinematics).
        units: "auto", a key of UNITS, or metres per file unit.
    Raises:
        BvhError: unreadable file or a skeleton joint it cannot map (the message names both).
    """
    bvh = parse_bvh(path)
    index = map_joints(bvh, skeleton)
    if units == "auto":
        unit, scale = detect_scale(bvh, index, skeleton)
    elif isinstance(units, str):
        if units not in UNITS:
            raise BvhError(f"{path}: unknown units {units!r} (expected auto, {', '.join(UNITS)} or a number)")
        unit, scale = units, UNITS[units]
    else:
        unit, scale = f"{units} m/unit", float(units)
    offsets, tip_notes = tip_offsets(bvh, index, skeleton)
    translations, quats = local_transforms(bvh, offsets)  # (F, J, 3), (F, J, 4)
    n_src, n_joints = translations.shape[:2]
    times = np.arange(n_src) * float(snap_frame_time(bvh.frame_time))  # (F,)
    flat, quats = resample(times, translations.reshape(n_src, -1), quats, fps)  # (T, 3J), (T, J, 4)
    translations = flat.reshape(len(flat), n_joints, 3) * scale  # (T, J, 3)
    # forward_kinematics broadcasts a per-frame offset: offsets[j] (T, 3) is joint j's translation
    world = forward_kinematics(bvh.parents, translations.transpose(1, 0, 2), quats, translations[:, 0])  # (T, Jbvh, 3)
    moving = sum(any(c.endswith("position") for c in ch) for j, ch in enumerate(bvh.channels) if bvh.parents[j] >= 0)
    notes = [f"units {unit} (x{scale:g} m)", f"{n_src} frames at {1.0 / bvh.frame_time:.1f} fps"]
    if moving:
        notes.append(f"position channels on {moving} non-root joints")
    return Take(Path(path).name, world[:, index], fps, notes + tip_notes)
