"""MoGlow baseline configuration: frozen dataclasses for the flow, its training and sampling.

The published locomotion model (Henter, Alexanderson, Beskow 2020; the StyleGestures
repository's ``hparams/preferred/locomotion.json``) is the ``paper`` preset. ``cpu`` keeps the
structure (K = 16 steps, 2-layer LSTM couplings) at a quarter of the LSTM width so that it
trains on the 2-core development machine; ``tiny`` is for tests. A ``MoGlowConfig`` is stored
whole in every MoGlow checkpoint (``to_dict``) and rebuilt with ``from_dict``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class FlowConfig:
    pose_dim: int = 63  # P = 3 J of the conditioning poses; set from the data's skeleton at training time
    control_dim: int = 3  # [dx, dz, dr] per frame
    history_frames: int = 10  # previous poses in the conditioning (published: 10)
    control_frames: int = 11  # control frames in the conditioning: the current one and the 10 before (published)
    flow_steps: int = 16  # K, steps of ActNorm -> LU 1x1 convolution -> affine coupling (published: 16)
    hidden: int = 512  # LSTM width of every coupling network (published: 512)
    lstm_layers: int = 2  # LSTM depth of every coupling network (published: 2)
    actnorm_scale: float = 1.0  # ActNorm's data-dependent init targets this output std (published: 1.0)
    scale_shift: float = 2.0  # coupling scale = sigmoid(s + scale_shift) + 1e-6 (published: 2)
    # Pose values that do not vary in the training data (the root's own horizontal position,
    # which the representation pins to 0): a flow has no finite density on a constant, so these
    # are left out of the flow and put back at their mean. Set from the data at training time.
    constant_dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.history_frames < 1 or self.control_frames < 1:
            raise ValueError("flow.history_frames and flow.control_frames must be >= 1")
        if self.control_frames > self.history_frames + 1:
            raise ValueError("flow.control_frames must be <= history_frames + 1 (controls of past frames and the current one)")
        if self.flow_steps < 1 or self.hidden < 1 or self.lstm_layers < 1:
            raise ValueError("flow.flow_steps, flow.hidden and flow.lstm_layers must be >= 1")
        if any(not 0 <= d < self.pose_dim for d in self.constant_dims):
            raise ValueError(f"flow.constant_dims must lie in [0, {self.pose_dim})")
        if self.x_dim < 2:
            raise ValueError("flow: at least 2 varying pose values are needed for a coupling split")

    @property
    def x_dim(self) -> int:
        """Values the flow models per frame (the varying pose values)."""
        return self.pose_dim - len(set(self.constant_dims))

    @property
    def cond_dim(self) -> int:
        """Conditioning width per frame: previous poses, then controls (published: 63 * 10 + 3 * 11 = 663)."""
        return self.pose_dim * self.history_frames + self.control_dim * self.control_frames


@dataclass(frozen=True)
class MoGlowTrainConfig:
    batch_size: int = 100  # training sequences per optimiser step (published: 100)
    seq_frames: int = 70  # generated frames per training sequence; the LSTMs start from zero state at its first frame
    lr: float = 1e-3  # Adam peak learning rate (published: 1e-3)
    warmup_steps: int = 1000  # noam schedule: linear warm-up to lr, then lr * sqrt(warmup / step) (published: 1000)
    min_lr: float = 1e-4  # floor of the noam decay after warm-up (published: 1e-4)
    grad_clip_value: float = 5.0  # clip every gradient value to +-this (published: 5; 0 = off)
    grad_clip_norm: float = 100.0  # then clip the global gradient norm (published: 100; 0 = off)
    pose_dropout: float = 0.7  # probability that a previous pose of the conditioning is zeroed (published: 0.7); never the controls
    epochs: int = 0  # > 0: passes over the training sequences instead of max_steps
    max_steps: int = 80000  # optimiser steps (published: 80000 batches)
    val_fraction: float = 0.1  # as MoDiff's TrainConfig, so both hold back the same segments
    test_fraction: float = 0.1  # as MoDiff's TrainConfig: the evaluation's test segments, never trained on
    split_seed: int = 0  # as MoDiff's TrainConfig
    val_windows: int = 512  # fixed validation sequences (no dropout) for the NLL per dimension
    eval_every: int = 200  # steps between validation NLLs (published: 200)
    checkpoint_every: int = 1000  # steps between checkpoints (and one at the end)
    log_every: int = 50  # steps between log lines in train.log (published: 50)
    augment: bool = True  # mirror + time-reverse the training clips (published: both)
    seed: int = 0  # seeds torch, numpy, the sequence order and the dropout

    def __post_init__(self) -> None:
        if not 0.0 <= self.pose_dropout < 1.0:
            raise ValueError(f"train.pose_dropout: expected a probability in [0, 1), got {self.pose_dropout}")
        if self.seq_frames < 1 or self.batch_size < 1:
            raise ValueError("train.seq_frames and train.batch_size must be >= 1")


@dataclass(frozen=True)
class MoGlowConfig:
    preset: str = "paper"  # name of the preset this config came from
    flow: FlowConfig = field(default_factory=FlowConfig)
    train: MoGlowTrainConfig = field(default_factory=MoGlowTrainConfig)
    eps_std: float = 1.0  # sampling temperature: z ~ N(0, eps_std^2) (published default: 1.0)

    kind = "moglow"  # written into checkpoints so that readers can tell a MoGlow run from a MoDiff one

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MoGlowConfig":
        flow = dict(d.get("flow", {}))
        flow["constant_dims"] = tuple(int(i) for i in flow.get("constant_dims", ()))
        return cls(preset=d.get("preset", "paper"), flow=FlowConfig(**flow),
                   train=MoGlowTrainConfig(**d.get("train", {})), eps_std=float(d.get("eps_std", 1.0)))

    def replace(self, **sections) -> "MoGlowConfig":
        """Copy with some fields changed: ``cfg.replace(flow={"hidden": 64}, train={"seed": 1})``."""
        out = {}
        for name, changes in sections.items():
            cur = getattr(self, name)
            out[name] = dataclasses.replace(cur, **changes) if dataclasses.is_dataclass(cur) else changes
        return dataclasses.replace(self, **out)


def _paper() -> MoGlowConfig:
    return MoGlowConfig(preset="paper")


def _cpu() -> MoGlowConfig:
    # K = 16 and 2-layer LSTMs as published, LSTM width 128 instead of 512. A step costs about
    # batch x seq_frames x K LSTM frames, so the batch is halved and the sequences are 40
    # frames (31 start offsets per 80-frame clip instead of 1 at 70 frames); the noam warm-up is
    # shortened with the run. Measured cost: docs/EVALUATION.md, "MoGlow".
    return MoGlowConfig(
        preset="cpu",
        flow=FlowConfig(hidden=128),
        train=MoGlowTrainConfig(batch_size=50, seq_frames=40, warmup_steps=200, max_steps=2400, eval_every=100,
                                checkpoint_every=300, val_windows=512),
    )


def _tiny() -> MoGlowConfig:
    return MoGlowConfig(
        preset="tiny",
        flow=FlowConfig(flow_steps=2, hidden=8),
        train=MoGlowTrainConfig(batch_size=16, seq_frames=10, lr=3e-3, warmup_steps=5, max_steps=40, val_windows=64,
                                eval_every=20, checkpoint_every=20, log_every=10),
    )


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


def get_preset(name: str) -> MoGlowConfig:
    """The named MoGlow preset (``paper``, ``cpu``, ``tiny``) as a fresh MoGlowConfig."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown MoGlow preset {name!r} (expected one of {sorted(PRESETS)})") from None
