"""``modiff eval``: footstep, bone-length and reconstruction evaluation of bundles and runs.

    modiff eval --bundle modiff-drop=bundles/drop --bundle bundles/nodrop --run runs/lstm \\
        --moglow MoGlow=runs/moglow --data data/clips.npz --out reports/eval --sampler default --sampler paper --seeds 3

writes ``report.md``, ``report.json`` and PNG figures into ``--out`` (docs/EVALUATION.md).
"""

from __future__ import annotations

import argparse
import logging
import time

log = logging.getLogger(__name__)

FOOT_LOCKS = {"model": None, "on": True, "off": False}  # --foot-lock: the bundle's choice, on, off


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``modiff eval``."""
    src = parser.add_argument_group("models (at least one; a row label may prefix the path: LABEL=DIR)")
    src.add_argument("--bundle", action="append", default=[], metavar="[LABEL=]DIR",
                     help="a bundle directory, run by the torch-free runtime (repeatable)")
    src.add_argument("--run", action="append", default=[], metavar="[LABEL=]RUN_DIR",
                     help="a training run directory, sampled by the PyTorch reference sampler (repeatable)")
    src.add_argument("--moglow", action="append", default=[], metavar="[LABEL=]RUN_DIR",
                     help="a MoGlow training run (modiff train --model moglow), rolled out in PyTorch (repeatable)")
    parser.add_argument("--eps-std", type=float, default=None,
                        help="MoGlow sampling temperature (default: the run's eps_std, 1.0 as published)")
    parser.add_argument("--data", required=True, metavar="FILE.npz", help="prepared clip file (modiff prepare)")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR",
                        help="directory for report.md, report.json and the figures")
    parser.add_argument("--sampler", action="append", default=None, metavar="default|paper|NAME[:STEPS]",
                        help="sampler setting, repeatable: 'default' (each model's manifest sampler and frames "
                             "per step), 'paper' (ddpm over the full schedule, 1 frame per step), or NAME[:STEPS] "
                             "such as ddim:20, combined with every --frames-per-step "
                             "(default: ddpm over the full schedule)")
    parser.add_argument("--frames-per-step", action="append", type=int, default=None, metavar="K",
                        help="frames committed per denoising loop, repeatable; 0 = the model's default (default 1)")
    parser.add_argument("--stream", action="store_true",
                        help="evaluate every setting streamed, as a joystick client of StreamGenerate sees it: one "
                             "control per frame, future controls unknown (held), frames_per_step frames per step "
                             "(the service streams at its stream_frames_per_step, 4 unless configured: give "
                             "--frames-per-step 4 to match it), --stream-lookahead, all clips and seeds batched as the "
                             "service batches its streams. Bundles only (--run is refused; MoGlow only ever uses "
                             "the controls up to the current frame, so its rows are the same). Table II's "
                             "generation rows are streamed too; its reconstruction (RMSE_re and the "
                             "'reconstructed' context) is not: it runs unstreamed, as the service's Reconstruct")
    parser.add_argument("--stream-lookahead", type=int, default=-1, metavar="K",
                        help="with --stream: the streams' look-ahead; -1 (default) is the service's default "
                             "prefetch (stream_prefetch: a step starts once the control before it is in), 0 starts "
                             "a step when its own first control is in, K > 0 awaits K more controls")
    parser.add_argument("--foot-lock", action="append", choices=tuple(FOOT_LOCKS), default=None,
                        help="pin planted heels (model.runtime.footlock), repeatable and combined with every "
                             "sampler setting: 'model' (default) as each bundle's manifest says, 'on', 'off' (the "
                             "raw network). Bundles only; training runs and MoGlow are never locked")
    parser.add_argument("--seeds", type=int, default=3, help="samples per clip (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--max-clips", type=int, default=None, help="evaluate at most N held-back clips")
    parser.add_argument("--horizon", type=int, default=None, help="frames to generate (default: the rest of each clip)")
    parser.add_argument("--split", choices=("segment", "take"), default="segment",
                        help="how the test clips are held back: 'segment' (default: the training's split by 4 s "
                             "segment, so test segments may share a take with training segments) or 'take' (the "
                             "same fractions and seed over whole takes, a clip's take being its source file; "
                             "report.json's data.training_split says which of them the training's segment split "
                             "trained on)")
    parser.add_argument("--split-val", type=float, default=None,
                        help="validation fraction of the training's segment split (default: the training default, 0.1)")
    parser.add_argument("--split-test", type=float, default=None,
                        help="test fraction of the training's segment split (default: the training default, 0.1)")
    parser.add_argument("--split-seed", type=int, default=None,
                        help="seed of the split (default: the training default, 0)")
    parser.add_argument("--all-clips", action="store_true",
                        help="evaluate every clip of the file, not only the test split")
    parser.add_argument("--part", choices=("test", "val"), default="test",
                        help="which held-back part to evaluate: the test clips (default) or the validation clips "
                             "(to choose a setting, such as a sampler, without touching the test clips)")
    parser.add_argument("--by-style", action="store_true",
                        help="also report every row on the test clips of each recorded style (data with style "
                             "labels; the recorded data's rows too). A styled bundle generates each clip in its "
                             "recorded style either way")
    parser.add_argument("--no-incomplete", action="store_true", help="skip Table II (incomplete input)")
    parser.add_argument("--incomplete-context", action="append", choices=("zero", "mean", "reconstructed"),
                        default=None,
                        help="Table II generation context, repeatable (the first is the Table II row, the others "
                             "are reported beside it): 'zero' = missing raw coordinates set to 0 (the paper's "
                             "wording, default), 'mean' = the training mean pose (0 after normalization), "
                             "'reconstructed' = filled by reconstruction first")
    parser.add_argument("--v-tol-max", type=float, default=40.0, help="largest v_tol of the sweep, cm/s (default 40)")
    parser.add_argument("--v-tol-step", type=float, default=1.0, help="step of the v_tol sweep, cm/s (default 1)")
    parser.add_argument("--min-step-frames", type=int, default=1, help="shortest footstep in speed samples (default 1)")
    parser.add_argument("--skate-height", type=float, default=None,
                        help="heel height (cm) below which a moving heel skates (default 2.5)")
    parser.add_argument("--threads", type=int, default=1,
                        help="onnxruntime threads per bundle session, torch threads for runs (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Evaluate every model under every setting and write the report. Returns the exit status."""
    import numpy as np

    from model.eval import protocol as P
    from model.eval.report import write_report
    from model.eval.sources import BundleSource, RunSource, parse_source_arg, settings_from

    if not args.bundle and not args.run and not args.moglow:
        log.error("give at least one --bundle, --run or --moglow")
        return 2
    if args.stream and args.run:
        log.error("--stream: only bundles are evaluated as streams (--run %s: export the run with modiff export "
                  "and give the bundle)", ", ".join(args.run))
        return 2
    try:
        settings = settings_from(args.sampler, args.frames_per_step, stream=args.stream,
                                 stream_lookahead=args.stream_lookahead,
                                 foot_locks=[FOOT_LOCKS[v] for v in args.foot_lock or ["model"]])
        contexts = list(dict.fromkeys(args.incomplete_context or ["zero"]))  # in order, each once
        v_tols = np.arange(args.v_tol_step, args.v_tol_max + 1e-9, args.v_tol_step)
        protocol = P.Protocol(
            seeds=args.seeds, seed0=args.seed, horizon=args.horizon, v_tols=tuple(float(v) for v in v_tols),
            min_frames=args.min_step_frames, incomplete=not args.no_incomplete,
            skate_height_cm=P.Protocol.skate_height_cm if args.skate_height is None else args.skate_height,
            incomplete_context=contexts[0], extra_contexts=tuple(contexts[1:]), by_style=args.by_style,
        )
    except ValueError as e:
        log.error("%s", e)
        return 2
    try:
        test = P.load_test_set(
            args.data, max_clips=args.max_clips,
            val_fraction=P.DEFAULT_VAL_FRACTION if args.split_val is None else args.split_val,
            test_fraction=P.DEFAULT_TEST_FRACTION if args.split_test is None else args.split_test,
            seed=P.DEFAULT_SPLIT_SEED if args.split_seed is None else args.split_seed,
            all_clips=args.all_clips, split=args.split, part=args.part,
        )
    except (OSError, KeyError, ValueError) as e:
        log.error("--data %s: %s", args.data, e)
        return 2
    takes = sorted(set(test.sources))
    log.info("%d %s clips from %s (%s; split by %s)", len(test.indices), args.part, test.file,
             ", ".join(takes) if len(takes) <= 12 else f"{len(takes)} takes", test.split)
    if args.by_style and test.styles is None:
        log.error("--by-style: %s has no style labels", test.file)
        return 2
    trained = [i for i, part in zip(test.indices.tolist(), test.training_parts or []) if part == "train"]
    if trained and not args.all_clips:
        log.warning("%d of the %d test clips are in the training part of the training's segment split (a model "
                    "trained on it has trained on them): %s", len(trained), len(test.indices), trained)
    sources = []
    for text in args.bundle:
        label, path = parse_source_arg(text)
        sources.append(BundleSource(path, label, threads=args.threads))
    for text in args.run:
        label, path = parse_source_arg(text)
        sources.append(RunSource(path, label, threads=args.threads))
    for text in args.moglow:
        from model.eval.moglow_source import MoGlowSource

        label, path = parse_source_arg(text)
        try:
            sources.append(MoGlowSource(path, label, threads=args.threads, eps_std=args.eps_std))
        except (OSError, ValueError) as e:
            log.error("--moglow %s: %s", path, e)
            return 2
    t0 = time.perf_counter()
    try:
        result = P.evaluate(test, sources, settings, protocol, progress=not args.no_progress)
    except ValueError as e:  # a style the model does not take (StyleError), data without the labels asked for
        log.error("%s", e)
        return 2
    result.report["seconds"] = round(time.perf_counter() - t0, 1)
    written = write_report(result, args.out, test.skeleton)
    log.info("evaluated %d model(s) x %d setting(s) in %.1f s; report: %s", len(sources), len(settings),
             time.perf_counter() - t0, written[-1])
    return 0
