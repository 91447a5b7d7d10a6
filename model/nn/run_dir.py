"""A training run's directory as both trainers (MoDiff's ``Trainer``, ``MoGlowTrainer``) write it.

``checkpoint.pt`` (saved atomically, with the run record every checkpoint carries), ``train.log``
(the ``model`` loggers' file handler), the seed of the fixed validation draws, and the pieces of
a training loop both trainers share: the running loss between log lines and the progress bar.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import torch

from model.nn.data import provenance
from model.nn.network import count_parameters

CHECKPOINT = "checkpoint.pt"
LOG_FILE = "train.log"
VAL_SEED = 20240601  # fixed draws (windows, steps, noise) of the validation loss, identical for every run


def run_record(trainer) -> dict:
    """The checkpoint fields both trainers keep about a run: normalization, skeleton, frame rate,
    data provenance, progress and the parameter count."""
    d = trainer.data
    return {
        "normalization": trainer.splits.normalization.to_dict(),
        "skeleton": d.skeleton.to_dict(),
        "fps": d.fps,
        "data": provenance(d, trainer.data_file, trainer.splits, trainer.cfg.train.split_seed),
        "step": trainer.step,
        "epoch": trainer.epoch,
        "total_steps": trainer.total_steps,
        "seconds": trainer.seconds,
        "parameters": count_parameters(trainer.model),
    }


def save_checkpoint(state: dict, path: Path) -> None:
    """Write a checkpoint atomically (a temporary file, then a rename): an interrupted save never
    leaves a truncated checkpoint.pt."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def add_file_log(out: Path) -> logging.Handler:
    """Log the ``model`` loggers (at INFO at least) to ``out/train.log``; returns the handler to remove."""
    handler = logging.FileHandler(out / LOG_FILE, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.getLogger("model").addHandler(handler)
    if logging.getLogger("model").getEffectiveLevel() > logging.INFO:
        logging.getLogger("model").setLevel(logging.INFO)
    return handler


def remove_file_log(handler: logging.Handler) -> None:
    logging.getLogger("model").removeHandler(handler)
    handler.close()


def progress_bar(total: int, initial: int):
    """A tqdm bar over a run's optimiser steps, starting at ``initial`` (a resumed run)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, mininterval=1.0)


class LossWindow:
    """The training loss since the last log line: its mean, and the time per step over it."""

    def __init__(self, step: int) -> None:
        self.total, self.n, self.t, self.step = 0.0, 0, time.perf_counter(), step

    def add(self, value: float) -> None:
        self.total += value
        self.n += 1

    def close(self, step: int) -> tuple[float, float]:
        """(mean loss, seconds per step) since the window opened; opens the next one at ``step``."""
        now = time.perf_counter()
        mean, per_step = self.total / self.n, (now - self.t) / max(1, step - self.step)
        self.total, self.n, self.t, self.step = 0.0, 0, now, step
        return mean, per_step
