"""MoGlow locomotion `.npz` files (key `clips`, (N, F, 66) for cmu21) read into our representation.

Columns 0-62 are 21 joints x (x, y, z) in the character's floor-level frame (facing +z, left +x),
63 lateral and 64 forward root velocity, 65 turning velocity, at 20 fps. The published files
differ from docs/CONTRACTS.md in two ways (docs/EVALUATION.md, "MoGlow data format"):
- units: the CMU/Holden unit (x 0.056444 m), not metres;
- root velocity: the displacement from frame t to t+1 is expressed in frame t+1's heading, and
  the turning velocity is h_t - h_{t+1} (> 0 turns right), where ours uses frame t's heading
  and h_{t+1} - h_t.
`read_moglow` converts both. A file that carries our `skeleton` metadata (a prepared file) is
already in our convention and takes its unit from that skeleton. Clips longer than the target
length are cut again into windows (50 % overlap); each source clip is its own segment (the file
does not say which clips share a take, so splits of such a file can only be by clip).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.data.bvh import TYPICAL_LEG_M, UNITS
from model.data.clips import clip_starts
from model.runtime.trajectory import rotate, wrap_angle
from model.skeleton import CMU21, Skeleton


class MoGlowError(ValueError):
    """A MoGlow .npz that cannot be read; the message names the file."""


def read_moglow(
    path: str | Path, skeleton: Skeleton = CMU21, length: int = 80, hop: int = 40, units: str | float = "auto"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a MoGlow locomotion .npz into the CONTRACTS representation (metres, frame-t controls).

    Args:
        path: the .npz with key `clips` of shape (N, F, 3J + 3).
        skeleton: the clips' skeleton (cmu21 for the MoGlow data).
        length, hop: output clip length and hop in frames.
        units: "auto" (the file's `skeleton` unit when it has one, else the unit of
            model.data.bvh.UNITS that makes the measured leg closest to 0.85 m), a UNITS name
            ("cmu" for the published data) or metres per file unit.
    Returns:
        clips (M, length, 3J + 3) float32, the source clip index of each (M,) and its start frame (M,).
    Raises:
        MoGlowError: unreadable file, no `clips` key, a width that does not fit the skeleton, or bad units.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "clips" not in z.files:
                raise MoGlowError(f"{path}: no 'clips' array (keys: {z.files})")
            data = np.asarray(z["clips"], dtype=np.float64)
            file_unit_cm = float(json.loads(str(z["skeleton"])).get("unit_cm", 100.0)) if "skeleton" in z.files else None
    except (OSError, ValueError, KeyError) as e:
        if isinstance(e, MoGlowError):
            raise
        raise MoGlowError(f"{path}: cannot read as .npz ({e})") from None
    width = skeleton.pose_dim + 3
    if data.ndim != 3 or data.shape[-1] != width:
        raise MoGlowError(f"{path}: 'clips' must be (N, F, {width}) for skeleton {skeleton.name}, got {data.shape}")
    scale = metres_per_unit(data, skeleton, units, file_unit_cm, path)
    data = data * scale  # positions and (dx, dz); dr (radians) is restored below
    if file_unit_cm is None:  # the published layout: convert its root velocity to ours
        data[..., skeleton.pose_dim :] = controls_from_moglow(data[..., skeleton.pose_dim :] / [1.0, 1.0, scale])
    else:
        data[..., -1] /= scale
    clips, index, starts = [], [], []
    for i, clip in enumerate(data.astype(np.float32)):
        for s in clip_starts(len(clip), length, hop):
            clips.append(clip[s : s + length])
            index.append(i)
            starts.append(s)
    out = np.stack(clips) if clips else np.zeros((0, length, width), dtype=np.float32)
    return out, np.asarray(index, dtype=np.int64), np.asarray(starts, dtype=np.int64)


def controls_from_moglow(controls: np.ndarray) -> np.ndarray:
    """MoGlow root velocity (..., 3) -> CONTRACTS controls (same length unit).

    MoGlow: world step (X, Z)_{t+1} - (X, Z)_t = R(h_{t+1})·(dx, dz) and dr = h_t - h_{t+1}.
    Ours: the same step = R(h_t)·(dx', dz') and dr' = h_{t+1} - h_t, so dr' = -dr and
    (dx', dz') = R(h_{t+1} - h_t)·(dx, dz) = R(dr')·(dx, dz).
    """
    c = np.asarray(controls, dtype=np.float64)
    dr = wrap_angle(-c[..., 2])
    dx, dz = rotate(dr, c[..., 0], c[..., 1])
    return np.stack([dx, dz, dr], axis=-1)


def controls_to_moglow(controls: np.ndarray) -> np.ndarray:
    """The inverse of ``controls_from_moglow``: CONTRACTS controls (..., 3) -> MoGlow root velocity."""
    c = np.asarray(controls, dtype=np.float64)
    dx, dz = rotate(-c[..., 2], c[..., 0], c[..., 1])
    return np.stack([dx, dz, wrap_angle(-c[..., 2])], axis=-1)


def leg_length(clips: np.ndarray, skeleton: Skeleton) -> float:
    """Median hip-knee-ankle length (file units) over every frame of clips (N, F, 3J + 3)."""
    heel = skeleton.heels[0]
    knee = skeleton.parents[heel]
    hip = skeleton.parents[knee]
    p = clips[..., : skeleton.pose_dim].reshape(-1, skeleton.num_joints, 3)
    leg = np.linalg.norm(p[:, heel] - p[:, knee], axis=-1) + np.linalg.norm(p[:, knee] - p[:, hip], axis=-1)
    return float(np.median(leg)) if len(leg) else 0.0


def metres_per_unit(clips: np.ndarray, skeleton: Skeleton, units: str | float, file_unit_cm: float | None,
                    path: Path) -> float:
    """Metres per file unit: explicit ``units``, else the file's skeleton, else detected from the leg."""
    if isinstance(units, (int, float)) and not isinstance(units, bool):
        if not units > 0:
            raise MoGlowError(f"{path}: units must be > 0 metres per unit, got {units}")
        return float(units)
    if units != "auto":
        if units not in UNITS:
            raise MoGlowError(f"{path}: unknown units {units!r} (expected auto, {', '.join(UNITS)} or a number)")
        return UNITS[units]
    if file_unit_cm is not None:
        return file_unit_cm / 100.0
    leg = leg_length(clips, skeleton)
    if not leg > 0:
        raise MoGlowError(f"{path}: zero leg length, cannot detect units (pass units=...)")
    return UNITS[min(UNITS, key=lambda u: abs(np.log(leg * UNITS[u] / TYPICAL_LEG_M)))]
