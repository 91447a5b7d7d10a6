"""DDPM and DDIM updates over a noise schedule, vectorized over rows at different steps.

Each row of a batch carries its own current step ``s`` and the step it moves to, ``s_prev``
(``s - 1`` for the paper's DDPM; the next entry of its strided plan otherwise), so requests at
different points of their sampling share one network call. The caller owns the randomness: the
DDPM update takes its noise ``z`` as an argument, drawn from each request's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.runtime.schedule import NoiseSchedule

SAMPLER_NAMES = ("ddpm", "ddim")


@dataclass(frozen=True)
class SamplerSpec:
    """A sampler setting: ``name`` in SAMPLER_NAMES and the number of network calls ``steps``."""

    name: str = "ddpm"
    steps: int = 100

    def validate(self, schedule: NoiseSchedule) -> None:
        if self.name not in SAMPLER_NAMES:
            raise ValueError(f"sampler.name: expected one of {list(SAMPLER_NAMES)}, got {self.name!r}")
        if not 1 <= int(self.steps) <= schedule.steps:
            raise ValueError(f"sampler.steps: expected an integer in [1, {schedule.steps}], got {self.steps}")

    def timesteps(self, schedule: NoiseSchedule) -> np.ndarray:
        """The decreasing steps visited, e.g. [S, ..., 1] for the full schedule.

        A strided plan takes ``steps`` evenly spaced steps from [1, S], always including S and 1
        (a one-step plan is [S]: it moves from S straight to 0).
        Returns int64 of shape (steps,); step i moves from plan[i] to plan[i + 1] (0 after the last).
        """
        self.validate(schedule)
        S, n = schedule.steps, int(self.steps)
        if n == S:
            return np.arange(S, 0, -1, dtype=np.int64)
        if n == 1:  # one call must start from pure noise (step S) and land on x0
            return np.array([S], dtype=np.int64)
        plan = np.unique(np.round(np.linspace(1, S, n)).astype(np.int64))[::-1]
        return plan.copy()

    def to_dict(self) -> dict:
        return {"name": self.name, "steps": int(self.steps)}


def as_sampler(sampler) -> "SamplerSpec | None":
    """A SamplerSpec from a SamplerSpec, a {"name", "steps"} dict, or None (kept: the default)."""
    if sampler is None or isinstance(sampler, SamplerSpec):
        return sampler
    if isinstance(sampler, dict):
        return SamplerSpec(name=str(sampler["name"]), steps=int(sampler["steps"]))
    raise TypeError(f"sampler: expected SamplerSpec, dict or None, got {type(sampler).__name__}")


def next_steps(plan: np.ndarray) -> np.ndarray:
    """For each entry of a plan, the step it moves to (the following entry, 0 after the last)."""
    return np.concatenate([plan[1:], [0]]).astype(np.int64)


def predict_x0(schedule: NoiseSchedule, sample: np.ndarray, eps: np.ndarray, s: np.ndarray) -> np.ndarray:
    """x0 implied by a noise prediction: (y_s - sqrt(1 - a_bar_s) eps) / sqrt(a_bar_s)."""
    ab = schedule._per_row(schedule.alpha_bar(s), sample)
    return (sample - np.sqrt(1.0 - ab) * eps) / np.sqrt(ab)


def ddpm_step(
    schedule: NoiseSchedule,
    sample: np.ndarray,
    eps: np.ndarray,
    s: np.ndarray,
    s_prev: np.ndarray,
    z: np.ndarray,
) -> np.ndarray:
    """One ancestral step (paper Algorithm 2), generalised to strided plans.

    With a_s = a_bar_s / a_bar_prev and b_s = 1 - a_s (so b_s = beta_s when s_prev = s - 1):
        y_prev = (y_s - b_s / sqrt(1 - a_bar_s) * eps) / sqrt(a_s) + sqrt(b_s) * z,  z = 0 at s_prev = 0.

    Args:
        sample: y_s, shape (B, ...). eps: predicted noise, same shape.
        s, s_prev: int arrays (B,), 1 <= s <= S, 0 <= s_prev < s.
        z: standard normal noise, same shape as sample (ignored where s_prev == 0).
    Returns:
        y_{s_prev}, float32.
    """
    s, s_prev = np.asarray(s), np.asarray(s_prev)
    ab = schedule._per_row(schedule.alpha_bar(s), sample)
    ab_prev = schedule._per_row(schedule.alpha_bar(s_prev), sample)
    a = ab / ab_prev
    b = 1.0 - a
    mean = (sample - b / np.sqrt(1.0 - ab) * eps) / np.sqrt(a)
    keep_noise = schedule._per_row((s_prev > 0).astype(np.float64), sample)
    return (mean + keep_noise * np.sqrt(b) * z).astype(np.float32)


def ddim_step(
    schedule: NoiseSchedule,
    sample: np.ndarray,
    eps: np.ndarray,
    s: np.ndarray,
    s_prev: np.ndarray,
) -> np.ndarray:
    """Deterministic DDIM step (Song et al. 2021, eta = 0).

        x0_hat = (y_s - sqrt(1 - a_bar_s) eps) / sqrt(a_bar_s)
        y_prev = sqrt(a_bar_prev) x0_hat + sqrt(1 - a_bar_prev) eps
    With a perfect noise predictor this lands on x0 exactly, for any plan.
    """
    s_prev = np.asarray(s_prev)
    ab_prev = schedule._per_row(schedule.alpha_bar(s_prev), sample)
    x0 = predict_x0(schedule, sample, eps, s)
    return (np.sqrt(ab_prev) * x0 + np.sqrt(1.0 - ab_prev) * eps).astype(np.float32)
