"""``modiff quantize``: the int8 variant of a bundle, its precision check at load, and the shipped
``default-int8`` made from the shipped default."""

from __future__ import annotations

import json
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from model.runtime import precision
from model.runtime.bundle import BundleError, PrecisionError, file_sha256, load_bundle, write_manifest
from model.runtime.quantize import quantize_bundle, reference_windows
from modiff.cli import main as modiff_main
from tests.fixtures.bundles import broken_int8_copy

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = Path(str(resources.files("modiff").joinpath("bundles")))
SOURCE, INT8 = SHIPPED / "default", SHIPPED / "default-int8"
DATA = ROOT / "data" / "prepared" / "humanoid3d.npz"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """The shipped default quantized now, as the shipped variant was made."""
    m = load_bundle(SOURCE).manifest
    windows = reference_windows(DATA, m.history_frames, m.horizon_frames)
    return quantize_bundle(SOURCE, tmp_path_factory.mktemp("q") / "int8", windows)


def _without_reference_hash(manifest: dict) -> dict:
    m = json.loads(json.dumps(manifest))
    m["model"]["precision_check"].pop("sha256")
    return m


def test_shipped_int8_variant_is_the_quantization_of_the_shipped_default(fresh):
    # The graphs byte for byte what `modiff quantize` makes of today's default: a re-export of the
    # default without re-quantizing fails here.
    hint = "regenerate: modiff quantize --bundle modiff/bundles/default --out modiff/bundles/default-int8 " \
           "--data data/prepared/humanoid3d.npz"
    for name in ("encoder.onnx", "decoder.onnx"):
        assert file_sha256(INT8 / name) == file_sha256(fresh / name), f"{hint} ({name} differs)"
    # The reference outputs are fp32 results of this CPU, equal to the stored ones to rounding only.
    with np.load(INT8 / precision.REFERENCE_FILE) as a, np.load(fresh / precision.REFERENCE_FILE) as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            if k.startswith("in."):
                assert np.array_equal(a[k], b[k]), f"{hint} ({k} differs)"
            else:
                assert np.allclose(a[k], b[k], rtol=1e-4, atol=1e-4), f"{hint} ({k} differs)"
    src = json.loads((SOURCE / "manifest.json").read_text())
    got = json.loads((INT8 / "manifest.json").read_text())
    assert _without_reference_hash(got) == _without_reference_hash(json.loads((fresh / "manifest.json").read_text()))
    assert got["model"]["precision"] == "int8" and got["model"]["name"] == src["model"]["name"] + "-int8"
    assert got["model"]["quantized_from"] == {"name": src["model"]["name"], "version": src["model"]["version"],
                                              "encoder_sha256": src["encoder"]["sha256"],
                                              "decoder_sha256": src["decoder"]["sha256"]}
    assert got["model"]["precision_check"]["sha256"] == file_sha256(INT8 / precision.REFERENCE_FILE)
    # Everything the service builds from the manifest is the source's.
    for key in ("skeleton", "fps", "history_frames", "horizon_frames", "schedule", "normalization", "default_sampler"):
        assert got[key] == src[key], key
    assert (INT8 / "MODEL_CARD.md").read_text().startswith("> **int8 variant**")


def _int8_weights(path: Path) -> list[np.ndarray]:
    """The quantized weight matrices of a graph: the constant B inputs of its MatMulInteger nodes."""
    g = onnx.load(str(path)).graph
    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    return [inits[n.input[1]] for n in g.node if n.op_type == "MatMulInteger" and n.input[1] in inits]


def test_int8_weights_are_7_bit_so_no_cpu_kernel_can_saturate():
    # The AVX2 kernel without VNNI adds pairs of u8 x s8 products in 16 bits: 2 * 255 * 128 overflows
    # 32767, 2 * 255 * 64 = 32640 does not. With every |weight| <= 64 the sums are exact on every CPU.
    for name in ("encoder.onnx", "decoder.onnx"):
        weights = _int8_weights(INT8 / name)
        assert len(weights) >= 10, name
        for w in weights:
            assert w.dtype == np.int8 and int(np.abs(w.astype(np.int16)).max()) <= 64, (name, int(w.min()), int(w.max()))
        assert max(int(np.abs(w).max()) for w in weights) >= 60  # the 7-bit range is used, not a smaller one
    for name in ("encoder.onnx", "decoder.onnx"):
        assert (INT8 / name).stat().st_size < 0.4 * (SOURCE / name).stat().st_size


def test_shipped_int8_passes_its_precision_check_on_this_cpu():
    b = load_bundle(INT8)
    check = b.precision_check
    assert b.precision == "int8" and check is not None and check.passed, check and check.describe()
    assert set(check.errors) == {"encoder.cross_k", "encoder.cross_v", "decoder.x0"}
    assert all(0 < e <= check.tolerance for e in check.errors.values())  # quantized, yet within tolerance
    assert check.tolerance == 0.05 and check.cpu == precision.cpu_features()
    assert load_bundle(SOURCE).precision == "fp32" and load_bundle(SOURCE).precision_check is None


def test_the_tolerance_holds_on_windows_the_reference_does_not_hold():
    # The stored rows are not special: 32 other recorded windows are as close on this CPU.
    fp32, int8 = load_bundle(SOURCE), load_bundle(INT8)
    m = fp32.manifest
    windows = reference_windows(DATA, m.history_frames, m.horizon_frames)
    inputs = precision.reference_inputs(fp32, rows=32, seed=123, windows=windows)
    want = precision.reference_outputs(fp32, inputs)
    inputs["context"] = {k: want[f"encoder.{k}"] for k in fp32.context_inputs}
    got = precision.reference_outputs(int8, inputs)
    for k, v in want.items():
        rel = np.linalg.norm(got[k] - v) / np.linalg.norm(v)
        assert 0 < rel <= int8.precision_check.tolerance, (k, rel)


def _broken_copy(tmp_path: Path) -> Path:
    return broken_int8_copy(INT8, tmp_path / "broken-int8")


def test_a_broken_int8_graph_is_refused_naming_the_cpu_and_the_error(tmp_path):
    broken = _broken_copy(tmp_path)
    with pytest.raises(PrecisionError) as e:
        load_bundle(broken)
    msg = str(e.value)
    assert "broken-int8" in msg and precision.cpu_features() in msg and "tolerance 5%" in msg
    assert "encoder.cross_" in msg and "MODIFF_PRECISION_FALLBACK" in msg


def _record_source(bundle: Path, encoder_sha256: str) -> None:
    d = json.loads((bundle / "manifest.json").read_text())
    d["model"]["quantized_from"]["encoder_sha256"] = encoder_sha256
    write_manifest(bundle, d)


def test_a_broken_int8_graph_falls_back_to_its_fp32_source(tmp_path):
    broken = _broken_copy(tmp_path)
    source_sha = json.loads((SOURCE / "manifest.json").read_text())["encoder"]["sha256"]
    # No bundle beside it or shipped has the graph hashes it records: refused even with the fallback.
    _record_source(broken, "f" * 64)
    with pytest.raises(PrecisionError, match="no fp32 source"):
        load_bundle(broken, precision_fallback=True)
    # A copy of the source beside it is found by its hashes (the shipped default has them too).
    _record_source(broken, source_sha)
    shutil.copytree(SOURCE, tmp_path / "fp32-source")
    served = load_bundle(broken, precision_fallback=True)
    assert served.precision == "fp32" and served.path == tmp_path / "fp32-source"
    check = served.precision_check
    assert check is not None and not check.passed and check.fallback_from == "broken-int8"
    assert check.worst[0].startswith("encoder.") and check.worst[1] > check.tolerance
    assert check.to_dict()["fallback_from"] == "broken-int8"
    # and it serves exactly what the source serves
    rng = np.random.default_rng(0)
    m = served.manifest
    motion = rng.standard_normal((2, m.history_frames, m.pose_dim)).astype(np.float32)
    control = rng.standard_normal((2, m.history_frames + m.horizon_frames, m.control_dim)).astype(np.float32)
    want, got = load_bundle(SOURCE).encode(motion, control), served.encode(motion, control)
    assert all(np.array_equal(got[k], want[k]) for k in want)


def test_a_tampered_reference_file_is_refused(tmp_path):
    copy = tmp_path / "int8"
    shutil.copytree(INT8, copy)
    with open(copy / precision.REFERENCE_FILE, "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="reference.npz: sha256"):
        load_bundle(copy)
    (copy / precision.REFERENCE_FILE).unlink()
    with pytest.raises(BundleError, match="reference.npz: not found"):
        load_bundle(copy)


def test_quantize_refuses_an_int8_bundle_and_a_non_bundle(tmp_path, caplog):
    with pytest.raises(BundleError, match="already int8"):
        quantize_bundle(INT8, tmp_path / "again")
    with pytest.raises(BundleError, match="not a bundle"):
        quantize_bundle(tmp_path, tmp_path / "out")
    assert modiff_main(["quantize", "--bundle", str(INT8), "--out", str(tmp_path / "cli")]) == 2
    assert "already int8" in caplog.text
