"""Motion quality metrics: footsteps, bone lengths, reconstruction error, foot skating, diversity.

Numpy only (never torch, never matplotlib). Every function takes motion in the data's own units
(``Skeleton.unit_cm`` centimetres per unit, ``fps`` frames per second) and returns centimetres
and seconds. The definitions, with their units and edge cases, are in ``docs/EVALUATION.md``.

Shapes: a pose sequence is ``(..., T, 3J)`` (the prepared file's layout, joint-major), a position
sequence ``(..., T, J, 3)``; leading axes are clips (and samples) and are kept where it matters.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.runtime.trajectory import frame_states, to_world
from model.skeleton import Skeleton

# Default tolerance sweep (cm/s): integers, like the paper's v_tol values (Table I: 5 and 6).
DEFAULT_V_TOLS = np.arange(1.0, 41.0, 1.0)
DEFAULT_FRACTION = 0.95
# A heel is "low" (on the floor) for the skating metric while its height is below this. The heel
# joints are ankles: a planted ankle reads 0-3 cm above the floor in the recorded humanoid3d data.
DEFAULT_SKATE_HEIGHT_CM = 2.5


# ---------------------------------------------------------------------------------------------
# World placement


def world_positions(poses: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """World positions of local poses moved along their controls' trajectory.

    Args:
        poses: ``(..., T, 3J)`` local poses. controls: ``(..., T, 3)``, the same leading axes.
    Returns:
        ``(..., T, J, 3)`` float64, same units as the poses (``model.runtime.trajectory.to_world``).
    """
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(controls, dtype=np.float64)
    lead, (T, P) = p.shape[:-2], p.shape[-2:]
    flat_p, flat_c = p.reshape(-1, T, P), c.reshape(-1, T, 3)
    out = np.stack([to_world(q, frame_states(u), np.float64) for q, u in zip(flat_p, flat_c)])
    return out.reshape(lead + (T, P // 3, 3))


def positions(poses: np.ndarray) -> np.ndarray:
    """``(..., T, 3J)`` -> ``(..., T, J, 3)`` float64 (no copy of the layout, only a reshape)."""
    p = np.asarray(poses, dtype=np.float64)
    return p.reshape(p.shape[:-1] + (-1, 3))


# ---------------------------------------------------------------------------------------------
# Footstep analysis (after MoGlow, Henter et al. 2020)


def heel_speeds(world: np.ndarray, skeleton: Skeleton, fps: float) -> np.ndarray:
    """Horizontal heel speed (cm/s) by backward differences.

    Args:
        world: ``(..., T, J, 3)`` world positions in skeleton units.
    Returns:
        ``(..., T - 1, H)``: entry t is the speed between frames t and t + 1, for each heel in
        ``skeleton.heels``.
    """
    heels = np.asarray(world)[..., list(skeleton.heels), :]  # (..., T, H, 3)
    d = np.diff(heels[..., [0, 2]], axis=-3)  # (..., T-1, H, 2): horizontal displacement
    return np.linalg.norm(d, axis=-1) * skeleton.unit_cm * fps


def _runs(below: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximal runs of True along the last axis of a 2-D bool array: (row, start, end) arrays,
    ``end`` exclusive, ordered by row then start."""
    rows, length = below.shape
    padded = np.zeros((rows, length + 2), dtype=np.int8)
    padded[:, 1:-1] = below
    edges = np.diff(padded, axis=1)  # +1 at a run's start, -1 just after its end
    r_start, start = np.nonzero(edges == 1)
    _, end = np.nonzero(edges == -1)  # same row order: runs alternate start/end within a row
    return r_start, start, end


@dataclass
class FootstepSweep:
    """Footsteps detected over a sweep of tolerances.

    ``counts[v, n]`` is the number of footsteps (both heels) of clip n at tolerance ``v_tols[v]``;
    ``durations[v]`` are the durations (s) of the footsteps at that tolerance that touch neither
    end of the analysed window (a footstep cut by the window has no known duration).
    """

    v_tols: np.ndarray  # (V,) cm/s
    counts: np.ndarray  # (V, N) int
    durations: list[np.ndarray] = field(default_factory=list)  # V arrays of seconds

    @property
    def totals(self) -> np.ndarray:
        """(V,) footsteps summed over clips: the curve of the paper's Fig. 3."""
        return self.counts.sum(axis=1)


def footstep_sweep(
    speeds: np.ndarray,
    fps: float,
    v_tols: np.ndarray = DEFAULT_V_TOLS,
    min_frames: int = 1,
) -> FootstepSweep:
    """Count footsteps at every tolerance of a sweep.

    A heel is in contact at speed sample t when ``speeds[..., t, h] < v_tol``; a footstep is a
    maximal run of contact samples at least ``min_frames`` long. Runs that touch either end of
    the window are counted as footsteps but left out of the durations.

    Args:
        speeds: ``(N, T', H)`` heel speeds in cm/s (``heel_speeds``), one row per clip.
        fps: frames per second (a footstep of k samples lasts k / fps seconds).
        v_tols: increasing tolerances in cm/s.
        min_frames: shortest run that counts as a footstep (>= 1).
    Returns:
        A ``FootstepSweep``.
    """
    if min_frames < 1:
        raise ValueError(f"min_frames must be >= 1, got {min_frames}")
    s = np.asarray(speeds, dtype=np.float64)
    if s.ndim != 3:
        raise ValueError(f"speeds: expected (clips, samples, heels), got shape {s.shape}")
    n, length, h = s.shape
    v_tols = np.asarray(v_tols, dtype=np.float64)
    series = np.moveaxis(s, 2, 1).reshape(n * h, length)  # (N*H, T'): one row per clip and heel
    below = series[None, :, :] < v_tols[:, None, None]  # (V, N*H, T')
    rows, start, end = _runs(below.reshape(len(v_tols) * n * h, length))
    keep = (end - start) >= min_frames
    rows, start, end = rows[keep], start[keep], end[keep]
    v_index, clip = rows // (n * h), (rows % (n * h)) // h
    counts = np.zeros((len(v_tols), n), dtype=np.int64)
    np.add.at(counts, (v_index, clip), 1)
    inner = (start > 0) & (end < length)
    seconds = (end - start) / float(fps)
    durations = [seconds[inner & (v_index == v)] for v in range(len(v_tols))]
    return FootstepSweep(v_tols=v_tols, counts=counts, durations=durations)


def v_tol_at_fraction(v_tols: np.ndarray, totals: np.ndarray, fraction: float = DEFAULT_FRACTION) -> float:
    """v_tol^95: the smallest tolerance of the sweep whose footstep total reaches ``fraction`` of
    the sweep's maximum total. NaN when no footstep is found anywhere in the sweep."""
    totals = np.asarray(totals, dtype=np.float64)
    peak = totals.max() if totals.size else 0.0
    if peak <= 0:
        return float("nan")
    return float(np.asarray(v_tols)[np.argmax(totals >= fraction * peak)])


@dataclass
class FootstepSummary:
    """The paper's footstep columns for one set of clips: f_est, v_tol^95, mu, sigma."""

    f_est: int  # footsteps over all clips at v_tol95
    v_tol95: float  # cm/s
    mu: float  # mean step duration (s) at v_tol95
    sigma: float  # std of the step duration (s) at v_tol95
    f_max: int  # the largest total over the sweep (the 100% of v_tol^95)
    per_clip: np.ndarray  # (N,) footsteps per clip at v_tol95
    curve: np.ndarray  # (V,) totals over the sweep
    v_tols: np.ndarray  # (V,)

    def to_dict(self) -> dict:
        return {
            "f_est": int(self.f_est),
            "v_tol95": _num(self.v_tol95),
            "mu": _num(self.mu),
            "sigma": _num(self.sigma),
            "f_max": int(self.f_max),
            "f_est_per_clip": [int(c) for c in self.per_clip],
            "curve": [int(c) for c in self.curve],
            "v_tols": [float(v) for v in self.v_tols],
        }


def footstep_analysis(
    speeds: np.ndarray,
    fps: float,
    v_tols: np.ndarray = DEFAULT_V_TOLS,
    fraction: float = DEFAULT_FRACTION,
    min_frames: int = 1,
) -> FootstepSummary:
    """Sweep the tolerance, find v_tol^95 and report the footsteps and step durations there.

    Args:
        speeds: ``(N, T', H)`` heel speeds in cm/s. fps: frames per second.
        v_tols: the sweep (cm/s). fraction: 0.95 for v_tol^95. min_frames: see ``footstep_sweep``.
    Returns:
        A ``FootstepSummary``; mu and sigma are NaN when no complete footstep is found.
    """
    sweep = footstep_sweep(speeds, fps, v_tols, min_frames)
    totals = sweep.totals
    v95 = v_tol_at_fraction(sweep.v_tols, totals, fraction)
    if np.isnan(v95):
        nan = float("nan")
        return FootstepSummary(0, nan, nan, nan, 0, np.zeros(sweep.counts.shape[1], int), totals, sweep.v_tols)
    i = int(np.nonzero(sweep.v_tols == v95)[0][0])
    d = sweep.durations[i]
    mu = float(d.mean()) if d.size else float("nan")
    sigma = float(d.std()) if d.size else float("nan")
    return FootstepSummary(
        f_est=int(totals[i]), v_tol95=v95, mu=mu, sigma=sigma, f_max=int(totals.max()),
        per_clip=sweep.counts[i].copy(), curve=totals, v_tols=sweep.v_tols,
    )


# ---------------------------------------------------------------------------------------------
# Bone lengths


def bone_lengths(pos: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Length of every bone (``skeleton.bones()`` order) in cm.

    Args:
        pos: ``(..., J, 3)`` positions in skeleton units (local or world: lengths do not care).
    Returns:
        ``(..., B)`` in cm.
    """
    bones = np.asarray(skeleton.bones(), dtype=np.int64)  # (B, 2) parent, child
    p = np.asarray(pos, dtype=np.float64)
    return np.linalg.norm(p[..., bones[:, 1], :] - p[..., bones[:, 0], :], axis=-1) * skeleton.unit_cm


def reference_bone_lengths(recorded_poses: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Per-clip reference length of every bone: its mean over the clip's recorded frames.

    Args:
        recorded_poses: ``(N, T, 3J)``.
    Returns:
        ``(N, B)`` in cm.
    """
    return bone_lengths(positions(recorded_poses), skeleton).mean(axis=-2)


def bone_length_errors(
    poses: np.ndarray,
    reference: np.ndarray,
    skeleton: Skeleton,
    bones: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """RMSE (cm) between the bone lengths of generated frames and the recorded reference.

    Args:
        poses: ``(N, T, 3J)`` the frames to measure.
        reference: ``(N, B)`` per-clip reference lengths (``reference_bone_lengths``) or ``(B,)``.
        bones: optional bool mask ``(B,)`` of the bones to include in the total.
    Returns:
        ``(rmse, per_bone)``: the RMSE over every clip, frame and included bone, and ``(B,)`` the
        RMSE of each bone over clips and frames.
    """
    lengths = bone_lengths(positions(poses), skeleton)  # (N, T, B)
    ref = np.asarray(reference, dtype=np.float64)
    ref = ref[:, None, :] if ref.ndim == 2 else ref
    sq = (lengths - ref) ** 2
    per_bone = np.sqrt(sq.reshape(-1, sq.shape[-1]).mean(axis=0))
    mask = np.ones(sq.shape[-1], bool) if bones is None else np.asarray(bones, bool)
    return float(np.sqrt(sq[..., mask].mean())), per_bone


# ---------------------------------------------------------------------------------------------
# Reconstruction, skating, diversity


def masked_rmse(pred: np.ndarray, target: np.ndarray, mask: np.ndarray, unit_cm: float) -> float:
    """RMSE (cm) over the scalar values where ``mask`` is True (e.g. the filled coordinates).

    Args:
        pred, target: same shape, skeleton units. mask: bool, broadcastable to that shape.
    Returns:
        sqrt(mean((pred - target)^2 over the masked values)) * unit_cm; NaN for an empty mask.
    """
    pred = np.asarray(pred, dtype=np.float64)
    m = np.broadcast_to(np.asarray(mask, bool), pred.shape)
    if not m.any():
        return float("nan")
    diff = pred[m] - np.asarray(target, dtype=np.float64)[m]
    return float(np.sqrt(np.mean(diff**2)) * unit_cm)


def foot_skate(
    world: np.ndarray,
    skeleton: Skeleton,
    fps: float,
    height_cm: float = DEFAULT_SKATE_HEIGHT_CM,
) -> float:
    """Mean horizontal heel speed (cm/s) while the heel is low.

    A speed sample between frames t and t + 1 counts when the heel's height (y, with the floor at
    0) is below ``height_cm`` in both frames. NaN when the heels are never low.

    Args:
        world: ``(..., T, J, 3)`` world positions in skeleton units.
    """
    w = np.asarray(world, dtype=np.float64)
    speed = heel_speeds(w, skeleton, fps)  # (..., T-1, H)
    y = w[..., list(skeleton.heels), 1] * skeleton.unit_cm  # (..., T, H)
    low = (y[..., 1:, :] < height_cm) & (y[..., :-1, :] < height_cm)
    if not low.any():
        return float("nan")
    return float(speed[low].mean())


def diversity(samples: np.ndarray, unit_cm: float) -> float:
    """Average pairwise distance (cm) between samples drawn under the same conditioning.

    The distance of two samples is their mean per-joint Euclidean distance over frames; the result
    averages it over every pair of samples and then over clips.

    Args:
        samples: ``(K, N, T, 3J)``: K samples (seeds) of N clips. K < 2 gives NaN.
    """
    p = positions(samples)  # (K, N, T, J, 3)
    k = p.shape[0]
    if k < 2:
        return float("nan")
    total, pairs = 0.0, 0
    for i in range(k):
        for j in range(i + 1, k):
            total += float(np.linalg.norm(p[i] - p[j], axis=-1).mean())
            pairs += 1
    return total / pairs * unit_cm


def right_arm_joints(skeleton: Skeleton) -> list[int]:
    """The right shoulder joint and every joint below it (the joints Table II removes)."""
    joints = [skeleton.shoulders[1]]
    for j, parent in enumerate(skeleton.parents):
        if parent in joints:
            joints.append(j)
    return joints


def bones_touching(skeleton: Skeleton, joints: list[int]) -> np.ndarray:
    """Bool mask ``(B,)`` of the bones whose child is one of ``joints``."""
    chosen = set(joints)
    return np.array([child in chosen for _, child in skeleton.bones()], dtype=bool)


def mean_std(values) -> tuple[float, float]:
    """Mean and (population) standard deviation of the finite values; NaN, NaN when none."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


def _num(x: float):
    return None if x is None or not np.isfinite(x) else float(x)
