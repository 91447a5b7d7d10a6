"""``python -m bench.train_throughput --out docs/bench/train_throughput.json``: ``modiff train`` steps per
setting (threads, batch, noise levels K per window, bf16 autocast) against torch's measured matmul
peak (bench/README.md; the results: docs/BENCHMARKS.md, "Training throughput")."""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from bench.flops import Dims, decoder_graph, encoder_graph
from bench.machine import peak
from bench.stats import markdown_table, median, time_calls, write_outputs
from model.data.dataset import load_prepared
from model.nn.config import get_preset
from model.nn.train import Dist, Trainer
from model.runtime.schedule import PREDICTIONS

log = logging.getLogger("bench.train_throughput")


def _trainer(args, threads: int, batch: int, k: int, autocast: str):
    torch.set_num_threads(threads)
    cfg = get_preset(args.preset).replace(
        train={"batch_size": batch, "autocast": autocast, "max_steps": 10**6, "eval_every": 10**9,
               "checkpoint_every": 10**9, "log_every": 10**9},
        loss={"noise_levels": k}, diffusion={"prediction": args.prediction})
    out = Path(tempfile.mkdtemp(prefix="modiff-tput-"))
    return Trainer(cfg, load_prepared(args.data), Path(args.data).name, out, Dist(), progress=False)


def run(args) -> dict:
    """The settings interleaved over rounds; the training GFLOP/s is 3x the analytic forward count."""
    d = Dims.from_config(get_preset(args.preset).model)
    enc, dec = encoder_graph(d), decoder_graph(d)
    settings = [(t, b, k, a) for t in args.threads for b in args.batch for k in args.k for a in args.autocast]
    trainers = {s: _trainer(args, *s) for s in settings}
    peaks = {(t, a): peak(t, (512, 1024) if a != "bf16" else (1024,), 0.5,
                          engines=("torch-bf16" if a == "bf16" else "torch",))["peak_gflops"]
             for t in args.threads for a in {"", *args.autocast}}
    per = {s: [] for s in settings}
    for r in range(args.rounds):
        for s in settings:  # median seconds per optimiser step (batch cut, loss, backward, Adam, EMA)
            torch.set_num_threads(s[0])
            tr, rng = trainers[s], np.random.default_rng(r)
            per[s].append(median(time_calls(lambda: tr.optimizer_step(*tr.windows.get(
                rng.integers(0, len(tr.windows), size=s[1])), 0.1), repeats=args.steps, warmup=1)))
            log.info("round %d %s: %.3f s/step", r, s, per[s][-1])
    rows = []
    for (t, b, k, a), ts in per.items():
        sec = median(ts)
        g = 3 * (enc * b + dec * b * k) / sec / 1e9
        fp32, same = peaks[t, ""], peaks[t, a]
        rows.append({"threads": t, "batch": b, "noise_levels": k, "autocast": a or "fp32", "s_per_step": sec,
                     "windows_per_s": b / sec, "terms_per_s": b * k / sec, "gflops": g, "peak_gflops": fp32,
                     "fraction_of_peak": g / fp32, "peak_gflops_same_precision": same,
                     "fraction_of_same_precision_peak": g / same,
                     "epoch_minutes": len(trainers[t, b, k, a].windows) / (b / sec) / 60})
    return {"preset": args.preset, "prediction": args.prediction, "data": args.data, "cpu_count": os.cpu_count(),
            "forward_mflop_per_window": {"encoder": enc / 1e6, "decoder": dec / 1e6},
            "windows_per_epoch": len(next(iter(trainers.values())).windows), "rows": rows}


def table(res: dict) -> str:
    return markdown_table(
        ["threads", "batch", "K", "precision", "s/step", "windows/s", "terms/s", "GFLOP/s", "fp32 peak", "of fp32 peak",
         "same-precision peak", "of it", "min/epoch"],
        [(str(r["threads"]), str(r["batch"]), str(r["noise_levels"]), r["autocast"], f"{r['s_per_step']:.3f}",
          f"{r['windows_per_s']:.0f}", f"{r['terms_per_s']:.0f}", f"{r['gflops']:.1f}", f"{r['peak_gflops']:.0f}",
          f"{100 * r['fraction_of_peak']:.0f}%", f"{r['peak_gflops_same_precision']:.0f}",
          f"{100 * r['fraction_of_same_precision_peak']:.0f}%", f"{r['epoch_minutes']:.1f}") for r in res["rows"]],
        align="l" * 13)


def main(argv=None) -> int:
    ints = lambda s: [int(x) for x in s.split(",")]  # noqa: E731
    ap = argparse.ArgumentParser(prog="python -m bench.train_throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--prediction", default="x0", choices=PREDICTIONS)
    ap.add_argument("--data", default="data/prepared/humanoid3d.npz")
    ap.add_argument("--threads", type=ints, default=[1, 2])
    ap.add_argument("--batch", type=ints, default=[64, 256])
    ap.add_argument("--k", type=ints, default=[1, 4])
    ap.add_argument("--autocast", type=lambda s: ["" if x == "fp32" else x for x in s.split(",")], default=["", "bf16"])
    ap.add_argument("--steps", type=int, default=5, help="timed steps per setting and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", help="write the results as JSON here (and a .md table beside it)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    res = run(args)
    print(table(res))
    if args.out:
        write_outputs(Path(args.out).parent, Path(args.out).stem, res, table(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
