"""``modiff eval-styles``: does a styled bundle walk in the style it is asked for?

    python -m model.eval.styles --bundle DIR --data FILE.npz --out DIR --seeds 3

The command line of ``model.eval.styles`` (the measurements: its package docstring).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from model.eval.styles.evaluate import Options, evaluate
from model.eval.styles.gifs import DEFAULT_CHANGES
from model.eval.styles.report import write
from model.eval.styles.rollout import ROLLOUT_WINDOW_S
from model.eval.styles.windows import SKIP, STRIDE, WINDOW

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``modiff eval-styles``."""
    parser.add_argument("--bundle", required=True, metavar="DIR", help="a styled bundle (torch-free runtime)")
    parser.add_argument("--data", required=True, metavar="FILE.npz",
                        help="the labelled prepared file it was trained on")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR", help="directory for report.md/.json, PNGs, GIFs")
    parser.add_argument("--seeds", type=int, default=3, help="samples per test take and style (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--sampler", default="default", metavar="default|paper|NAME[:STEPS]",
                        help="sampler (default: the bundle's own)")
    parser.add_argument("--frames-per-step", type=int, default=None, metavar="K",
                        help="frames committed per autoregressive step (default: the sampler's; a service stream "
                             "commits MODIFF_STREAM_FRAMES_PER_STEP, 4)")
    parser.add_argument("--window", type=int, default=WINDOW, help=f"classifier window, frames (default {WINDOW})")
    parser.add_argument("--stride", type=int, default=STRIDE, help=f"window stride, frames (default {STRIDE})")
    parser.add_argument("--skip", type=int, default=SKIP,
                        help=f"generated frames before the first generated window (default {SKIP})")
    parser.add_argument("--max-takes", type=int, default=None, help="generate from at most N test takes")
    parser.add_argument("--max-frames", type=int, default=None, help="generate at most N frames per test take")
    parser.add_argument("--rollout-seconds", type=float, default=20.0, help="rollout length (default 20)")
    parser.add_argument("--rollout-window", type=float, default=ROLLOUT_WINDOW_S,
                        help=f"consecutive cadence windows of the rollout, seconds (default {ROLLOUT_WINDOW_S:g})")
    parser.add_argument("--rollout-histories", type=int, default=1, help="test takes per style starting a rollout")
    parser.add_argument("--rollout-speeds", choices=("style", "default"), default="style",
                        help="command speeds: each style's recorded walking speed (default) or the commands' defaults")
    parser.add_argument("--gif-frames", type=int, default=160, help="frames of the GIFs (default 160)")
    parser.add_argument("--gif-step", type=int, default=2, help="draw every k-th frame in the GIFs (default 2)")
    parser.add_argument("--change", action="append", default=None, metavar="FROM:TO:FRAME",
                        help=f"a style change of the change GIF, repeatable (default {' '.join(DEFAULT_CHANGES)})")
    parser.add_argument("--no-gifs", action="store_true", help="skip the GIFs")
    parser.add_argument("--batch", type=int, default=256, help="rows per generate_many call (default 256)")
    parser.add_argument("--split-seed", type=int, default=0, help="seed of the training's split (default 0)")
    parser.add_argument("--part", choices=("test", "val"), default="test",
                        help="the takes to generate from and to compare with: the test takes (default) or the "
                             "validation takes (to choose a setting without touching the test takes)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")


def run(args: argparse.Namespace) -> int:
    """Evaluate as ``args`` say, write report.json and report.md; 0, or 2 on bad input."""
    try:
        if args.seeds < 1:
            raise ValueError(f"--seeds: expected >= 1, got {args.seeds}")
        opts = Options(seeds=args.seeds, seed0=args.seed, sampler=args.sampler, window=args.window, stride=args.stride,
                       skip=args.skip, max_takes=args.max_takes, max_frames=args.max_frames,
                       rollout_seconds=args.rollout_seconds, rollout_window=args.rollout_window,
                       rollout_histories=args.rollout_histories,
                       rollout_speeds=args.rollout_speeds, gif_frames=args.gif_frames, gif_step=args.gif_step,
                       changes=tuple(args.change) if args.change else DEFAULT_CHANGES, gifs=not args.no_gifs,
                       batch=args.batch, split_seed=args.split_seed, part=args.part,
                       frames_per_step=args.frames_per_step)
        report = evaluate(args.bundle, args.data, Path(args.out), opts, threads=args.threads)
    except (OSError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 2
    out = Path(args.out)
    write(out, report)
    a = report["accuracy"]
    num = lambda x: float("nan") if x is None else x  # noqa: E731
    log.info("style accuracy: recorded test %.2f, generated %.2f (network alone) / %.2f (foot lock on); report: %s",
             num(a["network"]["body"]["recorded"]), num(a["network"]["body"]["generated"]["mean"]),
             num(a["lock"]["body"]["generated"]["mean"]), out / "report.md")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m model.eval.styles``."""
    parser = argparse.ArgumentParser(prog="python -m model.eval.styles", description=__doc__.split("\n\n")[0])
    parser.add_argument("--log-level", default="INFO")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)

