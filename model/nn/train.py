"""``modiff train``: diffusion training of MoDiff with diffusion data dropout (paper Algorithm 1).

One optimiser step: sample windows, a step s ~ U{1..S} and noise eps per row, form
y_s = sqrt(a_bar_s) y0 + sqrt(1 - a_bar_s) eps, replace the motion context by its diffused
version at the same s with probability p_d (``dropout.diffusion_dropout``), and regress eps with
MSE. The schedule is the numpy ``NoiseSchedule`` read through ``torch.from_numpy``.

Labelled data (``PreparedData.style``) trains a styled model: ``model.styles`` is set from the
data's style names (as ``pose_dim`` from its skeleton) and every window carries its clip's
one-hot on each frame beside the controls (``model.nn.data``); unlabelled data trains an unstyled model.

RUN_DIR gets ``train.log`` and ``checkpoint.pt`` (config, weights, EMA weights, optimizer, RNG
states, normalization, skeleton, data provenance, step/epoch): a run resumes (``--resume``) and
exports from the directory alone. Under torchrun (WORLD_SIZE > 1) the model is wrapped in
DistributedDataParallel and each process takes its share of every global batch.
"""

from __future__ import annotations

import argparse
import copy
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.nn.config import ENCODERS, PREDICTIONS, PRESETS, Config, get_preset, schedule_for
from model.data.dataset import PreparedData, load_prepared
from model.nn.data import Splits, Windows, hold_future_controls, make_splits
from model.nn.dropout import DropoutScheduler
from model.nn.losses import Geometry, diffusion_loss, geometric_terms, step_controls
from model.nn.network import MoDiff, count_parameters
from model.nn.run_dir import (CHECKPOINT, VAL_SEED, LossWindow, add_file_log, progress_bar, remove_file_log,
                              run_record, save_checkpoint)
from model.runtime.precision import cpu_flags
from model.runtime.schedule import NoiseSchedule

log = logging.getLogger(__name__)

BRANCH_CHECKPOINT = "checkpoint-dropout-start.pt"  # the last state trained with p_d = 0 (ablation branch point)
CHECKPOINT_FORMAT = 1


# ----------------------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=("modiff", "moglow"), default="modiff",
                        help="modiff (default; --encoder lstm for TimeGrad-style) or the MoGlow baseline (model.nn.moglow_train)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="configuration preset (default cpu)")
    parser.add_argument("--data", required=True, help="prepared clip file (.npz from modiff prepare)")
    parser.add_argument("--out", required=True, help="run directory (train.log, checkpoint.pt)")
    parser.add_argument("--max-steps", type=int, default=None, help="train for this many optimiser steps")
    parser.add_argument("--epochs", type=int, default=None, help="train for this many epochs (overrides the preset's max_steps)")
    parser.add_argument("--no-dropout", action="store_true", help="switch diffusion data dropout off")
    parser.add_argument("--encoder", choices=ENCODERS, default=None, help="transformer (MoDiff) or lstm (TimeGrad-style)")
    parser.add_argument("--horizon", type=int, default=None, help="T_p, future frames per window (default from preset)")
    parser.add_argument("--batch-size", type=int, default=None, help="global batch size (default from preset)")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default from preset)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default from preset)")
    parser.add_argument("--prediction", choices=PREDICTIONS, default=None, help="decoder target: eps (paper) or x0")
    parser.add_argument("--schedule", default=None, metavar="KIND:STEPS",
                        help="noise schedule, e.g. linear:100 (paper) or cosine:8 (native few-step)")
    parser.add_argument("--noise-levels", type=int, default=None, help="K (s, eps) draws per encoded window")
    parser.add_argument("--bone-loss", type=float, default=None, help="weight of the bone-length term (x0 only)")
    parser.add_argument("--velocity-loss", type=float, default=None, help="weight of the joint-velocity term (x0 only)")
    parser.add_argument("--foot-loss", type=float, default=None, help="weight of the planted-foot term (x0 only)")
    parser.add_argument("--autocast", choices=("fp32", "bf16"), default=None, help="forward precision")
    parser.add_argument("--hold-future", type=float, default=None, metavar="P",
                        help="share of training windows whose future controls are cut at a random frame and "
                             "the last one held, as a stream without them sees its window (also on --resume)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="time box: after 30 steps, fix the run's length to what fits in MINUTES (GPU runs)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads per process (default: cores / processes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


LOSS_ARGS = (("noise_levels", "noise_levels"), ("bone_loss", "bone"), ("velocity_loss", "velocity"), ("foot_loss", "foot"))


def config_from_args(args: argparse.Namespace) -> Config:
    """The preset with the command line's overrides applied."""
    cfg = get_preset(args.preset)
    model, train, dropout = {}, {}, {}
    if args.encoder:
        model["encoder"] = args.encoder
    if args.horizon:
        model["horizon_frames"] = args.horizon
    if args.epochs is not None:
        train.update(epochs=args.epochs, max_steps=0)
    if args.max_steps is not None:
        train["max_steps"] = args.max_steps
    for key in ("batch_size", "lr", "seed"):
        if getattr(args, key) is not None:
            train[key] = getattr(args, key)
    if args.no_dropout:
        dropout["enabled"] = False
    if args.minutes is not None:
        train["time_limit_minutes"] = args.minutes
    if args.autocast is not None:
        train["autocast"] = "" if args.autocast == "fp32" else args.autocast
    elif cfg.train.autocast == "bf16" and not _bf16_is_fast():
        # a preset's bf16 on a CPU without bf16 units is emulated: ~10x slower than fp32 (an AVX2 EPYC:
        # over 15 s a step of the cpu preset against 1.8 s in fp32)
        log.warning("this CPU has no bf16 units (avx512_bf16 / amx_bf16) and no GPU: training in fp32 "
                    "(--autocast bf16 forces bf16)")
        train["autocast"] = ""
    if args.hold_future is not None:
        train["hold_future"] = args.hold_future
    diffusion, loss = {}, {}
    if args.prediction:
        diffusion["prediction"] = args.prediction
    if args.schedule:
        kind, _, steps = args.schedule.partition(":")
        diffusion["schedule"] = schedule_for(kind, int(steps))
    for key, name in LOSS_ARGS:
        if getattr(args, key) is not None:
            loss[name] = getattr(args, key)
    if diffusion.get("prediction") == "eps" and not any(k in loss for k in ("bone", "velocity", "foot")):
        loss.update(bone=0.0, velocity=0.0, foot=0.0)  # geometric terms need x0: an eps run drops them
    return cfg.replace(model=model, train=train, dropout=dropout, diffusion=diffusion, loss=loss)


def _bf16_is_fast() -> bool:
    """Whether bf16 autocast runs natively here: a CUDA device, or a CPU with bf16 matrix units."""
    if torch.cuda.is_available():
        return True
    flags = cpu_flags()
    return flags is None or "avx512_bf16" in flags or "amx_bf16" in flags  # not Linux: the preset's choice


def run(args: argparse.Namespace) -> int:
    if getattr(args, "model", "modiff") == "moglow":
        from model.nn.moglow_train import run as run_moglow

        return run_moglow(args)
    out = Path(args.out)
    if args.resume:
        if not (out / CHECKPOINT).is_file():
            log.error("--resume: %s not found", out / CHECKPOINT)
            return 2
        cfg = Config.from_dict(torch.load(out / CHECKPOINT, map_location="cpu", weights_only=True)["config"])
        if args.max_steps is not None or args.epochs is not None:  # a resumed run may be extended
            cfg = cfg.replace(train={"max_steps": args.max_steps} if args.max_steps is not None
                              else {"epochs": args.epochs, "max_steps": 0})
        loss = {name: getattr(args, key) for key, name in LOSS_ARGS if getattr(args, key, None) is not None}
        if loss:  # a resumed run may be fine-tuned with other loss weights (recorded in its config)
            cfg = cfg.replace(loss=loss)
        if getattr(args, "hold_future", None) is not None:  # ... or on held future controls
            cfg = cfg.replace(train={"hold_future": args.hold_future})
        if args.no_dropout and cfg.dropout.enabled:
            # Branch a no-dropout ablation from a checkpoint taken while the dropout rate was still
            # 0 (the first half of the paper's schedule): until then both runs are the same run.
            cfg = cfg.replace(dropout={"enabled": False})
    else:
        cfg = config_from_args(args)
    train(cfg, args.data, out, resume=args.resume, threads=args.threads, progress=not args.no_progress)
    return 0


# ------------------------------------------------------------------------------------ training


@dataclass
class Dist:
    """Process group facts (one process without torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world <= 1:
        return Dist(device=torch.device("cuda" if cuda else "cpu"))
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    return Dist(dist.get_rank(), world, local_rank, torch.device(f"cuda:{local_rank}" if cuda else "cpu"))


def _set_threads(threads: int | None, d: Dist) -> None:
    if d.device.type == "cpu":
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(d.world)))
        torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // local_world))


def lr_at(cfg: Config, step: int, total: int) -> float:
    """Linear warm-up to lr, then cosine decay to lr * min_lr_ratio at ``total``."""
    t = cfg.train
    if t.warmup_steps and step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    if t.min_lr_ratio >= 1.0:
        return t.lr
    frac = min(1.0, (step - t.warmup_steps) / max(1, total - t.warmup_steps))
    return t.lr * (t.min_lr_ratio + (1.0 - t.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))


TIME_PROBE_STEPS = 30  # a time-boxed run measures its speed over this many steps, then fixes its length


def steps_within(limit_s: float, elapsed_s: float, steps_done_in_fit: int, step: int, total: int) -> int:
    """Total steps of a run that must end ``limit_s`` after its start, from the speed so far:
    the current step plus what fits in the remaining time (at least one more), at most ``total``."""
    per = elapsed_s / max(1, steps_done_in_fit)
    remaining = max(0.0, limit_s - elapsed_s)
    return int(min(total, step + max(1, math.floor(remaining / max(per, 1e-9)))))


class Trainer:
    """State of one training run; ``fit`` trains to the configured length, checkpointing as it goes."""

    def __init__(self, cfg: Config, data: PreparedData, data_file: str, out: Path, d: Dist, progress: bool = True):
        self.out, self.d, self.progress = out, d, progress
        self.data, self.data_file = data, data_file
        t = cfg.train
        P = data.skeleton.pose_dim
        if cfg.model.pose_dim != P:
            cfg = cfg.replace(model={"pose_dim": P})
        if cfg.model.styles and data.style is None:
            raise ValueError(f"{data_file}: the model takes styles {list(cfg.model.styles)} but the data has no style labels")
        if data.style is not None and not cfg.model.styles:
            cfg = cfg.replace(model={"styles": data.styles})  # one-hot order: the sorted names
        splits: Splits = make_splits(
            data, (1.0 - t.val_fraction - t.test_fraction, t.val_fraction, t.test_fraction), t.split_seed, t.augment,
            styles=cfg.model.styles,
        )
        self.cfg = cfg
        self.splits = splits
        m = cfg.model
        self.windows = Windows(splits.train, P, m.history_frames, m.horizon_frames, splits.train_style)
        self.val_windows = Windows(splits.val, P, m.history_frames, m.horizon_frames, splits.val_style)
        if t.batch_size % d.world:
            raise ValueError(f"train.batch_size {t.batch_size} must be divisible by the number of processes {d.world}")
        self.steps_per_epoch = max(1, len(self.windows) // t.batch_size)
        self.total_steps = t.max_steps if t.max_steps > 0 else t.epochs * self.steps_per_epoch
        self.schedule = NoiseSchedule(cfg.diffusion.schedule)
        self.alpha_bars = torch.from_numpy(self.schedule.alpha_bars).to(torch.float32).to(d.device)  # (S,)
        self.dropout = DropoutScheduler(cfg.dropout)
        self.geometry = Geometry.from_data(splits.normalization, data.skeleton).to(d.device)
        
        torch.manual_seed(t.seed)
        self.model = MoDiff(cfg.model).to(d.device)
        self.ema = copy.deepcopy(self.model).requires_grad_(False) if t.ema_decay > 0 else None
        self.opt = torch.optim.Adam(self.model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        self.net = self.model
        if d.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.net = DDP(self.model, device_ids=[d.local_rank] if d.device.type == "cuda" else None)
        # Randomness: a numpy generator orders the windows; a torch generator (one stream per
        # process) draws steps, noise and dropout; the global torch RNG drives Bernoulli dropout.
        self.window_rng = np.random.default_rng(t.seed)
        self.noise_gen = torch.Generator(device=d.device).manual_seed(t.seed * 1000 + d.rank + 1)
        self.hold_gen = torch.Generator().manual_seed(t.seed * 1000 + d.rank + 2)  # hold_future's draws
        self.step = 0
        self.epoch = 0
        self.seconds = 0.0
        self.epoch_rng_state = self.window_rng.bit_generator.state
        self.history: dict[str, list] = {"val": [], "train": []}
        self.val_batch = self._fixed_val_batch()

    # ------------------------------------------------------------------ checkpoint
    def state(self) -> dict:
        """Everything a checkpoint stores (weights, optimizer, RNG, config, data provenance)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "optimizer": self.opt.state_dict(),
            **run_record(self),
            "rng": {
                "torch": torch.get_rng_state(),
                "noise": self.noise_gen.get_state(),
                "hold": self.hold_gen.get_state(),
                "window_epoch_start": self.epoch_rng_state,
                "cuda": torch.cuda.get_rng_state(self.d.device) if self.d.device.type == "cuda" else None,
            },
            "history": self.history,
        }

    def save(self, name: str = CHECKPOINT) -> None:
        if not self.d.main:
            return
        save_checkpoint(self.state(), self.out / name)
        log.info("checkpoint: step %d, epoch %d -> %s", self.step, self.epoch, name)

    def load(self, ck: dict) -> None:
        stored = Config.from_dict(ck["config"]).model.styles
        if stored != self.cfg.model.styles:
            raise ValueError(f"resume: the checkpoint's styles {list(stored)} differ from the data's "
                             f"{list(self.cfg.model.styles)}")
        self.model.load_state_dict(ck["model"])
        if self.ema is not None and ck.get("ema") is not None:
            self.ema.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step, self.epoch, self.seconds = int(ck["step"]), int(ck["epoch"]), float(ck["seconds"])
        self.history = ck.get("history", self.history)
        torch.set_rng_state(ck["rng"]["torch"])
        if self.d.world == 1:  # per-process noise streams: only a same-size run restores them exactly
            self.noise_gen.set_state(ck["rng"]["noise"])
            if ck["rng"].get("hold") is not None:
                self.hold_gen.set_state(ck["rng"]["hold"])
            if self.d.device.type == "cuda" and ck["rng"].get("cuda") is not None:
                torch.cuda.set_rng_state(ck["rng"]["cuda"], self.d.device)
        self.epoch_rng_state = ck["rng"]["window_epoch_start"]
        log.info("resumed from step %d (epoch %d, %.0f s trained)", self.step, self.epoch, self.seconds)

    # ------------------------------------------------------------------ loop
    def _fixed_val_batch(self) -> tuple[torch.Tensor, ...]:
        g = np.random.default_rng(VAL_SEED)
        n = min(self.cfg.train.val_windows, len(self.val_windows))
        idx = g.choice(len(self.val_windows), size=n, replace=False)
        motion, control, y0 = self.val_windows.get(idx)
        style = self.val_windows.style(idx)  # (n, T_h+T_p, K) or None
        s = torch.from_numpy(g.integers(1, self.schedule.steps + 1, size=n))
        noise = torch.from_numpy(g.standard_normal(y0.shape, dtype=np.float32))
        return tuple(None if x is None else x.to(self.d.device) for x in (motion, control, y0, s, noise, style))

    def loss(self, model, motion, control, y0, rate, generator, s=None, noise=None, loss_cfg=None, style=None):
        """``losses.diffusion_loss`` with this run's prediction, loss terms, geometry and autocast."""
        with torch.autocast(self.d.device.type, dtype=torch.bfloat16, enabled=self.cfg.train.autocast == "bf16"):
            return diffusion_loss(
                model, motion, control, y0, self.alpha_bars, rate, generator, s, noise,
                prediction=self.cfg.diffusion.prediction, loss=loss_cfg or self.cfg.loss, geometry=self.geometry,
                style=style,
            )

    @torch.no_grad()
    def validate(self, model: torch.nn.Module | None = None) -> dict[str, float]:
        """Losses on the fixed validation windows (clean motion context, fixed steps and noise).

        ``loss``: the MSE of the run's own target (eps or x0); ``x0``: the MSE of the clean future
        the prediction implies, comparable between eps and x0 runs; ``bone``/``velocity``/``foot``:
        the geometric terms of that clean future (cm^2, (cm/frame)^2).
        """
        model = model or self.model
        was = model.training
        model.eval()
        motion, control, y0, s, noise, style = self.val_batch
        sums: dict[str, float] = {}
        x0_model = self.cfg.diffusion.prediction == "x0"
        for i in range(0, len(y0), 256):
            sl = slice(i, i + 256)
            n = len(y0[sl])
            ab = self.alpha_bars[s[sl] - 1].view(-1, 1, 1)
            y_s = ab.sqrt() * y0[sl] + (1.0 - ab).sqrt() * noise[sl]
            with torch.autocast(self.d.device.type, dtype=torch.bfloat16, enabled=self.cfg.train.autocast == "bf16"):
                out = model(motion[sl], control[sl], y_s, s[sl],
                            style=None if style is None else style[sl]).float()  # one forward for every number
            x0 = out if x0_model else (y_s - (1.0 - ab).sqrt() * out) / ab.sqrt()
            target = y0[sl] if x0_model else noise[sl]
            g = geometric_terms(self.geometry, x0, y0[sl], motion[sl][:, -1], step_controls(control[sl], y0.shape[1]))
            vals = {"loss": float(((out - target) ** 2).mean()), "x0": float(((x0 - y0[sl]) ** 2).mean()),
                    **{k: float(v) for k, v in g.items()}}
            for k, v in vals.items():
                sums[k] = sums.get(k, 0.0) + v * n
        model.train(was)
        return {k: v / max(1, len(y0)) for k, v in sums.items()}

    def optimizer_step(self, motion, control, y0, rate: float, style=None):
        """One gradient step on a batch (loss, backward, clipping, Adam, EMA); returns (loss, parts).
        ``style``: the windows' style weights (B, T_h+T_p, K) for a styled model."""
        loss, parts = self.loss(self.net, motion, control, y0, rate, self.noise_gen, style=style)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self.opt.step()
        if self.ema is not None:
            self._ema_update()
        return loss, parts

    def _ema_update(self) -> None:
        decay = min(self.cfg.train.ema_decay, (1 + self.step) / (10 + self.step))  # short warm-up
        with torch.no_grad():
            for e, p in zip(self.ema.parameters(), self.model.parameters()):
                e.lerp_(p, 1.0 - decay)

    def fit(self, until: int | None = None) -> dict:
        """Train until ``total_steps`` (or stop early after step ``until``, checkpointed, as if interrupted).

        Returns a summary (step, epoch, seconds, loss history).
        """
        t = self.cfg.train
        stop = min(self.total_steps, until) if until is not None else self.total_steps
        fit_t0, fit_step0 = time.perf_counter(), self.step
        self._log_start()
        bar = progress_bar(self.total_steps, self.step) if self.progress and self.d.main else None
        self.model.train()
        window = LossWindow(self.step)
        last_val = self.history["val"][-1][1] if self.history["val"] else float("nan")  # the bar's val
        while self.step < stop:
            # windows of this epoch: the permutation is redrawn from the epoch's saved RNG state,
            # so a resumed run continues the same order mid-epoch
            self.window_rng.bit_generator.state = self.epoch_rng_state
            perm = self.window_rng.permutation(len(self.windows))
            next_epoch_state = self.window_rng.bit_generator.state
            first = max(0, self.step - self.epoch * self.steps_per_epoch)
            for k in range(first, self.steps_per_epoch):
                if self.step >= stop:
                    break
                loss, lr, rate = self._train_step(perm[k * t.batch_size : (k + 1) * t.batch_size])
                if k == self.steps_per_epoch - 1:  # epoch done: the next permutation starts from here
                    self.epoch += 1
                    self.epoch_rng_state = next_epoch_state
                lv = loss.item()
                window.add(lv)
                if self.step % t.log_every == 0 or self.step == self.total_steps:
                    self._log_train(window, lr, rate)
                if self.d.main and (self.step % t.eval_every == 0 or self.step == self.total_steps):
                    last_val = self._validate_and_log()
                if t.time_limit_minutes > 0 and self.step - fit_step0 == TIME_PROBE_STEPS:
                    stop = min(stop, self._fix_length(time.perf_counter() - fit_t0, self.step - fit_step0))
                if bar is not None:  # after validation, so the bar shows this step's validation loss
                    bar.update(1)
                    bar.set_postfix(loss=f"{lv:.4f}", p_d=f"{rate:.2f}", val=f"{last_val:.4f}", refresh=False)
                self._checkpoint(rate, stop)
        if bar is not None:
            bar.close()
        return {"step": self.step, "epoch": self.epoch, "seconds": self.seconds, "history": self.history}

    def _log_start(self) -> None:
        t = self.cfg.train
        log.info(
            "training %s (%s encoder, %d parameters) on %s: %d training windows from %d clips, %d validation "
            "windows; batch %d, %d steps/epoch, %d steps; dropout %s; predicts %s on %s:%d; loss %s; %s; styles %s",
            self.cfg.preset, self.cfg.model.encoder, count_parameters(self.model), self.data_file, len(self.windows),
            len(self.splits.train), len(self.val_windows), t.batch_size, self.steps_per_epoch, self.total_steps,
            "on" if self.cfg.dropout.enabled else "off", self.cfg.diffusion.prediction,
            self.cfg.diffusion.schedule.kind, self.cfg.diffusion.schedule.steps, self.cfg.loss,
            t.autocast or "fp32", ", ".join(self.cfg.model.styles) or "none",
        )

    def _train_step(self, batch: np.ndarray) -> tuple[torch.Tensor, float, float]:
        """One optimiser step on this process's share of ``batch`` (the global batch's window
        indices), counted in ``step`` and ``seconds``; returns (loss, lr, p_d)."""
        t, d = self.cfg.train, self.d
        t0 = time.perf_counter()
        B_local = t.batch_size // d.world
        idx = batch[d.rank * B_local : (d.rank + 1) * B_local]
        motion, control, y0 = self.windows.get(idx)
        style = self.windows.style(idx)  # a clip's style is constant: holding its future changes nothing
        if t.hold_future > 0:
            control = hold_future_controls(control, self.cfg.model.history_frames, t.hold_future, self.hold_gen)
        motion, control, y0 = (x.to(d.device, non_blocking=True) for x in (motion, control, y0))
        if style is not None:
            style = style.to(d.device, non_blocking=True)
        rate = self.dropout.rate_at_step(self.step, self.total_steps)
        lr = lr_at(self.cfg, self.step, self.total_steps)
        for g in self.opt.param_groups:
            g["lr"] = lr
        loss, _ = self.optimizer_step(motion, control, y0, rate, style)
        self.step += 1
        self.seconds += time.perf_counter() - t0
        return loss, lr, rate

    def _log_train(self, window: LossWindow, lr: float, rate: float) -> None:
        mean, per_step = window.close(self.step)
        self.history["train"].append([self.step, mean])
        log.info("step %d/%d epoch %d loss %.5f lr %.2e p_d %.2f %.3f s/step",
                 self.step, self.total_steps, self.epoch, mean, lr, rate, per_step)

    def _validate_and_log(self) -> float:
        """Validate (on the EMA weights when the run keeps them), record and log; returns the loss."""
        val = self.validate(self.ema if self.ema is not None else self.model)
        self.history["val"].append([self.step, val["loss"]])
        self.history.setdefault("val_parts", []).append([self.step, val])
        log.info("step %d validation loss %.5f (x0 mse %.4f, bone %.2f cm^2, velocity %.2f, foot %.2f)%s",
                 self.step, val["loss"], val["x0"], val["bone"], val["velocity"], val["foot"],
                 " (EMA weights)" if self.ema else "")
        return val["loss"]

    def _fix_length(self, elapsed: float, steps: int) -> int:
        """A time-boxed run, ``steps`` steps and ``elapsed`` seconds into this fit: fix its length from
        the measured speed, so that the lr and dropout schedules run their whole course inside the
        box; returns the new ``total_steps``."""
        t = self.cfg.train
        self.total_steps = min(self.total_steps, steps_within(60.0 * t.time_limit_minutes, elapsed, steps,
                                                              self.step, self.total_steps))
        log.info("time limit %.1f min: %.3f s/step -> %d steps in all", t.time_limit_minutes, elapsed / steps,
                 self.total_steps)
        return self.total_steps

    def _checkpoint(self, rate: float, stop: int) -> None:
        """Save every ``checkpoint_every`` steps and at the end; save the ablation branch point once."""
        if self.step % self.cfg.train.checkpoint_every == 0 or self.step in (self.total_steps, stop):
            self.save()
        if rate == 0.0 and self.dropout.rate_at_step(self.step, self.total_steps) > 0.0:
            # every step so far ran with p_d = 0: a no-dropout ablation can branch from here
            # (copy to a new RUN_DIR as checkpoint.pt, then --resume --no-dropout)
            self.save(BRANCH_CHECKPOINT)


def train(cfg: Config, data_path: str | Path, out: str | Path, resume: bool = False, threads: int | None = None,
          progress: bool = True, until: int | None = None) -> dict:
    """Train (or resume) a run in ``out``; returns the Trainer's summary.

    Args:
        cfg: the full configuration (ignored in favour of the checkpoint's when resuming, except
            the training length and the dropout switch).
        data_path: prepared clip file.
        out: run directory, created if missing.
        resume: continue from ``out/checkpoint.pt``.
        threads: torch CPU threads (default: cores / local processes).
        progress: show a tqdm bar.
        until: stop (with a checkpoint) after this step, as an interrupted run would.
    """
    out = Path(out)
    d = _init_distributed()
    _set_threads(threads, d)
    handler = None
    try:
        if d.main:
            out.mkdir(parents=True, exist_ok=True)
            handler = add_file_log(out)
        ck = torch.load(out / CHECKPOINT, map_location="cpu", weights_only=True) if resume else None
        trainer = Trainer(cfg, load_prepared(data_path), Path(data_path).name, out, d, progress=progress)
        if ck is not None:
            trainer.load(ck)
        summary = trainer.fit(until)
        log.info("done: %d steps, %.0f s of training (%.3f s/step)", trainer.step, trainer.seconds,
                 trainer.seconds / max(1, trainer.step))
        return summary
    finally:
        if handler is not None:
            remove_file_log(handler)
        if d.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()
