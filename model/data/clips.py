"""Clips: slicing takes into overlapping windows, mirror / time-reversal augmentation, splits.

A clip is (F, 3J + 3): poses then controls [dx, dz, dr] (docs/CONTRACTS.md).
"""

from __future__ import annotations

import zlib

import numpy as np

from model.data.dataset import PreparedData
from model.runtime.trajectory import reverse_controls
from model.skeleton import Skeleton

CLIP_SECONDS = 4.0
OVERLAP = 0.5


def clip_starts(num_frames: int, length: int, hop: int, tail: bool = False) -> np.ndarray:
    """Start frames of every full window of `length` frames taken every `hop` frames.

    With `tail`, when the last regular window stops short of the take's end, one more window
    ends exactly at the last frame (start `num_frames - length`), so the take's end is covered.
    A take shorter than `length` gives nothing either way.
    """
    if num_frames < length:
        return np.zeros(0, dtype=np.int64)
    starts = np.arange(0, num_frames - length + 1, hop, dtype=np.int64)
    if tail and starts[-1] + length < num_frames:
        starts = np.append(starts, np.int64(num_frames - length))
    return starts


def slice_clips(
    poses: np.ndarray, controls: np.ndarray, length: int = 80, hop: int = 40, tail: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Cut a take into clips of `length` frames every `hop` frames (default: 4 s at 20 fps, 50 % overlap).

    Controls are cut from the take and then, as CONTRACTS requires, each clip's last frame
    repeats its previous control (a clip does not know the frame after it). `tail`: one more
    clip aligned to the take's end when the hops miss it (`clip_starts`).

    Args:
        poses: (T, P) and controls: (T, 3) of one take.
    Returns:
        clips (N, length, P + 3) float32 and their start frames (N,).
    """
    starts = clip_starts(len(poses), length, hop, tail)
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


def _check_fractions(fractions: tuple[float, float, float]) -> None:
    if len(fractions) != 3 or abs(sum(fractions) - 1.0) > 1e-6 or min(fractions) < 0:
        raise ValueError(f"fractions must be three non-negative numbers summing to 1, got {fractions}")


def _assign_group(counts: np.ndarray, fractions: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """Part (0 train, 1 val, 2 test) of each of one group's segments, given their clip counts (S,).

    Segments are shuffled; test, then validation, take them in shuffled order while a segment
    brings the part's clip count closer to its share (fraction x the group's clips) than it was
    (so a part may overshoot by less than it would otherwise undershoot). With 3 or more segments
    a part with a positive fraction that got nothing takes the next segment; training always
    keeps one.
    """
    part = np.zeros(len(counts), dtype=np.int64)
    free = list(rng.permutation(len(counts)))  # shuffled positions of unassigned segments
    total = counts.sum()
    for p, reserve in ((2, 1 + (fractions[1] > 0)), (1, 1)):
        want, got = fractions[p] * total, 0.0
        if fractions[p] <= 0:
            continue
        for k in list(free):
            if len(free) > reserve and got + counts[k] / 2.0 <= want:
                part[k], got = p, got + counts[k]
                free.remove(k)
        if got == 0 and len(counts) >= 3 and len(free) > reserve:
            k = free.pop(0)
            part[k] = p
    return part


def split_stratified(
    segment: np.ndarray,
    group: np.ndarray,
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split clips into train / validation / test by segment, within each group.

    Every group (e.g. f"{content}/{style}") splits its own segments, so each part gets about its
    fraction of that group's clips and every group with >= 3 segments has at least one segment
    in validation and in test (when their fractions are positive). A group's segments are
    shuffled by a generator seeded with (seed, crc32 of the group's name): a group's split does
    not depend on the other groups. Deterministic for a seed.

    Args:
        segment: (N,) segment index of each clip.
        group: (N,) label of each clip, constant within a segment.
        fractions: (train, validation, test), summing to 1.
    Returns:
        Index arrays (train, validation, test) into the N clips, each sorted.
    Raises:
        ValueError: bad fractions, lengths that differ, or a segment whose clips have two groups.
    """
    segment, group = np.asarray(segment), np.asarray(group).astype(str)
    _check_fractions(fractions)
    if segment.shape != group.shape:
        raise ValueError(f"segment {segment.shape} and group {group.shape} must have one entry per clip")
    ids, first, inverse, counts = np.unique(segment, return_index=True, return_inverse=True, return_counts=True)
    seg_group = group[first]  # (S,) group of each segment
    mixed = np.flatnonzero(seg_group[inverse] != group)
    if len(mixed):
        raise ValueError(
            f"segment {segment[mixed[0]]} has clips of groups {seg_group[inverse[mixed[0]]]!r} and {group[mixed[0]]!r}"
        )
    part = np.zeros(len(ids), dtype=np.int64)  # (S,) part of each segment
    for name in np.unique(seg_group):
        members = np.flatnonzero(seg_group == name)
        rng = np.random.default_rng([seed, zlib.crc32(str(name).encode())])
        part[members] = _assign_group(counts[members], fractions, rng)
    clip_part = part[inverse]  # (N,)
    return tuple(np.flatnonzero(clip_part == p) for p in range(3))  # type: ignore[return-value]


def clip_groups(data: PreparedData) -> np.ndarray | None:
    """(N,) "content/style" label of each clip (or the one label present), None without labels."""
    labels = [x for x in (data.content, data.style) if x is not None]
    if not labels:
        return None
    return np.asarray(["/".join(v) for v in zip(*[np.asarray(x).astype(str) for x in labels])])


def split_data(
    data: PreparedData, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Train / validation / test clip indices of a prepared file, whole segments each.

    With style or content labels, `split_stratified` over groups "content/style"; without,
    `split(data.segment, fractions, seed)`.
    """
    groups = clip_groups(data)
    if groups is None:
        return split(data.segment, fractions, seed)
    return split_stratified(data.segment, groups, fractions, seed)
