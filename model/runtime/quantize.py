"""int8 variant of a bundle: both graphs with onnxruntime dynamic quantization, same interface.

Weights of every MatMul / Gemm are stored as 7-bit signed integers per output channel
(``reduce_range``); activations are quantized to uint8 on the fly per call, so the variant needs
no calibration and serves through the same runtime (input and output names, shapes and manifest
fields unchanged). 7-bit weights keep onnxruntime's AVX2 kernel (no VNNI) from saturating its
pairwise 16-bit sums, which made 8-bit weights 12% off fp32 there; on VNNI and AMX cores, which
never saturate, they cost a little accuracy and no speed (the measurement: ``python -m
bench.quantization``, docs/BENCHMARKS.md "int8 on CPUs with and without VNNI").

The variant checks itself where it is loaded: ``reference.npz`` holds a few inputs and the fp32
source's outputs for them (``model.runtime.precision``), and ``load_bundle`` compares the int8
outputs with them. The manifest records ``model.precision = "int8"``, ``model.precision_check``
(file, hash, tolerance) and ``model.quantized_from`` (name, version and graph hashes of the
source), so a stale variant is detectable after a re-export and the fp32 source can be found.
Every other manifest field is the source's as it is (``style``, ``license``, ``commands``, ...).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np

from model.runtime import precision
from model.runtime.bundle import MANIFEST_NAME, BundleError, file_sha256, load_bundle, read_manifest, write_manifest

log = logging.getLogger(__name__)

GRAPHS = ("encoder", "decoder")
CARD = "MODEL_CARD.md"


# quantize_dynamic's options for the shipped variant: signed 8-bit storage of 7-bit weights, per channel
QUANTIZATION = dict(weight_type="QInt8", per_channel=True, reduce_range=True)


def quantize_graph(src: Path, dst: Path, weight_type: str, per_channel: bool, reduce_range: bool) -> None:
    """One ONNX graph through onnxruntime's dynamic quantization (``weight_type`` "QInt8" or
    "QUInt8"), with the quantizer's per-tensor logging on the root logger held back."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(max(level, logging.ERROR))
    try:
        quantize_dynamic(str(src), str(dst), weight_type=getattr(QuantType, weight_type), per_channel=per_channel,
                         reduce_range=reduce_range)
    finally:
        root.setLevel(level)


def quantize_bundle(src: str | Path, dst: str | Path, windows: np.ndarray | None = None,
                    tolerance: float = precision.DEFAULT_TOLERANCE) -> Path:
    """Write the int8 variant of bundle ``src`` to directory ``dst``; returns ``dst``.

    Files other than the graphs and the manifest (a model card, say) are copied as they are.

    Args:
        windows: optional recorded windows (N, T_h + T_p, P + 3) from which the precision check's
            reference inputs are drawn (else standard-normal inputs).
        tolerance: the relative error of any reference output beyond which the variant refuses
            to serve on a CPU.
    Raises BundleError when ``src`` is not a bundle or is already quantized.
    """
    src, dst = Path(src), Path(dst)
    try:
        manifest = json.loads((src / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise BundleError(f"{src}: not a bundle ({e})") from None
    model = dict(manifest.get("model", {}))
    if model.get("precision") == "int8":
        raise BundleError(f"{src.name}: already int8 (quantized from {model.get('quantized_from', {}).get('name')})")
    dst.mkdir(parents=True, exist_ok=True)
    for part in GRAPHS:
        quantize_graph(src / manifest[part]["file"], dst / manifest[part]["file"], **QUANTIZATION)
    arrays = precision.reference_arrays(load_bundle(src), windows)
    with open(dst / precision.REFERENCE_FILE, "wb") as f:
        np.savez_compressed(f, **arrays)
    written = {manifest[p]["file"] for p in GRAPHS} | {MANIFEST_NAME, CARD, precision.REFERENCE_FILE}
    for f in src.iterdir():
        if f.is_file() and f.name not in written:
            shutil.copyfile(f, dst / f.name)
    if (src / CARD).is_file():
        note = (f"> **int8 variant** of `{model.get('name')}` {model.get('version')}, written by `modiff quantize` "
                "(onnxruntime dynamic quantization, 7-bit weights per output channel, uint8 activations). 7-bit "
                "weights keep onnxruntime's AVX2 kernel (CPUs without VNNI) from saturating; on VNNI and AMX CPUs, "
                "which never saturate, they cost a little accuracy and no speed (the same kernels; measured by "
                "`python -m bench.quantization`). At load the variant checks itself "
                "against fp32 outputs it stores and refuses to serve (or, with `MODIFF_PRECISION_FALLBACK=1`, "
                f"serves its fp32 source) where it is more than {tolerance:.0%} off. The card below describes the "
                "source model; the variant's speed and error beside the source's are in `docs/BENCHMARKS.md` "
                "(\"int8 on CPUs with and without VNNI\"), its motion quality in "
                "`docs/eval/default-int8/report.md`.\n\n")
        (dst / CARD).write_text(note + (src / CARD).read_text(encoding="utf-8"), encoding="utf-8")
    model["quantized_from"] = {"name": model.get("name"), "version": model.get("version"),
                               **{f"{p}_sha256": manifest[p]["sha256"] for p in GRAPHS}}
    model["name"] = f"{model.get('name', 'modiff')}-int8"
    model["precision"] = "int8"
    model["precision_check"] = {"file": precision.REFERENCE_FILE, "sha256": file_sha256(dst / precision.REFERENCE_FILE),
                                "tolerance": float(tolerance), "rows": precision.REFERENCE_ROWS,
                                "inputs": "recorded windows" if windows is not None else "standard normal"}
    manifest["model"] = model
    write_manifest(dst, manifest)
    log.info("wrote %s: int8 graphs of %s %s", dst, model["quantized_from"]["name"], model["quantized_from"]["version"])
    return dst


def add_arguments(p) -> None:
    p.add_argument("--bundle", required=True, type=Path, help="source bundle directory (fp32)")
    p.add_argument("--out", required=True, type=Path, help="directory for the int8 bundle")
    p.add_argument("--data", type=Path, default=None,
                   help="prepared clips (.npz) from which the precision check's reference windows are drawn")
    p.add_argument("--tolerance", type=float, default=precision.DEFAULT_TOLERANCE,
                   help=f"relative error beyond which the variant refuses to serve (default {precision.DEFAULT_TOLERANCE})")


def reference_windows(path: Path, history: int, horizon: int) -> np.ndarray:
    """The first T_h + T_p frames of each clip of a prepared file (CONTRACTS' ``clips``): (N, T, P + 3)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return np.asarray(z["clips"][:, : history + horizon], dtype=np.float32)
    except (OSError, KeyError, ValueError) as e:
        raise BundleError(f"{path}: cannot read prepared clips ({e})") from None


def run(args) -> int:
    try:
        windows = None
        if args.data is not None:
            m = read_manifest(args.bundle)
            windows = reference_windows(args.data, m.history_frames, m.horizon_frames)
        quantize_bundle(args.bundle, args.out, windows, args.tolerance)
    except BundleError as e:
        log.error("%s", e)
        return 2
    return 0
