"""``modiff quantize``: the int8 variant of a bundle, and the shipped ``default-int8`` made from the shipped default."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from model.runtime.bundle import BundleError, file_sha256, load_bundle
from model.runtime.quantize import quantize_bundle
from modiff.cli import main as modiff_main

SHIPPED = Path(str(resources.files("modiff").joinpath("bundles")))
SOURCE, INT8 = SHIPPED / "default", SHIPPED / "default-int8"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """The shipped default quantized now."""
    return quantize_bundle(SOURCE, tmp_path_factory.mktemp("q") / "int8")


def test_shipped_int8_variant_is_the_quantization_of_the_shipped_default(fresh):
    # Byte for byte what `modiff quantize` makes of today's default: a re-export of the default
    # without re-quantizing fails here.
    for name in ("encoder.onnx", "decoder.onnx", "manifest.json"):
        assert file_sha256(INT8 / name) == file_sha256(fresh / name), f"regenerate: modiff quantize --bundle " \
            f"modiff/bundles/default --out modiff/bundles/default-int8 ({name} differs)"
    src = json.loads((SOURCE / "manifest.json").read_text())
    got = json.loads((INT8 / "manifest.json").read_text())
    assert got["model"]["precision"] == "int8" and got["model"]["name"] == src["model"]["name"] + "-int8"
    assert got["model"]["quantized_from"] == {"name": src["model"]["name"], "version": src["model"]["version"],
                                              "encoder_sha256": src["encoder"]["sha256"],
                                              "decoder_sha256": src["decoder"]["sha256"]}
    # Everything the service builds from the manifest is the source's.
    for key in ("skeleton", "fps", "history_frames", "horizon_frames", "schedule", "normalization", "default_sampler"):
        assert got[key] == src[key], key
    assert (INT8 / "MODEL_CARD.md").read_text().startswith("> **int8 variant**")


def test_int8_graphs_are_smaller_and_close_to_fp32():
    for name in ("encoder.onnx", "decoder.onnx"):
        assert (INT8 / name).stat().st_size < 0.4 * (SOURCE / name).stat().st_size
    fp32, int8 = load_bundle(SOURCE, 1, 1), load_bundle(INT8, 1, 1)
    m = fp32.manifest
    rng = np.random.default_rng(0)
    motion = rng.standard_normal((8, m.history_frames, m.pose_dim)).astype(np.float32)
    control = rng.standard_normal((8, m.history_frames + m.horizon_frames, m.control_dim)).astype(np.float32)
    ca, cb = fp32.encode(motion, control), int8.encode(motion, control)
    for n in fp32.context_inputs:
        rel = np.linalg.norm(cb[n] - ca[n]) / np.linalg.norm(ca[n])
        assert 0 < rel < 0.05, (n, rel)  # quantized (not a copy), yet within 5% of the fp32 values
    y = rng.standard_normal((8, m.horizon_frames, m.pose_dim)).astype(np.float32)
    s = np.arange(8, dtype=np.int64) * 12 + 1
    ea, eb = fp32.denoise(y, s, ca), int8.denoise(y, s, ca)
    rel = np.linalg.norm(eb - ea) / np.linalg.norm(ea)
    assert 0 < rel < 0.05, rel


def test_quantize_refuses_an_int8_bundle_and_a_non_bundle(tmp_path, caplog):
    with pytest.raises(BundleError, match="already int8"):
        quantize_bundle(INT8, tmp_path / "again")
    with pytest.raises(BundleError, match="not a bundle"):
        quantize_bundle(tmp_path, tmp_path / "out")
    assert modiff_main(["quantize", "--bundle", str(INT8), "--out", str(tmp_path / "cli")]) == 2
    assert "already int8" in caplog.text
