"""int8 variant of a bundle: both graphs with onnxruntime dynamic quantization, same interface.

Weights of every MatMul / Gemm are stored as int8 (per output channel); activations are
quantized on the fly per call, so the bundle needs no calibration data and serves through the
same runtime (input and output names, shapes and manifest fields unchanged). On the x86 cores
this project runs on, onnxruntime executes these as int8 GEMMs (AVX512-VNNI / AMX), about 1.4x
faster per call than fp32 on the shipped model (``docs/BENCHMARKS.md`` section 1; the quality of
the result: ``modiff eval``, ``docs/eval/default-int8/report.md``).

The derived manifest records ``model.precision = "int8"`` and ``model.quantized_from`` (name,
version and graph hashes of the source), so a stale variant is detectable after a re-export.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from model.runtime.bundle import MANIFEST_NAME, BundleError, write_manifest

log = logging.getLogger(__name__)

GRAPHS = ("encoder", "decoder")
CARD = "MODEL_CARD.md"


def quantize_bundle(src: str | Path, dst: str | Path) -> Path:
    """Write the int8 variant of bundle ``src`` to directory ``dst``; returns ``dst``.

    Files other than the graphs and the manifest (a model card, say) are copied as they are.
    Raises BundleError when ``src`` is not a bundle or is already quantized.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    src, dst = Path(src), Path(dst)
    try:
        manifest = json.loads((src / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise BundleError(f"{src}: not a bundle ({e})") from None
    model = dict(manifest.get("model", {}))
    if model.get("precision") == "int8":
        raise BundleError(f"{src.name}: already int8 (quantized from {model.get('quantized_from', {}).get('name')})")
    dst.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger()
    level = root.level
    root.setLevel(max(level, logging.WARNING))  # the quantizer logs every tensor at INFO on the root logger
    try:
        for part in GRAPHS:
            name = manifest[part]["file"]
            quantize_dynamic(str(src / name), str(dst / name), weight_type=QuantType.QInt8, per_channel=True)
    finally:
        root.setLevel(level)
    written = {manifest[p]["file"] for p in GRAPHS} | {MANIFEST_NAME, CARD}
    for f in src.iterdir():
        if f.is_file() and f.name not in written:
            shutil.copyfile(f, dst / f.name)
    if (src / CARD).is_file():
        note = (f"> **int8 variant** of `{model.get('name')}` {model.get('version')}, written by `modiff quantize` "
                "(onnxruntime dynamic quantization, int8 weights per output channel). The card below describes "
                "the source model; the variant's speed beside the source's is in `docs/BENCHMARKS.md` "
                "(sections 1, 3-4), its quality in `docs/eval/default-int8/report.md`.\n\n")
        (dst / CARD).write_text(note + (src / CARD).read_text(encoding="utf-8"), encoding="utf-8")
    model["quantized_from"] = {"name": model.get("name"), "version": model.get("version"),
                               **{f"{p}_sha256": manifest[p]["sha256"] for p in GRAPHS}}
    model["name"] = f"{model.get('name', 'modiff')}-int8"
    model["precision"] = "int8"
    manifest["model"] = model
    write_manifest(dst, manifest)
    log.info("wrote %s: int8 graphs of %s %s", dst, model["quantized_from"]["name"], model["quantized_from"]["version"])
    return dst


def add_arguments(p) -> None:
    p.add_argument("--bundle", required=True, type=Path, help="source bundle directory (fp32)")
    p.add_argument("--out", required=True, type=Path, help="directory for the int8 bundle")


def run(args) -> int:
    try:
        quantize_bundle(args.bundle, args.out)
    except BundleError as e:
        log.error("%s", e)
        return 2
    return 0
