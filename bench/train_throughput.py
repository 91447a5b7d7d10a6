"""``python -m bench.train_throughput``: ``modiff train`` speed against the machine's matmul peak.

For each setting (threads, batch, noise levels K per encoded window, bf16 autocast) it builds
the real ``Trainer`` on the prepared data and times optimiser steps (data, forward, backward,
Adam, EMA), interleaving the settings over rounds so that a noisy neighbour hits all of them.
Reports windows/s, loss terms/s (windows x K), the analytic training GFLOP/s (3x the forward
FLOPs of ``bench.flops``: forward plus a backward of twice its cost) and that rate as a fraction
of torch's measured fp32 matmul peak at the same thread count.

    python -m bench.train_throughput --out docs/bench/train_throughput.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from pathlib import Path

from bench.flops import Dims, decoder_graph, encoder_graph
from bench.stats import median, time_calls
from bench.tables import markdown_table

log = logging.getLogger("bench.train_throughput")


def _trainer(preset: str, data: str, batch: int, k: int, autocast: str, threads: int, prediction: str):
    import torch

    from model.data.dataset import load_prepared
    from model.nn.config import get_preset
    from model.nn.train import Dist, Trainer

    torch.set_num_threads(threads)
    cfg = get_preset(preset)
    cfg = cfg.replace(train={"batch_size": batch, "autocast": autocast, "max_steps": 10**6, "eval_every": 10**9,
                             "checkpoint_every": 10**9, "log_every": 10**9},
                      loss={"noise_levels": k}, diffusion={"prediction": prediction})
    out = Path(tempfile.mkdtemp(prefix="modiff-tput-"))
    return Trainer(cfg, load_prepared(data), Path(data).name, out, Dist(), progress=False)


def time_steps(trainer, steps: int, seed: int) -> float:
    """Median seconds per optimiser step (batch cut, loss, backward, Adam, EMA) over ``steps`` steps,
    after one untimed step (allocator, autocast caches)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    n, b = len(trainer.windows), trainer.cfg.train.batch_size
    return median(time_calls(lambda: trainer.optimizer_step(*trainer.windows.get(rng.integers(0, n, size=b)), 0.1),
                             repeats=steps, warmup=1))


def bf16_peak(threads: int, n: int = 1024, seconds: float = 0.5) -> float:
    """torch's bf16 matmul GFLOP/s at ``threads`` threads (median of timed products)."""
    import torch

    torch.set_num_threads(threads)
    a = torch.randn(n, n, dtype=torch.bfloat16)
    b = torch.randn(n, n, dtype=torch.bfloat16)
    ts = time_calls(lambda: torch.mm(a, b), repeats=5, min_seconds=seconds, warmup=2)
    return 2.0 * n ** 3 / median(ts) / 1e9


def run(args) -> dict:
    import torch

    from bench.machine import peak
    from model.nn.config import get_preset

    cfg = get_preset(args.preset)
    d = Dims.from_config(cfg.model)
    enc, dec = encoder_graph(d), decoder_graph(d)
    settings = [(t, b, k, a) for t in args.threads for b in args.batch for k in args.k for a in args.autocast]
    trainers = {}
    for t, b, k, a in settings:
        trainers[(t, b, k, a)] = _trainer(args.preset, args.data, b, k, a, t, args.prediction)
    peaks = {t: peak(t, sizes=(512, 1024), seconds=0.5, engines=("torch",))["peak_gflops"] for t in args.threads}
    peaks_bf16 = {t: bf16_peak(t) for t in args.threads}
    per = {s: [] for s in settings}
    for r in range(args.rounds):
        for s in settings:
            torch.set_num_threads(s[0])
            tr = trainers[s]
            per[s].append(time_steps(tr, args.steps, seed=r))
            log.info("round %d %s: %.3f s/step", r, s, per[s][-1])
    rows = []
    for (t, b, k, a), ts in per.items():
        sec = median(ts)
        flops = 3 * (enc * b + dec * b * k)
        g = flops / sec / 1e9
        rows.append({"threads": t, "batch": b, "noise_levels": k, "autocast": a or "fp32", "s_per_step": sec,
                     "windows_per_s": b / sec, "terms_per_s": b * k / sec, "gflops": g,
                     "peak_gflops": peaks[t], "fraction_of_peak": g / peaks[t],
                     "peak_gflops_same_precision": peaks_bf16[t] if a == "bf16" else peaks[t],
                     "fraction_of_same_precision_peak": g / (peaks_bf16[t] if a == "bf16" else peaks[t]),
                     "epoch_minutes": len(trainers[(t, b, k, a)].windows) / (b / sec) / 60})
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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    from model.runtime.schedule import PREDICTIONS

    ap.add_argument("--prediction", default="x0", choices=PREDICTIONS)
    ap.add_argument("--data", default="data/prepared/humanoid3d.npz")
    ap.add_argument("--threads", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    ap.add_argument("--batch", type=lambda s: [int(x) for x in s.split(",")], default=[64, 256])
    ap.add_argument("--k", type=lambda s: [int(x) for x in s.split(",")], default=[1, 4])
    ap.add_argument("--autocast", type=lambda s: ["" if x == "fp32" else x for x in s.split(",")], default=["", "bf16"])
    ap.add_argument("--steps", type=int, default=5, help="timed steps per setting and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=None, help="write the results as JSON here (and a .md table beside it)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    res = run(args)
    print(table(res))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2))
        Path(args.out).with_suffix(".md").write_text(table(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
