"""``modiff export RUN_DIR --out BUNDLE_DIR``: a training run to an ONNX bundle (docs/CONTRACTS.md).

Two graphs, batch-first with a dynamic batch axis:
- ``encoder.onnx``: motion (B, T_h, P), control (B, T_h+T_p, 3) -> cross_k, cross_v
  (B, L, H, M, Dh): the decoder's per-layer cross-attention keys and values, computed once per
  autoregressive step;
- ``decoder.onnx``: y_s (B, T_p, P), step (B,) int64, cross_k, cross_v -> eps (B, T_p, P).
A styled model (``ModelConfig.styles``, K names) has a third encoder input ``style``
(B, T_h+T_p, K), the frames' style weights, and the manifest a ``style`` section (names in
one-hot order, the default style, the ramp of a change in frames); an unstyled model's graphs and
manifest are exactly those without styles.
Both are exported with ``torch.onnx.export(..., dynamo=True)`` and checked against PyTorch with
onnxruntime (batch 1 and 5, mixed steps) before ``manifest.json`` is written
(``model.runtime.bundle.write_manifest`` fills in the sha256 of each file).
"""

from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.nn.config import Config
from model.nn.network import MoDiff
from model.nn.run_dir import CHECKPOINT
from model.runtime.footlock import FootLockConfig
from model.skeleton import Skeleton

log = logging.getLogger(__name__)

ENCODER_FILE = "encoder.onnx"
DECODER_FILE = "decoder.onnx"
CONTEXT = list(MoDiff.CONTEXT_NAMES)  # ["cross_k", "cross_v"]
PARITY_ATOL = 1e-4


class EncoderGraph(nn.Module):
    """What encoder.onnx computes: the encoder and the decoder's cross-attention K/V projection."""

    def __init__(self, model: MoDiff):
        super().__init__()
        self.model = model

    def forward(self, motion: torch.Tensor, control: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ctx = self.model.encode(motion, control)
        return ctx["cross_k"], ctx["cross_v"]  # (B, L, H, M, Dh) each


class StyledEncoderGraph(EncoderGraph):
    """encoder.onnx of a styled model: the same, with the frames' style weights (B, T_h+T_p, K)."""

    def forward(self, motion: torch.Tensor, control: torch.Tensor, style: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ctx = self.model.encode(motion, control, style)
        return ctx["cross_k"], ctx["cross_v"]  # (B, L, H, M, Dh) each


class DecoderGraph(nn.Module):
    """What decoder.onnx computes: one prediction (the noise, or the clean sample for an x0 model) from
    y_s, per-row steps and the context; its output is named after the prediction ("eps" / "x0")."""

    def __init__(self, model: MoDiff):
        super().__init__()
        self.model = model

    def forward(self, y_s: torch.Tensor, step: torch.Tensor, cross_k: torch.Tensor, cross_v: torch.Tensor) -> torch.Tensor:
        return self.model.denoiser(y_s, step, cross_k, cross_v)  # (B, T_p, P)


def example_inputs(cfg: Config, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random normalized network inputs (motion, control, y_s, mixed steps; for a styled model
    ``style``: random blends of the styles per frame) for export and parity checks."""
    m = cfg.model
    g = torch.Generator().manual_seed(seed)
    S = cfg.diffusion.schedule.steps
    x = {
        "motion": torch.randn(batch, m.history_frames, m.pose_dim, generator=g),
        "control": torch.randn(batch, m.history_frames + m.horizon_frames, m.control_dim, generator=g),
        "y_s": torch.randn(batch, m.horizon_frames, m.pose_dim, generator=g),
        "step": torch.randint(1, S + 1, (batch,), generator=g, dtype=torch.int64),
    }
    if m.style_dim:  # drawn last: an unstyled model's inputs are those it always had
        x["style"] = torch.softmax(2.0 * torch.randn(batch, m.history_frames + m.horizon_frames, m.style_dim,
                                                     generator=g), dim=-1)
    return x


def encoder_inputs(cfg: Config) -> list[str]:
    """encoder.onnx's input names: motion, control, and style for a styled model."""
    from model.runtime.bundle import ENCODER_INPUTS, STYLE_INPUT

    return list(ENCODER_INPUTS) + ([STYLE_INPUT] if cfg.model.style_dim else [])


EXPORTERS = ("dynamo", "torchscript")


def _onnx_export(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str],
                 exporter: str = "dynamo") -> None:
    """Export with a dynamic batch axis on every input and output.

    ``dynamo`` (torch.export + onnxscript) is the default; ``torchscript`` (the legacy tracer) is
    ~20x faster and works here because attention is written out by hand (no fused
    TransformerEncoderLayer fast path), so tests use it for throwaway bundles.
    """
    if exporter not in EXPORTERS:
        raise ValueError(f"exporter: expected one of {list(EXPORTERS)}, got {exporter!r}")
    # the exporter's passes log every rewrite at INFO; keep train/export logs readable
    for name in ("onnxscript", "onnx_ir", "torch.onnx", "torch.export"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # it also warns, per graph, that torchvision's four detection ops cannot be registered:
    # this model uses none of them and torchvision is not a dependency
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if exporter == "dynamo":
            batch = torch.export.Dim("batch", min=1, max=65536)
            torch.onnx.export(
                module, args, str(path), dynamo=True, input_names=input_names, output_names=output_names,
                dynamic_shapes={name: {0: batch} for name in input_names}, external_data=False, verbose=False,
            )
        else:
            with torch.no_grad():
                torch.onnx.export(
                    module, args, str(path), dynamo=False, input_names=input_names, output_names=output_names,
                    dynamic_axes={name: {0: "batch"} for name in input_names + output_names}, opset_version=17,
                )
    _strip_debug_info(path)


def _strip_debug_info(path: Path) -> None:
    """Drop the exporter's per-node stack traces and doc strings: they hold the build machine's
    file paths, and a shipped bundle must not carry them (the graph itself is unchanged)."""
    import onnx

    proto = onnx.load(str(path))

    def clean(graph) -> None:
        graph.doc_string = ""
        for node in graph.node:
            node.doc_string = ""
            del node.metadata_props[:]
            for attr in node.attribute:
                if attr.g is not None and attr.HasField("g"):
                    clean(attr.g)
                for g in attr.graphs:
                    clean(g)

    clean(proto.graph)
    proto.doc_string = ""
    onnx.save(proto, str(path))


def _session(path: Path):
    """The graph as a bundle session runs it (``model.runtime.bundle.session_options``), one thread."""
    import onnxruntime as ort

    from model.runtime.bundle import session_options

    return ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])


def check_parity(model: MoDiff, cfg: Config, out: Path, batches: tuple[int, ...] = (1, 5), inputs: list[dict] | None = None,
                 atol: float = PARITY_ATOL) -> float:
    """Largest |onnxruntime - torch| over encoder and decoder outputs; raises if above ``atol``.

    Args:
        inputs: optional list of input dicts (motion, control, y_s, step as tensors, and style for a
            styled model); random ones at each batch size of ``batches`` when absent.
    """
    enc, dec = _session(out / ENCODER_FILE), _session(out / DECODER_FILE)
    worst = 0.0
    cases = inputs if inputs is not None else [example_inputs(cfg, b, seed=100 + b) for b in batches]
    names = encoder_inputs(cfg)
    for x in cases:
        with torch.no_grad():
            ctx = model.encode(*(x[n] for n in names))
            eps = model.denoise(x["y_s"], x["step"], ctx)
        got_ctx = dict(zip(CONTEXT, enc.run(CONTEXT, {n: x[n].numpy() for n in names})))
        got_eps = dec.run(None, {"y_s": x["y_s"].numpy(), "step": x["step"].numpy(), **got_ctx})[0]
        for name in CONTEXT:
            worst = max(worst, float(np.abs(got_ctx[name] - ctx[name].numpy()).max()))
        worst = max(worst, float(np.abs(got_eps - eps.numpy()).max()))
    if worst > atol:
        raise RuntimeError(f"ONNX parity check failed: max |onnxruntime - torch| = {worst:.3g} > {atol}")
    return worst


def export_model(
    model: MoDiff,
    cfg: Config,
    out: str | Path,
    *,
    normalization: dict,
    skeleton: Skeleton,
    fps: float,
    training: dict,
    name: str | None = None,
    version: str = "1.0.0",
    default_sampler: dict | None = None,
    exporter: str = "dynamo",
    foot_lock: dict | None = None,
    style_ramp_frames: int | None = None,
    license: str | None = None,
    commands: dict | None = None,
):
    """Write encoder.onnx, decoder.onnx and manifest.json for ``model`` into ``out``.

    Args:
        model: the network (put in eval mode here).
        cfg: its configuration (window sizes, schedule, default sampler).
        normalization: CONTRACTS normalization dict (pose/control mean and std lists).
        skeleton, fps: the data's skeleton and frame rate.
        training: the manifest's ``training`` section (data, licence, steps, seconds, ...).
        name, version: model name (default ``modiff-{skeleton}-{preset}``) and version.
        default_sampler: overrides the config's default sampler ({name, steps, frames_per_step}).
        exporter: "dynamo" (default) or "torchscript" (fast legacy tracer, see ``_onnx_export``).
        foot_lock: the manifest's ``foot_lock`` (``model.runtime.footlock.FootLockConfig`` fields):
            the bundle serves with planted heels pinned unless a request says otherwise; None: off.
        style_ramp_frames: a styled model's ramp of a change of style in frames (default: the
            config's ``model.style_ramp_frames``).
        license: the manifest's ``license``, an SPDX identifier (None: none written).
        commands: the manifest's ``commands`` section, a ``SpeedTable.to_dict()`` (None: none,
            the runtime's calibrated defaults).
    Returns:
        the parsed ``model.runtime.bundle.Manifest`` as written.
    """
    from model.runtime.bundle import FORMAT_VERSION, write_manifest
    from model.runtime.normalization import Normalization
    from model.runtime.style import default_style
    from model.runtime.trajectory import DR_POSITIVE

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    m = cfg.model
    x = example_inputs(cfg, batch=3)
    names = encoder_inputs(cfg)
    with torch.no_grad():
        ctx = model.encode(*(x[n] for n in names))
    graph = StyledEncoderGraph(model) if m.style_dim else EncoderGraph(model)
    _onnx_export(graph, tuple(x[n] for n in names), out / ENCODER_FILE, names, CONTEXT, exporter)
    _onnx_export(DecoderGraph(model), (x["y_s"], x["step"], ctx["cross_k"], ctx["cross_v"]), out / DECODER_FILE,
                 ["y_s", "step", *CONTEXT], [cfg.diffusion.prediction], exporter)
    worst = check_parity(model, cfg, out)
    log.info("exported %s and %s; onnxruntime matches torch to %.2g (batch 1 and 5, mixed steps%s)",
             ENCODER_FILE, DECODER_FILE, worst, ", blended styles" if m.style_dim else "")
    sampler = {**cfg.diffusion.default_sampler.to_dict(), **(default_sampler or {})}
    manifest = {
        "format_version": FORMAT_VERSION,
        "model": {"name": name or f"modiff-{skeleton.name}-{cfg.preset}", "version": version, "preset": cfg.preset,
                  "encoder": m.encoder},
        "skeleton": skeleton.to_dict(),
        "fps": float(fps),
        "history_frames": m.history_frames,
        "horizon_frames": m.horizon_frames,
        "pose_dim": m.pose_dim,
        "control_dim": m.control_dim,
        "schedule": cfg.diffusion.schedule.to_dict(),
        "normalization": Normalization.from_dict(normalization).to_dict(),
        "default_sampler": sampler,
        "encoder": {"file": ENCODER_FILE, "inputs": names, "outputs": CONTEXT},
        "decoder": {"file": DECODER_FILE, "context_inputs": CONTEXT, "output": cfg.diffusion.prediction},
        "training": {**training, "parity_max_abs_error": worst, "exporter": exporter},
        "dr_positive": DR_POSITIVE,
    }
    if foot_lock is not None:
        manifest["foot_lock"] = dict(foot_lock)
    if m.style_dim:
        ramp = m.style_ramp_frames if style_ramp_frames is None else int(style_ramp_frames)
        manifest["style"] = {"names": list(m.styles), "default": default_style(m.styles), "ramp_frames": ramp}
    elif style_ramp_frames is not None:
        log.warning("style ramp frames: ignored, this model has no styles")
    if license is not None:
        manifest["license"] = license
    if commands is not None:
        manifest["commands"] = dict(commands)
    return write_manifest(out, manifest)


def load_run(run_dir: str | Path, use_ema: bool = True) -> tuple[MoDiff, Config, dict]:
    """Rebuild the trained network from ``RUN_DIR/checkpoint.pt`` (EMA weights when present)."""
    ck = torch.load(Path(run_dir) / CHECKPOINT, map_location="cpu", weights_only=True)
    cfg = Config.from_dict(ck["config"])
    model = MoDiff(cfg.model)
    state = ck["ema"] if use_ema and ck.get("ema") is not None else ck["model"]
    model.load_state_dict(state)
    return model.eval(), cfg, ck


class CalibrationError(ValueError):
    """A prepared file the command speeds cannot be measured on (``--calibrate-commands``)."""


def command_table(prepared: str | Path, cfg: Config, ck: dict):
    """The command speeds (``model.runtime.commands.SpeedTable``) of a run's training clips in a
    prepared file: per style when the file has style and content labels (rows only for the
    model's styles), else ``calibrate`` over them as the default row.

    The training clips are the checkpoint's recorded ``data.indices.train``, or the run's split
    of the file (``model.nn.data.split_clips``) when it records none. CalibrationError naming the
    file when it is unreadable, the indices do not fit it, or its labelled clips lack a content.
    """
    from model.data.dataset import load_prepared
    from model.nn.data import split_clips
    from model.runtime.commands import SpeedTable, calibrate_table

    try:
        data = load_prepared(prepared)
    except ValueError as e:
        raise CalibrationError(str(e)) from None
    recorded = (ck.get("data") or {}).get("indices", {}).get("train")
    if recorded is not None:
        train = np.asarray(recorded, np.int64)
        if train.size and (train.min() < 0 or train.max() >= len(data.clips)):
            raise CalibrationError(f"{prepared}: the run's training clips (up to index {train.max()}) are not in "
                                   f"this file ({len(data.clips)} clips)")
    else:
        t = cfg.train
        train = split_clips(data, (1.0 - t.val_fraction - t.test_fraction, t.val_fraction, t.test_fraction),
                            t.split_seed)[0]

    def pick(labels):
        return None if labels is None else labels[train]

    try:
        table = calibrate_table(data.clips[train], data.fps, pick(data.style), pick(data.content))
    except ValueError as e:
        raise CalibrationError(f"{prepared}: {e}") from None
    names = set(cfg.model.styles or ())
    dropped = sorted(set(table.styles) - names)
    if dropped:
        log.warning("command speeds of styles %s left out: the model does not take them", dropped)
    table = SpeedTable(table.default, {k: v for k, v in table.styles.items() if k in names})
    log.info("command speeds from %d training clips of %s: default %s, %d style row(s)", len(train),
             Path(prepared).name, table.default.to_dict(), len(table.styles))
    return table


def export_run(run_dir: str | Path, out: str | Path, name: str | None = None, version: str = "1.0.0",
               use_ema: bool = True, licence: str | None = None, default_sampler: dict | None = None,
               exporter: str = "dynamo", foot_lock: dict | None = None, style_ramp_frames: int | None = None,
               license: str | None = None, calibrate_commands: str | Path | None = None):
    """Export a training run directory to a bundle; returns the written Manifest.

    ``license``: the manifest's SPDX ``license``; ``calibrate_commands``: a prepared file whose
    training clips give the manifest's ``commands`` section (``command_table``).
    """
    model, cfg, ck = load_run(run_dir, use_ema)
    commands = command_table(calibrate_commands, cfg, ck).to_dict() if calibrate_commands is not None else None
    data = ck.get("data", {})
    val = ck.get("history", {}).get("val") or []
    training = {
        "data": list(data.get("sources", [])),
        "licence": licence or data.get("licence") or "see the provenance of the source files (data/mocap/PROVENANCE.md)",
        "steps": int(ck["step"]),
        "seconds": float(ck["seconds"]),
        "data_file": data.get("file", ""),
        "train_sources": list(data.get("train_sources", [])),
        "diffusion_dropout": bool(cfg.dropout.enabled),
        "weights": "ema" if use_ema and ck.get("ema") is not None else "raw",
        "parameters": int(ck.get("parameters", 0)),
        "validation_loss": float(val[-1][1]) if val else None,
    }
    return export_model(
        model, cfg, out, normalization=ck["normalization"], skeleton=Skeleton.from_dict(ck["skeleton"]),
        fps=float(ck["fps"]), training=training, name=name, version=version, default_sampler=default_sampler,
        exporter=exporter, foot_lock=foot_lock, style_ramp_frames=style_ramp_frames, license=license,
        commands=commands,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="training run directory (with checkpoint.pt)")
    parser.add_argument("--out", required=True, help="bundle directory to write")
    parser.add_argument("--name", default=None, help="model name (default modiff-SKELETON-PRESET)")
    parser.add_argument("--version", default="1.0.0", help="model version (default 1.0.0)")
    parser.add_argument("--raw-weights", action="store_true", help="export the raw weights, not the EMA")
    parser.add_argument("--licence", default=None, help="licence text of the training data for the manifest")
    parser.add_argument("--license", default=None, metavar="SPDX",
                        help="the model's licence for the manifest's license field, an SPDX identifier "
                             "(MIT, CC-BY-NC-4.0, ...)")
    parser.add_argument("--calibrate-commands", default=None, type=Path, metavar="PREPARED.npz",
                        help="measure the command speeds on the run's training clips of this prepared file "
                             "(per style when it has style labels) and write them into the manifest")
    parser.add_argument("--sampler", choices=("ddpm", "ddim"), default=None, help="default sampler override")
    parser.add_argument("--sampler-steps", type=int, default=None, help="default sampler steps override")
    parser.add_argument("--frames-per-step", type=int, default=None, help="default frames kept per step override")
    parser.add_argument("--foot-lock", action="store_true",
                        help="serve with planted heels pinned by default (model.runtime.footlock, its default "
                             "thresholds in the manifest; a request's foot_lock overrides it)")
    parser.add_argument("--style-ramp-frames", type=int, default=None, metavar="N",
                        help="a styled model: frames over which a change of style ramps (default: the run's "
                             "model.style_ramp_frames)")
    parser.add_argument("--exporter", choices=EXPORTERS, default="dynamo", help="ONNX exporter (default dynamo)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    sampler = {k: v for k, v in (("name", args.sampler), ("steps", args.sampler_steps),
                                 ("frames_per_step", args.frames_per_step)) if v is not None}
    if args.style_ramp_frames is not None and args.style_ramp_frames < 0:
        log.error("--style-ramp-frames: expected an integer >= 0, got %d", args.style_ramp_frames)
        return 2
    if args.license is not None:
        from model.runtime.bundle import check_license

        try:
            check_license(args.license)
        except ValueError as e:
            log.error("--%s", e)
            return 2
    if args.calibrate_commands is not None and not args.calibrate_commands.is_file():
        log.error("--calibrate-commands: %s: no such file", args.calibrate_commands)
        return 2
    try:
        manifest = export_run(args.run_dir, args.out, name=args.name, version=args.version,
                              use_ema=not args.raw_weights, licence=args.licence, default_sampler=sampler or None,
                              exporter=args.exporter, foot_lock=FootLockConfig().to_dict() if args.foot_lock else None,
                              style_ramp_frames=args.style_ramp_frames, license=args.license,
                              calibrate_commands=args.calibrate_commands)
    except CalibrationError as e:
        log.error("--calibrate-commands: %s", e)
        return 2
    log.info("bundle %s written to %s (%s, %d training steps)", manifest.model.get("name"), args.out,
             manifest.default_sampler.to_dict(), manifest.training.get("steps", 0))
    return 0
