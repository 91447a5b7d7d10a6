"""A model bundle: ``manifest.json`` plus the two ONNX graphs, loaded for serving (torch-free).

The manifest describes everything the runtime needs (docs/CONTRACTS.md, "Bundle"): skeleton,
window sizes, noise schedule, normalization statistics, the default sampler and the names of the
tensors that travel from the encoder to the decoder. ``load_bundle`` checks the files against the
manifest before anything runs, and every problem is a ``BundleError`` naming the file.

The exporter (model/nn/export.py) writes a bundle with ``write_manifest(dir, manifest_dict)``,
which fills in the sha256 of each ONNX file and validates the result by reading it back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.runtime.commands import DEFAULT_TABLE, SpeedTable
from model.runtime.footlock import FootLockConfig
from model.runtime import precision
from model.runtime.normalization import Normalization
from model.runtime.samplers import SamplerSpec
from model.runtime.schedule import PREDICTIONS, NoiseSchedule
from model.runtime.style import StyleSpec
from model.runtime.trajectory import CONTROL_DIM, DR_POSITIVE, TURNS, control_sign_words, dr_positive_from_words
from model.skeleton import Skeleton

log = logging.getLogger(__name__)

FORMAT_VERSION = 1  # newest manifest format this runtime reads
MANIFEST_NAME = "manifest.json"
ENCODER_INPUTS = ("motion", "control")
STYLE_INPUT = "style"  # the encoder's third input, (B, T_h + T_p, K) style weights, in styled bundles only
DECODER_INPUTS = ("y_s", "step")


class BundleError(Exception):
    """A bundle that cannot be used; the message names the file and the problem."""


def shipped_bundle(name: str = "default") -> Path:
    """A bundle shipped as package data: ``modiff/bundles/NAME`` (it may not exist)."""
    from importlib import resources

    return Path(str(resources.files("modiff").joinpath("bundles", name)))


def resolve_bundle(arg: str | os.PathLike | None) -> Path:
    """The bundle directory meant by a ``--bundle`` / ``MODIFF_BUNDLE`` value, for every command.

    None is the shipped default; a bare name that is not a directory here but names a shipped
    bundle (``default``, ``default-int8``) is that shipped bundle; anything else is a path.
    """
    if arg is None:
        return shipped_bundle()
    path = Path(arg)
    name = str(arg)
    if name == path.name and name not in (".", "..") and not path.is_dir() and shipped_bundle(name).is_dir():
        return shipped_bundle(name)
    return path


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class GraphSpec:
    """One ONNX file of the bundle as the manifest names it."""

    file: str
    sha256: str
    inputs: tuple[str, ...]  # encoder: ("motion", "control"[, "style"]); decoder: ("y_s", "step", *context)
    outputs: tuple[str, ...]  # encoder: the context tensors; decoder: ("eps",)


@dataclass(frozen=True)
class Manifest:
    """The parsed ``manifest.json`` (docs/CONTRACTS.md, "Bundle")."""

    format_version: int
    model: dict
    skeleton: Skeleton
    fps: float
    history_frames: int  # T_h
    horizon_frames: int  # T_p
    pose_dim: int  # P = 3 J
    control_dim: int  # CONTROL_DIM: dx, dz, dr
    schedule: NoiseSchedule
    normalization: Normalization
    default_sampler: SamplerSpec
    frames_per_step: int  # frames committed per autoregressive step by default (1..T_p)
    encoder: GraphSpec
    decoder: GraphSpec
    training: dict = field(default_factory=dict)
    dr_positive: str = DR_POSITIVE  # which way dr > 0 turns the character: "left" (towards +x) or "right"
    control_sign_text: str | None = None  # the manifest's own ``control_sign`` words, kept verbatim (None: none)
    foot_lock: FootLockConfig | None = None  # the served clean-up of planted feet (None: off)
    style: StyleSpec | None = None  # style names, default and ramp (None: the encoder takes no style)
    license: str | None = None  # the model's licence: an SPDX identifier or expression ("MIT", "MIT AND Zlib")
    commands: SpeedTable | None = None  # the manifest's ``commands`` section as given (None: none)
    extra: dict = field(default_factory=dict)  # unknown top-level keys, kept on a round trip

    @property
    def command_speeds(self) -> SpeedTable:
        """The command speeds of this model: its ``commands`` section, else the calibrated defaults."""
        return self.commands if self.commands is not None else DEFAULT_TABLE

    @property
    def context_inputs(self) -> tuple[str, ...]:
        """Names of the encoder outputs the decoder consumes, in the decoder's input order."""
        return self.decoder.inputs[len(DECODER_INPUTS):]

    @property
    def decoder_output(self) -> str:
        return self.decoder.outputs[0]

    @property
    def prediction(self) -> str:
        """What the decoder predicts, named by its output: "eps" (the noise) or "x0" (the clean sample)."""
        return self.decoder_output

    @property
    def control_sign(self) -> str:
        """The turn convention in words, as GET /model states it: the manifest's own, or ``dr_positive``'s."""
        return self.control_sign_text if self.control_sign_text is not None else control_sign_words(self.dr_positive)

    @classmethod
    def from_dict(cls, d: dict) -> "Manifest":
        """Parse and validate a manifest dict; raises ValueError naming the field on a problem."""
        version = _format_version(d)
        missing = sorted(k for k in _KNOWN - _OPTIONAL if k not in d)
        if missing:
            raise ValueError(f"manifest: missing field(s) {missing}")
        skeleton = _parse("skeleton", Skeleton.from_dict, d["skeleton"], KeyError)
        ints = _window_sizes(d, skeleton)
        schedule = _parse("schedule", NoiseSchedule.from_dict, d["schedule"])
        norm = _normalization(d["normalization"], ints["pose_dim"], ints["control_dim"])
        sampler, frames_per_step = _default_sampler(d["default_sampler"], schedule, ints["horizon_frames"])
        encoder, decoder = _graphs(d["encoder"], d["decoder"])
        style = _parse("style", StyleSpec.from_dict, d["style"]) if d.get("style") is not None else None
        _check_graph_inputs(encoder, decoder, style)
        foot_lock = (_parse("foot_lock", FootLockConfig.from_dict, d["foot_lock"])
                     if d.get("foot_lock") is not None else None)
        dr_positive, control_sign_text = _turn_convention(d)
        license = check_license(d["license"]) if d.get("license") is not None else None
        commands = _commands(d["commands"], style) if d.get("commands") is not None else None
        return cls(
            format_version=version, model=dict(d["model"]), skeleton=skeleton, fps=float(d["fps"]),
            history_frames=ints["history_frames"], horizon_frames=ints["horizon_frames"],
            pose_dim=ints["pose_dim"], control_dim=ints["control_dim"], schedule=schedule,
            normalization=norm, default_sampler=sampler, frames_per_step=frames_per_step, encoder=encoder,
            decoder=decoder, training=dict(d.get("training", {})), dr_positive=dr_positive,
            control_sign_text=control_sign_text, foot_lock=foot_lock, style=style, license=license, commands=commands,
            extra={k: v for k, v in d.items() if k not in _KNOWN},
        )

    def to_dict(self) -> dict:
        """The JSON-ready dict (inverse of from_dict)."""
        d = {
            "format_version": self.format_version,
            "model": dict(self.model),
            "skeleton": self.skeleton.to_dict(),
            "fps": self.fps,
            "history_frames": self.history_frames,
            "horizon_frames": self.horizon_frames,
            "pose_dim": self.pose_dim,
            "control_dim": self.control_dim,
            "schedule": self.schedule.to_dict(),
            "normalization": self.normalization.to_dict(),
            "default_sampler": {**self.default_sampler.to_dict(), "frames_per_step": self.frames_per_step},
            "encoder": {"file": self.encoder.file, "sha256": self.encoder.sha256,
                        "inputs": list(self.encoder.inputs), "outputs": list(self.encoder.outputs)},
            "decoder": {"file": self.decoder.file, "sha256": self.decoder.sha256,
                        "context_inputs": list(self.context_inputs), "output": self.decoder_output},
            "training": dict(self.training),
        }
        if self.control_sign_text is not None:  # the convention as the manifest stated it
            d["control_sign"] = self.control_sign_text
        else:
            d["dr_positive"] = self.dr_positive
        if self.foot_lock is not None:
            d["foot_lock"] = self.foot_lock.to_dict()
        if self.style is not None:
            d["style"] = self.style.to_dict()
        if self.license is not None:
            d["license"] = self.license
        if self.commands is not None:
            d["commands"] = self.commands.to_dict()
        d.update(self.extra)
        return d


# ------------------------------------------------------------------------ reading a manifest

_KNOWN = {
    "format_version", "model", "skeleton", "fps", "history_frames", "horizon_frames", "pose_dim",
    "control_dim", "schedule", "normalization", "default_sampler", "encoder", "decoder", "training",
    "dr_positive", "control_sign", "foot_lock", "style", "license", "commands",
}
_OPTIONAL = {"training", "dr_positive", "control_sign", "foot_lock", "style", "license", "commands"}


def _parse(name: str, parse, value, *errors: type[Exception]):
    """``parse(value)``, its TypeError / ValueError (and ``errors``) as a ValueError naming ``name``."""
    try:
        return parse(value)
    except (TypeError, ValueError, *errors) as e:
        raise ValueError(f"{name}: {e}") from None


def _format_version(d) -> int:
    if not isinstance(d, dict):
        raise ValueError("manifest: expected a JSON object")
    version = d.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"format_version: expected a positive integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"format_version {version} is newer than this runtime supports ({FORMAT_VERSION}); upgrade modiff"
        )
    return version


def _window_sizes(d: dict, skeleton: Skeleton) -> dict[str, int]:
    """T_h, T_p, P and the control width, checked against the skeleton and CONTROL_DIM."""
    ints = {}
    for k in ("history_frames", "horizon_frames", "pose_dim", "control_dim"):
        v = d[k]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{k}: expected a positive integer, got {v!r}")
        ints[k] = v
    if ints["pose_dim"] != skeleton.pose_dim:
        raise ValueError(f"pose_dim: {ints['pose_dim']} but skeleton {skeleton.name} has {skeleton.pose_dim}")
    if ints["control_dim"] != CONTROL_DIM:
        raise ValueError(f"control_dim: expected {CONTROL_DIM} ([dx, dz, dr]), got {ints['control_dim']}")
    return ints


def _normalization(d, pose_dim: int, control_dim: int) -> Normalization:
    norm = _parse("normalization", Normalization.from_dict, d, KeyError)
    if norm.pose_mean.shape != (pose_dim,) or norm.control_mean.shape != (control_dim,):
        raise ValueError(
            f"normalization: expected {pose_dim} pose and {control_dim} control statistics, "
            f"got {norm.pose_mean.shape[0]} and {norm.control_mean.shape[0]}"
        )
    return norm


def _default_sampler(ds, schedule: NoiseSchedule, horizon_frames: int) -> tuple[SamplerSpec, int]:
    """The manifest's default sampler and its frames committed per step (1..T_p)."""
    try:
        sampler = SamplerSpec(name=str(ds["name"]), steps=int(ds["steps"]))
        sampler.validate(schedule)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"default_sampler: {e}") from None
    frames_per_step = int(ds.get("frames_per_step", 1))
    if not 1 <= frames_per_step <= horizon_frames:
        raise ValueError(f"default_sampler.frames_per_step: expected 1..{horizon_frames}, got {frames_per_step}")
    return sampler, frames_per_step


def _graphs(enc, dec) -> tuple[GraphSpec, GraphSpec]:
    """The encoder's and decoder's GraphSpec (a decoder predicts one of PREDICTIONS)."""
    try:
        encoder = GraphSpec(
            file=str(enc["file"]), sha256=str(enc.get("sha256", "")),
            inputs=tuple(enc.get("inputs", ENCODER_INPUTS)), outputs=tuple(enc["outputs"]),
        )
        decoder = GraphSpec(
            file=str(dec["file"]), sha256=str(dec.get("sha256", "")),
            inputs=DECODER_INPUTS + tuple(dec["context_inputs"]), outputs=(str(dec.get("output", "eps")),),
        )
    except (KeyError, TypeError) as e:
        raise ValueError(f"encoder/decoder: missing or malformed field {e}") from None
    if decoder.outputs[0] not in PREDICTIONS:
        raise ValueError(f"decoder.output: expected one of {list(PREDICTIONS)}, got {decoder.outputs[0]!r}")
    return encoder, decoder


def _check_graph_inputs(encoder: GraphSpec, decoder: GraphSpec, style: StyleSpec | None) -> None:
    """The encoder takes a style input exactly when the manifest has styles; the decoder reads encoder outputs."""
    inputs = ENCODER_INPUTS + ((STYLE_INPUT,) if style is not None else ())
    if tuple(encoder.inputs) != inputs:
        raise ValueError(f"encoder.inputs: expected {list(inputs)}, got {list(encoder.inputs)}"
                         + (" (a style input needs the manifest's style section)" if style is None else ""))
    if not encoder.outputs:
        raise ValueError("encoder.outputs: expected at least one tensor name")
    ctx = decoder.inputs[len(DECODER_INPUTS):]
    unknown = [n for n in ctx if n not in encoder.outputs]
    if unknown:
        raise ValueError(f"decoder.context_inputs: {unknown} are not encoder outputs {list(encoder.outputs)}")


_SPDX_ID = r"[A-Za-z0-9.+-]+"
SPDX_PATTERN = re.compile(rf"{_SPDX_ID}(?: (?:AND|OR) {_SPDX_ID})*")  # "MIT", "CC-BY-NC-4.0", "MIT AND Zlib"


def check_license(value) -> str:
    """An SPDX licence identifier (letters, digits, ``.``, ``+``, ``-``), or several joined by
    `` AND `` / `` OR ``; ValueError naming ``license`` otherwise."""
    if not isinstance(value, str) or not SPDX_PATTERN.fullmatch(value):
        raise ValueError(f"license: expected an SPDX identifier such as 'MIT' or 'CC-BY-NC-4.0' (several joined by "
                         f"' AND ' / ' OR '), got {value!r:.60}")
    return value


def _commands(d, style: StyleSpec | None) -> SpeedTable:
    """The ``commands`` section: a SpeedTable whose style rows are styles of the model."""
    table = _parse("commands", SpeedTable.from_dict, d)
    names = style.names if style is not None else ()
    unknown = [n for n in table.styles if n not in names]
    if unknown:
        have = f"the model's styles are {list(names)}" if names else "the model has no styles"
        raise ValueError(f"commands.styles: {unknown} are not styles of this model ({have})")
    return table


def _turn_convention(d: dict) -> tuple[str, str | None]:
    """(dr_positive, the manifest's ``control_sign`` words or None): which way dr > 0 turns, stated
    as ``dr_positive`` or in words as ``control_sign`` (both must then agree; neither: the default)."""
    dr = d.get("dr_positive")
    if dr is not None and dr not in TURNS:
        raise ValueError(f"dr_positive: expected one of {list(TURNS)}, got {dr!r}")
    if d.get("control_sign") is None:
        return dr or DR_POSITIVE, None
    words = str(d["control_sign"])
    said = dr_positive_from_words(words)
    if dr is not None and dr != said:
        raise ValueError(f"control_sign: {words!r} says dr > 0 turns {said}, dr_positive says {dr}")
    return said, words


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Read ``DIR/manifest.json`` (or the file itself); BundleError on any problem."""
    p = Path(path)
    mpath = p / MANIFEST_NAME if p.is_dir() else p
    if not mpath.is_file():
        raise BundleError(f"{mpath.name}: not found in bundle {p.name or p}")
    try:
        d = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{mpath.name}: not readable JSON ({e})") from None
    try:
        return Manifest.from_dict(d)
    except ValueError as e:
        raise BundleError(f"{mpath.name}: {e}") from None


def write_manifest(directory: str | os.PathLike, manifest_dict: dict) -> Manifest:
    """Write ``DIR/manifest.json`` for the ONNX files already in DIR; returns the parsed manifest.

    The sha256 of ``encoder.file`` and ``decoder.file`` is computed here (any value given is
    replaced), ``format_version`` defaults to FORMAT_VERSION, the dict is validated with
    ``Manifest.from_dict`` and written with sorted keys. Raises BundleError when a file is missing
    or the manifest is invalid.
    """
    directory = Path(directory)
    d = json.loads(json.dumps(manifest_dict))  # deep copy, and proof that it is JSON-serializable
    d.setdefault("format_version", FORMAT_VERSION)
    for part in ("encoder", "decoder"):
        spec = d.get(part)
        if not isinstance(spec, dict) or "file" not in spec:
            raise BundleError(f"{MANIFEST_NAME}: {part}.file is missing")
        f = directory / spec["file"]
        if not f.is_file():
            raise BundleError(f"{spec['file']}: not found in {directory.name}")
        spec["sha256"] = file_sha256(f)
    try:
        manifest = Manifest.from_dict(d)
    except ValueError as e:
        raise BundleError(f"{MANIFEST_NAME}: {e}") from None
    tmp = directory / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest.to_dict(), indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, directory / MANIFEST_NAME)
    return manifest


# onnxruntime graph rewrites left out of every bundle session. Its SkipLayerNormalization kernel
# is slower than the Add + LayerNormalization it replaces: one thread, batch 32, the paper decoder
# takes 25.6 ms instead of 28.6 and its int8 graph 8.7 instead of 12.0 (measured side by side by
# `python -m bench.run --sections calls`, variant "onnxruntime fp32, SkipLayerNorm fused").
DISABLED_OPTIMIZERS = ("SkipLayerNormFusion",)


def session_options(intra_threads: int, inter_threads: int = 1, disabled_optimizers=DISABLED_OPTIMIZERS):
    """onnxruntime options of every bundle session: sequential, full optimisation (less
    ``disabled_optimizers``), no spinning."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(intra_threads)
    so.inter_op_num_threads = int(inter_threads)
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if disabled_optimizers:
        so.add_session_config_entry("optimization.disable_specified_optimizers", ",".join(disabled_optimizers))
    # Idle worker threads otherwise spin and steal the other core (docs PERF-NOTES).
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def _check_io(file: str, kind: str, args: dict, expected: dict[str, tuple[Any, tuple]]) -> None:
    """Compare an ONNX graph's inputs or outputs to the expected (dtype, dims); None = any dim."""
    for name, (dtype, dims) in expected.items():
        if name not in args:
            raise BundleError(f"{file}: {kind} {name!r} missing (graph has {sorted(args)})")
        a = args[name]
        if dtype is not None and a.type != dtype:
            raise BundleError(f"{file}: {kind} {name!r} has type {a.type}, expected {dtype}")
        shape = a.shape
        if dims is None:
            if shape and isinstance(shape[0], int):
                raise BundleError(f"{file}: {kind} {name!r} has a static batch axis {shape[0]}, expected dynamic")
            continue
        if len(shape) != len(dims):
            raise BundleError(f"{file}: {kind} {name!r} has shape {shape}, expected rank {len(dims)} {list(dims)}")
        if isinstance(shape[0], int):
            raise BundleError(f"{file}: {kind} {name!r} has a static batch axis {shape[0]}, expected dynamic")
        for i, (got, want) in enumerate(zip(shape, dims)):
            if i and want is not None and isinstance(got, int) and got != want:
                raise BundleError(f"{file}: {kind} {name!r} axis {i} is {got}, expected {want} (shape {shape})")


MIN_SPLIT_ROWS = 4  # rows per part below which a call is not split (thread hand-off would cost more)


class PrecisionError(BundleError):
    """A reduced-precision bundle off its fp32 source on this CPU by more than its stated tolerance."""


class Bundle:
    """A loaded bundle: the manifest and one onnxruntime session per graph (created once).

    Sessions are safe to call from several threads; ``encode`` and ``denoise`` take and return
    normalized, batch-first arrays.

    ``row_split = K > 1``: a call with at least ``2 * MIN_SPLIT_ROWS`` rows is cut into up to K
    parts run at once on K threads (the caller's and K - 1 of the bundle's), and the outputs are
    joined in order. Rows are independent, so the result is the unsplit call's. On this model's
    small matrices (10-30 tokens per row) K calls on one onnxruntime thread each use K cores
    better than one call on K intra-op threads, whose parallel regions are too short
    (``docs/BENCHMARKS.md``).
    """

    precision_check: precision.PrecisionCheck | None = None  # set by load_bundle for a reduced-precision bundle

    def __init__(self, path: Path, manifest: Manifest, encoder_session, decoder_session, row_split: int = 1) -> None:
        if int(row_split) < 1:
            raise ValueError(f"row_split: expected an integer >= 1, got {row_split}")
        self.row_split = int(row_split)
        self._pool = None  # ThreadPoolExecutor of row_split - 1 threads, made at the first split call
        self.path = path
        self.manifest = manifest
        self.schedule = manifest.schedule
        self.normalization = manifest.normalization
        self._enc = encoder_session
        self._dec = decoder_session
        self._enc_outputs = list(manifest.encoder.outputs)
        self._ctx = list(manifest.context_inputs)
        self._eps = manifest.decoder_output

    @property
    def history_frames(self) -> int:
        return self.manifest.history_frames

    @property
    def horizon_frames(self) -> int:
        return self.manifest.horizon_frames

    @property
    def pose_dim(self) -> int:
        return self.manifest.pose_dim

    @property
    def context_inputs(self) -> tuple[str, ...]:
        return self.manifest.context_inputs

    @property
    def precision(self) -> str:
        """The precision of the graphs serving: "fp32", or "int8" for a quantized bundle."""
        return str(self.manifest.model.get("precision", "fp32"))

    def extra_encoder_inputs(self) -> dict[str, tuple]:
        """Encoder inputs beyond motion and control: name -> dims after the batch axis."""
        return {a.name: tuple(a.shape[1:]) for a in self._enc.get_inputs() if a.name not in ENCODER_INPUTS}

    def run_graph(self, part: str, feed: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every output of one graph ("encoder" or "decoder") for a feed of all its inputs."""
        session = {"encoder": self._enc, "decoder": self._dec}[part]
        names = [o.name for o in session.get_outputs()]
        return dict(zip(names, self._run(session, names, feed)))

    def encode(self, motion_n: np.ndarray, control_n: np.ndarray, style: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Run the encoder once.

        Args:
            motion_n: normalized history poses, (B, T_h, P).
            control_n: normalized controls, (B, T_h + T_p, 3).
            style: a styled bundle's style weights of the same frames, (B, T_h + T_p, K) (None: the
                manifest's default style on every frame); must be None for a bundle without styles.
        Returns:
            {name: array} for every encoder output the decoder consumes, each batch-first (B, ...).
        """
        m = self.manifest
        motion_n = np.ascontiguousarray(motion_n, dtype=np.float32)
        control_n = np.ascontiguousarray(control_n, dtype=np.float32)
        # callers pass validated input (docs/ARCHITECTURE.md); these catch a wiring mistake only
        assert motion_n.shape[1:] == (m.history_frames, m.pose_dim), f"motion {motion_n.shape}"
        assert control_n.shape == (len(motion_n), m.history_frames + m.horizon_frames, m.control_dim), \
            f"control {control_n.shape}"
        feed = {"motion": motion_n, "control": control_n}
        if m.style is not None:
            if style is None:
                style = np.broadcast_to(m.style.one_hot(m.style.default), control_n.shape[:2] + (m.style.width,))
            style = np.ascontiguousarray(style, dtype=np.float32)
            assert style.shape == control_n.shape[:2] + (m.style.width,), f"style {style.shape}"
            feed[STYLE_INPUT] = style
        else:
            assert style is None, "style: this bundle has no style input"
        outs = self._run(self._enc, self._ctx, feed)
        return dict(zip(self._ctx, outs))

    def denoise(self, y_s: np.ndarray, step: np.ndarray, context: dict[str, np.ndarray]) -> np.ndarray:
        """Run the decoder once: predicted noise for rows at any mix of diffusion steps.

        Args:
            y_s: noisy future poses, (B, T_p, P).
            step: diffusion step per row, int in [1, S], (B,).
            context: encoder outputs by name, each (B, ...), rows aligned with y_s.
        Returns:
            eps, float32 (B, T_p, P).
        """
        m = self.manifest
        y_s = np.ascontiguousarray(y_s, dtype=np.float32)
        step = np.ascontiguousarray(step, dtype=np.int64).reshape(-1)
        assert y_s.shape[1:] == (m.horizon_frames, m.pose_dim) and step.shape == y_s.shape[:1], \
            f"y_s {y_s.shape}, step {step.shape}"
        feed = {"y_s": y_s, "step": step}
        for name in self._ctx:
            feed[name] = np.ascontiguousarray(context[name])
        return self._run(self._dec, [self._eps], feed)[0]

    def _run(self, session, outputs: list[str], feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """``session.run``, with the rows split across ``row_split`` threads when there are enough."""
        rows = next(iter(feed.values())).shape[0]
        parts = min(self.row_split, rows // MIN_SPLIT_ROWS)
        if parts < 2:
            return session.run(outputs, feed)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.row_split - 1, thread_name_prefix="modiff-rows")
        bounds = [rows * i // parts for i in range(parts + 1)]
        feeds = [{n: v[a:b] for n, v in feed.items()} for a, b in zip(bounds, bounds[1:])]
        futures = [self._pool.submit(session.run, outputs, f) for f in feeds[1:]]
        results = [session.run(outputs, feeds[0])] + [f.result() for f in futures]
        return [np.concatenate([r[i] for r in results], axis=0) for i in range(len(outputs))]


def load_bundle(path: str | os.PathLike, intra_threads: int = 1, inter_threads: int = 1, row_split: int = 1,
                precision_fallback: bool = False) -> Bundle:
    """Load and check a bundle directory.

    Checks, each failure a BundleError naming the file: manifest present, valid and not newer than
    FORMAT_VERSION; each ONNX file present with the manifest's sha256; each graph loadable by
    onnxruntime, with the manifest's input and output names, float32/int64 types, a dynamic batch
    axis and the static dims T_h, T_p, P, 3 where the graph fixes them. A reduced-precision
    bundle then runs its precision check on this CPU (``model.runtime.precision``).

    Args:
        path: the bundle directory.
        intra_threads, inter_threads: onnxruntime thread counts per session (spinning is off).
        row_split: threads across which the rows of one call are split (``Bundle``).
        precision_fallback: a reduced-precision bundle that fails its check loads its fp32 source
            (a sibling or shipped bundle with the graph hashes its manifest records) instead of
            raising PrecisionError.
    """
    import onnxruntime as ort

    root = Path(path)
    if not root.is_dir():
        raise BundleError(f"{root.name or root}: bundle directory not found")
    manifest = read_manifest(root)
    T_h, T_p, P, C = manifest.history_frames, manifest.horizon_frames, manifest.pose_dim, manifest.control_dim
    so = session_options(intra_threads, inter_threads)
    sessions = []
    for spec in (manifest.encoder, manifest.decoder):
        f = root / spec.file
        if not f.is_file():
            raise BundleError(f"{spec.file}: not found in bundle {root.name}")
        digest = file_sha256(f)
        if digest != spec.sha256:
            raise BundleError(f"{spec.file}: sha256 {digest[:12]}... does not match the manifest's {spec.sha256[:12] or '(none)'}...")
        try:
            sess = ort.InferenceSession(str(f), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises several exception types for a bad graph
            raise BundleError(f"{spec.file}: onnxruntime cannot load the graph ({str(e).splitlines()[0][:200]})") from None
        sessions.append(sess)
    enc, dec = sessions
    f32, i64 = "tensor(float)", "tensor(int64)"
    enc_in = {a.name: a for a in enc.get_inputs()}
    enc_out = {a.name: a for a in enc.get_outputs()}
    dec_in = {a.name: a for a in dec.get_inputs()}
    dec_out = {a.name: a for a in dec.get_outputs()}
    ef, df = manifest.encoder.file, manifest.decoder.file
    _check_io(ef, "input", enc_in, {"motion": (f32, (None, T_h, P)), "control": (f32, (None, T_h + T_p, C))})
    if manifest.style is not None:
        _check_io(ef, "input", enc_in, {STYLE_INPUT: (f32, (None, T_h + T_p, manifest.style.width))})
    extra = sorted(set(enc_in) - set(manifest.encoder.inputs))
    if extra:
        raise BundleError(f"{ef}: unexpected input(s) {extra}")
    _check_io(ef, "output", enc_out, {n: (None, None) for n in manifest.encoder.outputs})
    ctx_types = {n: enc_out[n].type for n in manifest.context_inputs}
    _check_io(df, "input", dec_in, {
        "y_s": (f32, (None, T_p, P)), "step": (i64, (None,)),
        **{n: (ctx_types[n], None) for n in manifest.context_inputs},
    })
    extra = sorted(set(dec_in) - set(manifest.decoder.inputs))
    if extra:
        raise BundleError(f"{df}: input(s) {extra} not listed in the manifest's decoder.context_inputs")
    _check_io(df, "output", dec_out, {manifest.decoder_output: (f32, (None, T_p, P))})
    log.info("loaded bundle %s (%s %s)", root.name, manifest.model.get("name"), manifest.model.get("version"))
    bundle = Bundle(root, manifest, enc, dec, row_split)
    return _checked(bundle, precision_fallback, lambda p: load_bundle(p, intra_threads, inter_threads, row_split))


def _checked(bundle: Bundle, fallback: bool, load) -> Bundle:
    """``bundle`` once its precision check (if its manifest has one) passes on this CPU; else its
    fp32 source loaded with ``load(path)`` when ``fallback``, else PrecisionError."""
    spec = bundle.manifest.model.get("precision_check")
    if not spec:
        return bundle
    name = bundle.path.name
    ref = bundle.path / str(spec.get("file", precision.REFERENCE_FILE))
    if not ref.is_file():
        raise BundleError(f"{ref.name}: not found in bundle {name} (its manifest's model.precision_check names it)")
    if file_sha256(ref) != spec.get("sha256"):
        raise BundleError(f"{ref.name}: sha256 does not match the manifest's model.precision_check")
    result = precision.check(bundle, ref, float(spec.get("tolerance", precision.DEFAULT_TOLERANCE)))
    bundle.precision_check = result
    if result.passed:
        log.info("bundle %s: %s precision check passed: %s", name, bundle.precision, result.describe())
        return bundle
    message = (f"bundle {name} ({bundle.precision}) is off its fp32 source on this CPU: {result.describe()}; "
               "onnxruntime's int8 kernels differ between CPUs")
    source = _fp32_source(bundle) if fallback else None
    if source is None:
        hint = ("and no fp32 source with the graph hashes of its manifest's model.quantized_from was found" if fallback
                else "serve its fp32 source instead, or allow the fallback (MODIFF_PRECISION_FALLBACK=1)")
        raise PrecisionError(f"{message}; {hint}")
    log.warning("%s; serving its fp32 source %s instead", message, source.name)
    fp32 = load(source)
    fp32.precision_check = dataclasses.replace(result, fallback_from=name)
    return fp32


def _fp32_source(bundle: Bundle) -> Path | None:
    """The bundle a quantized one was made from: a sibling directory or a shipped bundle whose
    graph hashes are those its manifest's ``model.quantized_from`` records."""
    made_from = bundle.manifest.model.get("quantized_from", {})
    here = bundle.path.resolve()
    for parent in dict.fromkeys((here.parent, shipped_bundle().parent.resolve())):
        for cand in sorted(parent.iterdir()) if parent.is_dir() else ():
            if cand.resolve() == here or not (cand / MANIFEST_NAME).is_file():
                continue
            try:
                d = json.loads((cand / MANIFEST_NAME).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if precision.is_source(d, made_from):
                return cand
    return None
