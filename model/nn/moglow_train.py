"""``modiff train --model moglow``: maximum-likelihood training of the MoGlow baseline.

The same prepared data, segment split, augmentation, normalization and windows as MoDiff
(``model.nn.data``): a training sequence is a window of T_h history frames and ``seq_frames``
targets; every target is conditioned on its previous T_h poses (pose-history dropout applied
to those only) and its controls, and the coupling LSTMs run over the targets from zero state.
The loss is the published one (NLL in bits per frame, mean over the batch); the logs report the
NLL per modelled value in nats. RUN_DIR gets ``train.log`` and ``checkpoint.pt`` (config,
weights, optimizer, RNG states, normalization, skeleton, data provenance); ``--resume`` continues.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from model.data.dataset import PreparedData, load_prepared
from model.nn.data import Splits, Windows, make_splits
from model.nn.moglow import MoGlow, pose_history_dropout, sequence_inputs
from model.nn.moglow_config import MoGlowConfig, get_preset
from model.nn.network import count_parameters
from model.nn.run_dir import (CHECKPOINT, VAL_SEED, LossWindow, add_file_log, progress_bar, remove_file_log,
                              run_record, save_checkpoint)

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
BEST = "best.pt"  # the checkpoint of the lowest validation NLL so far (flows overfit small data: early stopping)
MODIFF_ONLY = ("encoder", "horizon")  # ``modiff train`` options that mean nothing for MoGlow
CONSTANT_STD = 1e-6  # a pose value whose training std is below this (data units) is constant


def config_from_args(args: argparse.Namespace) -> MoGlowConfig:
    """The MoGlow preset with the command line's overrides applied."""
    cfg = get_preset(args.preset)
    train = {}
    if args.epochs is not None:
        train.update(epochs=args.epochs, max_steps=0)
    if args.max_steps is not None:
        train.update(max_steps=args.max_steps, epochs=0)
    for key in ("batch_size", "lr", "seed"):
        if getattr(args, key, None) is not None:
            train[key] = getattr(args, key)
    if args.no_dropout:
        train["pose_dropout"] = 0.0
    return cfg.replace(train=train)


def run(args: argparse.Namespace) -> int:
    """``modiff train --model moglow ...``; returns the exit status."""
    given = [f"--{k}" for k in MODIFF_ONLY if getattr(args, k, None)]
    if given:
        log.error("%s: MoDiff options, not used by --model moglow", ", ".join(given))
        return 2
    out = Path(args.out)
    if args.resume:
        if not (out / CHECKPOINT).is_file():
            log.error("--resume: %s not found", out / CHECKPOINT)
            return 2
        ck = torch.load(out / CHECKPOINT, map_location="cpu", weights_only=True)
        if ck.get("kind") != MoGlowConfig.kind:
            log.error("--resume: %s is not a MoGlow run (drop --model moglow to resume it)", out / CHECKPOINT)
            return 2
        cfg = MoGlowConfig.from_dict(ck["config"])
        if args.max_steps is not None:
            cfg = cfg.replace(train={"max_steps": args.max_steps, "epochs": 0})
        elif args.epochs is not None:
            cfg = cfg.replace(train={"epochs": args.epochs, "max_steps": 0})
    else:
        try:
            cfg = config_from_args(args)
        except ValueError as e:
            log.error("%s", e)
            return 2
    try:
        train(cfg, args.data, out, resume=args.resume, threads=args.threads, progress=not args.no_progress)
    except ValueError as e:
        log.error("%s", e)
        return 2
    return 0


def lr_at(cfg: MoGlowConfig, step: int) -> float:
    """The published noam schedule: lr * sqrt(w) * min(n / w^1.5, 1 / sqrt(n)), n = step + 1, floored after warm-up."""
    t = cfg.train
    w, n = float(max(1, t.warmup_steps)), step + 1.0
    lr = t.lr * math.sqrt(w) * min(n * w**-1.5, n**-0.5)
    return max(lr, t.min_lr) if step > w else lr


def constant_dims(clips: np.ndarray, pose_dim: int) -> tuple[int, ...]:
    """Pose values that never vary in the (raw) training clips (N, F, P + 3)."""
    std = clips[..., :pose_dim].reshape(-1, pose_dim).std(0)
    return tuple(int(d) for d in np.flatnonzero(std < CONSTANT_STD))


class MoGlowTrainer:
    """State of one MoGlow training run; ``fit`` trains to the configured length, checkpointing as it goes."""

    def __init__(self, cfg: MoGlowConfig, data: PreparedData, data_file: str, out: Path, progress: bool = True,
                 device: torch.device | None = None):
        self.out, self.progress, self.data, self.data_file = out, progress, data, data_file
        self.device = device or torch.device("cuda" if torch.cuda.is_available() else "cpu")
        t = cfg.train
        splits: Splits = make_splits(
            data, (1.0 - t.val_fraction - t.test_fraction, t.val_fraction, t.test_fraction), t.split_seed, t.augment
        )
        P = data.skeleton.pose_dim
        raw_train = splits.normalization.denormalize_clips(splits.train)
        cfg = cfg.replace(flow={"pose_dim": P, "constant_dims": constant_dims(raw_train, P)})
        self.cfg, self.splits = cfg, splits
        T_h, L = cfg.flow.history_frames, t.seq_frames
        F = data.clips.shape[1]
        if F < T_h + L:
            raise ValueError(f"{data_file}: clips of {F} frames are shorter than T_h + seq_frames = {T_h + L}")
        self.windows = Windows(splits.train, P, T_h, L)
        self.val_windows = Windows(splits.val, P, T_h, L)
        self.steps_per_epoch = max(1, len(self.windows) // t.batch_size)
        self.total_steps = t.epochs * self.steps_per_epoch if t.epochs > 0 else t.max_steps

        torch.manual_seed(t.seed)
        self.model = MoGlow(cfg.flow).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=t.lr, betas=(0.9, 0.999), eps=1e-8)
        # Randomness: a numpy generator orders the windows, a torch generator draws the dropout.
        self.window_rng = np.random.default_rng(t.seed)
        self.dropout_gen = torch.Generator(device=self.device).manual_seed(t.seed * 1000 + 1)
        self.step = self.epoch = 0
        self.seconds = 0.0
        self.epoch_rng_state = self.window_rng.bit_generator.state
        self.history: dict[str, list] = {"val": [], "train": []}
        self.best_val = float("inf")
        self.val_batch = self._fixed_val_batch()

    # ------------------------------------------------------------------ checkpoint
    def state(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "kind": MoGlowConfig.kind,
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            **run_record(self),
            "rng": {"torch": torch.get_rng_state(), "dropout": self.dropout_gen.get_state(),
                    "window_epoch_start": self.epoch_rng_state},
            "history": self.history,
            "best_val": self.best_val,
        }

    def save(self) -> None:
        save_checkpoint(self.state(), self.out / CHECKPOINT)
        log.info("checkpoint: step %d, epoch %d -> %s", self.step, self.epoch, CHECKPOINT)

    def save_if_best(self, val: float) -> None:
        """Keep ``best.pt``, the checkpoint of the lowest validation NLL so far."""
        if val < self.best_val:
            self.best_val = val
            save_checkpoint(self.state(), self.out / BEST)
            log.info("best validation nll so far: step %d -> %s", self.step, BEST)

    def load(self, ck: dict) -> None:
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step, self.epoch, self.seconds = int(ck["step"]), int(ck["epoch"]), float(ck["seconds"])
        self.history = ck.get("history", self.history)
        self.best_val = float(ck.get("best_val", float("inf")))
        torch.set_rng_state(ck["rng"]["torch"])
        self.dropout_gen.set_state(ck["rng"]["dropout"])
        self.epoch_rng_state = ck["rng"]["window_epoch_start"]
        log.info("resumed from step %d (epoch %d, %.0f s trained)", self.step, self.epoch, self.seconds)

    # ------------------------------------------------------------------ loop
    def _batch(self, idx: np.ndarray, dropout: float) -> tuple[torch.Tensor, torch.Tensor]:
        motion, control, y0 = (x.to(self.device) for x in self.windows.get(idx))
        x, hist, ctrl = sequence_inputs(torch.cat([motion, y0], 1), control, self.cfg.flow)
        hist = pose_history_dropout(hist, dropout, self.cfg.flow.pose_dim, self.dropout_gen)
        return x, torch.cat([hist, ctrl], -1)

    def _fixed_val_batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        g = np.random.default_rng(VAL_SEED)
        n = min(self.cfg.train.val_windows, len(self.val_windows))
        idx = g.choice(len(self.val_windows), size=n, replace=False)
        motion, control, y0 = self.val_windows.get(idx)
        x, hist, ctrl = sequence_inputs(torch.cat([motion, y0], 1), control, self.cfg.flow)
        return x.to(self.device), torch.cat([hist, ctrl], -1).to(self.device)

    @torch.no_grad()
    def validate(self) -> float:
        """NLL per modelled value (nats) on the fixed validation sequences: clean history, zero LSTM state."""
        was = self.model.training
        self.model.eval()
        x, cond = self.val_batch
        total = 0.0
        for i in range(0, len(x), 256):
            total += float(self.model.nll(x[i : i + 256], cond[i : i + 256]).sum())
        self.model.train(was)
        return total / max(1, x.shape[0] * x.shape[1] * x.shape[2])

    def fit(self, until: int | None = None) -> dict:
        """Train until ``total_steps`` (or stop after step ``until``, checkpointed, as if interrupted)."""
        t = self.cfg.train
        stop = min(self.total_steps, until) if until is not None else self.total_steps
        self._log_start()
        bar = progress_bar(self.total_steps, self.step) if self.progress else None
        self.model.train()
        nats_per_bit = math.log(2.0) / self.cfg.flow.x_dim  # bits per frame -> nats per value
        window = LossWindow(self.step)
        last_val = float("nan")
        while self.step < stop:
            self.window_rng.bit_generator.state = self.epoch_rng_state
            perm = self.window_rng.permutation(len(self.windows))
            next_epoch_state = self.window_rng.bit_generator.state
            first = max(0, self.step - self.epoch * self.steps_per_epoch)
            for k in range(first, self.steps_per_epoch):
                if self.step >= stop:
                    break
                loss, lr = self._train_step(perm[k * t.batch_size : (k + 1) * t.batch_size])
                if k == self.steps_per_epoch - 1:
                    self.epoch += 1
                    self.epoch_rng_state = next_epoch_state
                lv = loss.item() * nats_per_bit
                if not math.isfinite(lv):
                    raise FloatingPointError(f"step {self.step}: the NLL is {lv} (lower --lr?)")
                window.add(lv)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(nll=f"{lv:.4f}", val=f"{last_val:.4f}", refresh=False)
                if self.step % t.log_every == 0 or self.step == self.total_steps:
                    mean, per_step = window.close(self.step)
                    self.history["train"].append([self.step, mean])
                    log.info("step %d/%d epoch %d nll %.5f nats/dim lr %.2e %.3f s/step",
                             self.step, self.total_steps, self.epoch, mean, lr, per_step)
                if self.step % t.eval_every == 0 or self.step == self.total_steps:
                    last_val = self.validate()
                    self.history["val"].append([self.step, last_val])
                    log.info("step %d validation nll %.5f nats/dim", self.step, last_val)
                    self.save_if_best(last_val)
                if self.step % t.checkpoint_every == 0 or self.step in (self.total_steps, stop):
                    self.save()
        if bar is not None:
            bar.close()
        return {"step": self.step, "epoch": self.epoch, "seconds": self.seconds, "history": self.history}

    def _log_start(self) -> None:
        t, flow = self.cfg.train, self.cfg.flow
        log.info(
            "training MoGlow %s (K=%d, LSTM %dx%d, %d parameters, %d of %d pose values modelled) on %s: %d training "
            "sequences of %d frames from %d clips, %d validation sequences; batch %d, %d steps/epoch, %d steps; "
            "pose dropout %.2f",
            self.cfg.preset, flow.flow_steps, flow.lstm_layers, flow.hidden, count_parameters(self.model),
            flow.x_dim, flow.pose_dim, self.data_file, len(self.windows), t.seq_frames, len(self.splits.train),
            len(self.val_windows), t.batch_size, self.steps_per_epoch, self.total_steps, t.pose_dropout,
        )

    def _train_step(self, idx: np.ndarray) -> tuple[torch.Tensor, float]:
        """One optimiser step on the windows ``idx``, counted in ``step`` and ``seconds``; returns
        (loss in bits per frame, lr)."""
        t = self.cfg.train
        t0 = time.perf_counter()
        x, cond = self._batch(idx, t.pose_dropout)
        lr = lr_at(self.cfg, self.step)
        for g in self.opt.param_groups:
            g["lr"] = lr
        # the published objective: NLL in bits per frame, mean over the batch
        loss = self.model.nll(x, cond).mean() / (math.log(2.0) * x.shape[1])
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if t.grad_clip_value > 0:
            torch.nn.utils.clip_grad_value_(self.model.parameters(), t.grad_clip_value)
        if t.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip_norm)
        self.opt.step()
        self.step += 1
        self.seconds += time.perf_counter() - t0
        return loss, lr


def train(cfg: MoGlowConfig, data_path: str | Path, out: str | Path, resume: bool = False, threads: int | None = None,
          progress: bool = True, until: int | None = None) -> dict:
    """Train (or resume) a MoGlow run in ``out``; returns the trainer's summary.

    Args:
        cfg: the configuration (the checkpoint's when resuming, with the training length extended).
        data_path: prepared clip file. out: run directory, created if missing.
        resume: continue from ``out/checkpoint.pt``. threads: torch CPU threads (default: all cores).
        progress: show a tqdm bar. until: stop (with a checkpoint) after this step.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
    handler = add_file_log(out)
    try:
        ck = torch.load(out / CHECKPOINT, map_location="cpu", weights_only=True) if resume else None
        trainer = MoGlowTrainer(cfg, load_prepared(data_path), Path(data_path).name, out, progress=progress)
        if ck is not None:
            trainer.load(ck)
        summary = trainer.fit(until)
        log.info("done: %d steps, %.0f s of training (%.3f s/step)", trainer.step, trainer.seconds,
                 trainer.seconds / max(1, trainer.step))
        return summary
    finally:
        remove_file_log(handler)


def load_moglow_run(run: str | Path) -> tuple[MoGlow, MoGlowConfig, dict]:
    """Rebuild the trained flow from ``RUN_DIR/checkpoint.pt``, or from the checkpoint file ``run``
    (e.g. ``RUN_DIR/best.pt``, the lowest validation NLL), in eval mode on the CPU."""
    path = Path(run)
    if path.is_dir():
        path = path / CHECKPOINT
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if ck.get("kind") != MoGlowConfig.kind:
        raise ValueError(f"{path}: not a MoGlow checkpoint (train one with modiff train --model moglow)")
    cfg = MoGlowConfig.from_dict(ck["config"])
    model = MoGlow(cfg.flow)
    model.load_state_dict(ck["model"])
    return model.eval(), cfg, ck
