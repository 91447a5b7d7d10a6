"""Compare the reconstruction methods of the runtime on real clips and write a markdown table.

    python -m model.eval.reconstruction_compare --bundle BUNDLE_DIR --data data/prepared/humanoid3d.npz \
        --clips 16 --seeds 2 --out reconstruction.md [--split take]

Each test clip (the training's held-back split, ``model.eval.protocol.load_test_set``, by segment or
with ``--split take`` by whole take) is cut to a window of ``--frames`` frames (default 3 T_h) and
damaged in three ways:

- ``right arm, past``: the right arm removed from the first T_h frames (the paper's Table II
  setting); the later frames stay observed. The right arm is the skeleton's right shoulder joint
  (``Skeleton.shoulders``) and every joint below it, named in the report: on humanoid3d
  right_shoulder, right_elbow, right_wrist; on cmu21 RightArm, RightForeArm, RightHand,
  RightHandIndex1 (the same joints as ``modiff eval``'s Table II, ``metrics.right_arm_joints``);
- ``right arm, all frames``: the same joints removed from every frame;
- ``frames dropped``: ``--gap`` whole frames (default T_h) removed after the first T_h.

Then ``paper`` (Sec. III-E), ``inpaint`` (masked diffusion), the ``naive`` baseline (linear
interpolation in time, mean pose where never observed) and the ``mean`` baseline (the bundle's
training mean pose pasted into every missing joint) fill the holes, and the filled values are
compared with the recording: position RMSE and mean joint error over the filled joints, the bone
length RMSE of the bones that end in a filled joint (against the clip's recorded lengths), the
velocity RMSE over frame steps that touch a filled joint, and the wall time. Stochastic methods
run with ``--seeds`` seeds; the table gives mean ± std over seeds. Runs on any bundle. A styled
bundle on data with style labels fills each clip in the clip's recorded style
(``model.eval.sources.reconstruct_styled``).

The targets are ratios of position RMSE: a missing right arm against the ``mean`` baseline
(``--arm-target``, default <= 0.5x), dropped frames against linear interpolation (``naive``,
``--gap-target``, default <= 0.8x).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from model.eval.metrics import right_arm_joints
from model.eval.sources import reconstruct_styled
from model.runtime.cli import sampler_from_args
from model.runtime.reconstruction import RECONSTRUCTION_METHODS as RUNTIME_METHODS

log = logging.getLogger(__name__)

METHODS = (*RUNTIME_METHODS, "mean")  # the runtime's, and pasting the training mean pose
# The baseline each scenario's ratio is taken against, and the target ratio.
BASELINES = {"right arm": ("mean", 0.5), "frames dropped": ("naive", 0.8)}


def baseline_of(scenario: str, targets: dict[str, float] | None = None) -> tuple[str, float]:
    """(baseline method, target ratio) of a scenario name; ``targets`` overrides the target of a
    scenario kind ("right arm", "frames dropped")."""
    kind, (base, target) = next((k, v) for k, v in BASELINES.items() if k in scenario)
    return base, float((targets or {}).get(kind, target))


def ratios(rows: list[dict], targets: dict[str, float] | None = None) -> None:
    """Add ``ratio`` (position RMSE over the scenario's baseline's), ``baseline`` and ``target``
    to every row of a model method (in place); ``targets``: as for ``baseline_of``."""
    for r in rows:
        base, target = baseline_of(r["scenario"], targets)
        ref = [b for b in rows if b["scenario"] == r["scenario"] and b["method"] == base]
        if r["method"] == base or not ref:
            continue
        r["baseline"], r["target"] = base, target
        r["ratio"] = float(np.mean(r["pos_rmse"]) / np.mean(ref[0]["pos_rmse"]))
        r["meets_target"] = bool(r["ratio"] <= target)


def scenarios(skeleton, F: int, T_h: int, gap: int) -> dict[str, np.ndarray]:
    """Named (F, J) bool masks of the joints to remove."""
    J = skeleton.num_joints
    arm = right_arm_joints(skeleton)
    past = np.zeros((F, J), bool)
    past[:T_h, arm] = True
    every = np.zeros((F, J), bool)
    every[:, arm] = True
    frames = np.zeros((F, J), bool)
    frames[T_h:min(F, T_h + gap)] = True
    return {"right arm, past": past, "right arm, all frames": every, f"{gap} frames dropped": frames}


def measure(pred: np.ndarray, truth: np.ndarray, removed: np.ndarray, skeleton, fps: float) -> dict[str, float]:
    """Errors of the filled values (cm, cm/s) over a batch: pred/truth (N, F, P), removed (N, F, J)."""
    cm = skeleton.unit_cm
    N, F, _ = pred.shape
    p = pred.reshape(N, F, -1, 3).astype(np.float64)  # (N, F, J, 3)
    t = truth.reshape(N, F, -1, 3).astype(np.float64)
    d = p - t
    pos_rmse = float(np.sqrt((d[removed] ** 2).mean()) * cm)
    joint_err = float(np.linalg.norm(d, axis=-1)[removed].mean() * cm)
    bones = np.asarray(skeleton.bones())  # (B, 2) parent, child
    length = lambda x: np.linalg.norm(x[..., bones[:, 1], :] - x[..., bones[:, 0], :], axis=-1)  # noqa: E731
    ref = length(t).mean(axis=1, keepdims=True)  # (N, 1, B) recorded length per clip
    touched = removed[..., bones[:, 1]] | removed[..., bones[:, 0]]  # (N, F, B)
    bone_rmse = float(np.sqrt(((length(p) - ref)[touched] ** 2).mean()) * cm) if touched.any() else float("nan")
    step = removed[:, 1:] | removed[:, :-1]  # (N, F-1, J)
    dv = np.diff(p, axis=1) - np.diff(t, axis=1)  # (N, F-1, J, 3)
    vel_rmse = float(np.sqrt((dv[step] ** 2).mean()) * cm * fps) if step.any() else float("nan")
    return {"pos_rmse": pos_rmse, "joint_err": joint_err, "bone_rmse": bone_rmse, "vel_rmse": vel_rmse}


def _fmt(values: list[float], decimals: int = 2) -> str:
    v = np.asarray(values, np.float64)
    if len(v) == 1 or np.allclose(v, v[0]):
        return f"{v.mean():.{decimals}f}"
    return f"{v.mean():.{decimals}f} ± {v.std():.{decimals}f}"


def run(args: argparse.Namespace) -> int:
    from model.eval.protocol import load_test_set
    from model.runtime.bundle import load_bundle

    bundle = load_bundle(args.bundle, intra_threads=args.threads)
    m = bundle.manifest
    test = load_test_set(args.data, max_clips=args.clips or None, all_clips=args.all_clips, split=args.split)
    if test.skeleton.pose_dim != m.pose_dim or test.skeleton.joints != m.skeleton.joints:
        log.error("%s: skeleton %s does not match the bundle's %s", Path(args.data).name, test.skeleton.name, m.skeleton.name)
        return 2
    styles = test.styles if m.style is not None else None  # each clip in its recorded style
    if styles is not None and set(styles) - set(m.style.names):
        log.error("%s: the clips' styles %s are not styles of the bundle (%s)", Path(args.data).name,
                  sorted(set(styles) - set(m.style.names)), ", ".join(m.style.names))
        return 2
    T_h = m.history_frames
    F = min(args.frames or 3 * T_h, test.clips.shape[1])
    poses, controls = test.poses[:, :F], test.controls[:, :F]  # (N, F, P), (N, F, 3)
    sampler = sampler_from_args(args, m)
    fps_ = args.frames_per_step or m.frames_per_step
    log.info("%d clips x %d frames, sampler %s %d, %d frames per step", len(poses), F, sampler.name, sampler.steps, fps_)

    rows = []
    for scen, removed in scenarios(m.skeleton, F, T_h, args.gap or T_h).items():
        for method in args.methods:
            rows.append(compare_method(bundle, poses, controls, removed, scen, method, args.seeds, sampler, fps_,
                                       styles))
    targets = {"right arm": args.arm_target, "frames dropped": args.gap_target}
    ratios(rows, targets)
    arm = [m.skeleton.joints[j] for j in right_arm_joints(m.skeleton)]
    held = ("clips" if args.all_clips else
            "held-back test clips (whole test takes of the split by take)" if args.split == "take" else
            "held-back test clips (the training's split by segment)")
    setup = (f"- bundle: `{Path(args.bundle).name}` ({m.model.get('name')} {m.model.get('version')}), "
             f"sampler {sampler.name} {sampler.steps} steps, {fps_} frame(s) per step",
             f"- data: `{test.file}`, {len(poses)} {held} from {len(set(test.sources))} takes "
             f"x {F} frames at {m.fps:g} fps; seeds per stochastic method: {args.seeds}",
             f"- right arm ({m.skeleton.name}): {', '.join(arm)} (the right shoulder joint and every joint below it)",
             "- styles: " + ("each clip filled in its recorded style (" + ", ".join(
                 f"{k} {v}" for k, v in sorted(Counter(styles).items())) + " clips)" if styles is not None else
                 "the bundle's default style" if m.style is not None else "none (the bundle has no styles)"))
    text = markdown(rows, setup)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
        log.info("wrote %s", args.out)
    sys.stdout.write(text)
    return 0


def compare_method(bundle, poses: np.ndarray, controls: np.ndarray, removed: np.ndarray, scenario: str, method: str,
                   seeds: int, sampler, frames_per_step: int, styles: list[str] | None = None) -> dict:
    """One table row: ``method`` fills the joints ``removed`` (F, J) from every clip of ``poses``
    (N, F, P), with ``seeds`` seeds when it is stochastic (each clip in its style of ``styles``,
    None: the bundle's default); the errors per seed and the time per clip."""
    m = bundle.manifest
    N, F = poses.shape[:2]
    damaged = poses.copy()
    damaged.reshape(N, F, -1, 3)[:, removed] = np.nan
    mask = np.broadcast_to(removed, (N,) + removed.shape)
    runs = [0] if method in ("naive", "mean") else list(range(seeds))
    per_seed, seconds = [], 0.0
    for k in runs:
        t0 = time.perf_counter()
        if method == "mean":  # paste the training mean pose into every missing value
            pred = np.where(np.isnan(damaged), np.asarray(m.normalization.pose_mean, np.float32), damaged)
        else:
            out = reconstruct_styled(bundle, list(damaged), list(controls), method=method,
                                     seeds=[k * 100_003 + i for i in range(N)], sampler=sampler,
                                     frames_per_step=frames_per_step, styles=styles)
            pred = np.stack([o.poses for o in out])
        seconds += time.perf_counter() - t0
        assert np.array_equal(pred[~np.isnan(damaged)], damaged[~np.isnan(damaged)])
        per_seed.append(measure(pred, poses, mask, m.skeleton, m.fps))
    row = {"scenario": scenario, "method": method, "seconds_per_clip": seconds / (len(runs) * N)}
    for key in ("pos_rmse", "joint_err", "bone_rmse", "vel_rmse"):
        row[key] = [s[key] for s in per_seed]
    log.info("%s / %s: position RMSE %s cm (%.2f s per clip)", scenario, method, _fmt(row["pos_rmse"]),
             row["seconds_per_clip"])
    return row


def markdown(rows: list[dict], setup: tuple[str, ...]) -> str:
    """The report: ``setup`` (the bundle and data lines), the table of ``rows`` and the targets."""
    lines = [
        "# Reconstruction: paper (III-E) vs inpainting vs naive interpolation vs the mean pose",
        "",
        *setup,
        "- errors over the filled joints only, against the recording; bone RMSE over bones ending in "
        "a filled joint, against each clip's recorded lengths; mean ± std over seeds",
        "",
        "- baselines: `naive` = linear interpolation in time per value (held at the ends, the mean pose where "
        "never observed); `mean` = the training mean pose pasted into every missing joint",
        "",
        "| scenario | method | position RMSE (cm) | ratio to baseline | joint error (cm) | bone-length RMSE (cm) "
        "| velocity RMSE (cm/s) | s / clip |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ratio = f"{r['ratio']:.2f} x {r['baseline']}" if "ratio" in r else "-"
        lines.append(f"| {r['scenario']} | {r['method']} | {_fmt(r['pos_rmse'])} | {ratio} | {_fmt(r['joint_err'])} | "
                     f"{_fmt(r['bone_rmse'])} | {_fmt(r['vel_rmse'], 1)} | {r['seconds_per_clip']:.3f} |")
    targets = [r for r in rows if "ratio" in r and r["method"] in ("paper", "inpaint")]
    if targets:
        lines += ["", "## Targets: position RMSE as a ratio to the baseline", "",
                  "| scenario | method | ratio | target | met |", "| --- | --- | --- | --- | --- |"]
        for r in targets:
            lines.append(f"| {r['scenario']} | {r['method']} | {r['ratio']:.2f} x {r['baseline']} | "
                         f"<= {r['target']:g} | {'yes' if r['meets_target'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory")
    p.add_argument("--data", type=Path, required=True, help="prepared clip file (.npz)")
    p.add_argument("--clips", "--max-clips", dest="clips", type=int, default=16,
                   help="test clips to use, spread over the split (default 16; 0 = every test clip)")
    p.add_argument("--all-clips", action="store_true", help="use every clip, not the held-back test split")
    p.add_argument("--split", choices=("segment", "take"), default="segment",
                   help="how the test clips are held back: 'segment' (default, the training's split) or 'take' "
                        "(whole takes, as modiff eval --split take)")
    p.add_argument("--arm-target", type=float, default=BASELINES["right arm"][1],
                   help="target ratio of a missing right arm to the mean pose (default 0.5)")
    p.add_argument("--gap-target", type=float, default=BASELINES["frames dropped"][1],
                   help="target ratio of dropped frames to linear interpolation (default 0.8)")
    p.add_argument("--frames", type=int, default=None, help="window length in frames (default 3 T_h)")
    p.add_argument("--gap", type=int, default=None, help="whole frames dropped after the first T_h (default T_h)")
    p.add_argument("--seeds", type=int, default=2, help="seeds per stochastic method (default 2)")
    p.add_argument("--methods", type=lambda s: s.split(","), default=list(METHODS), help="comma-separated subset")
    p.add_argument("--sampler", choices=("ddpm", "ddim"), default=None, help="sampler (default: the bundle's)")
    p.add_argument("--steps", type=int, default=None, help="sampler steps")
    p.add_argument("--frames-per-step", type=int, default=None, help="frames kept per denoising loop")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--out", type=Path, default=None, help="markdown file to write (and a .json beside it)")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    bad = [x for x in args.methods if x not in METHODS]
    if bad:
        p.error(f"--methods: unknown {bad} (expected a subset of {','.join(METHODS)})")
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
