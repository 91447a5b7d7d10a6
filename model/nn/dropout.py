"""Diffusion data dropout (paper Sec. III-D, Algorithm 1) and its rate scheduler.

Per training sample, with probability p_d the motion context x is replaced by its forward-
diffused version x_s = sqrt(a_bar_s) x + sqrt(1 - a_bar_s) eps' at the same step s as the target
(``NoiseSchedule.add_noise`` semantics, with its own noise eps').
"""

from __future__ import annotations

import math

import torch

from model.nn.config import DropoutConfig


class DropoutScheduler:
    """p_d as a function of training progress: 0 until ``start``, then ``increment`` more every ``every``.

    With the defaults and 1000 epochs: 0 for epochs 0-499, 0.05 for 500-599, ..., 0.25 for 900-999.
    """

    def __init__(self, cfg: DropoutConfig):
        self.cfg = cfg

    def rate(self, progress: float) -> float:
        """Dropout rate at ``progress`` = done / total in [0, 1] (epochs or steps)."""
        c = self.cfg
        if not c.enabled or c.increment <= 0 or progress + 1e-9 < c.start:
            return 0.0
        k = 1 + math.floor((progress - c.start) / c.every + 1e-9) if c.every > 0 else 1
        return float(min(c.max_rate, round(k * c.increment, 10)))

    def rate_at_step(self, step: int, total_steps: int) -> float:
        return self.rate(step / max(total_steps, 1))


def diffusion_dropout(
    x: torch.Tensor,
    s: torch.Tensor,
    rate: float,
    alpha_bars: torch.Tensor,
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 1's x_d: each row of x replaced by x_s with probability ``rate``.

    Args:
        x: motion context, (B, T_h, P), normalized.
        s: diffusion step per row, int64 (B,) in [1, S] (the target's step).
        rate: p_d in [0, 1].
        alpha_bars: (S,) a_bar_1..a_bar_S (``torch.from_numpy(schedule.alpha_bars)``).
        generator: torch generator for the draws of ``u`` and ``noise`` when they are not given.
        noise: optional standard normal noise like x (eps'); u: optional uniform (B,) draws (p).
    Returns:
        (x_d, dropped): x_d like x, dropped bool (B,).
    """
    B = x.shape[0]
    if u is None:
        u = torch.rand(B, generator=generator, device=x.device)
    dropped = u < rate  # (B,)
    if rate <= 0.0:
        return x, dropped
    if noise is None:
        noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    ab = alpha_bars.to(device=x.device)[s - 1].to(x.dtype).view(B, *([1] * (x.ndim - 1)))  # (B, 1, 1)
    x_s = ab.sqrt() * x + (1.0 - ab).sqrt() * noise  # (B, T_h, P)
    return torch.where(dropped.view(B, *([1] * (x.ndim - 1))), x_s, x), dropped
