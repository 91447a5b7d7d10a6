"""MoGlow locomotion `.npz` files (key `clips`, (N, F, 66) for cmu21): already in our representation.

Columns 0-62 are 21 joints x (x, y, z), 63 lateral dx, 64 forward dz, 65 yaw dr, at 20 fps, which
is exactly the prepared-clip layout, so the clips are read as they are. Clips longer than the
target length are cut again into windows (50 % overlap); each source clip is its own segment
(the file does not say which clips share a take, so splits of such a file can only be by clip).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.data.clips import clip_starts
from model.skeleton import CMU21, Skeleton


class MoGlowError(ValueError):
    """A MoGlow .npz that cannot be read; the message names the file."""


def read_moglow(
    path: str | Path, skeleton: Skeleton = CMU21, length: int = 80, hop: int = 40
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a MoGlow locomotion .npz.

    Args:
        path: the .npz with key `clips` of shape (N, F, 3J + 3).
        skeleton: the clips' skeleton (cmu21 for the MoGlow data).
        length, hop: output clip length and hop in frames.
    Returns:
        clips (M, length, 3J + 3) float32, the source clip index of each (M,) and its start frame (M,).
    Raises:
        MoGlowError: unreadable file, no `clips` key, or a width that does not fit the skeleton.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "clips" not in z.files:
                raise MoGlowError(f"{path}: no 'clips' array (keys: {z.files})")
            data = np.asarray(z["clips"], dtype=np.float32)
    except (OSError, ValueError) as e:
        if isinstance(e, MoGlowError):
            raise
        raise MoGlowError(f"{path}: cannot read as .npz ({e})") from None
    width = skeleton.pose_dim + 3
    if data.ndim != 3 or data.shape[-1] != width:
        raise MoGlowError(f"{path}: 'clips' must be (N, F, {width}) for skeleton {skeleton.name}, got {data.shape}")
    clips, index, starts = [], [], []
    for i, clip in enumerate(data):
        for s in clip_starts(len(clip), length, hop):
            clips.append(clip[s : s + length])
            index.append(i)
            starts.append(s)
    out = np.stack(clips) if clips else np.zeros((0, length, width), dtype=np.float32)
    return out, np.asarray(index, dtype=np.int64), np.asarray(starts, dtype=np.int64)
