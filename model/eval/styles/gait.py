"""Gait per style: root speed, cadence from alternating heel contacts and stride lengths of walking
sequences, generated against recorded."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.eval import metrics as M
from model.eval.styles.generation import VARIANTS, seed_summary

# Cadence from heel contacts: a footstep starts where a heel's speed falls below CADENCE_V_TOL for
# at least CADENCE_MIN_FRAMES speed samples (metrics.footstep_onsets). On the recorded Bandai walking
# takes of the training split the alternating-step cadence of every style is flat to within 2.5% from
# 15 to 30 cm/s (97.8 masculine .. 135 active steps/min at 20), and the strides it finds imply the root
# speed to within 4%; at 8 cm/s (the data's v_tol^95) the short stances of fast walkers are missed
# (youthful 78 instead of 113 steps/min).
CADENCE_V_TOL = 20.0
CADENCE_MIN_FRAMES = 2
CADENCE_SENSITIVITY = (15.0, 20.0, 25.0)  # recorded cadence reported at these tolerances too
SPEED_TOL = 0.15  # generated speed and cadence within +-15% of the recorded


def world_of(poses: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``(T, J, 3)`` world positions of one sequence's local poses ``(T, P)`` under its controls."""
    return M.world_positions(np.asarray(poses)[None], np.asarray(controls)[None])[0]


def root_speed(controls: np.ndarray, fps: float) -> float:
    """Mean horizontal root speed (m/s, skeleton units x fps) of controls ``(T, 3)`` (the last
    control moves out of the sequence and is not counted)."""
    c = np.asarray(controls, np.float64)[:-1]
    return float(np.hypot(c[:, 0], c[:, 1]).mean() * fps) if len(c) else float("nan")


def alternating_steps(speeds: np.ndarray, v_tol: float = CADENCE_V_TOL,
                      min_frames: int = CADENCE_MIN_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """Steps of one sequence from its heel speeds ``(T', H)`` (cm/s, ``metrics.heel_speeds``).

    Footsteps start where ``metrics.footstep_onsets`` says (a run of at least ``min_frames``
    samples below ``v_tol``; a run touching the start is left out). A step is a footstep of the
    other heel than the previous one: a heel that dips below the tolerance twice in one stance, or
    a stance of the other heel that was missed, gives no extra step. Returns ``(sample, heel)`` of
    every step in time order (simultaneous onsets in heel order).
    """
    on = M.footstep_onsets(np.asarray(speeds)[None], v_tol, min_frames)[0]  # (T', H)
    t, h = np.nonzero(on)
    order = np.lexsort((h, t))
    t, h = t[order], h[order]
    keep = np.ones(len(t), bool)
    keep[1:] = h[1:] != h[:-1]
    return t[keep], h[keep]


def steps_in(t: np.ndarray, a: int | None = None, b: int | None = None) -> tuple[int, float]:
    """``(intervals, span in samples)`` of the steps at samples ``t`` inside ``[a, b)``: the number
    of step-to-step intervals and the samples from the first to the last step."""
    t = np.asarray(t)
    if a is not None:
        t = t[(t >= a) & (t < b)]
    if len(t) < 2:
        return 0, 0.0
    return len(t) - 1, float(t[-1] - t[0])


def cadence_from(parts, fps: float) -> float:
    """Steps per minute of ``(intervals, span)`` pairs pooled: 60 fps * sum(intervals) / sum(span);
    NaN when no part has two steps."""
    n = sum(p[0] for p in parts)
    span = sum(p[1] for p in parts)
    return float(60.0 * fps * n / span) if span > 0 else float("nan")


def cadence(speeds: np.ndarray, fps: float, v_tol: float = CADENCE_V_TOL,
            min_frames: int = CADENCE_MIN_FRAMES) -> float:
    """Cadence (steps per minute) of one sequence's heel speeds ``(T', H)``: ``alternating_steps``,
    then 60 / the mean interval between consecutive steps."""
    t, _ = alternating_steps(speeds, v_tol, min_frames)
    return cadence_from([steps_in(t)], fps)


def strides(world: np.ndarray, t: np.ndarray, h: np.ndarray, skeleton) -> np.ndarray:
    """Stride lengths (m): horizontal distance between consecutive steps of the same heel.

    ``world`` ``(T, J, 3)``; ``t``, ``h`` from ``alternating_steps`` on the speeds of ``world``
    (sample t is frames t -> t + 1: the heel is placed at frame t + 1)."""
    out = []
    heels = list(skeleton.heels)
    for k in range(len(heels)):
        frames = t[h == k] + 1
        p = np.asarray(world)[frames, heels[k]][:, [0, 2]]
        out.append(np.linalg.norm(np.diff(p, axis=0), axis=1))
    return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Gait:
    """Speed, cadence and strides of a set of sequences (pooled)."""

    speed: float  # m/s, mean root speed over the sequences' frames
    cadence: float  # steps per minute
    stride: float  # m, mean stride length
    steps: int  # step intervals counted
    seconds: float  # seconds covered

    @property
    def stride_speed(self) -> float:
        """m/s the strides imply: stride length x strides per second (cadence / 120)."""
        return self.stride * self.cadence / 120.0

    def to_dict(self) -> dict:
        return {"speed_m_s": self.speed, "cadence_spm": self.cadence, "stride_m": self.stride,
                "stride_speed_m_s": self.stride_speed, "step_intervals": self.steps, "seconds": self.seconds}


def gait(poses: list, controls: list, skeleton, fps: float, start: int = 0, v_tol: float = CADENCE_V_TOL,
         min_frames: int = CADENCE_MIN_FRAMES) -> Gait:
    """Pooled gait of sequences ``poses[i]`` ``(T_i, P)`` under ``controls[i]``, measured on frames
    ``start - 1 ..`` (with ``start`` = T_h: the generated frames and the seam before them)."""
    parts, strides_, speed_num, speed_den = [], [], 0.0, 0
    a = max(start - 1, 0)
    for p, c in zip(poses, controls):
        world = world_of(p, c)  # (T, J, 3)
        sp = M.heel_speeds(world, skeleton, fps)[a:]
        t, h = alternating_steps(sp, v_tol, min_frames)
        parts.append(steps_in(t))
        strides_.append(strides(world[a:], t, h, skeleton))
        seg = np.asarray(c, np.float64)[a:-1]
        speed_num += float(np.hypot(seg[:, 0], seg[:, 1]).sum() * fps)
        speed_den += len(seg)
    s = np.concatenate(strides_) if strides_ else np.zeros(0)
    return Gait(speed_num / speed_den if speed_den else float("nan"), cadence_from(parts, fps),
                float(s.mean()) if len(s) else float("nan"), int(sum(q[0] for q in parts)),
                float(sum(len(p) - a for p in poses) / fps))


def per_style_gait(rows, test, names, skeleton, fps: float, T_h: int, seeds: int) -> tuple[dict, dict]:
    """report.json's ``gait`` section: per style, the walking test takes recorded against the rows
    of ``rows`` (``generation.TestRows``) that requested the take's own style, per variant over the
    seeds; and the recorded cadence per style (NaN for a style without walking test takes)."""
    gen, req, own, src_take, src_seed = rows.gen, rows.requested, rows.own, rows.take, rows.seed
    gen_frames, sk = rows.frames, skeleton
    walk_take = test.walking
    gait_report = {"v_tol_cm_s": CADENCE_V_TOL, "min_frames": CADENCE_MIN_FRAMES, "per_style": {}, "sensitivity": {}}
    rec_cadence = {}
    for j, n in enumerate(names):
        takes = np.flatnonzero(walk_take & (test.style == n))
        rows_ = [r for r in range(len(req)) if req[r] == j and own[r] == j and walk_take[src_take[r]]]
        if not len(takes):
            gait_report["per_style"][n] = {"takes": 0}
            rec_cadence[n] = float("nan")
            continue
        # recorded: the same frames as generated (the history, then as many frames as were generated)
        rp = [test.poses[i][:T_h + gen_frames[i]] for i in takes]
        rc = [test.controls[i][:T_h + gen_frames[i]] for i in takes]
        rec = gait(rp, rc, sk, fps, T_h)
        rec_cadence[n] = rec.cadence
        entry = {"takes": int(len(takes)), "recorded": rec.to_dict(), "generated": {}}
        gait_report["sensitivity"][n] = {f"{v:g}": gait(rp, rc, sk, fps, T_h, v_tol=v).cadence
                                         for v in CADENCE_SENSITIVITY}
        for v in VARIANTS:
            per_seed = [gait([gen.poses[v][r] for r in rows_ if src_seed[r] == k],
                             [gen.controls[r] for r in rows_ if src_seed[r] == k], sk, fps, T_h)
                        for k in range(seeds)]
            g = {key: seed_summary([getattr(x, key) if key != "stride_speed" else x.stride_speed for x in per_seed])
                 for key in ("speed", "cadence", "stride", "stride_speed")}
            ratios = {key: g[key]["mean"] / getattr(rec, key) if getattr(rec, key) else float("nan")
                      for key in ("speed", "cadence", "stride_speed")}
            entry["generated"][v] = {**g, "ratio": ratios,
                                     "speed_within": bool(abs(ratios["speed"] - 1) <= SPEED_TOL),
                                     "cadence_within": bool(np.isfinite(ratios["cadence"]) and
                                                            abs(ratios["cadence"] - 1) <= SPEED_TOL),
                                     "stride_speed_within": bool(np.isfinite(ratios["stride_speed"]) and
                                                                 abs(ratios["stride_speed"] - 1) <= SPEED_TOL)}
        gait_report["per_style"][n] = entry
    return gait_report, rec_cadence
