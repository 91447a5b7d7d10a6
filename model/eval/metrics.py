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


# A curve "has not peaked" when its maximum is first reached in this last fraction of the sweep
# (from 37 cm/s on the default 1..40 sweep) and it never comes down after it.
NOT_PEAKED_TAIL = 0.1


def curve_peaked(totals: np.ndarray, tail: float = NOT_PEAKED_TAIL) -> bool:
    """Whether a footstep curve (totals over the sweep) peaked inside the sweep.

    Not peaked: the maximum is first reached within the last ``tail`` of the sweep (at least its
    last tolerance) and the curve stays at it to the end: the count was still rising when the
    sweep stopped, so f_max, v_tol^95 and f_est depend on where it stops. A curve flat from the
    start (heels exactly still, as in forward-kinematics test data) has peaked. An all-zero curve
    (no footstep) counts as not peaked.
    """
    t = np.asarray(totals, dtype=np.float64)
    if t.size == 0 or t.max() <= 0:
        return False
    first = int(np.argmax(t >= t.max()))
    tail_start = t.size - max(1, int(np.ceil(tail * t.size)))
    return not (first >= tail_start and bool(np.all(t[first:] >= t.max())))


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

    @property
    def peaked(self) -> bool:
        """False when the curve has not peaked by the sweep's end (``curve_peaked``): f_max,
        v_tol^95 and f_est are then set by where the sweep stops."""
        return curve_peaked(self.curve)

    def to_dict(self) -> dict:
        return {
            "f_est": int(self.f_est),
            "v_tol95": _num(self.v_tol95),
            "mu": _num(self.mu),
            "sigma": _num(self.sigma),
            "f_max": int(self.f_max),
            "f_est_per_clip": [int(c) for c in self.per_clip],
            "peaked": self.peaked,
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


BONE_OFF = 0.15  # a frame is "off" when some bone is more than 15% off its recorded length


def frame_bone_errors(poses: np.ndarray, reference: np.ndarray, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Worst relative bone error of every frame, and which bone it is.

    Args:
        poses: ``(N, T, 3J)`` frames to measure. reference: ``(N, B)`` (or ``(B,)``) recorded
            lengths in cm (``reference_bone_lengths``).
    Returns:
        ``(err, bone)``, both ``(N, T)``: ``err = max_b |L_b - L_ref,b| / L_ref,b`` (0.15 = 15% off)
        and the index (``skeleton.bones()`` order) of the bone that gives it.
    """
    lengths = bone_lengths(positions(poses), skeleton)  # (N, T, B)
    ref = np.asarray(reference, dtype=np.float64)
    ref = ref[:, None, :] if ref.ndim == 2 else ref
    rel = np.abs(lengths - ref) / np.maximum(ref, 1e-9)  # (N, T, B)
    return rel.max(axis=-1), rel.argmax(axis=-1)


def bone_frame_summary(frame_err: np.ndarray, threshold: float = BONE_OFF) -> dict[str, float]:
    """``bones_off_15``: the fraction of frames whose worst bone is more than ``threshold`` off;
    ``bone_worst``: the largest relative bone error of any frame. ``frame_err`` from
    ``frame_bone_errors`` (any shape)."""
    e = np.asarray(frame_err, dtype=np.float64)
    if e.size == 0:
        return {"bones_off_15": float("nan"), "bone_worst": float("nan")}
    return {"bones_off_15": float((e > threshold).mean()), "bone_worst": float(e.max())}


def worst_frames(frame_err: np.ndarray, n: int = 4) -> list[tuple[int, ...]]:
    """Index tuples of the ``n`` largest entries of ``frame_err`` (any shape), largest first."""
    e = np.asarray(frame_err, dtype=np.float64)
    order = np.argsort(-e, axis=None, kind="stable")[: max(0, n)]
    return [tuple(int(i) for i in np.unravel_index(o, e.shape)) for o in order]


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


# Foot skating as the field defines it (docs/EVALUATION.md, "Foot skating"). Each takes world
# positions ``(..., T, J, 3)`` in skeleton units (y up, the data's floor at y = 0) and uses the
# skeleton's toe joints (``Skeleton.toes``; the ankles for humanoid3d, which has no toes).
CAMDM_CONTACT_CM = 1.0  # a toe touches the ground below 1 cm (after grounding on the lowest toe)
GMD_HEIGHT_CM = 5.0  # a foot is low below 5 cm, in both frames of a speed sample
GMD_SPEED_CM_S = 50.0  # ... and skates above 0.5 m/s, instantaneous and 5-frame average
GMD_WINDOW = 5
DART_HEIGHT_CM = 3.0  # height scale of DART's weight 2 - 2^clamp(h / 3 cm, 0, 1)


def _toes(world: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(M, T, F, 3) toe positions in cm, every leading axis folded into M."""
    w = np.asarray(world, dtype=np.float64)
    toes = w[..., list(skeleton.toes), :] * skeleton.unit_cm
    return toes.reshape((-1,) + toes.shape[-3:])


def skate_camdm(world: np.ndarray, skeleton: Skeleton, contact_cm: float = CAMDM_CONTACT_CM) -> float:
    """CAMDM's foot sliding: horizontal toe displacement while in contact over root displacement.

    Per motion, heights are taken above the lowest toe of the whole motion; a toe is in contact
    at frame t when its height there is below ``contact_cm``; its displacement is the horizontal
    distance from frame t to t + 1. Score = mean displacement of contacting toes / mean per-frame
    horizontal displacement of the root (joint 0) over all frames. Dimensionless; NaN when no toe
    ever touches or the root never moves.
    """
    w = np.asarray(world, dtype=np.float64)
    toes = _toes(w, skeleton)  # (M, T, F, 3) cm
    root = (w[..., 0, :] * skeleton.unit_cm).reshape((-1,) + w.shape[-3:-2] + (3,))  # (M, T, 3)
    h = toes[..., 1] - toes[..., 1].min(axis=(1, 2), keepdims=True)  # (M, T, F) above the lowest toe
    disp = np.linalg.norm(np.diff(toes[..., [0, 2]], axis=1), axis=-1)  # (M, T-1, F)
    contact = h[:, :-1] < contact_cm
    root_disp = np.linalg.norm(np.diff(root[..., [0, 2]], axis=1), axis=-1)  # (M, T-1)
    if not contact.any() or root_disp.size == 0 or root_disp.mean() <= 0:
        return float("nan")
    return float(disp[contact].mean() / root_disp.mean())


def _centred_mean(x: np.ndarray, size: int) -> np.ndarray:
    """Mean over a centred window of ``size`` samples along axis 1, zeros beyond the ends (as
    ``scipy.ndimage.uniform_filter1d(mode="constant")``, which GMD uses)."""
    pad = [(0, 0)] * x.ndim
    pad[1] = (size // 2, size - 1 - size // 2)
    c = np.cumsum(np.pad(x, pad), axis=1)
    c = np.concatenate([np.zeros_like(c[:, :1]), c], axis=1)
    return (c[:, size:] - c[:, :-size]) / size


def skate_gmd(world: np.ndarray, skeleton: Skeleton, fps: float, height_cm: float = GMD_HEIGHT_CM,
              speed_cm_s: float = GMD_SPEED_CM_S, window: int = GMD_WINDOW) -> float:
    """GMD's skating ratio: the fraction of speed samples in which either foot skates.

    A foot skates at sample t (frames t, t + 1) when it is below ``height_cm`` (y above the
    data's floor) in both frames and its horizontal speed is above ``speed_cm_s`` both at t and
    averaged over a centred ``window``-sample window. GMD's feet are its toes at 20 fps.
    """
    toes = _toes(world, skeleton)  # (M, T, F, 3)
    if toes.shape[1] < 2:
        return float("nan")
    speed = np.linalg.norm(np.diff(toes[..., [0, 2]], axis=1), axis=-1) * fps  # (M, T-1, F) cm/s
    avg = _centred_mean(speed, window)
    y = toes[..., 1]
    low = (y[:, :-1] < height_cm) & (y[:, 1:] < height_cm)
    skating = low & (speed > speed_cm_s) & (avg > speed_cm_s)
    return float(skating.any(axis=-1).mean())


def skate_dart(world: np.ndarray, skeleton: Skeleton, fps: float, height_cm: float = DART_HEIGHT_CM) -> float:
    """DART's foot skating (m/s): per toe and speed sample, the horizontal displacement times
    ``2 - 2^clamp(h / height_cm, 0, 1)`` (h: the height in the later frame above the data's floor;
    weight 1 on the floor, 0 from ``height_cm`` up), averaged over samples and toes, times fps."""
    toes = _toes(world, skeleton)  # (M, T, F, 3) cm
    if toes.shape[1] < 2:
        return float("nan")
    disp = np.linalg.norm(np.diff(toes[..., [0, 2]], axis=1), axis=-1)  # (M, T-1, F) cm
    weight = 2.0 - 2.0 ** np.clip(toes[:, 1:, :, 1] / height_cm, 0.0, 1.0)
    return float((disp * weight).mean() * fps / 100.0)


def jerk(world: np.ndarray, unit_cm: float, fps: float) -> float:
    """DART's jerk (m/s^3): the mean norm of the third finite difference of every joint's
    position, times fps^3. ``world``: ``(..., T, J, 3)``; NaN with fewer than 4 frames."""
    w = np.asarray(world, dtype=np.float64)
    if w.shape[-3] < 4:
        return float("nan")
    d3 = np.diff(w, n=3, axis=-3)
    return float(np.linalg.norm(d3, axis=-1).mean() * unit_cm / 100.0 * fps**3)


# ---------------------------------------------------------------------------------------------
# Footstep rate over time (the long-rollout check)


# Stances, for a footstep rate that mocap jitter does not inflate: a heel below 8 cm/s for at
# least 3 frames (150 ms at 20 fps). Recorded heels dip below 3 cm/s for one or two frames several
# times in one stance, so runs at v_tol^95 with no minimum length count those dips as footsteps.
STANCE_V_TOL_CM_S = 8.0
STANCE_MIN_FRAMES = 3


def footstep_onsets(speeds: np.ndarray, v_tol: float, min_frames: int = 1) -> np.ndarray:
    """Where footsteps start: ``(N, T', H)`` bool, True at the first sample of every footstep.

    A footstep is a run of at least ``min_frames`` samples below ``v_tol`` (as ``footstep_sweep``
    counts them), with two differences at the window's edges. A run that touches the window's
    start began before it and is left out: counting it (as f_est does) would add about one
    footstep per heel and clip whatever the clip's length, so the rate of short recorded clips
    would be biased up against long rollouts. A run cut by the window's end began inside it and
    counts whatever its length so far (``footstep_sweep`` requires ``min_frames`` of it too).
    """
    s = np.asarray(speeds, dtype=np.float64)
    if s.ndim != 3:
        raise ValueError(f"speeds: expected (clips, samples, heels), got shape {s.shape}")
    n, length, h = s.shape
    below = np.moveaxis(s < v_tol, 2, 1).reshape(n * h, length)
    rows, start, end = _runs(below)
    keep = (((end - start) >= min_frames) | (end == length)) & (start > 0)
    out = np.zeros((n * h, length), bool)
    out[rows[keep], start[keep]] = True
    return np.moveaxis(out.reshape(n, h, length), 1, 2)


def footstep_rate(onsets: np.ndarray, fps: float) -> float:
    """Footsteps per second (both heels) over ``(N, T', H)`` onsets: total / (N * T' / fps)."""
    o = np.asarray(onsets, bool)
    if o.shape[1] == 0:
        return float("nan")
    return float(o.sum() / (o.shape[0] * o.shape[1] / fps))


def windowed_footstep_rate(onsets: np.ndarray, fps: float, window_s: float = 4.0,
                           step_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Footstep rate in sliding windows: ``(starts, rates)``.

    Window w covers samples ``[round(w * step_s * fps), + round(window_s * fps))``; windows that
    would run past the end are left out. ``starts`` (W,) in seconds; ``rates`` (N, W) footsteps per
    second per row (both heels).
    """
    o = np.asarray(onsets, bool)
    n, length, _ = o.shape
    width, stride = int(round(window_s * fps)), int(round(step_s * fps))
    if width < 1 or stride < 1:
        raise ValueError(f"window {window_s} s / step {step_s} s: both must be at least one frame at {fps:g} fps")
    begins = np.arange(0, length - width + 1, stride)
    per = o.sum(axis=2)  # (N, T')
    c = np.concatenate([np.zeros((n, 1)), np.cumsum(per, axis=1)], axis=1)
    counts = c[:, begins + width] - c[:, begins]  # (N, W)
    return begins / fps, counts / (width / fps)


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
