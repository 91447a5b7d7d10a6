"""BVH reader: any CMU-style hierarchy mapped onto the 21-joint `cmu21` skeleton.

Joints are matched by name through `ALIASES` (case-insensitive, first alias present wins), which
covers the CMU names (LeftUpLeg, ...), the cgspeed 3dsMax-friendly names (LHipJoint/LeftHip/
LeftKnee/LeftAnkle/LeftToe, LeftCollar/LeftShoulder/LeftElbow/LeftWrist/LFingers) and the cgspeed
Daz-friendly names (hip/abdomen/chest/neck/head, lThigh/lShin/lFoot, lShldr/lForeArm/lHand/
lIndex1). A toe or hand tip that has no joint of its own is taken from the End Site below the
foot or hand. The file is assumed y up.

Units (`units`): "cmu" (x 0.056444, the CMU FAQ's (1/0.45)*2.54/100), "cm", "m", "mm", "inch",
a number (metres per file unit), or "auto" (default): the candidate unit that makes the leg
(hip-knee plus knee-ankle offsets) closest to 0.85 m. This picks "cmu" for the cgspeed CMU
conversions (leg ~14 units) and "cm" for the cm-scale GANimator 08_01 file (leg ~82 units).

Rotations are converted to quaternions and slerp-resampled before forward kinematics, so bone
lengths stay exact at the output frame rate.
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

_LEFT = {
    "Hips": ["Hips", "hip", "pelvis", "root"],
    "LeftUpLeg": ["LeftUpLeg", "LeftHip", "lThigh", "LeftThigh", "LeftUpperLeg"],
    "LeftLeg": ["LeftLeg", "LeftKnee", "lShin", "LeftShin", "LeftLowerLeg"],
    "LeftFoot": ["LeftFoot", "LeftAnkle", "lFoot"],
    "LeftToeBase": ["LeftToeBase", "LeftToe", "lToe", "LeftToes", "lToes"],
    # order matters: "Chest" is the first vertebra in cgspeed-3dsMax files but "chest" is the
    # upper one in Daz files (which also have "abdomen"), so Spine1 tries Chest2 before chest.
    "Spine": ["Spine", "abdomen", "Chest"],
    "Spine1": ["Spine1", "Chest2", "chest", "Spine2"],
    "Neck1": ["Neck1", "Neck"],
    "Head": ["Head"],
    # "LeftShoulder" is the collar in CMU files (with LeftArm present) but the upper arm in
    # cgspeed-3dsMax files (with LeftCollar): LeftArm is tried first.
    "LeftArm": ["LeftArm", "lShldr", "LeftUpArm", "LeftShoulder"],
    "LeftForeArm": ["LeftForeArm", "LeftElbow", "lForeArm", "LeftLowArm"],
    "LeftHand": ["LeftHand", "LeftWrist", "lHand"],
    "LeftHandIndex1": ["LeftHandIndex1", "LFingers", "lIndex1", "LeftFingerBase", "LeftHandIndex"],
}
# cmu21 joint -> the cmu21 joint whose End Site stands in for it when it has no joint of its own
END_SITE_FALLBACK = {
    "LeftToeBase": "LeftFoot",
    "RightToeBase": "RightFoot",
    "LeftHandIndex1": "LeftHand",
    "RightHandIndex1": "RightHand",
}


def _right(name: str) -> str:
    if name.startswith("Left"):
        return "Right" + name[4:]
    if name.startswith("LF"):
        return "RF" + name[2:]
    if name[:1] == "l" and name[1:2].isupper():
        return "r" + name[1:]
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
    """Parse a BVH file (hierarchy and motion). Raises BvhError naming the file on bad input."""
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
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = 1
    try:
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
                    channels[stack[-1]] = tokens[i + 2 : i + 2 + n]
                    i += 1 + n
                else:
                    raise BvhError(f"{path}: unexpected token {tok!r} in HIERARCHY")
                i += 1
        lines = body.strip().splitlines()
        n_frames = int(lines[0].split(":")[1])
        frame_time = float(lines[1].split(":")[1])
        values = np.array(" ".join(lines[2:]).split(), dtype=np.float64)
    except (IndexError, ValueError) as e:
        if isinstance(e, BvhError):
            raise
        raise BvhError(f"{path}: malformed BVH ({e})") from None
    n_channels = sum(len(c) for c in channels)
    if n_channels == 0 or values.size != n_frames * n_channels:
        raise BvhError(f"{path}: expected {n_frames} frames x {n_channels} channels, got {values.size} numbers")
    if frame_time <= 0:
        raise BvhError(f"{path}: frame time must be positive, got {frame_time}")
    return Bvh(str(path), names, parents, np.array(offsets), channels, frame_time, values.reshape(n_frames, n_channels))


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
    """
    n_frames = bvh.motion.shape[0]
    quats = np.zeros((n_frames, len(bvh.names), 4))
    quats[..., 0] = 1.0
    root = np.zeros((n_frames, 3))
    col = 0
    for j, chans in enumerate(bvh.channels):
        for c in chans:
            values = bvh.motion[:, col]
            col += 1
            axis = c[0].lower()
            if c.lower().endswith("rotation"):
                quats[:, j] = qmul(quats[:, j], qaxis(axis, np.radians(values)))
            elif c.lower().endswith("position") and bvh.parents[j] < 0:
                root[:, "xyz".index(axis)] = values
    return root, quats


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
        fps: output frame rate (rotations slerp-resampled before forward kinematics).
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
    root, quats = local_rotations(bvh)
    times = np.arange(len(root)) * float(snap_frame_time(bvh.frame_time))  # (F,)
    root, quats = resample(times, root, quats, fps)  # (T, 3), (T, J, 4)
    world = forward_kinematics(bvh.parents, bvh.offsets * scale, quats, root * scale)  # (T, Jbvh, 3)
    notes = [f"units {unit} (x{scale:g} m)", f"{len(times)} frames at {1.0 / bvh.frame_time:.1f} fps"]
    return Take(Path(path).name, world[:, index], fps, notes)
