"""DeepMimic motion reader (`humanoid3d` JSON clips: 44 numbers per frame).

Frame layout: [duration s, root position xyz (m, world), root quaternion wxyz (world), then per
joint in character order: a wxyz quaternion (spherical joints) or one angle in radians about the
joint's local z axis (revolute knees and elbows); the fixed wrists have no numbers]. Positions are
obtained by forward kinematics on the character file's attach offsets (metres).

Looped clips ("Loop": "wrap") are single cycles whose last frame is the first pose again, moved
and turned by one cycle's root displacement. They are tiled into a take of `loop_seconds`
(default 12 s: five 4 s clips at 50 % overlap): each new cycle is the previous one carried by the
rigid ground motion (yaw about y, then horizontal translation) that takes the cycle's first root
onto its last, so straight cycles continue in a line and turning cycles keep turning on a circle.
Because the captured last frame differs slightly from the first (up to ~50 degrees in one joint of
pybullet's turn_right0), that residual is spread linearly over the cycle (per joint, by slerp) so
the seam between cycles is continuous.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.motion import Take
from model.data.rotations import (
    forward_kinematics,
    qaxis,
    qconj,
    qmul,
    qnormalize,
    qrot,
    qslerp,
    resample,
    snap_frame_time,
    yaw_quat,
)
from model.skeleton import HUMANOID3D

DEFAULT_LOOP_SECONDS = 12.0


class DeepMimicError(ValueError):
    """A DeepMimic file that cannot be read; the message names the file."""


@dataclass(frozen=True)
class Character:
    """A DeepMimic character: joints in file order, their parents, types and attach offsets (J, 3)."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    types: tuple[str, ...]
    offsets: np.ndarray

    def dofs(self) -> list[int]:
        """Numbers per joint in a frame (root: 7 = position + quaternion)."""
        return [7 if p < 0 else {"spherical": 4, "revolute": 1, "fixed": 0}[t] for p, t in zip(self.parents, self.types)]


# data/mocap/skeletons/deepmimic_humanoid3d.txt (DeepMimic data/characters/humanoid3d.txt), joints
# (name, parent, type, attach xyz); a test checks this table against the file.
_HUMANOID3D_JOINTS = (
    ("root", -1, "none", (0.0, 0.0, 0.0)),
    ("chest", 0, "spherical", (0.0, 0.236151, 0.0)),
    ("neck", 1, "spherical", (0.0, 0.223894, 0.0)),
    ("right_hip", 0, "spherical", (0.0, 0.0, 0.084887)),
    ("right_knee", 3, "revolute", (0.0, -0.421546, 0.0)),
    ("right_ankle", 4, "spherical", (0.0, -0.40987, 0.0)),
    ("right_shoulder", 1, "spherical", (-0.02405, 0.2435, 0.18311)),
    ("right_elbow", 6, "revolute", (0.0, -0.274788, 0.0)),
    ("right_wrist", 7, "fixed", (0.0, -0.258947, 0.0)),
    ("left_hip", 0, "spherical", (0.0, 0.0, -0.084887)),
    ("left_knee", 9, "revolute", (0.0, -0.421546, 0.0)),
    ("left_ankle", 10, "spherical", (0.0, -0.40987, 0.0)),
    ("left_shoulder", 1, "spherical", (-0.02405, 0.2435, -0.18311)),
    ("left_elbow", 12, "revolute", (0.0, -0.274788, 0.0)),
    ("left_wrist", 13, "fixed", (0.0, -0.258947, 0.0)),
)
HUMANOID3D_CHARACTER = Character(
    names=tuple(j[0] for j in _HUMANOID3D_JOINTS),
    parents=tuple(j[1] for j in _HUMANOID3D_JOINTS),
    types=tuple(j[2] for j in _HUMANOID3D_JOINTS),
    offsets=np.array([j[3] for j in _HUMANOID3D_JOINTS]),
)


def load_character(path: str | Path) -> Character:
    """Read a DeepMimic character file (JSON with Skeleton.Joints). Attach rotations must be zero."""
    path = Path(path)
    try:
        joints = json.loads(path.read_text())["Skeleton"]["Joints"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DeepMimicError(f"{path}: not a DeepMimic character file ({e})") from None
    joints = sorted(joints, key=lambda j: j["ID"])
    for j in joints:
        if any(float(j.get(k, 0.0)) != 0.0 for k in ("AttachThetaX", "AttachThetaY", "AttachThetaZ")):
            raise DeepMimicError(f"{path}: joint {j['Name']!r} has an attach rotation, which is not supported")
    return Character(
        names=tuple(j["Name"] for j in joints),
        parents=tuple(int(j["Parent"]) for j in joints),
        types=tuple("none" if int(j["Parent"]) < 0 else j["Type"] for j in joints),
        offsets=np.array([[j["AttachX"], j["AttachY"], j["AttachZ"]] for j in joints], dtype=np.float64),
    )


def load_frames(path: str | Path, character: Character = HUMANOID3D_CHARACTER) -> tuple[np.ndarray, bool]:
    """The frame table (F, 1 + dofs) of a DeepMimic motion file and whether it loops ("wrap")."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        frames = np.asarray(data["Frames"], dtype=np.float64)
        loop = str(data.get("Loop", "none")).lower() == "wrap"
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DeepMimicError(f"{path}: not a DeepMimic motion file ({e})") from None
    width = 1 + sum(character.dofs())
    if frames.ndim != 2 or frames.shape[1] != width or len(frames) < 2:
        raise DeepMimicError(f"{path}: expected at least 2 frames of {width} numbers, got shape {frames.shape}")
    if np.any(frames[:-1, 0] <= 0):
        raise DeepMimicError(f"{path}: frame durations must be positive")
    return frames, loop


def frames_to_rotations(frames: np.ndarray, character: Character) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample times (F,), root positions (F, 3) and local quaternions (F, J, 4) of a frame table.

    Revolute joints become rotations about their local z axis, fixed joints the identity.
    """
    times = np.concatenate([[0.0], np.cumsum(snap_frame_time(frames[:-1, 0]))])  # (F,) frame i lasts frames[i, 0]
    root = frames[:, 1:4].copy()
    quats = np.zeros((len(frames), len(character.names), 4))
    quats[..., 0] = 1.0
    col = 4
    for j, (n, kind) in enumerate(zip(character.dofs(), character.types)):
        if j == 0:
            quats[:, 0] = frames[:, col : col + 4]
            col += 4
        elif n == 4:
            quats[:, j] = frames[:, col : col + 4]
            col += 4
        elif n == 1:
            quats[:, j] = qaxis("z", frames[:, col])
            col += 1
    return times, root, qnormalize(quats)


def root_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw about +y (radians) of DeepMimic root rotations (..., 4): the character faces +x at rest."""
    fwd = qrot(q, np.array([1.0, 0.0, 0.0]))
    return np.arctan2(-fwd[..., 2], fwd[..., 0])  # R_y(a) maps +x to (cos a, 0, -sin a)


def tile_cycle(
    times: np.ndarray, root: np.ndarray, quats: np.ndarray, seconds: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Repeat one looped cycle (frame F-1 = frame 0 carried by the cycle's root motion) to >= `seconds`.

    Args: times (F,), root (F, 3), quats (F, J, 4) of the cycle (root rotation world-space).
    Returns: times, root, quats of the tiled take and the number of cycles used.
    """
    n = len(times)
    period = float(times[-1] - times[0])
    cycles = max(1, math.ceil(seconds / period - 1e-6))  # 96 x (1/24) s is 4 s, not a bit less
    alpha = np.linspace(0.0, 1.0, n)  # (F,) share of the seam residual removed at each frame

    # split the root rotation into yaw (carried by the cycle transform) and the rest (tilt)
    yaw = root_yaw(quats[:, 0])  # (F,)
    rest = qmul(qconj(yaw_quat(yaw)), quats[:, 0])  # (F, 4)
    local = quats.copy()
    local[:, 0] = rest
    # spread the residual q_last^-1 q_first over the cycle so the last frame equals the first
    residual = qmul(qconj(local[-1]), local[0])  # (J, 4)
    identity = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), local.shape)
    corr = qslerp(identity, np.broadcast_to(residual, local.shape), np.broadcast_to(alpha[:, None], local.shape[:2]))
    local = qmul(local, corr)  # (F, J, 4)
    root = root.copy()
    root[:, 1] += alpha * (root[0, 1] - root[-1, 1])

    # the rigid ground motion of one cycle: rotate by dyaw about frame 0's root, move to frame F-1's
    dyaw = float(yaw[-1] - yaw[0])
    pivot = root[0] * np.array([1.0, 0.0, 1.0])
    shift = root[-1] * np.array([1.0, 0.0, 1.0])
    qd = yaw_quat(dyaw)

    t_out, r_out, yaw_out, l_out = [times], [root], [yaw], [local]
    r, y = root, yaw
    for k in range(1, cycles):
        r = qrot(qd, r - pivot) + shift  # (F, 3) carried by one more cycle
        y = y + dyaw
        t_out.append(times[1:] + k * period)
        r_out.append(r[1:])
        yaw_out.append(y[1:])
        l_out.append(local[1:])
        pivot, shift = r[0] * np.array([1.0, 0.0, 1.0]), r[-1] * np.array([1.0, 0.0, 1.0])
    times = np.concatenate(t_out)
    root = np.concatenate(r_out)
    local = np.concatenate(l_out)
    yaw = np.concatenate(yaw_out)
    local[:, 0] = qmul(yaw_quat(yaw), local[:, 0])
    return times, root, local, cycles


def read_deepmimic(
    path: str | Path,
    fps: float = 20.0,
    character: Character = HUMANOID3D_CHARACTER,
    loop_seconds: float = DEFAULT_LOOP_SECONDS,
) -> Take:
    """Read a DeepMimic motion as a Take of `humanoid3d` joint positions (metres, y up) at `fps`.

    Args:
        path: a DeepMimic .txt (JSON) motion.
        fps: output frame rate (rotations slerp-resampled before forward kinematics).
        character: joint offsets and types (default: the humanoid3d character file's).
        loop_seconds: a "wrap" cycle is tiled to at least this long (0 keeps the single cycle).
    Raises:
        DeepMimicError: unreadable or malformed file (the message names it).
    """
    if tuple(character.names) != HUMANOID3D.joints:
        raise DeepMimicError(f"{path}: character joints {character.names} differ from the humanoid3d skeleton")
    frames, loop = load_frames(path, character)
    times, root, quats = frames_to_rotations(frames, character)
    notes = [f"{len(frames)} frames at {1.0 / frames[0, 0]:.1f} fps"]
    if loop and loop_seconds > 0:
        times, root, quats, cycles = tile_cycle(times, root, quats, loop_seconds)
        notes.append(f"looped cycle tiled {cycles}x")
    root, quats = resample(times, root, quats, fps)  # (T, 3), (T, J, 4)
    positions = forward_kinematics(list(character.parents), character.offsets, quats, root)  # (T, J, 3)
    return Take(Path(path).name, positions, fps, notes)
