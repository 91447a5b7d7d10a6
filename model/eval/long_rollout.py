"""``modiff eval-rollout``: does the gait last? A long rollout per test clip, its footstep rate over time.

    python -m model.eval.long_rollout --bundle DIR --data FILE --seconds 20 --out DIR

Each test clip is continued from its first T_h recorded frames for ``--seconds`` under its own
recorded controls (those after the history, repeated), through the torch-free runtime
(``synthesis.generate_many``). Footsteps are the heel-speed footsteps of ``metrics`` at the
recorded data's v_tol^95; the rate (footsteps per second, both heels) is measured in sliding
windows and over the whole rollout and compared with the recorded rate of the same clips. Beside
it, the rate of stances (``metrics.STANCE_V_TOL_CM_S``, ``STANCE_MIN_FRAMES``), which the one- and
two-frame dips of recorded heels below v_tol^95 do not inflate.
Writes ``rollout.json``, ``rollout.md`` and ``rollout_rate.png`` (docs/EVALUATION.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``modiff eval-rollout``."""
    parser.add_argument("--bundle", required=True, metavar="DIR", help="bundle directory (torch-free runtime)")
    parser.add_argument("--data", required=True, metavar="FILE.npz", help="prepared clip file (modiff prepare)")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR", help="directory for rollout.json/.md/.png")
    parser.add_argument("--seconds", type=float, default=20.0, help="rollout length after the history (default 20)")
    parser.add_argument("--sampler", default="default", metavar="default|paper|NAME[:STEPS]",
                        help="sampler setting as in modiff eval (default: the bundle's own)")
    parser.add_argument("--frames-per-step", type=int, default=None, metavar="K",
                        help="frames kept per denoising loop for a NAME[:STEPS] sampler (default 1)")
    parser.add_argument("--seeds", type=int, default=1, help="rollouts per clip (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--max-clips", type=int, default=None, help="at most N held-back test clips")
    parser.add_argument("--all-clips", action="store_true", help="every clip of the file, not only the test split")
    parser.add_argument("--window", type=float, default=4.0, help="sliding window, seconds (default 4)")
    parser.add_argument("--step", type=float, default=1.0, help="window stride, seconds (default 1)")
    parser.add_argument("--tolerance", type=float, default=0.2,
                        help="allowed relative deviation from the recorded rate (default 0.2: ±20%%)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")


def rollout_controls(controls: np.ndarray, history_frames: int, frames: int) -> np.ndarray:
    """The clip's recorded controls after its history, repeated to ``frames`` frames.

    Args:
        controls: ``(T, 3)`` recorded controls of the clip. history_frames: T_h (< T).
    Returns:
        ``(frames, 3)``: controls ``T_h .. T-1``, then again from ``T_h``, ... (cut at ``frames``).
    """
    c = np.asarray(controls)[history_frames:]
    if len(c) == 0:
        raise ValueError(f"clip of {len(controls)} frames has no controls after its {history_frames} history frames")
    return np.tile(c, (int(np.ceil(frames / len(c))), 1))[:frames]


def rate_check(recorded_onsets: np.ndarray, generated_onsets: np.ndarray, fps: float, window_s: float,
               step_s: float, tolerance: float) -> dict:
    """Compare the footstep rate of rollouts with the recorded one.

    Args:
        recorded_onsets: ``(N, T_r, H)`` footstep onsets of the recorded clips (``footstep_onsets``).
        generated_onsets: ``(R, T_g, H)`` of the rollouts (any number of rows, e.g. clips x seeds).
        tolerance: allowed relative deviation (0.2: within ±20% of the recorded rate).
    Returns:
        JSON-ready: the recorded rate (overall and per clip), the rollouts' rate over the whole
        rollout, per window (mean over rows and the spread across rows), the band, and whether
        the whole-rollout rate and every window's rate lie in it.
    """
    from model.eval import metrics as M

    recorded = M.footstep_rate(recorded_onsets, fps)
    per_clip = [M.footstep_rate(o[None], fps) for o in recorded_onsets]
    whole = M.footstep_rate(generated_onsets, fps)
    starts, rates = M.windowed_footstep_rate(generated_onsets, fps, window_s, step_s)  # (R, W)
    mean = rates.mean(axis=0) if rates.size else np.zeros(0)
    low, high = recorded * (1 - tolerance), recorded * (1 + tolerance)
    inside = (mean >= low) & (mean <= high)
    first_out = int(np.argmin(inside)) if mean.size and not inside.all() else None
    return {
        "recorded_rate": recorded, "recorded_rate_per_clip": per_clip,
        "band": [low, high], "tolerance": tolerance,
        "whole_rate": whole, "whole_ratio": whole / recorded if recorded > 0 else None,
        "window_s": window_s, "step_s": step_s,
        "window_starts_s": starts.tolist(), "window_rate_mean": mean.tolist(),
        "window_rate_std": (rates.std(axis=0) if rates.size else np.zeros(0)).tolist(),
        "window_rate_per_row": rates.tolist(),
        "whole_within": bool(low <= whole <= high),
        "windows_within": bool(inside.all()) if mean.size else False,
        "first_window_out_s": None if first_out is None else float(starts[first_out]),
        "stays_within": bool(low <= whole <= high and mean.size and inside.all()),
    }


def run_rollout(source, test, seconds: float, setting, seeds: int = 1, seed0: int = 0, window_s: float = 4.0,
                step_s: float = 1.0, tolerance: float = 0.2, v_tols=None, min_frames: int = 1) -> dict:
    """Generate a ``seconds`` rollout per clip and seed and check its footstep rate.

    Args:
        source: a ``sources.Source`` (a ``BundleSource`` for the torch-free runtime).
        test: the clips (``protocol.TestSet``). setting: a ``sources.Setting``.
    Returns:
        JSON-ready report (``rate_check`` plus the data, the sampler, v_tol^95 and the frames).
    """
    from model.eval import metrics as M
    from model.eval.protocol import row_seeds

    sk, fps, T_h = test.skeleton, test.fps, source.history_frames
    if abs(source.fps - fps) > 1e-6 or source.skeleton.joints != sk.joints:
        raise ValueError(f"{source.label}: skeleton/fps ({source.skeleton.name}, {source.fps}) do not match the "
                         f"data's ({sk.name}, {fps})")
    F = int(round(seconds * fps))
    if F < 1:
        raise ValueError(f"--seconds {seconds}: less than one frame at {fps:g} fps")
    v_tols = M.DEFAULT_V_TOLS if v_tols is None else np.asarray(v_tols, np.float64)
    poses, controls = test.poses.astype(np.float64), test.controls.astype(np.float64)
    N = len(poses)

    # The recorded data: v_tol^95 and the rate on the same frames modiff eval measures.
    world = M.world_positions(poses, controls)
    rec_speeds = M.heel_speeds(world, sk, fps)[:, T_h - 1:]
    steps = M.footstep_analysis(rec_speeds, fps, v_tols, M.DEFAULT_FRACTION, min_frames)
    if not np.isfinite(steps.v_tol95):
        raise ValueError("the recorded clips have no footstep anywhere in the v_tol sweep")
    rec_onsets = M.footstep_onsets(rec_speeds, steps.v_tol95, min_frames)

    K = seeds
    seed_rows = row_seeds(test.indices, K, seed0).reshape(-1)  # (K*N,) clip-major within a seed
    ctl = np.stack([np.concatenate([c[:T_h], rollout_controls(c, T_h, F)]) for c in controls])  # (N, T_h+F, 3)
    hist = np.tile(poses[:, :T_h], (K, 1, 1))
    ctl_rows = np.tile(ctl, (K, 1, 1))
    run_as = setting.concrete(source)
    t0 = time.perf_counter()
    gen = np.asarray(source.generate(hist.astype(np.float32), ctl_rows.astype(np.float32), seed_rows, run_as),
                     np.float64)  # (K*N, F, P)
    seconds_taken = time.perf_counter() - t0
    full = np.concatenate([hist, gen], axis=1)
    gen_speeds = M.heel_speeds(M.world_positions(full, ctl_rows), sk, fps)[:, T_h - 1:]
    gen_onsets = M.footstep_onsets(gen_speeds, steps.v_tol95, min_frames)
    reference = np.tile(M.reference_bone_lengths(test.poses, sk), (K, 1))
    frame_err, _ = M.frame_bone_errors(gen, reference, sk)
    check = rate_check(rec_onsets, gen_onsets, fps, window_s, step_s, tolerance)
    stance = {"v_tol": M.STANCE_V_TOL_CM_S, "min_frames": M.STANCE_MIN_FRAMES, **{
        name: M.footstep_rate(M.footstep_onsets(speeds, M.STANCE_V_TOL_CM_S, M.STANCE_MIN_FRAMES), fps)
        for name, speeds in (("recorded_rate", rec_speeds), ("whole_rate", gen_speeds))}}
    return {
        "model": source.describe(),
        "data": {"file": test.file, "clips": int(N), "clip_indices": test.indices.tolist(), "fps": fps,
                 "skeleton": sk.name, "heel_joints": [sk.joints[j] for j in sk.heels],
                 "history_frames": int(T_h), "recorded_frames": int(poses.shape[1] - T_h)},
        "sampler": {**run_as.to_dict(), "label": run_as.label, "setting": setting.label},
        "seconds": float(seconds), "frames": F, "seeds": K, "row_seeds": seed_rows.tolist(),
        "v_tol95_recorded": float(steps.v_tol95), "min_frames": min_frames,
        "bones_off_15": float((frame_err > M.BONE_OFF).mean()),
        "window_bones_off_15": _window_means(frame_err > M.BONE_OFF, fps, window_s, step_s),
        **check,
        "stance_rate": stance,
        "generation_seconds": round(seconds_taken, 1),
    }


def _window_means(flags: np.ndarray, fps: float, window_s: float, step_s: float) -> list[float]:
    """Mean of ``flags`` ``(R, F)`` over rows and the frames of each window (windows as in
    ``metrics.windowed_footstep_rate``: generated frame i is speed sample i)."""
    width, stride = int(round(window_s * fps)), int(round(step_s * fps))
    return [float(flags[:, b:b + width].mean()) for b in range(0, flags.shape[1] - width + 1, stride)]


def markdown(report: dict) -> str:
    """rollout.md: the verdict, the rates and the plot."""
    d, s = report["data"], report["sampler"]
    lo, hi = report["band"]
    verdict = "stays within" if report["stays_within"] else "does NOT stay within"
    lines = [
        f"# Long rollout: {report['model']['label']}",
        "",
        f"{d['clips']} clips of `{d['file']}` x {report['seeds']} seed(s), each continued for {report['seconds']:g} s "
        f"({report['frames']} frames at {d['fps']:g} fps) from its first {d['history_frames']} recorded frames under "
        f"its own recorded controls (those after the history, repeated); sampler {s['label']}.",
        "",
        f"Footsteps: runs of heel ({', '.join(d['heel_joints'])}) speed below the recorded data's v_tol^95 = "
        f"{report['v_tol95_recorded']:g} cm/s (metrics.footstep_onsets); rate = footsteps of both heels per second.",
        "",
        f"**The footstep rate {verdict} ±{report['tolerance']:.0%} of the recorded rate over the whole rollout.**",
        "",
        "| | footsteps / s | ratio to recorded |",
        "| --- | --- | --- |",
        f"| recorded ({d['recorded_frames']} frames per clip) | {report['recorded_rate']:.2f} | 1.00 |",
        f"| band (±{report['tolerance']:.0%}) | {lo:.2f} .. {hi:.2f} | |",
        f"| rollout, whole {report['seconds']:g} s | {report['whole_rate']:.2f} | "
        f"{(report['whole_ratio'] or float('nan')):.2f} |",
    ]
    m = np.asarray(report["window_rate_mean"])
    if m.size:
        lines.append(f"| rollout, {report['window_s']:g} s windows every {report['step_s']:g} s: min .. max | "
                     f"{m.min():.2f} .. {m.max():.2f} | {m.min() / report['recorded_rate']:.2f} .. "
                     f"{m.max() / report['recorded_rate']:.2f} |")
    st = report["stance_rate"]
    lines.append(f"| stances instead (heel below {st['v_tol']:g} cm/s for >= {st['min_frames']} frames): recorded / "
                 f"rollout, whole | {st['recorded_rate']:.2f} / {st['whole_rate']:.2f} | "
                 f"{st['whole_rate'] / st['recorded_rate'] if st['recorded_rate'] > 0 else float('nan'):.2f} |")
    lines.append(f"| frames with a bone >15% off, whole rollout | {report['bones_off_15']:.1%} | |")
    if report["first_window_out_s"] is not None:
        lines += ["", f"First window out of the band starts at {report['first_window_out_s']:g} s."]
    lines += ["", "![rollout_rate.png](rollout_rate.png)"]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Run the check and write the report. Returns the exit status (0 also when the check fails:
    the verdict is in the report)."""
    from model.eval.protocol import load_test_set
    from model.eval.report import plot_rollout_rate
    from model.eval.sources import BundleSource, settings_from

    try:
        setting = settings_from([args.sampler], [args.frames_per_step] if args.frames_per_step else None)[0]
        if args.seeds < 1:
            raise ValueError(f"--seeds: expected >= 1, got {args.seeds}")
        test = load_test_set(args.data, max_clips=args.max_clips, all_clips=args.all_clips)
        source = BundleSource(args.bundle, threads=args.threads)
        report = run_rollout(source, test, args.seconds, setting, args.seeds, args.seed, args.window, args.step,
                             args.tolerance)
    except (OSError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot_rollout_rate(report, out / "rollout_rate.png")
    (out / "rollout.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    (out / "rollout.md").write_text(markdown(report), encoding="utf-8")
    log.info("footstep rate %.2f /s over the rollout against %.2f recorded (%s); report: %s", report["whole_rate"],
             report["recorded_rate"], "within" if report["stays_within"] else "NOT within", out / "rollout.md")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.eval.long_rollout", description=__doc__.split("\n\n")[0])
    parser.add_argument("--log-level", default="INFO")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
