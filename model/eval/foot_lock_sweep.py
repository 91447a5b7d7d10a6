"""How the foot lock's thresholds were chosen: each candidate on the VALIDATION clips (never the test split).

    python -m model.eval.foot_lock_sweep --bundle modiff/bundles/default --data data/prepared/humanoid3d.npz \\
        --out docs/eval/foot-lock-sweep.md

The bundle generates every validation clip once (seed = the clip's row), unstreamed (all controls
known) and streamed (``synthesis.stream_many``: one control per frame, 4 frames a step, the
service's prefetch), with the lock off; then each candidate ``FootLockConfig`` (the defaults and
one field changed at a time) is applied to those same frames (the lock is a causal post-process,
so this is what the service would send) and measured as ``modiff eval`` measures: heel skating
while below 2.5 cm, v_tol^95 and f_est of the footstep sweep, and the 99th percentile of the leg
joints' acceleration (cm/frame^2: pops and jitter). Writes a Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

STREAM_K = 4  # frames a step of the streamed rows (the service's stream_frames_per_step)
# One field changed at a time from the defaults (the chosen setting is the first row).
CANDIDATES: tuple[dict, ...] = (
    {}, {"height_on_cm": 5.0}, {"height_on_cm": 3.0}, {"height_on_cm": 10.0}, {"height_on_cm": 12.0},
    {"speed_on_cm_s": 30.0}, {"speed_on_cm_s": 40.0},
    {"speed_on_cm_s": 60.0}, {"lift_off_cm": 1.0}, {"lift_off_cm": 2.5}, {"slide_off_cm": 4.0},
    {"slide_off_cm": 12.0}, {"blend_frames": 4}, {"blend_frames": 8}, {"smooth": False}, {"catch_up_cm_s": 1e6},
    {"slide_fraction": 0.0}, {"slide_fraction": 0.1}, {"slide_fraction": 0.3},
)


def measure(poses: np.ndarray, controls: np.ndarray, sk, fps: float, skate_height_cm: float | None = None) -> dict:
    """The columns of the table for generated (or recorded) frames (N, F, P) under controls (N, F, 3)."""
    from model.eval import metrics as M

    world = M.world_positions(poses, controls)  # (N, F, J, 3)
    fs = M.footstep_analysis(M.heel_speeds(world, sk, fps), fps)
    legs = sorted({j for h in sk.heels for j in (h, sk.parents[h])})
    accel = np.linalg.norm(np.diff(world[:, :, legs] * sk.unit_cm, n=2, axis=1), axis=-1)
    return {"skate": M.foot_skate(world, sk, fps, skate_height(skate_height_cm)), "v_tol95": fs.v_tol95, "f_est": fs.f_est,
            "accel_p99": float(np.percentile(accel, 99))}


def run(args: argparse.Namespace) -> int:
    from model.eval.protocol import load_test_set
    from model.runtime.bundle import load_bundle
    from model.runtime.footlock import FootLock, FootLockConfig
    from model.runtime.synthesis import generate_many, stream_many
    from model.runtime.trajectory import generation_trajectory

    bundle = load_bundle(args.bundle, intra_threads=args.threads)
    T_h = bundle.manifest.history_frames
    val = load_test_set(args.data, part="val")
    P, C, sk, fps = val.poses, val.controls, val.skeleton, val.fps
    seeds = list(range(len(P)))
    inputs = ([p[:T_h] for p in P], [c[:T_h] for c in C], [c[T_h:] for c in C])
    styles = {"styles": val.styles} if bundle.manifest.style is not None and val.styles is not None else {}
    log.info("%d validation clips: generating, unstreamed and streamed%s", len(P), " (each in its style)" * bool(styles))
    raw = {
        "unstreamed": np.stack([r.frames for r in generate_many(bundle, *inputs, seeds=seeds, foot_lock=False, **styles)]),
        "streamed": np.stack([r.frames for r in stream_many(bundle, *inputs, seeds=seeds, frames_per_step=STREAM_K,
                                                            lookahead=-1, foot_lock=False, **styles)]),
    }
    h = args.skate_height
    future = C[:, T_h:]

    def locked(frames, cfg, frames_per_step):
        return np.stack([FootLock.after_history(sk, fps, cfg, P[i, :T_h], C[i, :T_h], frames_per_step)
                         .apply(frames[i], generation_trajectory(C[i, T_h - 1], future[i])) for i in range(len(P))])

    rows = [("recorded", measure(P[:, T_h:], future, sk, fps, h), None),
            ("no lock", measure(raw["unstreamed"], future, sk, fps, h), measure(raw["streamed"], future, sk, fps, h))]
    for change in CANDIDATES:
        cfg = dataclasses.replace(FootLockConfig(), **change)
        label = "defaults" if not change else ", ".join(f"{k} {v:g}" if not isinstance(v, bool) else f"{k} {v}"
                                                          for k, v in change.items())
        rows.append((label, *(measure(locked(raw[k], cfg, k_), future, sk, fps, h)
                              for k, k_ in (("unstreamed", bundle.manifest.frames_per_step), ("streamed", STREAM_K)))))
        log.info("%s done", label)
    write(Path(args.out), rows, len(P), FootLockConfig(), skate_height(h))
    log.info("wrote %s", args.out)
    return 0


def skate_height(height_cm: float | None) -> float:
    """The skating threshold in force (cm): ``--skate-height`` or the metrics' default."""
    from model.eval import metrics as M

    return M.DEFAULT_SKATE_HEIGHT_CM if height_cm is None else height_cm


def write(out: Path, rows, n: int, defaults, skate_height_cm: float) -> None:
    cols = ("skate", "v_tol95", "f_est", "accel_p99")

    def cells(m):
        if m is None:
            return ["", "", "", ""]
        return [f"{m['skate']:.1f}", f"{m['v_tol95']:g}", f"{m['f_est']}", f"{m['accel_p99']:.1f}"]

    lines = [
        "# Foot lock: thresholds on the validation clips",
        "",
        f"`python -m model.eval.foot_lock_sweep` ({n} validation clips, one seed each; the test split is "
        "never used to choose). Each row is the defaults with one field changed; the lock is applied to "
        f"the same generated frames. Columns: heel skating below {skate_height_cm:g} cm (cm/s), v_tol^95 (cm/s), f_est "
        "(footsteps at v_tol^95), leg joints' acceleration p99 (cm/frame^2). Unstreamed = all controls known; "
        "streamed = one control per frame, 4 frames a step, prefetch (as StreamGenerate serves a joystick).",
        "",
        f"Defaults (`model.runtime.footlock.FootLockConfig`): {json.dumps(defaults.to_dict())}",
        "",
        "| lock | " + " | ".join(f"{c} unstreamed" for c in cols) + " | " + " | ".join(f"{c} streamed" for c in cols) + " |",
        "|" + " --- |" * (1 + 2 * len(cols)),
    ]
    for label, a, b in rows:
        lines.append(f"| {label} | " + " | ".join(cells(a) + cells(b)) + " |")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.eval.foot_lock_sweep", description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", required=True, help="bundle directory")
    parser.add_argument("--data", required=True, help="prepared clip file (modiff prepare)")
    parser.add_argument("--out", required=True, help="Markdown file to write")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    parser.add_argument("--skate-height", type=float, default=None, metavar="CM",
                        help="heel height below which skating counts (default: the metrics' 2.5 cm; a skeleton whose "
                             "heel joint is the ankle needs its planted ankle height plus 2.5)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
