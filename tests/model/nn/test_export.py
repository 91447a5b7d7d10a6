"""ONNX export: bundle layout, manifest, and onnxruntime-vs-PyTorch parity (random and real inputs)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from model.nn.config import Config
from model.nn.export import CONTEXT, load_run
from model.nn.network import MoDiff
from model.runtime.bundle import file_sha256, load_bundle
from tests.fixtures.bundles import TINY_TORCH, make_tiny_bundle

ATOL = 1e-4


def torch_model(bundle_dir: Path) -> tuple[MoDiff, Config]:
    d = torch.load(bundle_dir / TINY_TORCH, weights_only=True)
    cfg = Config.from_dict(d["config"])
    model = MoDiff(cfg.model)
    model.load_state_dict(d["model"])
    return model.eval(), cfg


@pytest.fixture(scope="module", params=["transformer", "lstm"])
def tiny_bundle(request, tmp_path_factory) -> Path:
    return make_tiny_bundle(tmp_path_factory.mktemp(f"tiny_{request.param}"), encoder=request.param)


@pytest.fixture(scope="module")
def trained_run(real_data, tmp_path_factory) -> Path:
    """A tiny run (with EMA weights) trained a few steps on the real prepared clips."""
    from model.nn.config import get_preset
    from model.nn.train import train

    out = tmp_path_factory.mktemp("run")
    cfg = get_preset("tiny").replace(train={"max_steps": 10, "eval_every": 10, "ema_decay": 0.9})
    train(cfg, real_data, out, threads=1, progress=False)
    return out


def compare(bundle, model: MoDiff, motion, control, y_s, step) -> float:
    ctx = bundle.encode(motion, control)
    eps = bundle.denoise(y_s, step, ctx)
    with torch.no_grad():
        tctx = model.encode(torch.from_numpy(motion), torch.from_numpy(control))
        teps = model.denoise(torch.from_numpy(y_s), torch.from_numpy(step), tctx).numpy()
    worst = max(float(np.abs(ctx[n] - tctx[n].numpy()).max()) for n in CONTEXT)
    return max(worst, float(np.abs(eps - teps).max()))


def test_bundle_layout_and_manifest(tiny_bundle):
    m = json.loads((tiny_bundle / "manifest.json").read_text())
    assert m["encoder"]["outputs"] == ["cross_k", "cross_v"] and m["decoder"]["context_inputs"] == ["cross_k", "cross_v"]
    assert m["encoder"]["inputs"] == ["motion", "control"] and m["decoder"]["output"] == "eps"
    for part in ("encoder", "decoder"):
        assert m[part]["sha256"] == file_sha256(tiny_bundle / m[part]["file"])
    assert m["schedule"] == {"steps": 20, "beta_start": 1e-3, "beta_end": 0.3, "kind": "linear"}
    assert m["default_sampler"] == {"name": "ddim", "steps": 5, "frames_per_step": 2}
    assert m["pose_dim"] == 45 and m["history_frames"] == 10 and m["horizon_frames"] == 10
    assert m["training"]["parity_max_abs_error"] <= ATOL
    bundle = load_bundle(tiny_bundle)  # the runtime's checks: names, shapes, dynamic batch, sha256
    assert bundle.context_inputs == ("cross_k", "cross_v")


def test_graph_io_is_batch_first_with_dynamic_batch(tiny_bundle):
    import onnx

    for name in ("encoder.onnx", "decoder.onnx"):
        g = onnx.load(str(tiny_bundle / name)).graph
        for v in list(g.input) + list(g.output):
            dim0 = v.type.tensor_type.shape.dim[0]
            assert dim0.dim_param and not dim0.HasField("dim_value"), (name, v.name)
    dec = onnx.load(str(tiny_bundle / "decoder.onnx")).graph
    assert [i.name for i in dec.input] == ["y_s", "step", "cross_k", "cross_v"]
    assert dec.input[1].type.tensor_type.elem_type == onnx.TensorProto.INT64


@pytest.mark.parametrize("batch", [1, 5, 8])
def test_parity_random_inputs_mixed_steps(tiny_bundle, batch):
    bundle = load_bundle(tiny_bundle)
    model, cfg = torch_model(tiny_bundle)
    rng = np.random.default_rng(batch)
    S = cfg.diffusion.schedule.steps
    motion = rng.standard_normal((batch, 10, 45), dtype=np.float32) * 2
    control = rng.standard_normal((batch, 20, 3), dtype=np.float32) * 2
    y_s = rng.standard_normal((batch, 10, 45), dtype=np.float32)
    step = np.resize(np.array([1, S, 7, 13, 2], np.int64), batch)  # every row at its own step
    assert compare(bundle, model, motion, control, y_s, step) <= ATOL


def test_parity_on_real_clips_from_an_exported_run(real_data, trained_run, tmp_path):
    """``modiff export RUN_DIR``: manifest provenance, then parity on normalized real windows."""
    from model.data.dataset import load_prepared
    from modiff.cli import main

    out = tmp_path / "bundle"
    assert main(["export", str(trained_run), "--out", str(out), "--frames-per-step", "3", "--exporter", "torchscript"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    ck = torch.load(trained_run / "checkpoint.pt", weights_only=True)
    assert m["training"]["steps"] == 10 and m["training"]["seconds"] == pytest.approx(ck["seconds"])
    assert m["training"]["data"] == ck["data"]["sources"] and m["training"]["licence"]
    assert m["model"] == {"name": "modiff-humanoid3d-tiny", "version": "1.0.0", "preset": "tiny", "encoder": "transformer"}
    assert m["default_sampler"]["frames_per_step"] == 3
    assert m["normalization"].keys() == ck["normalization"].keys()
    for key, value in ck["normalization"].items():
        np.testing.assert_allclose(m["normalization"][key], value, rtol=1e-6)
    bundle = load_bundle(out)
    model, cfg, _ = load_run(trained_run)
    data = load_prepared(real_data)
    norm = bundle.normalization
    clips = data.clips[ck["data"]["indices"]["val"][:6]]  # (6, 80, 48), held-back clips
    starts = np.array([0, 13, 25, 40, 51, 60])
    win = np.stack([c[s : s + 20] for c, s in zip(clips, starts)])  # (6, 20, 48)
    motion = norm.normalize_pose(win[:, :10, :45])
    control = norm.normalize_control(win[:, :, 45:])
    y0 = norm.normalize_pose(win[:, 10:, :45])
    step = np.array([1, 3, 8, 12, 17, 20], np.int64)
    ab = bundle.schedule.alpha_bar(step)[:, None, None]
    noise = np.random.default_rng(0).standard_normal(y0.shape).astype(np.float32)
    y_s = (np.sqrt(ab) * y0 + np.sqrt(1 - ab) * noise).astype(np.float32)
    assert compare(bundle, model, motion, control, y_s, step) <= ATOL
    assert compare(bundle, model, motion[:1], control[:1], y_s[:1], step[:1]) <= ATOL


def test_export_uses_ema_weights_when_present(trained_run):
    model_ema, _, ck = load_run(trained_run)
    model_raw, _, _ = load_run(trained_run, use_ema=False)
    assert ck["ema"] is not None
    k = "denoiser.head.2.weight"
    assert torch.equal(model_ema.state_dict()[k], ck["ema"][k])
    assert torch.equal(model_raw.state_dict()[k], ck["model"][k])


@pytest.mark.slow
def test_cli_export_with_dynamo(trained_run, tmp_path):
    """``modiff export`` with its default exporter (torch.export + onnxscript): loads and matches torch."""
    from modiff.cli import main

    class Warnings(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.messages = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    seen, torch_onnx = Warnings(), logging.getLogger("torch.onnx")  # torch's loggers do not reach caplog
    torch_onnx.addHandler(seen)
    try:
        assert main(["export", str(trained_run), "--out", str(tmp_path)]) == 0
    finally:
        torch_onnx.removeHandler(seen)
    assert not [m for m in seen.messages if "torchvision" in m]  # no warnings about ops this model does not use
    assert json.loads((tmp_path / "manifest.json").read_text())["training"]["exporter"] == "dynamo"
    bundle = load_bundle(tmp_path)
    model, _, _ = load_run(trained_run)
    rng = np.random.default_rng(1)
    motion, control = rng.standard_normal((5, 10, 45), dtype=np.float32), rng.standard_normal((5, 20, 3), dtype=np.float32)
    y_s, step = rng.standard_normal((5, 10, 45), dtype=np.float32), np.array([1, 20, 5, 9, 14], np.int64)
    assert compare(bundle, model, motion, control, y_s, step) <= ATOL
    assert compare(bundle, model, motion[:1], control[:1], y_s[:1], step[:1]) <= ATOL


@pytest.mark.slow
def test_lstm_variant_exports_with_dynamo(tmp_path):
    """The TimeGrad-style LSTM encoder through the production exporter (the fast fixture uses torchscript)."""
    out = make_tiny_bundle(tmp_path, encoder="lstm", exporter="dynamo")
    assert json.loads((out / "manifest.json").read_text())["training"]["exporter"] == "dynamo"
    bundle = load_bundle(out)
    model, _ = torch_model(out)
    rng = np.random.default_rng(0)
    motion, control = rng.standard_normal((3, 10, 45), dtype=np.float32), rng.standard_normal((3, 20, 3), dtype=np.float32)
    y_s, step = rng.standard_normal((3, 10, 45), dtype=np.float32), np.array([1, 10, 20], np.int64)
    assert compare(bundle, model, motion, control, y_s, step) <= ATOL
