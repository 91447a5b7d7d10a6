"""Samplers over a noise schedule, as objects (diffusers' schedulers), vectorized over rows.

``SamplerSpec`` is a request's setting (a name and a number of network calls), the one type of a
sampler choice everywhere: the CLI, the evaluation and the benchmarks read it from text
(``SamplerSpec.parse("ddim:4")``), the service's request models build it (``from_dict``,
``check_name``, ``checked``) and answer with ``to_dict``; the names are ``SAMPLER_NAMES``, the
keys of ``SAMPLERS``. ``spec.build(schedule, prediction)`` gives the ``Sampler`` that runs it: ``timesteps()`` (the plan),
``needs_noise(s_prev)`` and ``step(sample, output, s, s_prev, z)``. ``output`` is what the
decoder predicts, the noise (``prediction = "eps"``, the paper) or the clean sample (``"x0"``);
``split`` turns it into both. Every sampler kind lives in ``SAMPLERS`` and nowhere else: the
runtime rollout, the PyTorch reference sampler, the service's validation and the benchmarks all
go through it.

Each row of a batch carries its own current step ``s`` and the step it moves to, ``s_prev``
(``s - 1`` for the paper's DDPM; the next entry of its strided plan otherwise), so requests at
different points of their sampling share one network call. The caller owns the randomness: the
DDPM update takes its noise ``z`` as an argument, drawn from each request's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.runtime.schedule import PREDICTIONS, NoiseSchedule

@dataclass(frozen=True)
class SamplerSpec:
    """A sampler setting: ``name`` in SAMPLER_NAMES and the number of network calls ``steps``."""

    name: str = "ddpm"
    steps: int = 100

    @classmethod
    def parse(cls, text: str, default_steps: int | None = None, field: str = "sampler",
              others: tuple[str, ...] = ()) -> "SamplerSpec":
        """A setting from text: ``"NAME:STEPS"`` or ``"NAME"``, NAME one of SAMPLER_NAMES in any case.

        Args:
            text: e.g. ``"ddim:4"``, ``"DDPM"``.
            default_steps: the steps of a text without STEPS (None: STEPS is required). A caller
                that resolves them later against a model passes a placeholder (0) and sees it back.
            field: how messages name the input (a flag, e.g. ``--sampler``).
            others: names the caller takes besides (the evaluation's named settings), listed in
                the message of an unknown name.
        Returns:
            The SamplerSpec; its steps are not checked against a schedule (``validate``).
        Raises:
            ValueError naming ``field`` and the text: an unknown name, STEPS not an integer >= 1,
            STEPS missing without ``default_steps``.
        """
        name, sep, steps = str(text).strip().partition(":")
        name = name.strip().lower()
        if name not in SAMPLER_NAMES:
            forms = [*others, *(f"{n}[:STEPS]" for n in SAMPLER_NAMES)]
            raise ValueError(f"{field} {text!r}: expected {', '.join(forms[:-1])} or {forms[-1]}")
        if not steps.strip():
            if sep or default_steps is None:
                raise ValueError(f"{field} {text!r}: expected NAME:STEPS, e.g. {SAMPLER_NAMES[-1]}:4")
            return cls(name, int(default_steps))
        try:
            n = int(steps)
        except ValueError:
            raise ValueError(f"{field} {text!r}: STEPS must be an integer") from None
        if n < 1:
            raise ValueError(f"{field} {text!r}: STEPS must be >= 1")
        return cls(name, n)

    @classmethod
    def from_dict(cls, d: dict, field: str = "sampler") -> "SamplerSpec":
        """A setting from ``{"name": str, "steps": int}`` (``to_dict``'s form); ValueError naming
        ``field`` for another shape. The name and steps are checked by ``check_name`` / ``checked``."""
        if not isinstance(d, dict) or set(d) != {"name", "steps"}:
            got = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"{field}: expected an object with name and steps, got {got}")
        name, steps = d["name"], d["steps"]
        if not isinstance(name, str) or isinstance(steps, bool) or not isinstance(steps, (int, np.integer)):
            raise ValueError(f"{field}: expected a name (string) and steps (integer), got {name!r}, {steps!r}")
        return cls(name, int(steps))

    @staticmethod
    def check_name(name: str, field: str = "sampler") -> None:
        """ValueError (``field.name: expected one of [...], got ...``) unless ``name`` is in SAMPLER_NAMES."""
        if name not in SAMPLER_NAMES:
            raise ValueError(f"{field}.name: expected one of {list(SAMPLER_NAMES)}, got {str(name)[:40]!r}")

    def checked(self, diffusion_steps: int, field: str = "sampler") -> "SamplerSpec":
        """This setting, or ValueError naming ``field``: a name not in SAMPLER_NAMES, steps
        outside [1, diffusion_steps]."""
        self.check_name(self.name, field)
        if not 1 <= int(self.steps) <= diffusion_steps:
            raise ValueError(f"{field}.steps: expected an integer in [1, {diffusion_steps}], got {self.steps}")
        return self

    def validate(self, schedule: NoiseSchedule) -> None:
        """``checked`` against the schedule's steps."""
        self.checked(schedule.steps)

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

    def build(self, schedule: NoiseSchedule, prediction: str = "eps") -> "Sampler":
        """The sampler object for this setting (validates it)."""
        self.validate(schedule)
        return SAMPLERS[self.name](schedule, int(self.steps), prediction)


def as_sampler(sampler) -> "SamplerSpec | None":
    """A SamplerSpec from a SamplerSpec, a {"name", "steps"} dict (``SamplerSpec.from_dict``), or
    None (kept: the default)."""
    if sampler is None or isinstance(sampler, SamplerSpec):
        return sampler
    if isinstance(sampler, dict):
        return SamplerSpec.from_dict(sampler)
    raise TypeError(f"sampler: expected SamplerSpec, dict or None, got {type(sampler).__name__}")


def next_steps(plan: np.ndarray) -> np.ndarray:
    """For each entry of a plan, the step it moves to (the following entry, 0 after the last)."""
    return np.concatenate([plan[1:], [0]]).astype(np.int64)


def predict_x0(schedule: NoiseSchedule, sample: np.ndarray, eps: np.ndarray, s: np.ndarray) -> np.ndarray:
    """x0 implied by a noise prediction: (y_s - sqrt(1 - a_bar_s) eps) / sqrt(a_bar_s)."""
    ab = schedule.alpha_bar_rows(s, sample)
    return (sample - np.sqrt(1.0 - ab) * eps) / np.sqrt(ab)


def predict_eps(schedule: NoiseSchedule, sample: np.ndarray, x0: np.ndarray, s: np.ndarray) -> np.ndarray:
    """eps implied by a clean-sample prediction: (y_s - sqrt(a_bar_s) x0) / sqrt(1 - a_bar_s)."""
    ab = schedule.alpha_bar_rows(s, sample)
    return (sample - np.sqrt(ab) * x0) / np.sqrt(1.0 - ab)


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
    ab = schedule.alpha_bar_rows(s, sample)
    ab_prev = schedule.alpha_bar_rows(s_prev, sample)
    a = ab / ab_prev
    b = 1.0 - a
    mean = (sample - b / np.sqrt(1.0 - ab) * eps) / np.sqrt(a)
    return (mean + _keep_noise(s_prev, sample) * np.sqrt(b) * z).astype(np.float32)


def _keep_noise(s_prev: np.ndarray, like: np.ndarray) -> np.ndarray:
    return (np.asarray(s_prev) > 0).astype(np.float64).reshape(np.shape(s_prev) + (1,) * (like.ndim - np.ndim(s_prev)))


def ddpm_step_x0(
    schedule: NoiseSchedule,
    sample: np.ndarray,
    x0: np.ndarray,
    s: np.ndarray,
    s_prev: np.ndarray,
    z: np.ndarray,
) -> np.ndarray:
    """The same ancestral step written with the clean-sample estimate (no division by sqrt(a_s)):

        y_prev = sqrt(a_bar_prev) b_s / (1 - a_bar_s) x0 + sqrt(a_s) (1 - a_bar_prev) / (1 - a_bar_s) y_s
                 + sqrt(b_s) z,
    the posterior mean of q(y_prev | y_s, x0) (paper eq. 8) plus the paper's variance beta_s.
    Algebraically equal to ``ddpm_step`` with eps = predict_eps(x0); stable where a_s -> 0.
    """
    s, s_prev = np.asarray(s), np.asarray(s_prev)
    ab = schedule.alpha_bar_rows(s, sample)
    ab_prev = schedule.alpha_bar_rows(s_prev, sample)
    a = ab / ab_prev
    b = 1.0 - a
    mean = np.sqrt(ab_prev) * b / (1.0 - ab) * x0 + np.sqrt(a) * (1.0 - ab_prev) / (1.0 - ab) * sample
    return (mean + _keep_noise(s_prev, sample) * np.sqrt(b) * z).astype(np.float32)


def ddim_update(schedule: NoiseSchedule, sample: np.ndarray, x0: np.ndarray, eps: np.ndarray, s_prev: np.ndarray) -> np.ndarray:
    """Deterministic DDIM step (Song et al. 2021, eta = 0) from both estimates of ``Sampler.split``:

        y_prev = sqrt(a_bar_prev) x0 + sqrt(1 - a_bar_prev) eps
    With a perfect noise predictor (x0 = (y_s - sqrt(1 - a_bar_s) eps) / sqrt(a_bar_s)) this lands
    on x0 exactly, for any plan.
    """
    ab_prev = schedule.alpha_bar_rows(s_prev, sample)
    return (np.sqrt(ab_prev) * x0 + np.sqrt(1.0 - ab_prev) * eps).astype(np.float32)


# ------------------------------------------------------------------------------ sampler objects


class Sampler:
    """A reverse-diffusion sampler over a schedule for a decoder that predicts ``prediction``.

    Rows of one ``step`` call may be at different steps (and come from samplers with different
    plans of the same kind): the update depends only on each row's (s, s_prev).
    """

    name = ""
    stochastic = False  # draws fresh noise z before updates with s_prev > 0

    def __init__(self, schedule: NoiseSchedule, steps: int, prediction: str = "eps"):
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction: expected one of {list(PREDICTIONS)}, got {prediction!r}")
        self.schedule, self.prediction = schedule, prediction
        self.spec = SamplerSpec(self.name, int(steps))
        self._plan = self.spec.timesteps(schedule)

    def timesteps(self) -> np.ndarray:
        """The decreasing steps visited (int64 (K,)); entry i moves to entry i + 1 (0 after the last)."""
        return self._plan

    def next_steps(self) -> np.ndarray:
        return next_steps(self._plan)

    def needs_noise(self, s_prev: int) -> bool:
        """Whether the update to ``s_prev`` takes a noise draw z (the caller draws it from its rng)."""
        return self.stochastic and s_prev > 0

    def split(self, sample: np.ndarray, output: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x0, eps) estimates from the decoder's output at steps s."""
        if self.prediction == "eps":
            return predict_x0(self.schedule, sample, output, s), output
        return output, predict_eps(self.schedule, sample, output, s)

    def step(self, sample: np.ndarray, output: np.ndarray, s: np.ndarray, s_prev: np.ndarray,
             z: np.ndarray | None = None) -> np.ndarray:
        """y_{s_prev} (float32) from y_s and the decoder's output; ``z`` only for a stochastic sampler."""
        raise NotImplementedError


class DDPMSampler(Sampler):
    """Ancestral sampling (paper Algorithm 2), over every step or a strided plan."""

    name = "ddpm"
    stochastic = True

    def step(self, sample, output, s, s_prev, z=None):
        if z is None:
            z = np.zeros_like(sample)
        if self.prediction == "eps":
            return ddpm_step(self.schedule, sample, output, s, s_prev, z)
        return ddpm_step_x0(self.schedule, sample, output, s, s_prev, z)


class DDIMSampler(Sampler):
    """Deterministic DDIM (eta = 0)."""

    name = "ddim"

    def step(self, sample, output, s, s_prev, z=None):
        x0, eps = self.split(sample, output, s)
        return ddim_update(self.schedule, sample, x0, eps, s_prev)


SAMPLERS: dict[str, type[Sampler]] = {c.name: c for c in (DDPMSampler, DDIMSampler)}
SAMPLER_NAMES = tuple(SAMPLERS)  # the one list of sampler names: parsing, validation, the API's enum
