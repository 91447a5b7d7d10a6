"""Long rollouts per style under a fixed command sequence: cadence in consecutive windows against
the style's recorded cadence, the footstep rate and the frames with a bone off."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from model.eval import metrics as M
from model.eval.styles.gait import (CADENCE_MIN_FRAMES, CADENCE_V_TOL, alternating_steps, cadence_from, steps_in,
                                    world_of)
from model.eval.styles.generation import VARIANTS, generate_rows, row_seed
from model.eval.styles.takes import Takes

ROLLOUT_TOL = 0.2  # rollout cadence within +-20% of the style's recorded cadence in every window
ROLLOUT_WINDOW_S = 5.0


def rollout_commands(frames: int):
    """walk, turn-left, walk, turn-right, a quarter of ``frames`` each (the last takes the rest)."""
    from model.runtime.commands import Command

    q = frames // 4
    return [Command("walk", q), Command("turn-left", q), Command("walk", q), Command("turn-right", frames - 3 * q)]


def style_speeds(train: Takes, fps: float, names) -> dict:
    """Per style the command speeds of its recorded TRAINING walking takes: ``walk`` = median
    forward speed (m/s) of the straight-walk takes (content ``walk``; every walking take where
    there is none), ``turn_rate`` = median |yaw rate| (rad/s) of the turning takes (content with
    ``turn``; the default where there is none); ramps as ``commands.DEFAULT_SPEEDS``. ``"all"``: the
    same over every style (the speeds of the side-by-side GIF)."""
    from model.runtime.commands import DEFAULT_SPEEDS

    out = {}
    for name in list(names) + ["all"]:
        sel = np.ones(len(train), bool) if name == "all" else train.style == name
        walking = sel & train.walking
        straight = walking & (train.content == "walk")
        if not straight.any():
            straight = walking
        turning = walking & np.array(["turn" in c for c in train.content])
        if not straight.any():
            out[name] = DEFAULT_SPEEDS
            continue
        fwd = np.concatenate([c[:-1, 1] for c, k in zip(train.controls, straight) if k]) * fps
        speeds = replace(DEFAULT_SPEEDS, walk=float(np.median(fwd)))
        if turning.any():
            yaw = np.abs(np.concatenate([c[:-1, 2] for c, k in zip(train.controls, turning) if k])) * fps
            speeds = replace(speeds, turn_rate=float(np.median(yaw)))
        out[name] = speeds
    return out


def command_rows(manifest, history_poses, history_controls, commands, speeds):
    """Controls ``(F, 3)`` of ``commands`` at the bundle's fps and control sign, ramped from the
    history's last control (``commands.command_controls``)."""
    from model.runtime.commands import command_controls

    turn = getattr(manifest, "dr_positive", None) or manifest.control_sign  # "left" / the manifest's words
    return command_controls(commands, manifest.fps, turn, start=history_controls[-1], speeds=speeds)


def rollout_measure(poses: list, controls: list, reference: list, skeleton, fps: float, T_h: int,
                    recorded_cadence: float, recorded_onsets: np.ndarray | None, window_s: float = ROLLOUT_WINDOW_S,
                    tolerance: float = ROLLOUT_TOL) -> dict:
    """Cadence per consecutive ``window_s`` window, footstep rate (``long_rollout.rate_check``) and
    bone errors of rollouts ``poses[i]`` ``(T_h + F, P)`` (recorded history first).

    Window w covers generated frames ``[w * n, (w + 1) * n)``, n = window_s * fps (speed sample i of
    the generated part is frames i - 1 -> i). ``reference[i]`` ``(B,)``: recorded bone lengths (cm).
    """
    from model.eval.long_rollout import rate_check

    width = int(round(window_s * fps))
    F = min(len(p) for p in poses) - T_h
    n_windows = F // width
    per_row, onsets, frame_err = [], [], []
    for p, c, ref in zip(poses, controls, reference):
        world = world_of(p, c)
        sp = M.heel_speeds(world, skeleton, fps)[T_h - 1:T_h - 1 + F]  # (F, H): sample i ends at generated frame i
        t, _ = alternating_steps(sp, CADENCE_V_TOL, CADENCE_MIN_FRAMES)
        per_row.append([steps_in(t, w * width, (w + 1) * width) for w in range(n_windows)])
        onsets.append(M.footstep_onsets(sp[None], CADENCE_V_TOL, CADENCE_MIN_FRAMES)[0])
        err, _ = M.frame_bone_errors(np.asarray(p)[None, T_h:T_h + F], np.asarray(ref)[None], skeleton)
        frame_err.append(err[0])
    frame_err = np.stack(frame_err)  # (R, F)
    windows = []
    for w in range(n_windows):
        cad = cadence_from([r[w] for r in per_row], fps)
        rows = [cadence_from([r[w]], fps) for r in per_row]
        ratio = cad / recorded_cadence if recorded_cadence and np.isfinite(recorded_cadence) else float("nan")
        off = frame_err[:, w * width:(w + 1) * width] > M.BONE_OFF
        windows.append({"start_s": w * window_s, "end_s": (w + 1) * window_s, "cadence_spm": cad,
                        "cadence_spm_per_row": rows, "ratio": ratio,
                        "within": bool(np.isfinite(ratio) and abs(ratio - 1) <= tolerance),
                        "frames_bone_off": int(off.sum()), "frames": int(off.size)})
    out = {"windows": windows,
           "cadence_within_all_windows": bool(windows) and all(w["within"] for w in windows),
           "frames_bone_off": int((frame_err > M.BONE_OFF).sum()), "frames": int(frame_err.size),
           "bone_worst": float(frame_err.max()) if frame_err.size else float("nan"),
           "no_bone_off": bool((frame_err <= M.BONE_OFF).all())}
    if recorded_onsets is not None and len(recorded_onsets):
        check = rate_check(recorded_onsets, np.stack(onsets), fps, window_s, window_s, tolerance)
        out["footstep_rate"] = {k: check[k] for k in ("recorded_rate", "whole_rate", "whole_ratio", "window_starts_s",
                                                      "window_rate_mean", "band", "windows_within", "stays_within")}
    return out


def style_rollouts(bundle, test: Takes, names, speeds: dict, rec_cadence: dict, gen_frames: list, opts,
                   sampler=None, frames_per_step=None) -> tuple[dict, float]:
    """report.json's ``rollout`` section: ``opts.rollout_seconds`` under ``rollout_commands`` from
    ``opts.rollout_histories`` walking test takes of each style, ``opts.seeds`` seeds, at the
    style's speeds (``style_speeds``) or the commands' defaults; and the seconds generation took.
    ``rec_cadence``: the recorded cadence per style; ``gen_frames``: the frames per test take it
    was measured on (the recorded footstep rate is measured on the same)."""
    from model.runtime.commands import DEFAULT_SPEEDS

    m = bundle.manifest
    sk, fps, T_h = m.skeleton, m.fps, m.history_frames
    walk_take = test.walking
    F_roll = int(round(opts.rollout_seconds * fps))
    commands = rollout_commands(F_roll)
    r_hist, r_hctl, r_ctl, r_seed, r_style, r_ref, r_from = [], [], [], [], [], [], []
    for n in names:
        cand = np.flatnonzero(walk_take & (test.style == n) & (test.content == "walk"))
        if not len(cand):
            cand = np.flatnonzero(walk_take & (test.style == n))
        if not len(cand):
            cand = np.flatnonzero(walk_take)
        for i in cand[:opts.rollout_histories]:
            p, c = test.poses[i], test.controls[i]
            sp = speeds[n] if opts.rollout_speeds == "style" else DEFAULT_SPEEDS
            u = command_rows(m, p[:T_h], c[:T_h], commands, sp)
            for k in range(opts.seeds):
                r_hist.append(p[:T_h])
                r_hctl.append(c[:T_h])
                r_ctl.append(u)
                r_seed.append(row_seed(opts.seed0, k, test.clip[i]))
                r_style.append(n)
                r_ref.append(M.reference_bone_lengths(p[None], sk)[0])
                r_from.append(int(test.clip[i]))
    roll = generate_rows(bundle, r_hist, r_hctl, r_ctl, r_seed, r_style, sampler=sampler,
                         frames_per_step=frames_per_step, batch=opts.batch)
    rollout_report = {"seconds": opts.rollout_seconds, "frames": F_roll, "window_s": opts.rollout_window,
                      "tolerance": ROLLOUT_TOL, "commands": [[c.name, c.frames] for c in commands],
                      "speeds": opts.rollout_speeds, "per_style": {}}
    for n in names:
        rows = [r for r in range(len(r_style)) if r_style[r] == n]
        takes = np.flatnonzero(walk_take & (test.style == n))
        rec_on = None
        if len(takes):
            n_i = [T_h + gen_frames[i] for i in takes]  # the frames the recorded cadence is measured on
            on = [M.footstep_onsets(M.heel_speeds(world_of(test.poses[i][:k], test.controls[i][:k])[None], sk, fps)
                                    [:, T_h - 1:], CADENCE_V_TOL, CADENCE_MIN_FRAMES)[0] for i, k in zip(takes, n_i)]
            rec_on = np.concatenate(on)[None]
        entry = {"history_clips": sorted(set(r_from[r] for r in rows)), "seeds": [r_seed[r] for r in rows],
                 "speed": speeds[n].to_dict() if opts.rollout_speeds == "style" else None,
                 "recorded_cadence_spm": rec_cadence.get(n, float("nan"))}
        for v in VARIANTS:
            entry[v] = rollout_measure([roll.poses[v][r] for r in rows], [roll.controls[r] for r in rows],
                                       [r_ref[r] for r in rows], sk, fps, T_h, rec_cadence.get(n, float("nan")), rec_on,
                                       opts.rollout_window)
        rollout_report["per_style"][n] = entry
    return rollout_report, roll.seconds
