"""Where generated motion comes from: a bundle (torch-free runtime) or a training run (PyTorch).

Both adapters expose the same two batched calls, in the data's own units (not normalized):

- ``generate(history, controls, seeds, setting) -> (B, F, P)``: continue ``history`` ``(B, T_h, P)``
  under ``controls`` ``(B, T_h + F, 3)`` (the history frames' controls, then one per new frame).
- ``reconstruct(poses, controls, seeds, setting) -> (B, F, P)``: fill the NaN values of ``poses``
  ``(B, F, P)`` under ``controls`` ``(B, F, 3)``; observed values come back unchanged.

A styled model (``Source.styles``: its style names, empty for a model without styles) takes a
keyword ``styles``, one style name per row (None: the model's default style), in both calls: the
evaluation generates and reconstructs each test clip in its recorded style.

Row ``b`` of a batch is one request with its own seed (docs/CONTRACTS.md, "Randomness"), so a batch
of every clip and seed gives the same frames as the clips one by one. The PyTorch path is imported
only when a run directory is evaluated, so the metrics and the bundle path never import torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.runtime.reconstruction import reconstruct_many
from model.runtime.synthesis import generate_many, stream_many
from model.skeleton import Skeleton


@dataclass(frozen=True)
class Setting:
    """One sampler setting to evaluate: sampler name, network calls per frame window, frames kept.

    ``steps = 0`` means the full schedule (the paper's DDPM); ``frames_per_step = 0`` means the
    model's own default. A named setting (``name``) is one of ``NAMED_SETTINGS``: ``default`` is
    each model's own manifest sampler and frames per step (``concrete`` resolves it per model),
    ``paper`` is DDPM over the full schedule keeping one frame per step. ``stream``: generate as a
    joystick client of ``StreamGenerate`` gets it, one control per frame with the future ones
    unknown (``model.runtime.synthesis.stream_many``) and ``stream_lookahead`` (-1: the service's
    default prefetch; 0: a step starts when its first control is in); reconstruction is never streamed.
    """

    sampler: str = "ddpm"
    steps: int = 0
    frames_per_step: int = 1
    name: str = ""  # "default" or "paper" for a named setting; "" for NAME[:STEPS] x K
    stream: bool = False
    stream_lookahead: int = -1
    foot_lock: bool | None = None  # pin planted heels (model.runtime.footlock); None: the bundle's choice

    def _suffix(self, label: bool) -> str:
        lock = {None: ("", ""), True: (", foot lock", "_lock"), False: (", no foot lock", "_nolock")}[self.foot_lock]
        if not self.stream:
            return lock[0] if label else lock[1]
        if label:
            la = " (prefetch)" if self.stream_lookahead == -1 else f", look-ahead {self.stream_lookahead}"
            return ", streamed one control per frame" + la + lock[0]
        return "_stream" + ("" if self.stream_lookahead == -1 else f"_la{self.stream_lookahead}") + lock[1]

    @property
    def label(self) -> str:
        if self.name:
            text = NAMED_SETTINGS[self.name]
        else:
            steps = "S" if self.steps == 0 else str(self.steps)
            k = "default" if self.frames_per_step == 0 else str(self.frames_per_step)
            text = f"{self.sampler}:{steps}, {k} frame(s) per step"
        return text + self._suffix(label=True)

    @property
    def slug(self) -> str:
        if self.name:
            text = self.name
        else:
            steps = "S" if self.steps == 0 else str(self.steps)
            k = "d" if self.frames_per_step == 0 else str(self.frames_per_step)
            text = f"{self.sampler}{steps}_k{k}"
        return text + self._suffix(label=False)

    def concrete(self, source: "Source") -> "Setting":
        """The sampler that runs for ``source``: ``default`` becomes the model's manifest sampler
        and frames per step; any other setting is returned as it is."""
        if self.name != "default":
            return self
        name, steps = getattr(source, "default_sampler", ("ddpm", 0))
        return Setting(name, 0 if steps >= source.schedule_steps else int(steps), source.default_frames_per_step,
                       stream=self.stream, stream_lookahead=self.stream_lookahead, foot_lock=self.foot_lock)

    def resolve(self, schedule_steps: int, default_frames_per_step: int) -> tuple[str, int, int]:
        """(name, steps, frames_per_step) for a model with ``schedule_steps`` diffusion steps."""
        return (
            self.sampler,
            schedule_steps if self.steps == 0 else min(self.steps, schedule_steps),
            default_frames_per_step if self.frames_per_step == 0 else self.frames_per_step,
        )

    def to_dict(self) -> dict:
        d = {"sampler": self.sampler, "steps": self.steps or None, "frames_per_step": self.frames_per_step or None}
        if self.name:
            d["name"] = self.name
        if self.stream:
            d["stream"] = True
            d["stream_lookahead"] = self.stream_lookahead
        if self.foot_lock is not None:
            d["foot_lock"] = self.foot_lock
        return d


# Named settings of ``--sampler`` (not crossed with ``--frames-per-step``).
NAMED_SETTINGS = {
    "default": "default (each model's manifest sampler and frames per step)",
    "paper": "paper (DDPM over the full schedule, 1 frame per step)",
}


def named_setting(name: str, stream: bool = False, stream_lookahead: int = -1,
                  foot_lock: bool | None = None) -> Setting:
    """``Setting`` of a named sampler setting (``NAMED_SETTINGS``)."""
    kw = {"stream": stream, "stream_lookahead": stream_lookahead, "foot_lock": foot_lock}
    if name == "paper":
        return Setting("ddpm", 0, 1, name="paper", **kw)
    if name == "default":
        return Setting("default", 0, 0, name="default", **kw)
    raise ValueError(f"--sampler {name!r}: expected one of {sorted(NAMED_SETTINGS)} or ddpm[:STEPS] / ddim[:STEPS]")


def parse_sampler(text: str) -> tuple[str, int]:
    """``"ddpm:100"`` -> ("ddpm", 100); ``"ddpm"`` -> ("ddpm", 0) (the full schedule), read by the
    runtime's one parser (``SamplerSpec.parse``; ValueError naming ``--sampler``)."""
    from model.runtime.samplers import SamplerSpec

    spec = SamplerSpec.parse(text, default_steps=0, field="--sampler", others=tuple(NAMED_SETTINGS))
    return spec.name, spec.steps


def settings_from(samplers: list[str] | None, frames_per_step: list[int] | None, stream: bool = False,
                  stream_lookahead: int = -1, foot_locks: list[bool | None] | None = None) -> list[Setting]:
    """Every combination of the given samplers, frames-per-step values and foot-lock choices
    (defaults: ddpm, 1, the bundle's choice).

    ``default`` and ``paper`` are named settings with their own frames per step (``named_setting``);
    they are not combined with ``frames_per_step``. ``stream``: every setting is streamed.
    """
    out = []
    for k in frames_per_step or []:
        if k < 0:
            raise ValueError(f"--frames-per-step {k}: expected >= 1 (or 0 for the model's default)")
    for text in samplers or ["ddpm"]:
        for lock in foot_locks or [None]:
            if text.strip().lower() in NAMED_SETTINGS:
                candidates = [named_setting(text.strip().lower(), stream, stream_lookahead, lock)]
            else:
                name, steps = parse_sampler(text)
                candidates = [Setting(name, steps, int(k), stream=stream, stream_lookahead=stream_lookahead,
                                      foot_lock=lock) for k in frames_per_step or [1]]
            out += [s for s in candidates if s not in out]
    return out


class Source:
    """A model to evaluate. Subclasses set the attributes and implement the two calls."""

    label: str
    kind: str  # "bundle", "run" or "moglow"
    path: Path
    skeleton: Skeleton
    fps: float
    history_frames: int
    horizon_frames: int
    schedule_steps: int
    default_frames_per_step: int
    default_sampler: tuple[str, int] = ("ddpm", 0)  # the manifest's (name, steps): ``--sampler default``
    pose_mean: np.ndarray  # (P,) raw pose that the network sees as 0 (normalized): a missing value
    test_indices: list[int] | None = None  # the run's own test clips, when it recorded them
    data_file: str | None = None  # the prepared file the model was trained on, when known
    info: dict  # model description for the report (name, encoder, dropout, ...)
    can_reconstruct: bool = True  # False: Table II generates from the zeroed context and leaves RMSE_re empty
    # The model's style names (a styled model: ``generate`` and ``reconstruct`` take ``styles=``,
    # one name per row); () for a model without styles, whose calls never get ``styles``.
    styles: tuple[str, ...] = ()

    def generate(self, history: np.ndarray, controls: np.ndarray, seeds: np.ndarray, setting: Setting,
                 styles: list[str | None] | None = None) -> np.ndarray:
        raise NotImplementedError

    def reconstruct(self, poses: np.ndarray, controls: np.ndarray, seeds: np.ndarray, setting: Setting,
                    styles: list[str | None] | None = None) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> dict:
        """JSON-ready description of the source for report.json."""
        d = {"label": self.label, "kind": self.kind, "path": self.path.name, "history_frames": self.history_frames,
             "horizon_frames": self.horizon_frames, "diffusion_steps": self.schedule_steps, **self.info}
        if self.styles:
            d["styles"] = list(self.styles)
        return d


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
        self.default_sampler = (m.default_sampler.name, int(m.default_sampler.steps))
        self.pose_mean = np.asarray(m.normalization.pose_mean, np.float64)
        self.data_file = m.training.get("data_file") or None
        self.styles = tuple(m.style.names) if m.style is not None else ()
        self.info = {"model": dict(m.model), "training": _training_summary(m.training)}
        self.label = label or self.path.name or str(m.model.get("name", "model"))

    def generate(self, history, controls, seeds, setting, styles=None):
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        if setting.stream:
            return _call_stream_many(self.bundle, history, controls, seeds, name, steps, k,
                                     setting.stream_lookahead, setting.foot_lock, styles)
        return _call_generate_many(self.bundle, history, controls, seeds, name, steps, k, setting.foot_lock, styles)

    def reconstruct(self, poses, controls, seeds, setting, styles=None):
        # Never streamed: the service's Reconstruct is one request that knows all its controls.
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return _call_reconstruct(self.bundle, poses, controls, seeds, name, steps, k, styles)


class RunSource(Source):
    """A training run directory: the checkpoint's network in PyTorch (imported only here).

    Generation goes through the batched reference sampler (``model.nn.reference_sampler.sample``);
    reconstruction, which has no PyTorch twin, runs the runtime's ``reconstruct_many`` with the
    torch network behind a bundle-like adapter (``TorchBundle``). Both draw their noise as the
    contract says, so a run and its exported bundle give the same frames up to float error.
    """

    kind = "run"

    def __init__(self, path: str | Path, label: str | None = None, use_ema: bool = True, threads: int = 1) -> None:
        import torch

        from model.nn.export import load_run

        # Intra-op threads: on a small shared CPU torch's spinning workers cost far more than they
        # give (a tiny model ran 20x slower with 2 threads than with 1 beside another job).
        torch.set_num_threads(max(1, int(threads)))
        self.path = Path(path)
        self.network, self.cfg, ck = load_run(self.path, use_ema)
        self.bundle = TorchBundle(self.network, self.cfg, ck)
        m = self.bundle.manifest
        self.skeleton, self.fps = m.skeleton, m.fps
        self.history_frames, self.horizon_frames = m.history_frames, m.horizon_frames
        self.schedule_steps = m.schedule.config.steps
        self.default_frames_per_step = m.frames_per_step
        self.default_sampler = (m.default_sampler.name, int(m.default_sampler.steps))
        self.pose_mean = np.asarray(m.normalization.pose_mean, np.float64)
        data = ck.get("data", {}) or {}
        self.data_file = data.get("file") or None
        test = (data.get("indices") or {}).get("test")
        self.test_indices = [int(i) for i in test] if test else None
        self.styles = tuple(m.style.names) if m.style is not None else ()
        self.info = {"model": dict(m.model), "training": _training_summary(m.training)}
        self.label = label or self.path.name or str(m.model.get("name", "model"))

    def generate(self, history, controls, seeds, setting, styles=None):
        from model.nn.reference_sampler import sample
        from model.runtime.rollout import make_rng
        from model.runtime.samplers import SamplerSpec

        if setting.stream or setting.foot_lock:
            what = "--stream: only bundles are evaluated as streams" if setting.stream else \
                "--foot-lock on: only bundles are locked"
            raise ValueError(f"{what} ({self.label} is a training run; export it with modiff export and evaluate "
                             "the bundle)")
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        norm = self.bundle.manifest.normalization
        t_h = history.shape[1]
        out = sample(
            self.network, self.bundle.schedule, norm.normalize_pose(history), norm.normalize_control(controls[:, :t_h]),
            norm.normalize_control(controls[:, t_h:]), [make_rng(int(s)) for s in seeds],
            sampler=SamplerSpec(name, steps), frames_per_step=k, prediction=self.bundle.manifest.prediction,
            style=_style_rows(self.bundle.manifest, styles, len(seeds)),
        )
        return norm.denormalize_pose(out)

    def reconstruct(self, poses, controls, seeds, setting, styles=None):
        name, steps, k = setting.resolve(self.schedule_steps, self.default_frames_per_step)
        return _call_reconstruct(self.bundle, poses, controls, seeds, name, steps, k, styles)


class TorchBundle:
    """The runtime's view of a bundle (``manifest``, ``schedule``, ``encode``, ``denoise``) over a
    PyTorch network, so the runtime's rollout and reconstruction can drive a training run."""

    def __init__(self, network, cfg, checkpoint: dict) -> None:
        from model.runtime.bundle import FORMAT_VERSION, Manifest

        from model.runtime.bundle import ENCODER_INPUTS, STYLE_INPUT
        from model.runtime.style import default_style

        names = list(type(network).CONTEXT_NAMES)
        m = cfg.model
        styles = tuple(getattr(m, "styles", ()) or ())
        self.network = network.eval()
        style = ({"names": list(styles), "default": default_style(styles), "ramp_frames": int(m.style_ramp_frames)}
                 if styles else None)
        self.manifest = Manifest.from_dict({
            "format_version": FORMAT_VERSION,
            "model": {"name": f"run-{cfg.preset}", "version": "run", "preset": cfg.preset, "encoder": m.encoder},
            "skeleton": checkpoint["skeleton"], "fps": float(checkpoint["fps"]),
            "history_frames": m.history_frames, "horizon_frames": m.horizon_frames, "pose_dim": m.pose_dim,
            "control_dim": m.control_dim, "schedule": cfg.diffusion.schedule.to_dict(),
            "normalization": checkpoint["normalization"], "default_sampler": cfg.diffusion.default_sampler.to_dict(),
            "encoder": {"file": "checkpoint.pt", "outputs": names,
                        "inputs": list(ENCODER_INPUTS) + ([STYLE_INPUT] if styles else [])},
            "style": style,
            "decoder": {"file": "checkpoint.pt", "context_inputs": names, "output": cfg.diffusion.prediction},
            "training": {"steps": int(checkpoint.get("step", 0)), "seconds": float(checkpoint.get("seconds", 0.0)),
                         "diffusion_dropout": bool(cfg.dropout.enabled),
                         "data_file": (checkpoint.get("data") or {}).get("file", "")},
        })
        self.schedule = self.manifest.schedule
        self.normalization = self.manifest.normalization
        self.context_inputs = tuple(names)

    def encode(self, motion_n: np.ndarray, control_n: np.ndarray,
               style: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Encoder outputs (numpy, batch-first) for normalized motion (B, T_h, P) and control (B, T_h+T_p, 3)
        (and a styled network's style weights (B, T_h+T_p, K); None: its default style)."""
        import torch

        spec = self.manifest.style
        if spec is not None and style is None:
            style = np.broadcast_to(spec.one_hot(spec.default), np.shape(control_n)[:2] + (spec.width,))
        extra = () if spec is None else (torch.from_numpy(np.ascontiguousarray(style, np.float32)),)
        with torch.no_grad():
            ctx = self.network.encode(torch.from_numpy(np.ascontiguousarray(motion_n, np.float32)),
                                      torch.from_numpy(np.ascontiguousarray(control_n, np.float32)), *extra)
        return {k: v.numpy() for k, v in ctx.items()}

    def denoise(self, y_s: np.ndarray, step: np.ndarray, context: dict[str, np.ndarray]) -> np.ndarray:
        """Predicted noise (B, T_p, P) for rows at any mix of steps."""
        import torch

        with torch.no_grad():
            ctx = {k: torch.from_numpy(np.ascontiguousarray(context[k])) for k in self.context_inputs}
            eps = self.network.denoise(torch.from_numpy(np.ascontiguousarray(y_s, np.float32)),
                                       torch.from_numpy(np.ascontiguousarray(step, np.int64).reshape(-1)), ctx)
        return eps.numpy()


def _row_styles(styles, n: int) -> list[str | None] | None:
    """``styles`` as a list of n names (None: every row in the model's default style)."""
    if styles is None:
        return None
    styles = [None if s is None else str(s) for s in styles]
    if len(styles) != n:
        raise ValueError(f"styles: expected one per row ({n}), got {len(styles)}")
    return None if all(s is None for s in styles) else styles


def _style_rows(manifest, styles, n: int) -> np.ndarray | None:
    """The reference sampler's ``style`` of rows ``styles``: (B, 1, K) one-hots (the last row
    repeats over every frame), None for the default style (or a model without styles)."""
    styles = _row_styles(styles, n)
    if styles is None:
        return None
    spec = manifest.style
    if spec is None:
        from model.runtime.style import no_styles_error

        raise no_styles_error(next(s for s in styles if s is not None))
    return np.stack([spec.one_hot(spec.default if s is None else s) for s in styles])[:, None]


def _call_generate_many(bundle, history, controls, seeds, name, steps, k, foot_lock=None, styles=None):
    """``synthesis.generate_many`` over rows: (B, T_h, P), (B, T_h + F, 3) -> (B, F, P); ``styles``:
    one style name per row (None: the manifest's default)."""
    t_h = history.shape[1]
    out = generate_many(
        bundle, [h for h in history], [c[:t_h] for c in controls], [c[t_h:] for c in controls],
        seeds=[int(s) for s in seeds], sampler={"name": name, "steps": steps}, frames_per_step=k, foot_lock=foot_lock,
        styles=_row_styles(styles, len(seeds)),
    )
    return np.stack([np.asarray(o.frames, np.float32) for o in out])


def _call_stream_many(bundle, history, controls, seeds, name, steps, k, lookahead, foot_lock=None, styles=None):
    """``synthesis.stream_many`` over rows (one joystick stream per row, with ``lookahead``):
    (B, T_h, P), (B, T_h + F, 3) -> (B, F, P). ``styles``: as for ``_call_generate_many``."""
    styles = _row_styles(styles, len(seeds))
    t_h = history.shape[1]
    out = stream_many(
        bundle, [h for h in history], [c[:t_h] for c in controls], [c[t_h:] for c in controls],
        seeds=[int(s) for s in seeds], sampler={"name": name, "steps": steps}, frames_per_step=k, lookahead=lookahead,
        foot_lock=foot_lock, **({} if styles is None else {"styles": styles}),  # as a stream's start names it
    )
    return np.stack([np.asarray(o.frames, np.float32) for o in out])


def _call_reconstruct(bundle, poses, controls, seeds, name, steps, k, styles=None):
    """``reconstruct_styled`` (the paper's method) over rows: (B, F, P) -> (B, F, P)."""
    out = reconstruct_styled(
        bundle, [p for p in poses], [c for c in controls], method="paper", seeds=[int(s) for s in seeds],
        sampler={"name": name, "steps": steps}, frames_per_step=k, styles=styles,
    )
    return np.stack([np.asarray(o.poses, np.float32) for o in out])


def reconstruct_styled(bundle, poses: list[np.ndarray], controls: list[np.ndarray], method: str = "paper",
                       seeds: list[int] | None = None, sampler=None, frames_per_step: int | None = None,
                       styles: list[str | None] | None = None):
    """``model.runtime.reconstruction.reconstruct_many`` with a style per motion (``styles``, a
    name or None per motion; None: the manifest's default): every job of a styled motion's rounds
    runs in its style; the runtime's jobs refuse an unknown style, or any on a bundle without
    styles (StyleError)."""
    return reconstruct_many(bundle, poses, controls, method=method, seeds=seeds, sampler=sampler,
                            frames_per_step=frames_per_step, styles=_row_styles(styles, len(poses)))


def _training_summary(training: dict) -> dict:
    keep = ("steps", "seconds", "diffusion_dropout", "weights", "parameters", "validation_loss", "data_file")
    return {k: training[k] for k in keep if k in training}


def parse_source_arg(text: str) -> tuple[str | None, str]:
    """``"LABEL=DIR"`` -> (LABEL, DIR); ``"DIR"`` -> (None, DIR). A label has no path separator."""
    label, sep, rest = text.partition("=")
    if sep and label and "/" not in label and "\\" not in label:
        return label, rest
    return None, text
