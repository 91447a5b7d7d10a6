"""Training on real clips: the CLI, checkpoints, exact resume, determinism, the schedule, the split."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.clips import augment
from model.data.dataset import load_prepared, save_prepared
from model.runtime.normalization import Normalization
from model.nn.config import Config, get_preset
from model.nn.data import Windows, hold_future_controls
from model.nn.run_dir import CHECKPOINT, LOG_FILE
from model.nn.train import BRANCH_CHECKPOINT, Dist, Trainer, lr_at, train
from model.runtime.schedule import NoiseSchedule

ROOT = Path(__file__).resolve().parents[3]


def tiny(steps: int = 30, **train) -> Config:
    return get_preset("tiny").replace(train={"max_steps": steps, "eval_every": 10, "checkpoint_every": 10, **train})


def load(run: Path) -> dict:
    return torch.load(run / CHECKPOINT, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def straight_run(real_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("straight")
    train(tiny(), real_data, out, threads=1, progress=False)
    return out


def test_tiny_cli_run_writes_a_complete_checkpoint(real_data, tmp_path):
    from modiff.cli import main

    rc = main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(tmp_path / "run"), "--threads", "1",
               "--no-progress"])
    assert rc == 0
    ck = load(tmp_path / "run")
    cfg = Config.from_dict(ck["config"])
    assert cfg == get_preset("tiny").replace(model={"pose_dim": 45})
    assert ck["step"] == cfg.train.max_steps == 40
    assert set(ck["normalization"]) == {"pose_mean", "pose_std", "control_mean", "control_std"}
    assert ck["skeleton"]["name"] == "humanoid3d" and ck["fps"] == 20.0
    assert ck["data"]["file"] == real_data.name
    assert "humanoid3d_long_walk1.txt" in ck["data"]["sources"]
    assert all("/" not in s for s in ck["data"]["sources"])
    assert ck["optimizer"]["state"] and set(ck["rng"]) == {"torch", "noise", "hold", "window_epoch_start", "cuda"}
    assert ck["seconds"] > 0 and ck["history"]["val"]
    log = (tmp_path / "run" / LOG_FILE).read_text()
    assert "validation loss" in log and "checkpoint: step 40" in log


def test_progress_bar_shows_the_latest_validation_loss(real_data, tmp_path, capsys):
    summary = train(tiny(steps=20), real_data, tmp_path, threads=1, progress=True)
    vals = summary["history"]["val"]
    assert [v[0] for v in vals] == [10, 20] and vals[0][1] != vals[1][1]
    shown = capsys.readouterr().err.rsplit("val=", 1)[1][:6]  # the bar's last line, as it stays on screen
    assert shown == f"{vals[-1][1]:.4f}"


def test_training_uses_the_numpy_schedule(real_data, tmp_path):
    cfg = tiny()
    tr = Trainer(cfg, load_prepared(real_data), real_data.name, tmp_path, Dist(), progress=False)
    want = torch.from_numpy(NoiseSchedule(cfg.diffusion.schedule).alpha_bars).to(torch.float32)
    assert torch.equal(tr.alpha_bars, want)
    assert tr.schedule.to_dict() == cfg.diffusion.schedule.to_dict()


def test_split_by_segment_and_normalizer_on_augmented_training_clips(real_data, tmp_path):
    data = load_prepared(real_data)
    tr = Trainer(tiny(), data, real_data.name, tmp_path, Dist(), progress=False)
    idx = tr.splits.indices
    segs = {k: set(data.segment[v].tolist()) for k, v in idx.items()}
    assert segs["train"] and segs["val"] and segs["test"]
    assert not (segs["train"] & segs["val"]) and not (segs["train"] & segs["test"]) and not (segs["val"] & segs["test"])
    want = Normalization.fit(augment(data.clips[idx["train"]], data.skeleton), data.skeleton.pose_dim)
    np.testing.assert_allclose(tr.splits.normalization.pose_std, want.pose_std)
    assert len(tr.splits.train) == 4 * len(idx["train"])  # originals, mirrored, reversed, both


def test_windows_follow_the_contract():
    clips = np.arange(2 * 30 * 8, dtype=np.float32).reshape(2, 30, 8)  # P = 5, control 3
    w = Windows(clips, pose_dim=5, history=4, horizon=3)
    assert len(w) == 2 * (30 - 7 + 1)
    k = int(np.flatnonzero((w.pairs[:, 0] == 1) & (w.pairs[:, 1] == 6))[0])
    motion, control, y0 = w.get(np.array([k]))
    np.testing.assert_array_equal(motion[0].numpy(), clips[1, 6:10, :5])
    np.testing.assert_array_equal(control[0].numpy(), clips[1, 6:13, 5:])
    np.testing.assert_array_equal(y0[0].numpy(), clips[1, 10:13, :5])


def test_loss_falls_on_real_data(real_data, tmp_path):
    summary = train(tiny(steps=150, eval_every=25, log_every=25), real_data, tmp_path, threads=1, progress=False)
    val = [v for _, v in summary["history"]["val"]]
    tr_loss = [v for _, v in summary["history"]["train"]]
    assert val[-1] < 0.85 * val[0], val
    assert tr_loss[-1] < 0.85 * tr_loss[0], tr_loss


def test_resume_continues_exactly(real_data, straight_run, tmp_path):
    """Stopping at step 15 and resuming gives the weights of an uninterrupted run, bit for bit."""
    from modiff.cli import main

    train(tiny(), real_data, tmp_path, threads=1, progress=False, until=15)
    assert load(tmp_path)["step"] == 15
    rc = main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(tmp_path), "--resume", "--threads", "1",
               "--max-steps", "30", "--no-progress"])
    assert rc == 0
    a, b = load(straight_run), load(tmp_path)
    assert b["step"] == 30
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert a["history"]["val"] == b["history"]["val"]


def test_hold_future_controls_cuts_and_holds_as_a_stream_pads():
    """p = 1: every window keeps its history and k of its T_p future controls (k in 0 .. T_p - 1,
    each drawn), the rest repeat the last kept one; p = 0 changes nothing."""
    T_h, T_p, B = 4, 5, 400
    control = torch.arange(B * (T_h + T_p) * 3, dtype=torch.float32).reshape(B, T_h + T_p, 3)
    g = torch.Generator().manual_seed(0)
    out = hold_future_controls(control, T_h, 1.0, g)
    ks = []
    for b in range(B):
        k = next(k for k in range(T_p + 1) if k == T_p or not torch.equal(out[b, T_h + k], control[b, T_h + k]))
        assert k < T_p  # something was held
        assert torch.equal(out[b, :T_h + k], control[b, :T_h + k])
        assert torch.equal(out[b, T_h + k:], control[b, T_h + k - 1].expand(T_p - k, 3))
        ks.append(k)
    assert set(ks) == set(range(T_p))  # every cut, the prefetch's k = 0 included
    assert torch.equal(hold_future_controls(control, T_h, 0.0, g), control)
    half = hold_future_controls(control, T_h, 0.5, g)
    changed = (half != control).any(dim=(1, 2)).float().mean()
    assert 0.35 < changed < 0.65


def test_hold_future_trains_resumes_exactly_and_changes_the_run(real_data, straight_run, tmp_path):
    """A resumed run with --hold-future gives the weights of the same run uninterrupted (its draws
    are checkpointed), and differs from the run without it."""
    from modiff.cli import main

    whole = tmp_path / "whole"
    train(tiny(hold_future=0.5), real_data, whole, threads=1, progress=False)
    part = tmp_path / "part"
    train(tiny(hold_future=0.5), real_data, part, threads=1, progress=False, until=15)
    assert main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(part), "--resume", "--threads",
                 "1", "--max-steps", "30", "--no-progress"]) == 0
    a, b, plain = load(whole), load(part), load(straight_run)
    assert b["config"]["train"]["hold_future"] == 0.5
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert any(not torch.equal(a["model"][k], plain["model"][k]) for k in a["model"])
    # a fine-tune of a finished run on held future controls: --resume --hold-future
    import shutil

    tune = tmp_path / "tune"
    shutil.copytree(straight_run, tune)
    assert main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(tune), "--resume", "--threads",
                 "1", "--max-steps", "32", "--hold-future", "0.7", "--no-progress"]) == 0
    assert load(tune)["step"] == 32 and load(tune)["config"]["train"]["hold_future"] == 0.7


def test_no_dropout_ablation_branches_from_the_dropout_start(real_data, straight_run, tmp_path):
    """Until p_d first rises the two runs are one: the branch checkpoint resumed with --no-dropout
    equals a no-dropout run from scratch."""
    import shutil

    from modiff.cli import main

    branch = torch.load(straight_run / BRANCH_CHECKPOINT, weights_only=True)
    assert branch["step"] == 15  # dropout starts at half of the 30 steps
    (tmp_path / "branch").mkdir()
    shutil.copy(straight_run / BRANCH_CHECKPOINT, tmp_path / "branch" / CHECKPOINT)
    common = ["--data", str(real_data), "--threads", "1", "--no-progress", "--no-dropout"]
    assert main(["train", "--out", str(tmp_path / "branch"), "--resume", *common]) == 0
    assert main(["train", "--preset", "tiny", "--max-steps", "30", "--out", str(tmp_path / "scratch"), *common]) == 0
    a, b = load(tmp_path / "branch"), load(tmp_path / "scratch")
    assert Config.from_dict(a["config"]).dropout.enabled is False and a["step"] == b["step"] == 30
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_deterministic_with_a_seed(real_data, straight_run, tmp_path):
    train(tiny(), real_data, tmp_path / "same", threads=1, progress=False)
    train(tiny(seed=1), real_data, tmp_path / "other", threads=1, progress=False)
    a, same, other = load(straight_run), load(tmp_path / "same"), load(tmp_path / "other")
    assert all(torch.equal(a["model"][k], same["model"][k]) for k in a["model"])
    assert not all(torch.equal(a["model"][k], other["model"][k]) for k in a["model"])


def test_flags_no_dropout_lstm_epochs(real_data, tmp_path):
    from modiff.cli import main

    rc = main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(tmp_path), "--no-dropout", "--encoder",
               "lstm", "--epochs", "1", "--batch-size", "512", "--seed", "3", "--threads", "1", "--no-progress"])
    assert rc == 0
    ck = load(tmp_path)
    cfg = Config.from_dict(ck["config"])
    assert cfg.dropout.enabled is False and cfg.model.encoder == "lstm" and cfg.train.seed == 3
    assert cfg.train.max_steps == 0 and cfg.train.epochs == 1 and ck["epoch"] == 1
    assert ck["step"] == ck["total_steps"] > 0


def test_lr_schedule():
    cfg = get_preset("cpu")
    t = cfg.train
    assert lr_at(cfg, 0, 4000) == pytest.approx(t.lr / t.warmup_steps)
    assert lr_at(cfg, t.warmup_steps, 4000) == pytest.approx(t.lr)
    assert lr_at(cfg, 4000, 4000) == pytest.approx(t.lr * t.min_lr_ratio)
    paper = get_preset("paper")
    assert lr_at(paper, 0, 10) == lr_at(paper, 9, 10) == 5e-5 and paper.train.batch_size == 64


@pytest.mark.slow
def test_torchrun_two_processes(real_data, tmp_path):
    """DistributedDataParallel over 2 CPU processes (gloo) trains and writes one checkpoint."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "modiff.cli",
           "train", "--preset", "tiny", "--data", str(real_data), "--out", str(tmp_path), "--max-steps", "6",
           "--threads", "1", "--no-progress"]
    res = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    ck = load(tmp_path)
    assert ck["step"] == 6
