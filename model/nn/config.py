"""MoDiff configuration: frozen dataclasses for the network, diffusion, dropout and training.

A ``Config`` is stored whole in every checkpoint (``Config.to_dict``) and rebuilt with
``Config.from_dict``, so export and sampling never re-declare a hyperparameter. Presets:
``paper`` (the paper's sizes and optimiser), ``cpu`` (same structure, sized to train on a 2-core
CPU in under an hour and to serve hundreds of frames per second), ``tiny`` (tests).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from model.runtime.schedule import PREDICTIONS, ScheduleConfig  # noqa: F401 (PREDICTIONS re-exported)

ENCODERS = ("transformer", "lstm")


@dataclass(frozen=True)
class ModelConfig:
    encoder: str = "transformer"  # "transformer" (MoDiff) or "lstm" (the TimeGrad-style baseline)
    history_frames: int = 10  # T_h, past poses in the motion context (paper: 10, as MoGlow)
    horizon_frames: int = 10  # T_p, future poses denoised together per autoregressive step
    pose_dim: int = 45  # P = 3 J; set from the data's skeleton at training time
    control_dim: int = 3  # [dx, dz, dr] per frame
    styles: tuple[str, ...] = ()  # K style names in one-hot order, set from the data's labels; (): no style input
    style_ramp_frames: int = 10  # frames over which a change of style ramps at serving (0.5 s at 20 fps; manifest)
    width: int = 256  # D, token width of every transformer (paper: 256)
    heads: int = 4  # attention heads (paper: 4); width must divide by heads
    ff_width: int = 2048  # hidden width of each feed-forward block (nn.TransformerEncoderLayer's default)
    motion_layers: int = 2  # self-attention layers over the motion context (paper: 2)
    control_layers: int = 2  # self-attention layers over the control context (paper: 2)
    cross_layers: int = 6  # cross-modal layers over [motion; control] tokens (paper: 6)
    decoder_layers: int = 3  # decoder layers over y_s attending to the cross-modal output (paper: 3)
    lstm_layers: int = 2  # LSTM depth of the TimeGrad-style encoder (encoder = "lstm" only)
    dropout: float = 0.1  # ordinary (Bernoulli) dropout inside attention and feed-forward blocks
    rel_buckets: int = 32  # T5 relative-position buckets (both directions together)
    rel_max_distance: int = 64  # distance (frames) beyond which T5 buckets saturate
    cross_attention_bias: bool = True  # relative bias in decoder cross-attention too (time-aligned tokens)
    step_embed_dim: int = 128  # sinusoidal diffusion-step embedding width, concatenated to each y_s token
    norm_first: bool = False  # False: post-norm layers, nn.TransformerEncoderLayer's default (the paper's)
    activation: str = "relu"  # feed-forward activation: "relu" (PyTorch's default, the paper's) or "gelu"

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"model.encoder: expected one of {list(ENCODERS)}, got {self.encoder!r}")
        if self.width % self.heads:
            raise ValueError(f"model.width ({self.width}) must be divisible by model.heads ({self.heads})")
        if self.history_frames < 1 or self.horizon_frames < 1:
            raise ValueError("model.history_frames and model.horizon_frames must be >= 1")
        if self.activation not in ("relu", "gelu"):
            raise ValueError(f"model.activation: expected 'relu' or 'gelu', got {self.activation!r}")
        if self.step_embed_dim % 2:
            raise ValueError("model.step_embed_dim must be even (sin and cos halves)")
        if len(set(self.styles)) != len(self.styles) or not all(isinstance(n, str) and n for n in self.styles):
            raise ValueError(f"model.styles: expected distinct non-empty names, got {list(self.styles)}")
        if self.style_ramp_frames < 0:
            raise ValueError(f"model.style_ramp_frames must be >= 0, got {self.style_ramp_frames}")

    @property
    def style_dim(self) -> int:
        """K, the style weights beside each frame's control (0 without styles)."""
        return len(self.styles)


@dataclass(frozen=True)
class DefaultSampler:
    name: str = "ddim"  # sampler written to the bundle manifest as the serving default
    steps: int = 10  # network calls per autoregressive step
    frames_per_step: int = 1  # predicted frames committed per autoregressive step (1..T_p)

    def to_dict(self) -> dict:
        return {"name": self.name, "steps": self.steps, "frames_per_step": self.frames_per_step}


@dataclass(frozen=True)
class DiffusionConfig:
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)  # S = 100, linear betas (paper)
    default_sampler: DefaultSampler = field(default_factory=DefaultSampler)  # manifest default
    prediction: str = "eps"  # decoder output: "eps" (paper eq. 13) or "x0" (the clean future)

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"diffusion.prediction: expected one of {list(PREDICTIONS)}, got {self.prediction!r}")


@dataclass(frozen=True)
class DropoutConfig:
    """Diffusion data dropout rate as a function of training progress (fraction in [0, 1]).

    Paper: 0 for the first 500 of 1000 epochs, then 0.05, 0.10, ..., 0.25, +0.05 every 100 epochs.
    """

    enabled: bool = True  # False: never replace the motion context (``--no-dropout``)
    start: float = 0.5  # fraction of training before which the rate is 0
    every: float = 0.1  # fraction of training between two increments
    increment: float = 0.05  # rate added at ``start`` and after every ``every``
    max_rate: float = 0.25  # ceiling of the rate


@dataclass(frozen=True)
class LossConfig:
    noise_levels: int = 1  # K draws (s, eps) per encoded window (1: Algorithm 1 as written)
    bone: float = 0.0  # weight of the bone-length term, cm^2 (x0 prediction only)
    velocity: float = 0.0  # weight of the joint-velocity term, (cm/frame)^2 (x0 prediction only)
    foot: float = 0.0  # weight of the planted-foot velocity term, (cm/frame)^2 (x0 prediction only)

    def __post_init__(self) -> None:
        if self.noise_levels < 1:
            raise ValueError(f"loss.noise_levels must be >= 1, got {self.noise_levels}")

    @property
    def geometric(self) -> bool:
        return self.bone > 0 or self.velocity > 0 or self.foot > 0


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 64  # windows per optimiser step, summed over processes (paper: 64)
    lr: float = 5e-5  # Adam learning rate (paper: 5e-5)
    warmup_steps: int = 0  # linear warm-up from 0 to lr (paper: none)
    min_lr_ratio: float = 1.0  # cosine decay to lr * this at the end (1.0 = constant, the paper's)
    weight_decay: float = 0.0  # Adam L2 (paper: none)
    grad_clip: float = 0.0  # max global grad norm (0 = off, the paper's)
    ema_decay: float = 0.0  # > 0: keep an exponential moving average of the weights (exported when present)
    epochs: int = 1000  # passes over the training windows (paper: 1000); max_steps overrides
    max_steps: int = 0  # > 0: train for this many optimiser steps instead of epochs
    val_fraction: float = 0.1  # fraction of clips (whole segments) held back for validation
    test_fraction: float = 0.1  # fraction of clips (whole segments) held back for evaluation, never trained on
    split_seed: int = 0  # seed of the segment split (model.data.clips.split), fixed so eval finds the same test set
    val_windows: int = 1024  # fixed validation windows (fixed steps and noise), evaluated periodically
    eval_every: int = 500  # steps between validation losses
    checkpoint_every: int = 1000  # steps between checkpoints (and one at the end)
    log_every: int = 50  # steps between log lines in train.log
    augment: bool = True  # mirror + time-reverse the training clips (model.data.augment)
    hold_future: float = 0.0  # share of windows whose future controls are cut and held, as a stream sees them
    seed: int = 0  # seeds torch, numpy and the window sampler
    autocast: str = ""  # "bf16": bfloat16 autocast of the forward pass (GPU; CPUs with AVX-512 BF16)
    time_limit_minutes: float = 0.0  # > 0: the run's length is fixed after 30 steps to fit this box


@dataclass(frozen=True)
class Config:
    preset: str = "paper"  # name of the preset this config came from (recorded in the manifest)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    dropout: DropoutConfig = field(default_factory=DropoutConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        diff = d.get("diffusion", {})
        return cls(
            preset=d.get("preset", "paper"),
            model=ModelConfig(**_model_fields(d.get("model", {}))),
            diffusion=DiffusionConfig(
                schedule=ScheduleConfig(**diff.get("schedule", {})),
                default_sampler=DefaultSampler(**diff.get("default_sampler", {})),
                prediction=diff.get("prediction", "eps"),
            ),
            dropout=DropoutConfig(**d.get("dropout", {})),
            train=TrainConfig(**d.get("train", {})),
            loss=LossConfig(**d.get("loss", {})),
        )

    def replace(self, **sections) -> "Config":
        """Copy with some fields changed: ``cfg.replace(model={"encoder": "lstm"}, train={"seed": 1})``."""
        out = {}
        for name, changes in sections.items():
            cur = getattr(self, name)
            out[name] = dataclasses.replace(cur, **changes) if dataclasses.is_dataclass(cur) else changes
        return dataclasses.replace(self, **out)


def _model_fields(d: dict) -> dict:
    """A stored model section; one written before ``norm_first`` existed had pre-norm GELU layers
    (one written before ``styles`` has none: the defaults)."""
    d = dict(d)
    if "styles" in d:
        d["styles"] = tuple(d["styles"])
    if "norm_first" not in d:
        d.setdefault("norm_first", True)
        d.setdefault("activation", "gelu")
    return d


def schedule_for(kind: str, steps: int) -> ScheduleConfig:
    """The noise schedule of a kind and length: ``linear`` keeps the paper's beta range (scaled so
    that S steps destroy the signal as the paper's 100 do), ``cosine`` is Nichol & Dhariwal's."""
    if kind == "linear":
        base = ScheduleConfig()
        scale = base.steps / steps
        return ScheduleConfig(steps=steps, beta_start=min(0.5, base.beta_start * scale),
                              beta_end=min(0.999, base.beta_end * scale), kind="linear")
    if kind == "cosine":
        return ScheduleConfig(steps=steps, kind="cosine")
    raise ValueError(f"schedule: expected linear:STEPS or cosine:STEPS, got {kind!r}")


def _paper() -> Config:
    return Config(preset="paper")


def _cpu() -> Config:
    # The shipped default. Same 2+2+6+3 structure as the paper at half width (128, FF 512): 2.0 M
    # encoder + 0.8 M decoder parameters. Where it departs from the paper, each choice measured
    # against the paper's setting in docs/EVALUATION.md ("Beyond the paper"):
    # - the decoder predicts the clean future (x0), not the noise, on a cosine schedule of 8 steps
    #   (zero terminal SNR) served natively by the ancestral sampler: no DDIM shortcut and no
    #   1/sqrt(a_bar) amplification of the prediction error (the exploding-bone failure of the
    #   eps-model under DDIM, docs/EVALUATION.md "Why DDIM broke bones");
    # - x0 allows geometric loss terms: bone lengths, joint velocities, planted-foot velocity;
    # - K = 2 noise levels per encoded window (one encoder pass, two decoder passes);
    # - batch 256 with bf16 autocast: 2-3x the fp32 throughput on 2 AVX-512-BF16 cores
    #   (bench/train_throughput.py); lr 1e-3 with warm-up and cosine decay; EMA weights exported;
    # - Bernoulli dropout off (the diffusion noise and data dropout regularise).
    return Config(
        preset="cpu",
        model=ModelConfig(width=128, heads=4, ff_width=512, step_embed_dim=64, dropout=0.0, norm_first=True,
                          activation="gelu"),
        diffusion=DiffusionConfig(
            schedule=ScheduleConfig(steps=8, kind="cosine"),
            default_sampler=DefaultSampler(name="ddpm", steps=8, frames_per_step=4),
            prediction="x0",
        ),
        train=TrainConfig(
            batch_size=256, lr=1e-3, warmup_steps=200, min_lr_ratio=0.05, epochs=100, max_steps=0, ema_decay=0.999,
            eval_every=250, checkpoint_every=250, val_windows=1024, autocast="bf16", grad_clip=1.0,
        ),
        loss=LossConfig(noise_levels=2, bone=0.02, velocity=0.01, foot=0.02),
    )


def _tiny() -> Config:
    return Config(
        preset="tiny",
        model=ModelConfig(
            width=16, heads=2, ff_width=32, motion_layers=1, control_layers=1, cross_layers=1,
            decoder_layers=1, lstm_layers=1, dropout=0.0, step_embed_dim=8, rel_buckets=8, rel_max_distance=16,
            norm_first=True, activation="gelu",
        ),
        diffusion=DiffusionConfig(
            schedule=ScheduleConfig(steps=20, beta_start=1e-3, beta_end=0.3),
            default_sampler=DefaultSampler(name="ddim", steps=5, frames_per_step=2),
        ),
        train=TrainConfig(
            batch_size=16, lr=3e-3, max_steps=40, val_windows=64, eval_every=20, checkpoint_every=20,
            log_every=10,
        ),
    )


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


def get_preset(name: str) -> Config:
    """The named preset (``paper``, ``cpu``, ``tiny``) as a fresh Config."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r} (expected one of {sorted(PRESETS)})") from None
