"""How closely a BVH export follows the positions it was made from (the numbers of docs/SERVICE.md).

    python -m model.eval.bvh_export_check [--bundle modiff/bundles/default] [--seeds 4] [--frames 80]

Recorded clips (every clip of data/prepared/humanoid3d.npz and cmu21.npz): the joint position
error of the exported rigid skeleton, mean / 90th percentile / max in cm. Generated clips (the
bundle, histories from its data file's clips, a turn-left and a walk control, ``--seeds`` seeds):
the same error beside the generated bone-length error (|generated length - the history's length|,
the error a rigid skeleton cannot follow), and the conversion time per frame. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from model.data.dataset import load_prepared
from model.runtime.bvh_writer import export_bvh
from model.runtime.trajectory import frame_states, history_trajectory
from model.skeleton import Skeleton

REPO = Path(__file__).resolve().parents[2]


def _stats(e: np.ndarray) -> str:
    return f"{e.mean():.3f} / {np.percentile(e, 90):.3f} / {e.max():.3f}"


def _bone_errors(ex, skeleton: Skeleton, frames: slice = slice(None)) -> np.ndarray:
    """|length of each bone in the positions - the exported rigid length| (n, B)."""
    b = np.asarray(skeleton.bones())
    w = ex.world[frames]
    return np.abs(np.linalg.norm(w[:, b[:, 1]] - w[:, b[:, 0]], axis=-1) - np.linalg.norm(ex.offsets[b[:, 1]], axis=-1))


def recorded(name: str) -> str:
    data = load_prepared(REPO / f"data/prepared/{name}.npz")
    sk, clips, fps = data.skeleton, data.clips.astype(np.float64), data.fps
    P = sk.pose_dim
    exports = [export_bvh(sk, fps, c[:, :P], frame_states(c[:, P:])) for c in clips]
    err = np.concatenate([ex.position_error() for ex in exports]) * sk.unit_cm
    bone = np.concatenate([_bone_errors(ex, sk) for ex in exports]) * sk.unit_cm
    return f"| recorded {name} ({len(clips)} clips) | {_stats(err)} | {_stats(bone)} | |"


def generated(bundle_dir: Path, seeds: int, frames: int) -> str:
    from model.runtime.bundle import load_bundle
    from model.runtime.synthesis import generate

    bundle = load_bundle(bundle_dir)
    m = bundle.manifest
    sk, P, T_h = m.skeleton, m.pose_dim, m.history_frames
    data = REPO / "data/prepared" / m.training.get("data_file", f"{sk.name}.npz")
    clips = load_prepared(data).clips
    v = float(np.hypot(m.normalization.control_mean[1], m.normalization.control_std[1]))
    w = np.radians(90.0) / m.fps
    errors, bone_errors, seconds, n_frames = [], [], 0.0, 0
    for seed in range(seeds):
        for turn in (0.0, w):
            hist = clips[(7 * seed) % len(clips), :T_h]
            controls = np.tile(np.float32([0.0, v, turn]), (frames, 1))
            res = generate(bundle, hist[:, :P], hist[:, P:], controls, seed=seed)
            poses = np.concatenate([hist[:, :P], res.frames])
            observed = np.zeros((len(poses), sk.num_joints), bool)
            observed[:T_h] = True
            t0 = time.perf_counter()
            ex = export_bvh(sk, m.fps, poses, np.concatenate([history_trajectory(hist[:, P:]), res.trajectory]), observed)
            seconds += time.perf_counter() - t0
            n_frames += len(poses)
            errors.append(ex.position_error()[T_h:])
            bone_errors.append(_bone_errors(ex, sk, slice(T_h, None)))
    cm = sk.unit_cm
    return (f"| generated {sk.name} ({m.model.get('name')}, {2 * seeds} takes x {frames} frames) | "
            f"{_stats(np.concatenate(errors) * cm)} | {_stats(np.concatenate(bone_errors) * cm)} | "
            f"{1e3 * seconds / n_frames:.2f} ms |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=REPO / "modiff/bundles/default")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--frames", type=int, default=80)
    args = parser.parse_args(argv)
    print("| take | joint error of the BVH, cm: mean / p90 / max | bone-length error of the positions, cm: mean / p90 / max | export time per frame |")
    print("| --- | --- | --- | --- |")
    print(recorded("humanoid3d"))
    print(recorded("cmu21"))
    print(generated(args.bundle, args.seeds, args.frames))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
