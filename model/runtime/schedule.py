"""The DDPM noise schedule: one numpy object shared by training and serving.

Training reads the arrays through ``torch.from_numpy``; the runtime samplers use them as they
are. Diffusion steps are numbered as in the paper, ``s = 1 .. S`` (Algorithm 1 and 2); the arrays
are stored 0-based, so step ``s`` lives at index ``s - 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PREDICTIONS = ("eps", "x0")  # what a decoder may predict: the noise (the paper) or the clean sample


@dataclass(frozen=True)
class ScheduleConfig:
    steps: int = 100  # S, the paper's maximum number of diffusion steps
    beta_start: float = 1e-4  # beta_1 (TimeGrad's linear schedule for S = 100)
    beta_end: float = 0.1  # beta_S: alpha_bar_S ~ 0.007, so y_S is close to N(0, I)
    kind: str = "linear"  # "linear" | "cosine"

    def to_dict(self) -> dict:
        return {"steps": self.steps, "beta_start": self.beta_start, "beta_end": self.beta_end, "kind": self.kind}


@dataclass(frozen=True)
class NoiseSchedule:
    """Fixed variance schedule beta_1..beta_S and its derived products (float64)."""

    config: ScheduleConfig = field(default_factory=ScheduleConfig)

    def __post_init__(self) -> None:
        c = self.config
        if c.steps < 1:
            raise ValueError(f"schedule steps must be >= 1, got {c.steps}")
        if c.kind == "linear":
            betas = np.linspace(c.beta_start, c.beta_end, c.steps, dtype=np.float64)
        elif c.kind == "cosine":  # Nichol & Dhariwal (2021), clipped at 0.999
            t = np.arange(c.steps + 1, dtype=np.float64) / c.steps
            f = np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
            betas = np.clip(1 - f[1:] / f[:-1], 0.0, 0.999)
        else:
            raise ValueError(f"unknown schedule kind {c.kind!r} (expected 'linear' or 'cosine')")
        if not np.all((betas > 0) & (betas < 1)):
            raise ValueError("every beta must lie in (0, 1)")
        alphas = 1.0 - betas
        alpha_bars = np.cumprod(alphas)
        # alpha_bar_0 = 1 (no noise) makes the s = 1 updates fall out of the general formulas.
        alpha_bars_prev = np.concatenate([[1.0], alpha_bars[:-1]])
        object.__setattr__(self, "betas", betas)
        object.__setattr__(self, "alphas", alphas)
        object.__setattr__(self, "alpha_bars", alpha_bars)
        object.__setattr__(self, "alpha_bars_prev", alpha_bars_prev)

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseSchedule":
        return cls(ScheduleConfig(**d))

    def to_dict(self) -> dict:
        return self.config.to_dict()

    @property
    def steps(self) -> int:
        return self.config.steps

    def alpha_bar(self, s: np.ndarray | int) -> np.ndarray:
        """alpha_bar_s for steps s in [0, S] (s = 0 gives 1)."""
        s = np.asarray(s)
        self._check(s, lo=0)
        return np.where(s == 0, 1.0, self.alpha_bars[np.maximum(s, 1) - 1])

    def add_noise(self, x0: np.ndarray, noise: np.ndarray, s: np.ndarray | int) -> np.ndarray:
        """Forward process in one step (paper eq. 2): x_s = sqrt(a_bar_s) x0 + sqrt(1 - a_bar_s) eps.

        Args:
            x0: clean data, shape (B, ...).
            noise: standard normal noise of the same shape.
            s: step per row, int in [1, S], scalar or shape (B,).
        Returns:
            x_s with the dtype of x0.
        """
        ab = self.alpha_bar_rows(s, x0)
        return (np.sqrt(ab) * x0 + np.sqrt(1.0 - ab) * noise).astype(x0.dtype, copy=False)

    def alpha_bar_rows(self, s: np.ndarray | int, like: np.ndarray) -> np.ndarray:
        """alpha_bar_s (float64) shaped to broadcast against ``like`` (B, ...): one value per row."""
        return self._per_row(self.alpha_bar(s), like)

    def _check(self, s: np.ndarray, lo: int = 1) -> None:
        if s.size and (s.min() < lo or s.max() > self.steps):
            raise ValueError(f"diffusion step out of range [{lo}, {self.steps}]: {s.min()}..{s.max()}")

    @staticmethod
    def _per_row(v: np.ndarray, like: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=np.float64)
        if v.ndim == 0:
            return v
        return v.reshape(v.shape + (1,) * (like.ndim - v.ndim))
