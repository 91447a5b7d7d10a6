"""Clips: slicing takes into overlapping windows, mirror / time-reversal augmentation, splits.

A clip is (F, 3J + 3): poses then controls [dx, dz, dr] (docs/CONTRACTS.md).
"""

from __future__ import annotations

import numpy as np

from model.runtime.trajectory import reverse_controls
from model.skeleton import Skeleton

CLIP_SECONDS = 4.0
OVERLAP = 0.5


def clip_starts(num_frames: int, length: int, hop: int) -> np.ndarray:
    """Start frames of every full window of `length` frames taken every `hop` frames."""
    if num_frames < length:
        return np.zeros(0, dtype=np.int64)
    return np.arange(0, num_frames - length + 1, hop, dtype=np.int64)


def slice_clips(poses: np.ndarray, controls: np.ndarray, length: int = 80, hop: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Cut a take into clips of `length` frames every `hop` frames (default: 4 s at 20 fps, 50 % overlap).

    Controls are cut from the take and then, as CONTRACTS requires, each clip's last frame
    repeats its previous control (a clip does not know the frame after it).

    Args:
        poses: (T, P) and controls: (T, 3) of one take.
    Returns:
        clips (N, length, P + 3) float32 and their start frames (N,).
    """
    starts = clip_starts(len(poses), length, hop)
    data = np.concatenate([poses, controls], axis=1)  # (T, P + 3)
    clips = np.stack([data[s : s + length] for s in starts]) if len(starts) else np.zeros((0, length, data.shape[1]))
    if len(clips):
        clips[:, -1, -3:] = clips[:, -2, -3:]
    return clips.astype(np.float32), starts


def mirror_clips(clips: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Lateral mirror of clips (..., F, 3J + 3): swap left/right joints, negate every x, dx and dr.

    The mirrored motion integrates to the world path reflected across the character's initial
    forward axis (an involution: mirroring twice is the identity).
    """
    j = skeleton.num_joints
    out = np.array(clips, copy=True)
    poses = out[..., : 3 * j].reshape(out.shape[:-1] + (j, 3))  # (..., F, J, 3) view
    poses[:] = poses[..., skeleton.mirror_permutation(), :]
    poses[..., 0] *= -1.0
    out[..., 3 * j] *= -1.0  # dx
    out[..., 3 * j + 2] *= -1.0  # dr
    return out


def reverse_clips(clips: np.ndarray, pose_dim: int) -> np.ndarray:
    """Time reversal of clips (..., F, P + 3): frames reversed, controls recomputed for the reversed path.

    The reversed take visits the same root positions and headings backwards
    (``model.runtime.trajectory.reverse_controls``); the last frame repeats its previous control.
    """
    out = np.array(clips[..., ::-1, :], copy=True)
    out[..., pose_dim:] = reverse_controls(np.asarray(clips)[..., pose_dim:])
    return out


def augment(clips: np.ndarray, skeleton: Skeleton, mirror: bool = True, reverse: bool = True) -> np.ndarray:
    """Training augmentation (paper: mirroring and time reversal): originals first, then variants.

    Args:
        clips: (N, F, 3J + 3).
    Returns:
        (N * k, F, 3J + 3), k = 1, 2 or 4: [originals, mirrored, reversed, mirrored+reversed].
    """
    out = [np.asarray(clips)]
    if mirror:
        out.append(mirror_clips(clips, skeleton))
    if reverse:
        out += [reverse_clips(c, skeleton.pose_dim) for c in list(out)]
    return np.concatenate(out, axis=0)


def split(
    segment: np.ndarray, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split clips into train / validation / test by segment (clips of one segment overlap).

    Segments are shuffled with `seed`; test, then validation, take whole segments (first fit in
    shuffled order) up to their fraction of the clips, or the smallest segment if none fits; the
    rest is training. With 3 or more segments each part gets at least one segment (when its
    fraction is positive); training always keeps one. Deterministic for a seed.

    Args:
        segment: (N,) segment index of each clip.
        fractions: (train, validation, test), summing to 1.
    Returns:
        Index arrays (train, validation, test) into the N clips, each sorted.
    """
    segment = np.asarray(segment)
    if len(fractions) != 3 or abs(sum(fractions) - 1.0) > 1e-6 or min(fractions) < 0:
        raise ValueError(f"fractions must be three non-negative numbers summing to 1, got {fractions}")
    ids, counts = np.unique(segment, return_counts=True)
    remaining = list(np.random.default_rng(seed).permutation(len(ids)))  # shuffled segment positions

    def take(fraction: float, reserve: int) -> list[int]:
        # first fit in shuffled order up to `fraction` of the clips, leaving `reserve` segments;
        # if no segment fits, the smallest one (so a positive fraction never gets nothing)
        chosen, got, want = [], 0, fraction * len(segment)
        if fraction <= 0:
            return chosen
        for k in list(remaining):
            if len(remaining) > reserve and got + counts[k] <= want:
                chosen.append(k)
                remaining.remove(k)
                got += counts[k]
        if not chosen and len(remaining) > reserve:
            k = min(remaining, key=lambda k: counts[k])
            chosen.append(k)
            remaining.remove(k)
        return chosen

    test = take(fractions[2], reserve=1 + (fractions[1] > 0))
    val = take(fractions[1], reserve=1)
    parts = (remaining, val, test)
    return tuple(np.flatnonzero(np.isin(segment, ids[p])) for p in parts)  # type: ignore[return-value]


def split_segments(segment: np.ndarray, fraction: float = 0.15, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two-way split by segment: (train, held-back) clip indices with `fraction` of the clips held back.

    The held-back part is exactly the validation part of `split(segment, (1 - f, f, 0), seed)`
    (and the test part of `split(segment, (1 - f, 0, f), seed)`), so training and evaluation that
    use the same fraction and seed hold back the same segments.
    """
    train, held, _ = split(segment, (1.0 - fraction, fraction, 0.0), seed)
    return train, held
