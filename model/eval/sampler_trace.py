"""``python -m model.eval.sampler_trace``: follow the clean-sample estimate through every diffusion step.

For one clip and seed, at one sampler, it rolls the bundle out frame by frame (one frame kept per
step) and records, at every network call, the largest relative bone error of the x0 the sampler
would commit if it stopped there. The frames with the worst committed bones then show *when*
they went wrong: for the eps-predicting bundle under DDIM the first estimate (at s = S, where
x0 = (y_S - sqrt(1 - a_bar_S) eps) / sqrt(a_bar_S) multiplies the noise prediction's error by
1 / sqrt(a_bar_S)) is already broken, and the deterministic updates never correct it; the
ancestral sampler's fresh noise washes it out. docs/EVALUATION.md, "Why DDIM broke bones".

    python -m model.eval.sampler_trace --bundle modiff/bundles/default --clip 0 --seed 0   # its own sampler
    python -m model.eval.sampler_trace --bundle BUNDLE --sampler ddim:10   # NAME:STEPS within its schedule
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def trace(bundle, clip: np.ndarray, frames: int, seed: int, name: str, steps: int) -> dict:
    from model.runtime.rollout import GenerationJob, Phase
    from model.eval.metrics import frame_bone_errors, reference_bone_lengths
    from model.runtime.samplers import SamplerSpec

    m = bundle.manifest
    P, T_h, sk = m.pose_dim, m.history_frames, m.skeleton
    ref_len = reference_bone_lengths(clip[None, :, :P], sk)  # (1, B) cm, the clip's mean lengths

    def worst_rel(pose_n):
        raw = m.normalization.denormalize_pose(pose_n)[None, None]  # (1, 1, P)
        return float(frame_bone_errors(raw, ref_len, sk)[0].max())

    job = GenerationJob(m, clip[:T_h, :P], clip[:T_h, P:], clip[T_h:T_h + frames, P:], seed=seed,
                        sampler=SamplerSpec(name, steps), frames_per_step=1)
    sampler = job.sampler_impl
    per_frame, cur = [], []
    while not job.done:
        if job.phase is Phase.ENCODE:
            motion, control = job.window()
            job.start_step(bundle.encode(motion[None], control[None]))
        s, sp = job.step, job.step_prev
        y = job.sample_for_network()[None]
        out = bundle.denoise(y, np.array([s]), job.context)
        x0, _ = sampler.split(y, out, np.array([s]))
        cur.append({"s": s, "x0_worst_bone": round(worst_rel(x0[0, 0]), 3)})
        z = job.draw_z()[None] if sampler.stochastic else None
        done = job.finish_step(sampler.step(y, out, np.array([s]), np.array([sp]), z)[0])
        if done is not None:
            per_frame.append({"frame": len(per_frame), "committed_worst_bone": round(worst_rel(job.frames_n[-1]), 3),
                              "trace": cur})
            cur = []
    order = sorted(per_frame, key=lambda f: -f["committed_worst_bone"])
    ab_S = float(m.schedule.alpha_bar(m.schedule.steps))
    return {"sampler": f"{name}:{steps}", "prediction": m.prediction, "alpha_bar_S": ab_S,
            "eps_error_gain_at_S": 1.0 / np.sqrt(ab_S) if m.prediction == "eps" else 1.0,
            "frames_off_15": float(np.mean([f["committed_worst_bone"] > 0.15 for f in per_frame])),
            "worst": order[:3]}


def main(argv=None) -> int:
    from model.data.dataset import load_prepared
    from model.eval.sources import parse_sampler
    from model.runtime.bundle import load_bundle

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="modiff/bundles/default")
    ap.add_argument("--data", default="data/prepared/humanoid3d.npz")
    ap.add_argument("--clip", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--sampler", default=None, help="NAME:STEPS (default: the bundle's own, from its manifest)")
    args = ap.parse_args(argv)
    bundle = load_bundle(args.bundle)
    m = bundle.manifest
    name, steps = parse_sampler(args.sampler) if args.sampler else (m.default_sampler.name, m.default_sampler.steps)
    res = trace(bundle, load_prepared(args.data).clips[args.clip], args.frames, args.seed, name,
                steps or m.schedule.steps)  # NAME alone: the full schedule, as modiff eval reads it
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
