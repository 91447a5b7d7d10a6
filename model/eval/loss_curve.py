"""``python -m model.eval.loss_curve RUN_DIR --out PNG``: the training and validation loss of a run.

Reads the loss history stored in ``RUN_DIR/checkpoint.pt`` (train: the mean loss of every
``log_every`` steps; val: the fixed-window validation loss, EMA weights) and plots both against
the optimiser step, with the epoch on a second axis.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def plot(run_dir: str, out: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    ck = torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=True)
    h = ck["history"]
    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    if h.get("train"):
        s, v = zip(*h["train"])
        ax.plot(s, v, lw=0.8, color="0.6", label="training loss (incl. geometric terms)")
    if h.get("val"):
        s, v = zip(*h["val"])
        ax.plot(s, v, "o-", ms=3, color="tab:blue", label="validation MSE (EMA weights)")
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    steps_per_epoch = max(1, ck["step"] // max(1, ck["epoch"]))
    top = ax.secondary_xaxis("top", functions=(lambda x: x / steps_per_epoch, lambda e: e * steps_per_epoch))
    top.set_xlabel("epoch")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return Path(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run_dir")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    plot(args.run_dir, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
