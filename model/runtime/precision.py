"""The precision check of a reduced-precision bundle: it is measured on the CPU that loads it.

``modiff quantize`` stores a few reference inputs and the fp32 source's outputs for them in the
quantized bundle (``reference.npz``, named by the manifest's ``model.precision_check``);
``check`` runs the loaded graphs on those inputs and compares every output with the stored one
(relative L2 error). int8 kernels differ between CPUs (onnxruntime's AVX2 kernel without VNNI
saturates where VNNI and AMX do not), so a bundle that is right on one machine can be wrong on
another. ``model.runtime.bundle.load_bundle`` runs the check and refuses the bundle, or serves
its fp32 source, when it fails.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REFERENCE_FILE = "reference.npz"
DEFAULT_TOLERANCE = 0.05  # relative L2 error of any reference output against fp32
REFERENCE_ROWS = 4  # windows in the reference file
# CPU flags that decide which int8 kernels onnxruntime runs (x86: /proc/cpuinfo "flags"; arm64: "Features")
INT8_FLAGS = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8", "asimddp", "i8mm")


def cpu_flags() -> set[str] | None:
    """The CPU's feature flags (Linux /proc/cpuinfo: x86 "flags", arm64 "Features"); None where unreadable."""
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    flags.update(value.split())
    except OSError:
        return None
    return flags


def cpu_features() -> str:
    """The machine and the int8-relevant CPU flags it has, e.g. "x86_64: avx2" (Linux; else the machine only)."""
    flags = cpu_flags() or set()
    have = [f for f in INT8_FLAGS if f in flags]
    return f"{platform.machine() or 'unknown'}: {', '.join(have) if have else 'none of ' + '/'.join(INT8_FLAGS)}"


@dataclass(frozen=True)
class PrecisionCheck:
    """The guard's result: relative error per output, against the tolerance, on this CPU."""

    errors: dict[str, float]  # "encoder.cross_k", ..., "decoder.x0" -> relative L2 error
    tolerance: float
    cpu: str
    fallback_from: str = ""  # non-empty: this check failed for that bundle and its fp32 source serves

    @property
    def passed(self) -> bool:
        return all(e <= self.tolerance for e in self.errors.values())

    @property
    def worst(self) -> tuple[str, float]:
        return max(self.errors.items(), key=lambda kv: kv[1])

    def describe(self) -> str:
        errs = ", ".join(f"{k} {v:.1%}" for k, v in self.errors.items())
        return f"{errs} (tolerance {self.tolerance:.0%}) on {self.cpu}"

    def to_dict(self) -> dict:
        return {"passed": self.passed, "tolerance": self.tolerance, "cpu": self.cpu,
                "errors": {k: round(v, 5) for k, v in self.errors.items()}, "fallback_from": self.fallback_from or None}


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / max(np.linalg.norm(np.asarray(b, np.float64)), 1e-12))


def reference_inputs(source, rows: int = REFERENCE_ROWS, seed: int = 0, windows: np.ndarray | None = None) -> dict:
    """Encoder and decoder inputs for the reference file, drawn with ``seed``.

    Args:
        source: the fp32 ``Bundle``.
        windows: optional (N, T_h + T_p, P + 3) recorded windows (normalized here); else
            standard-normal inputs in normalized units.
    Returns:
        {"encoder": {input: array}, "decoder": {"y_s", "step"}}, every array batch-first (rows, ...).
    """
    m = source.manifest
    rng = np.random.default_rng(seed)
    T_h, T_p, P = m.history_frames, m.horizon_frames, m.pose_dim
    if windows is not None:
        pick = windows[rng.choice(len(windows), rows, replace=len(windows) < rows)]
        motion = m.normalization.normalize_pose(pick[:, :T_h, :P])
        control = m.normalization.normalize_control(pick[:, :, P:])
    else:
        motion = rng.standard_normal((rows, T_h, P))
        control = rng.standard_normal((rows, T_h + T_p, m.control_dim))
    enc = {"motion": motion.astype(np.float32), "control": control.astype(np.float32)}
    for name, dims in source.extra_encoder_inputs().items():  # e.g. per-frame style weights: one-hot rows
        hot = rng.integers(0, dims[-1], size=(rows,))
        enc[name] = np.repeat(np.eye(dims[-1], dtype=np.float32)[hot][:, None, :], dims[0], axis=1)
    steps = rng.integers(1, m.schedule.steps + 1, size=rows).astype(np.int64)
    dec = {"y_s": rng.standard_normal((rows, T_p, P)).astype(np.float32), "step": steps}
    return {"encoder": enc, "decoder": dec}


def reference_outputs(bundle, inputs: dict) -> dict[str, np.ndarray]:
    """The bundle's outputs for ``reference_inputs``: every encoder output, and the decoder's for
    ``inputs["context"]`` (the fp32 encoder outputs, so each graph is measured on its own) or,
    without it, for the bundle's own encoder outputs."""
    ctx = bundle.run_graph("encoder", inputs["encoder"])
    stored = inputs.get("context")
    context = {k: stored[k] if stored else ctx[k] for k in bundle.context_inputs}
    dec = bundle.run_graph("decoder", {**inputs["decoder"], **context})
    return {**{f"encoder.{k}": v for k, v in ctx.items()}, **{f"decoder.{k}": v for k, v in dec.items()}}


def reference_arrays(source, windows: np.ndarray | None = None, rows: int = REFERENCE_ROWS, seed: int = 0) -> dict:
    """The contents of ``reference.npz`` for the fp32 ``source``: inputs (``in.encoder.*``,
    ``in.decoder.*``) and outputs (``out.encoder.*``, ``out.decoder.*``); the decoder's outputs
    are for the fp32 encoder outputs as its context."""
    inputs = reference_inputs(source, rows, seed, windows)
    outputs = reference_outputs(source, inputs)
    return {**{f"in.encoder.{k}": v for k, v in inputs["encoder"].items()},
            **{f"in.decoder.{k}": v for k, v in inputs["decoder"].items()},
            **{f"out.{k}": v for k, v in outputs.items()}}


def check(bundle, reference: Path, tolerance: float) -> PrecisionCheck:
    """Run ``bundle`` on the stored reference inputs on this CPU and compare with the stored outputs."""
    with np.load(reference, allow_pickle=False) as z:
        inputs: dict[str, dict] = {"encoder": {}, "decoder": {}}
        expected = {}
        for key in z.files:
            kind, _, rest = key.partition(".")
            if kind == "in":
                part, _, name = rest.partition(".")
                inputs[part][name] = z[key]
            else:
                expected[rest] = z[key]
    inputs["context"] = {k: expected[f"encoder.{k}"] for k in bundle.context_inputs}
    got = reference_outputs(bundle, inputs)
    return PrecisionCheck({k: _relative(got[k], v) for k, v in expected.items()}, float(tolerance), cpu_features())


def is_source(manifest: dict, quantized_from: dict) -> bool:
    """Whether a manifest dict is the fp32 bundle that ``quantized_from`` (an int8 manifest's record) names."""
    try:
        return (manifest["encoder"]["sha256"], manifest["decoder"]["sha256"]) == (
            quantized_from.get("encoder_sha256"), quantized_from.get("decoder_sha256"))
    except (KeyError, TypeError):
        return False
