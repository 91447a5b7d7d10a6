"""A run split into parts of bounded size (GPU machine -> here) and joined back, and the time box."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from model.nn.config import get_preset
from model.nn.export import load_run
from model.nn.parts import INDEX, join, split
from model.nn.train import steps_within, train

ROOT = Path(__file__).resolve().parents[3]
DATA = ROOT / "data" / "prepared" / "humanoid3d.npz"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny-ema")
    cfg = get_preset("tiny").replace(train={"max_steps": 20, "ema_decay": 0.9})
    train(cfg, DATA, out, threads=1, progress=False)
    return out


def test_parts_are_bounded_and_join_to_the_ema_weights(tiny_run, tmp_path):
    files = split(tiny_run, tmp_path / "parts", max_bytes=20_000)
    parts = [f for f in files if f.name != INDEX]
    assert len(parts) > 1 and all(f.stat().st_size <= 20_000 for f in parts)
    index = json.loads((tmp_path / "parts" / INDEX).read_text())
    assert index["weights"] == "ema" and index["step"] == 20
    join(tmp_path / "parts", tmp_path / "joined")
    model, cfg, ck = load_run(tmp_path / "joined")
    ref = torch.load(tiny_run / "checkpoint.pt", map_location="cpu", weights_only=True)
    for k, v in ref["ema"].items():  # the exported weights are the EMA ones, bit for bit
        assert torch.equal(model.state_dict()[k], v), k
    assert "optimizer" not in ck and ck["config"] == ref["config"] and ck["normalization"] == ref["normalization"]


def test_join_refuses_a_changed_part(tiny_run, tmp_path):
    split(tiny_run, tmp_path / "parts", max_bytes=20_000)
    p = tmp_path / "parts" / "checkpoint.part001"
    data = bytearray(p.read_bytes())
    data[10] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        join(tmp_path / "parts", tmp_path / "joined")


def test_time_box_fits_the_remaining_steps():
    # 30 steps took 60 s (2 s/step) of a 9-minute box: 480 s left -> 240 more steps
    assert steps_within(540.0, 60.0, 30, 30, 10**6) == 270
    assert steps_within(540.0, 60.0, 30, 30, 100) == 100  # never beyond the configured length
    assert steps_within(50.0, 60.0, 30, 30, 10**6) == 31  # over the box already: one more step, then stop


def test_gpu_script_writes_parts_that_join_into_an_exportable_run(tmp_path):
    """scripts/train_gpu.sh end to end (on the CPU, tiny preset, a 6-second box): bounded parts,
    the log, and a joined run that loads."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, MODIFF_GPU_SCRIPT_ALLOW_CPU="1", GPU_BATCH_FACTOR="1", PYTHON=sys.executable,
               RUN_DIR=str(tmp_path / "run"))
    p = subprocess.run(["bash", str(ROOT / "scripts" / "train_gpu.sh"), str(tmp_path / "out"), "0.1", "tiny",
                        "--threads", "1"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = tmp_path / "out"
    assert (out / "train.log").is_file() and "time limit 0.1 min" in (out / "train.log").read_text()
    assert all(f.stat().st_size <= 16 * 1024 * 1024 for f in out.glob("checkpoint.part*"))
    join(out, tmp_path / "joined")
    _, cfg, ck = load_run(tmp_path / "joined")
    assert cfg.preset == "tiny" and cfg.train.autocast == "bf16" and ck["step"] == ck["total_steps"] >= 30
