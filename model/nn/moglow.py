"""MoGlow (Henter, Alexanderson, Beskow 2020): a conditional Glow over one pose per frame.

Each of K flow steps is ActNorm -> invertible 1x1 convolution (LU-decomposed) -> affine
coupling whose network is an LSTM over time with a zero-initialised output layer; the coupling
sees the untouched half of the pose and the conditioning (the previous T_h poses and the current
and previous controls), and its scale is sigmoid(s + 2) + 1e-6, as in the published code
(simonalexanderson/StyleGestures, glow/models.py). Every coupling LSTM carries its state from one
frame to the next, so ``sample`` threads the K states along the rollout; training runs whole
sequences from zero state. Shapes are batch-first: x (B, T, C), cond (B, T, D_c).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn

from model.nn.moglow_config import FlowConfig

LOG_2PI = math.log(2.0 * math.pi)
State = list  # one (h, c) pair per flow step, each (layers, B, hidden); None = zero state


class ActNorm(nn.Module):
    """Per-channel affine map, initialised from the first training batch to zero mean and unit std."""

    def __init__(self, channels: int, scale: float = 1.0) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(channels))
        self.logs = nn.Parameter(torch.zeros(channels))
        self.scale = float(scale)
        self.register_buffer("initialized", torch.tensor(False))  # saved, so a loaded model is never re-initialised

    @torch.no_grad()
    def initialize(self, x: torch.Tensor) -> None:
        flat = x.reshape(-1, x.shape[-1])  # (B*T, C)
        mean = flat.mean(0)
        std = (flat - mean).pow(2).mean(0).sqrt()
        self.bias.copy_(-mean)
        self.logs.copy_(torch.log(self.scale / (std + 1e-6)))
        self.initialized.fill_(True)

    def forward(self, x: torch.Tensor, reverse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """y = (x + bias) * exp(logs) (or its inverse); returns y and log|det| per frame (scalar)."""
        if not reverse and self.training and not bool(self.initialized):
            self.initialize(x)
        if reverse:
            return x * torch.exp(-self.logs) - self.bias, -self.logs.sum()
        return (x + self.bias) * torch.exp(self.logs), self.logs.sum()


class InvConv1x1(nn.Module):
    """Invertible channel mixing W = P L (U + diag(sign(s) exp(log|s|))), initialised to a random rotation."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        w = torch.linalg.qr(torch.randn(channels, channels, dtype=torch.float64))[0]
        p, lower, upper = torch.linalg.lu(w)
        s = torch.diagonal(upper)
        self.register_buffer("p", p.float())
        self.register_buffer("sign_s", torch.sign(s).float())
        self.register_buffer("l_mask", torch.tril(torch.ones(channels, channels), -1))
        self.l = nn.Parameter(lower.float())
        self.u = nn.Parameter(torch.triu(upper, 1).float())
        self.log_s = nn.Parameter(torch.log(torch.abs(s)).float())

    def weight(self) -> torch.Tensor:
        eye = torch.eye(self.l.shape[0], device=self.l.device, dtype=self.l.dtype)
        lower = self.l * self.l_mask + eye
        upper = self.u * self.l_mask.T + torch.diag(self.sign_s * torch.exp(self.log_s))
        return self.p @ lower @ upper  # (C, C)

    def forward(self, x: torch.Tensor, reverse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """y = x W^T per frame (or its inverse); returns y and log|det W| per frame (scalar)."""
        w = self.weight()
        if reverse:
            return x @ torch.linalg.inv(w.double()).float().T, -self.log_s.sum()
        return x @ w.T, self.log_s.sum()


class Coupling(nn.Module):
    """Affine coupling: z2 -> (z2 + shift) * scale with (shift, scale) from an LSTM over (z1, cond)."""

    def __init__(self, channels: int, cond_dim: int, hidden: int, layers: int, scale_shift: float) -> None:
        super().__init__()
        self.c1 = channels // 2
        self.c2 = channels - self.c1
        self.scale_shift = scale_shift
        self.lstm = nn.LSTM(self.c1 + cond_dim, hidden, layers, batch_first=True)
        self.out = nn.Linear(hidden, 2 * self.c2)
        nn.init.zeros_(self.out.weight)  # zero-initialised output: every coupling starts as identity * sigmoid(2)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor, cond: torch.Tensor, state, reverse: bool = False):
        """Returns (z', log|det| per sequence (B,), new LSTM state)."""
        z1, z2 = z[..., : self.c1], z[..., self.c1 :]  # (B, T, c1), (B, T, c2)
        h, state = self.lstm(torch.cat([z1, cond], -1), state)  # (B, T, hidden)
        h = self.out(h)  # (B, T, 2 c2)
        shift, scale = h[..., 0::2], torch.sigmoid(h[..., 1::2] + self.scale_shift) + 1e-6  # published "cross" split
        if reverse:
            z2 = z2 / scale - shift
        else:
            z2 = (z2 + shift) * scale
        logdet = torch.log(scale).sum(dim=(1, 2))
        return torch.cat([z1, z2], -1), (-logdet if reverse else logdet), state


class FlowStep(nn.Module):
    def __init__(self, cfg: FlowConfig) -> None:
        super().__init__()
        self.actnorm = ActNorm(cfg.x_dim, cfg.actnorm_scale)
        self.invconv = InvConv1x1(cfg.x_dim)
        self.coupling = Coupling(cfg.x_dim, cfg.cond_dim, cfg.hidden, cfg.lstm_layers, cfg.scale_shift)

    def forward(self, x, cond, state, reverse: bool = False):
        T = x.shape[1]
        if reverse:
            x, ld_c, state = self.coupling(x, cond, state, reverse=True)
            x, ld_w = self.invconv(x, reverse=True)
            x, ld_a = self.actnorm(x, reverse=True)
        else:
            x, ld_a = self.actnorm(x)
            x, ld_w = self.invconv(x)
            x, ld_c, state = self.coupling(x, cond, state)
        return x, ld_c + (ld_a + ld_w) * T, state


class MoGlow(nn.Module):
    """The flow x <-> z over the varying pose values of one frame, conditioned per frame."""

    def __init__(self, cfg: FlowConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.steps = nn.ModuleList(FlowStep(cfg) for _ in range(cfg.flow_steps))
        self.register_buffer("modelled", modelled_index(cfg), persistent=False)  # (C,) pose values the flow models

    def forward(self, x: torch.Tensor, cond: torch.Tensor, state: State | None = None):
        """x (B, T, C) -> z (B, T, C), log|det dz/dx| (B,), new state."""
        state = state or [None] * len(self.steps)
        logdet = x.new_zeros(x.shape[0])
        new = []
        for step, s in zip(self.steps, state):
            x, ld, s = step(x, cond, s)
            logdet = logdet + ld
            new.append(s)
        return x, logdet, new

    def reverse(self, z: torch.Tensor, cond: torch.Tensor, state: State | None = None):
        """z (B, T, C) -> x (B, T, C), new state (the same states ``forward`` would reach)."""
        state = state or [None] * len(self.steps)
        new = [None] * len(self.steps)
        for k in reversed(range(len(self.steps))):
            z, _, new[k] = self.steps[k](z, cond, state[k], reverse=True)
        return z, new

    def nll(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood per sequence (B,), nats, from zero LSTM state."""
        z, logdet, _ = self(x, cond)
        logp = -0.5 * (z.pow(2) + LOG_2PI).sum(dim=(1, 2))
        return -(logp + logdet)


# ----------------------------------------------------------------------------- conditioning


def sequence_inputs(poses: torch.Tensor, controls: torch.Tensor, cfg: FlowConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets and conditioning of a normalized training sequence.

    Args:
        poses (B, T_h + L, P), controls (B, T_h + L, 3): T_h frames of history, then L targets.
    Returns:
        x (B, L, C) the modelled values of the targets, hist (B, L, T_h * P) the previous poses of
        each target (oldest first), ctrl (B, L, T_c * 3) its controls (the T_c - 1 before it, then its own).
    """
    T_h, T_c = cfg.history_frames, cfg.control_frames
    L = poses.shape[1] - T_h
    hist = poses.unfold(1, T_h, 1)[:, :L]  # (B, L, P, T_h): window j = frames j .. j+T_h-1
    hist = hist.transpose(2, 3).reshape(poses.shape[0], L, -1)  # (B, L, T_h * P), frame-major
    ctrl = controls.unfold(1, T_c, 1)[:, T_h + 1 - T_c :]  # (B, L, 3, T_c): frames t-T_c+1 .. t
    ctrl = ctrl.transpose(2, 3).reshape(controls.shape[0], L, -1)  # (B, L, T_c * 3)
    return poses[:, T_h:].index_select(-1, modelled_index(cfg, poses.device)), hist, ctrl


def modelled_index(cfg: FlowConfig, device=None) -> torch.Tensor:
    skip = set(cfg.constant_dims)
    return torch.tensor([d for d in range(cfg.pose_dim) if d not in skip], dtype=torch.long, device=device)


def pose_history_dropout(hist: torch.Tensor, rate: float, pose_dim: int, generator: torch.Generator | None) -> torch.Tensor:
    """Zero each previous pose (all P values of one frame of one target's history) with probability ``rate``.

    Only the pose history is touched; the controls are concatenated after this (MoGlow's data
    dropout; zero is the training mean in normalized space).
    """
    if rate <= 0.0:
        return hist
    B, L, W = hist.shape
    keep = torch.rand((B, L, W // pose_dim, 1), generator=generator, device=hist.device) >= rate  # (B, L, T_h, 1)
    return (hist.view(B, L, W // pose_dim, pose_dim) * keep).view(B, L, W)


# ----------------------------------------------------------------------------------- sampling


@torch.no_grad()
def sample(model: MoGlow, history: np.ndarray, controls: np.ndarray, rngs: list[np.random.Generator],
           eps_std: float = 1.0) -> np.ndarray:
    """Autoregressive rollout, one frame per step, the LSTM states carried from frame to frame.

    Args:
        model: the flow (eval mode).
        history: (B, T_h, P) normalized poses. controls: (B, T_h + F, 3) normalized: the history
            frames' controls, then one per new frame.
        rngs: one generator per row; row b's noise (F, C) is drawn from rngs[b] alone, so a row
            gives the same frames alone or in any batch.
        eps_std: temperature, z ~ N(0, eps_std^2).
    Returns:
        (B, F, P) normalized poses; constant values are 0 (their training mean).
    """
    cfg = model.cfg
    B, T_h, P = history.shape
    F = controls.shape[1] - T_h
    if T_h != cfg.history_frames or P != cfg.pose_dim:
        raise ValueError(f"history: expected (B, {cfg.history_frames}, {cfg.pose_dim}), got {history.shape}")
    idx = model.modelled
    noise = np.stack([r.standard_normal((F, cfg.x_dim)) for r in rngs]).astype(np.float32) * np.float32(eps_std)
    noise = torch.from_numpy(noise)  # (B, F, C)
    ctl = torch.from_numpy(np.ascontiguousarray(controls, np.float32))
    window = torch.from_numpy(np.ascontiguousarray(history, np.float32))  # (B, T_h, P), the last T_h poses
    T_c = cfg.control_frames
    out = torch.zeros(B, F, P)
    state = None
    for j in range(F):
        t = T_h + j  # index of the new frame in the controls
        cond = torch.cat([window.reshape(B, 1, -1), ctl[:, t + 1 - T_c : t + 1].reshape(B, 1, -1)], -1)  # (B, 1, D_c)
        x, state = model.reverse(noise[:, j : j + 1], cond, state)  # (B, 1, C)
        frame = torch.zeros(B, P)
        frame[:, idx] = x[:, 0]
        out[:, j] = frame
        window = torch.cat([window[:, 1:], frame[:, None]], 1)
    return out.numpy()
