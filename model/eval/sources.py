"""Where generated motion comes from: a bundle (torch-free runtime) or a training run (PyTorch).

Both adapters expose the same two batched calls, in the data's own units (not normalized):

- ``generate(history, controls, seeds, setting) -> (B, F, P)``: continue ``history`` ``(B, T_h, P)``
  under ``controls`` ``(B, T_h + F, 3)`` (the history frames' controls, then one per new frame).
- ``reconstruct(poses, controls, seeds, setting) -> (B, F, P)``: fill the NaN values of ``poses``
  ``(B, F, P)`` under ``controls`` ``(B, F, 3)``; observed values come back unchanged.

Row ``b`` of a batch is one request with its own seed (docs/CONTRACTS.md, "Randomness"), so a batch
of every clip and seed gives the same frames as the clips one by one. The PyTorch path is imported
only when a run directory is evaluated, so the metrics and the bundle path never import torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.skeleton import Skeleton


@dataclass(frozen=True)
class Setting:
    """One sampler setting to evaluate: sampler name, network calls per frame window, frames kept.

    ``steps = 0`` means the full schedule (the paper's DDPM); ``frames_per_step = 0`` means the
    model's own default.
    """

    sampler: str = "ddpm"
    steps: int = 0
    frames_per_step: int = 1

    @property
    def label(self) -> str:
        steps = "S" if self.steps == 0 else str(self.steps)
        k = "default" if self.frames_per_step == 0 else str(self.frames_per_step)
        return f"{self.sampler}:{steps}, {k} frame(s) per step"

    @property
    def slug(self) -> str:
        steps = "S" if self.steps == 0 else str(self.steps)
        k = "d" if self.frames_per_step == 0 else str(self.frames_per_step)
        return f"{self.sampler}{steps}_k{k}"

    def resolve(self, schedule_steps: int, default_frames_per_step: int) -> tuple[str, int, int]:
        """(name, steps, frames_per_step) for a model with ``schedule_steps`` diffusion steps."""
        return (
            self.sampler,
            schedule_steps if self.steps == 0 else min(self.steps, schedule_steps),
            default_frames_per_step if self.frames_per_step == 0 else self.frames_per_step,
        )

    def to_dict(self) -> dict:
        return {"sampler": self.sampler, "steps": self.steps or None, "frames_per_step": self.frames_per_step or None}


def parse_sampler(text: str) -> tuple[str, int]:
    """``"ddpm:100"`` -> ("ddpm", 100); ``"ddpm"`` -> ("ddpm", 0) (the full schedule)."""
    name, _, steps = text.strip().partition(":")
    name = name.strip().lower()
    if name not in ("ddpm", "ddim"):
        raise ValueError(f"--sampler {text!r}: expected ddpm[:STEPS] or ddim[:STEPS]")
    if not steps:
        return name, 0
    try:
        n = int(steps)
    except ValueError:
        raise ValueError(f"--sampler {text!r}: STEPS must be an integer") from None
    if n < 1:
        raise ValueError(f"--sampler {text!r}: STEPS must be >= 1")
    return name, n


def settings_from(samplers: list[str] | None, frames_per_step: list[int] | None) -> list[Setting]:
    """Every combination of the given samplers and frames-per-step values (defaults: ddpm, 1)."""
    out = []
    for text in samplers or ["ddpm"]:
        name, steps = parse_sampler(text)
        for k in frames_per_step or [1]:
            if k < 0:
                raise ValueError(f"--frames-per-step {k}: expected >= 1 (or 0 for the model's default)")
            s = Setting(name, steps, int(k))
            if s not in out:
                out.append(s)
    return out


class Source:
    """A model to evaluate. Subclasses set the attributes and implement the two calls."""

    label: str
    kind: str  # "bundle" or "run"
    path: Path
    skeleton: Skeleton
    fps: float
    history_frames: int
    horizon_frames: int
    schedule_steps: int
    default_frames_per_step: int
    pose_mean: np.ndarray  # (P,) raw pose that the network sees as 0 (normalized): a missing value
    test_indices: list[int] | None = None  # the run's own test clips, when it recorded them
    data_file: str | None = None  # the prepared file the model was trained on, when known
    info: dict  # model description for the report (name, encoder, dropout, ...)

    def generate(self, history: np.ndarray, controls: np.ndarray, seeds: np.ndarray, setting: Setting) -> np.ndarray:
        raise NotImplementedError

    def reconstruct(self, poses: np.ndarray, controls: np.ndarray, seeds: np.ndarray, setting: Setting) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> dict:
        """JSON-ready description of the source for report.json."""
        return {"label": self.label, "kind": self.kind, "path": self.path.name, "history_frames": self.history_frames,
                "horizon_frames": self.horizon_frames, "diffusion_steps": self.schedule_steps, **self.info}


class BundleSource(Source):
    """A bundle directory run by the torch-free runtime (``model.runtime.synthesis`` and
    ``model.runtime.reconstruction``)."""

    kind = "bundle"

    def __init__(self, path: str | Path, label: str | None = None, threads: int = 1) -> None:
        from model.runtime.bundle import load_bundle

        self.path = Path(path)
        self.bundle = load_bundle(self.path, intra_threads=threads)
        m = self.bundle.manifest
        self.skeleton, self.fps = m.skeleton, m.fps
        self.history_frames, self.horizon_frames = m.history_frames, m.horizon_frames
        self.schedule_steps = m.schedule.config.steps
        self.default_frames_per_step = m.frames_per_step
        self.pose_mean = np.asarray(m.normalization.pose_mean, np.float64)
        self.data_file = m.training.get("data_file") or None
        self.info = {"model": dict(m.model), "training": _training_summary(m.training)}
        self.label = label or _default_label(self.path, m.model, m.training)

    def generate(self, history, controls, seeds, setting):
        synthesis = importlib.import_module("model.runtime.synthesis")
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return _call_generate_many(synthesis, self.bundle, history, controls, seeds, name, steps, k)

    def reconstruct(self, poses, controls, seeds, setting):
        reconstruction = importlib.import_module("model.runtime.reconstruction")
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return _call_reconstruct(reconstruction, self.bundle, poses, controls, seeds, name, steps, k)


class RunSource(Source):
    """A training run directory sampled by the PyTorch reference sampler
    (``model.nn.reference_sampler``), imported only here."""

    kind = "run"

    def __init__(self, path: str | Path, label: str | None = None) -> None:
        self.path = Path(path)
        self._sampler_module = importlib.import_module("model.nn.reference_sampler")
        self.model = self._sampler_module.load_run(self.path)
        m = self.model
        self.skeleton, self.fps = m.skeleton, float(m.fps)
        self.history_frames, self.horizon_frames = int(m.history_frames), int(m.horizon_frames)
        self.schedule_steps = int(m.schedule.config.steps)
        self.default_frames_per_step = int(getattr(m, "frames_per_step", 1))
        description = dict(getattr(m, "description", {}) or {})
        self.info = {"model": description.get("model", {}), "training": _training_summary(description.get("training", {}))}
        self.label = label or _default_label(self.path, self.info["model"], description.get("training", {}))

    def generate(self, history, controls, seeds, setting):
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return np.asarray(self._sampler_module.generate_many(
            self.model, history, controls, seeds=seeds, sampler=name, steps=steps, frames_per_step=k), np.float32)

    def reconstruct(self, poses, controls, seeds, setting):
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return np.asarray(self._sampler_module.reconstruct_many(
            self.model, poses, controls, seeds=seeds, sampler=name, steps=steps, frames_per_step=k), np.float32)


def _call_generate_many(synthesis, bundle, history, controls, seeds, name, steps, k):
    """``synthesis.generate_many`` over rows: (B, T_h, P), (B, T_h + F, 3) -> (B, F, P)."""
    t_h = history.shape[1]
    out = synthesis.generate_many(
        bundle, [h for h in history], [c[:t_h] for c in controls], [c[t_h:] for c in controls],
        seeds=[int(s) for s in seeds], sampler={"name": name, "steps": steps}, frames_per_step=k,
    )
    return np.stack([np.asarray(o.frames, np.float32) for o in out])


def _call_reconstruct(reconstruction, bundle, poses, controls, seeds, name, steps, k):
    """``reconstruction.reconstruct_many`` (the paper's method) over rows: (B, F, P) -> (B, F, P)."""
    out = reconstruction.reconstruct_many(
        bundle, [p for p in poses], [c for c in controls], method="paper", seeds=[int(s) for s in seeds],
        sampler={"name": name, "steps": steps}, frames_per_step=k,
    )
    return np.stack([np.asarray(o.poses, np.float32) for o in out])


def _training_summary(training: dict) -> dict:
    keep = ("steps", "seconds", "diffusion_dropout", "weights", "parameters", "validation_loss", "data_file")
    return {k: training[k] for k in keep if k in training}


def _default_label(path: Path, model: dict, training: dict) -> str:
    """A readable row label: the directory name (it usually says the variant: modiff-drop, lstm-nodrop)."""
    return path.name or str(model.get("name", "model"))


def parse_source_arg(text: str) -> tuple[str | None, str]:
    """``"LABEL=DIR"`` -> (LABEL, DIR); ``"DIR"`` -> (None, DIR). A label has no path separator."""
    label, sep, rest = text.partition("=")
    if sep and label and "/" not in label and "\\" not in label:
        return label, rest
    return None, text
