"""The styles evaluation end to end: load and check the bundle and the data, split the takes, run
the four measurements (style accuracy, gait per style, rollouts, GIFs) and assemble the report."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from model.eval import metrics as M
from model.eval.styles.accuracy import ACCURACY_RATIO, confusion_figures, fit_recorded, generated_accuracy
from model.eval.styles.classifier import CLASSIFIER_GRID
from model.eval.styles.figures import GIF_LIMIT_BYTES
from model.eval.styles.gait import SPEED_TOL, per_style_gait
from model.eval.styles.generation import VARIANT_LABELS, VARIANTS, generate_test_rows, parse_sampler, sampler_label
from model.eval.styles.gifs import DEFAULT_CHANGES, style_gifs
from model.eval.styles.report import clean
from model.eval.styles.rollout import ROLLOUT_TOL, ROLLOUT_WINDOW_S, style_rollouts, style_speeds
from model.eval.styles.takes import split_takes, spread
from model.eval.styles.windows import SKIP, STRIDE, WINDOW

log = logging.getLogger(__name__)


@dataclass
class Options:
    """The settings of one evaluation (``modiff eval-styles``' options)."""

    seeds: int = 3
    seed0: int = 0
    sampler: str = "default"
    window: int = WINDOW
    stride: int = STRIDE
    skip: int = SKIP
    max_takes: int | None = None  # at most this many test takes (spread over the split)
    max_frames: int | None = None  # at most this many generated frames per test take
    rollout_seconds: float = 20.0
    rollout_window: float = ROLLOUT_WINDOW_S  # seconds of each consecutive cadence window
    rollout_histories: int = 1  # test walking takes per style whose history starts a rollout
    rollout_speeds: str = "style"  # "style": each style at its recorded walking speed; "default": commands' defaults
    gif_frames: int = 160
    gif_step: int = 2
    changes: tuple = DEFAULT_CHANGES
    gifs: bool = True
    batch: int = 256
    grid: tuple = CLASSIFIER_GRID
    fractions: tuple = (0.8, 0.1, 0.1)
    split_seed: int = 0
    part: str = "test"  # "val": the validation takes stand in for the test takes (choosing settings)
    frames_per_step: int | None = None  # None: the sampler's (``parse_sampler``)


def evaluate(bundle_dir, data_path, out: Path, opts: Options = Options(), threads: int = 1) -> dict:
    """Run the four measurements and write the figures into ``out``; returns the JSON report."""
    from model.data.dataset import load_prepared
    from model.runtime.bundle import load_bundle

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bundle = load_bundle(bundle_dir, intra_threads=threads)
    m = bundle.manifest
    if m.style is None:
        raise ValueError(f"{bundle_dir}: the bundle has no styles (its manifest has no style section)")
    names = tuple(m.style.names)
    data = load_prepared(data_path)
    if data.style is None:
        raise ValueError(f"{data_path}: the data file has no style labels")
    unknown = sorted(set(data.style.tolist()) - set(names))
    if unknown:
        raise ValueError(f"{data_path}: styles {unknown} are not the bundle's ({', '.join(names)})")
    sk, fps, T_h = m.skeleton, m.fps, m.history_frames
    if data.skeleton.joints != sk.joints or abs(data.fps - fps) > 1e-6:
        raise ValueError(f"{data_path}: skeleton/fps ({data.skeleton.name}, {data.fps}) differ from the bundle's "
                         f"({sk.name}, {fps})")
    trained_on = m.training.get("data_file") or ""
    if trained_on and Path(trained_on).name != Path(data_path).name:
        log.warning("the bundle was trained on %s, not %s: the test takes may not be held back", trained_on,
                    Path(data_path).name)
    sampler, k_step = parse_sampler(opts.sampler, m)
    if opts.frames_per_step is not None:
        if not 1 <= opts.frames_per_step <= m.horizon_frames:
            raise ValueError(f"frames_per_step: expected 1..{m.horizon_frames}, got {opts.frames_per_step}")
        k_step = opts.frames_per_step
    s_label = sampler_label(m, sampler, k_step)
    parts = split_takes(data, opts.fractions, opts.split_seed)
    if opts.part == "val":  # compare with, and generate from, the validation takes; the test takes stay unseen
        parts = {**parts, "test": parts["val"]}
    elif opts.part != "test":
        raise ValueError(f"part: expected 'test' or 'val', got {opts.part!r}")
    train, val, test_all = parts["train"], parts["val"], parts["test"]
    skip0 = T_h + opts.skip
    log.info("takes: %d train, %d val, %d test; %s", len(train), len(val), len(test_all), s_label)

    # 1. the classifier on recorded windows, then every test history generated in every style
    fit = fit_recorded(parts, names, fps, opts, skip0)
    test = test_all.subset(spread(len(test_all), opts.max_takes))
    test = test.subset(test.lengths >= T_h + 2)
    rows = generate_test_rows(bundle, test, names, opts, sampler, k_step)
    accuracy_report, cms_gen = generated_accuracy(fit, rows, names, fps, opts, skip0)
    figures = confusion_figures(fit, cms_gen, names, opts.window, opts.seeds, out)
    # 2. walking speed and cadence per style (requested = the take's own style)
    gait_report, rec_cadence = per_style_gait(rows, test, names, sk, fps, T_h, opts.seeds)
    # 3. rollouts under commands
    speeds = style_speeds(train, fps, names)
    rollout_report, roll_seconds = style_rollouts(bundle, test, names, speeds, rec_cadence, rows.frames, opts,
                                                  sampler, k_step)
    # 4. GIFs
    gifs = style_gifs(bundle, test, names, speeds, sampler, k_step, opts, out) if opts.gifs else {}

    report = {
        "model": {"bundle": Path(bundle_dir).name, **dict(m.model), "styles": list(names),
                  "default_style": m.style.default,
                  "ramp_frames": m.style.ramp_frames, "foot_lock_in_manifest": m.foot_lock is not None,
                  "history_frames": T_h},
        "data": {"file": Path(data_path).name, "skeleton": sk.name, "fps": fps,
                 "split": {"fractions": list(opts.fractions), "seed": opts.split_seed, "part": opts.part,
                           "takes": {"train": len(train), "val": len(val), "test": len(test_all)},
                           "test_takes_generated": len(test), "test_clips": test.clip.tolist()}},
        "sampler": s_label, "seeds": opts.seeds, "seed0": opts.seed0,
        "variants": {v: VARIANT_LABELS[v] + (" (what the service serves)" if (v == "lock") == (m.foot_lock is not None)
                                            else "") for v in VARIANTS},
        "windows": {"frames": opts.window, "stride": opts.stride,
                    "generated_start": f"generated frame {opts.skip} (frame {skip0} of the take)"},
        "classifier": fit.report(),
        "accuracy": accuracy_report,
        "gait": gait_report,
        "rollout": rollout_report,
        "gifs": gifs,
        "figures": figures + [g["file"] for g in gifs.values()],
        "targets": {"accuracy_ratio": ACCURACY_RATIO, "speed_cadence_tolerance": SPEED_TOL,
                    "rollout_cadence_tolerance": ROLLOUT_TOL, "bone_off": M.BONE_OFF,
                    "gif_limit_bytes": GIF_LIMIT_BYTES},
    }
    log.info("done in %.0f s (generation %.0f s + rollouts %.0f s)", time.perf_counter() - t_start, rows.gen.seconds,
             roll_seconds)
    return clean(report)
