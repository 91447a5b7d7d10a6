"""The MoGlow baseline: an exact, invertible flow; its data dropout; training; the rollout; the eval source."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.dataset import load_prepared
from model.nn.moglow import MoGlow, pose_history_dropout, sample, sequence_inputs
from model.nn.moglow_config import FlowConfig, MoGlowConfig, get_preset
from model.nn.moglow_train import BEST, MoGlowTrainer, constant_dims, load_moglow_run, lr_at, train
from model.nn.run_dir import CHECKPOINT, LOG_FILE
from model.runtime.rollout import make_rng

# real_data and the one-thread guard come from tests/model/nn/conftest.py


def tiny(steps: int = 40, **train_changes) -> MoGlowConfig:
    return get_preset("tiny").replace(train={"max_steps": steps, **train_changes})


@pytest.fixture(scope="module")
def tiny_run(real_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("moglow")
    train(tiny(), real_data, out, threads=1, progress=False)
    return out


def random_flow(cfg: FlowConfig, seed: int = 0, dtype=torch.float32) -> MoGlow:
    """A flow whose couplings are not the identity (the zero-initialised output is perturbed), ActNorm initialised."""
    torch.manual_seed(seed)
    model = MoGlow(cfg).to(dtype)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    model.train()
    model(torch.randn(4, 6, cfg.x_dim, dtype=dtype) * 2 + 1, torch.randn(4, 6, cfg.cond_dim, dtype=dtype))  # ActNorm init
    return model.eval()


SMALL = FlowConfig(pose_dim=7, history_frames=3, control_frames=4, flow_steps=3, hidden=6, constant_dims=(0, 2))


# ----------------------------------------------------------------------------------- the flow


def test_forward_then_reverse_returns_the_input():
    model = random_flow(SMALL)
    x = torch.randn(5, 8, SMALL.x_dim) * 1.5
    cond = torch.randn(5, 8, SMALL.cond_dim)
    with torch.no_grad():
        z, _, state_f = model(x, cond)
        back, state_r = model.reverse(z, cond)
    assert (z - x).abs().max() > 0.1  # the flow does something
    assert (back - x).abs().max() < 1e-4
    # frame by frame with the LSTM state carried along (as sampling runs) gives the same frames and states
    state, frames = None, []
    with torch.no_grad():
        for t in range(x.shape[1]):
            f, state = model.reverse(z[:, t : t + 1], cond[:, t : t + 1], state)
            frames.append(f)
    assert (torch.cat(frames, 1) - x).abs().max() < 1e-4
    for (h1, c1), (h2, c2), (h3, c3) in zip(state_f, state_r, state):
        assert torch.allclose(h1, h2, atol=1e-5) and torch.allclose(c1, c3, atol=1e-5)


def test_log_determinant_matches_the_brute_force_jacobian():
    model = random_flow(SMALL, seed=3, dtype=torch.float64)
    T, C = 3, SMALL.x_dim
    x = torch.randn(1, T, C, dtype=torch.float64)
    cond = torch.randn(1, T, SMALL.cond_dim, dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda v: model(v.view(1, T, C), cond)[0].reshape(-1), x.reshape(-1))
    sign, logabs = torch.linalg.slogdet(jac)  # (T C, T C): block lower-triangular in time through the LSTM
    with torch.no_grad():
        _, logdet, _ = model(x, cond)
        z = model(x, cond)[0]
    assert sign != 0
    assert abs(float(logabs) - float(logdet[0])) < 1e-6
    # the NLL is the change of variables: -log N(z; 0, I) - log|det|
    expected = 0.5 * (z.pow(2).sum() + T * C * np.log(2 * np.pi)) - logabs
    with torch.no_grad():
        assert abs(float(model.nll(x, cond)[0]) - float(expected)) < 1e-6


def test_zero_initialised_couplings_start_at_the_published_scale():
    model = MoGlow(SMALL).eval()
    x = torch.randn(2, 4, SMALL.x_dim)
    cond = torch.randn(2, 4, SMALL.cond_dim)
    for step in model.steps:
        out, logdet, _ = step.coupling(x, cond, None)
        c1 = step.coupling.c1
        assert torch.equal(out[..., :c1], x[..., :c1])
        torch.testing.assert_close(out[..., c1:], x[..., c1:] * (torch.sigmoid(torch.tensor(2.0)) + 1e-6))


def test_invconv_is_lu_parameterised_with_a_rotation_at_init():
    model = MoGlow(SMALL)
    for step in model.steps:
        w = step.invconv.weight().detach().double()
        torch.testing.assert_close(w @ w.T, torch.eye(w.shape[0], dtype=torch.float64), atol=1e-5, rtol=0)
        assert abs(float(step.invconv.log_s.detach().sum())) < 1e-5  # |det W| = 1 at init
        assert {"l", "u", "log_s"} <= {n for n, _ in step.invconv.named_parameters()}


# ---------------------------------------------------------------------------- conditioning


def test_sequence_inputs_condition_each_frame_on_its_previous_poses_and_controls():
    cfg = FlowConfig(pose_dim=2, history_frames=3, control_frames=4, flow_steps=1, hidden=2)
    F = 7
    poses = torch.arange(F, dtype=torch.float32)[None, :, None].repeat(1, 1, 2) * torch.tensor([1.0, 100.0])
    controls = torch.arange(F, dtype=torch.float32)[None, :, None].repeat(1, 1, 3) + torch.tensor([0.0, 0.1, 0.2])
    x, hist, ctrl = sequence_inputs(poses, controls, cfg)
    assert x.shape == (1, 4, 2) and hist.shape == (1, 4, 6) and ctrl.shape == (1, 4, 12)
    for j, t in enumerate(range(3, F)):  # target frame t
        assert x[0, j].tolist() == [t, 100 * t]
        assert hist[0, j].tolist() == [v for f in (t - 3, t - 2, t - 1) for v in (f, 100 * f)]
        np.testing.assert_allclose(ctrl[0, j].numpy(), [f + d for f in range(t - 3, t + 1) for d in (0, 0.1, 0.2)], atol=1e-6)


def test_dropout_touches_only_the_pose_history(real_data, tmp_path):
    trainer = MoGlowTrainer(tiny(batch_size=64), load_prepared(real_data), "h.npz", tmp_path, progress=False)
    f = trainer.cfg.flow
    idx = np.arange(64)
    x0, clean = trainer._batch(idx, 0.0)
    x1, dropped = trainer._batch(idx, 0.7)
    assert torch.equal(x0, x1)  # the targets are never touched
    n_hist = f.pose_dim * f.history_frames
    assert torch.equal(clean[..., n_hist:], dropped[..., n_hist:])  # nor the controls
    B, L, _ = clean.shape
    c = clean[..., :n_hist].reshape(B, L, f.history_frames, f.pose_dim)
    d = dropped[..., :n_hist].reshape(B, L, f.history_frames, f.pose_dim)
    kept = (d == c).all(-1)
    zeroed = (d == 0).all(-1)
    assert bool((kept | zeroed).all())  # whole previous poses, nothing in between
    rate = float((zeroed & ~kept).float().mean())
    assert abs(rate - 0.7) < 0.03, rate  # 64 x 10 x 10 slots
    assert torch.equal(pose_history_dropout(clean[..., :n_hist], 0.0, f.pose_dim, None), clean[..., :n_hist])


def test_constant_pose_values_are_left_out_of_the_flow(real_data, tmp_path):
    data = load_prepared(real_data)
    trainer = MoGlowTrainer(tiny(), data, "h.npz", tmp_path, progress=False)
    # the representation pins the root's own horizontal position to 0: x0 and z0
    assert trainer.cfg.flow.constant_dims == (0, 2)
    assert trainer.cfg.flow.x_dim == data.skeleton.pose_dim - 2
    assert constant_dims(np.ones((2, 5, 4)), 3) == (0, 1, 2)


# --------------------------------------------------------------------------------- training


def test_noam_schedule_warms_up_then_decays_to_the_floor():
    cfg = get_preset("paper")
    assert lr_at(cfg, 0) == pytest.approx(1e-3 / 1000)
    assert lr_at(cfg, 999) == pytest.approx(1e-3)
    assert lr_at(cfg, 3999) == pytest.approx(1e-3 * 0.5)
    assert lr_at(cfg, 79999) == pytest.approx(1e-3 * (1000 / 80000) ** 0.5)  # 1.1e-4 at the published end
    assert lr_at(cfg, 199999) == pytest.approx(1e-4)  # sqrt(1000 / 200000) * 1e-3 < 1e-4: floored


def test_published_sizes_in_the_paper_preset():
    cfg = get_preset("paper")
    f, t = cfg.flow, cfg.train
    assert (f.flow_steps, f.hidden, f.lstm_layers, f.history_frames, f.control_frames) == (16, 512, 2, 10, 11)
    assert f.cond_dim == 63 * 10 + 3 * 11
    assert (t.batch_size, t.lr, t.max_steps, t.pose_dropout, cfg.eps_std) == (100, 1e-3, 80000, 0.7, 1.0)
    assert MoGlowConfig.from_dict(cfg.to_dict()) == cfg


def test_tiny_training_lowers_the_validation_nll(real_data, tmp_path):
    trainer = MoGlowTrainer(tiny(60), load_prepared(real_data), "h.npz", tmp_path, progress=False)
    before = trainer.validate()
    trainer.fit()
    after = trainer.validate()
    assert np.isfinite(before) and after < before - 0.1, (before, after)
    vals = [v for _, v in trainer.history["val"]]
    assert vals[-1] < vals[0]


def test_training_is_deterministic_with_a_seed_and_resumes_exactly(real_data, tmp_path):
    a, b, c, r = (tmp_path / n for n in "abcr")
    train(tiny(), real_data, a, threads=1, progress=False)
    train(tiny(), real_data, b, threads=1, progress=False)
    train(tiny(seed=1), real_data, c, threads=1, progress=False)
    train(tiny(), real_data, r, threads=1, progress=False, until=20)  # interrupted at step 20
    train(tiny(), real_data, r, resume=True, threads=1, progress=False)
    ck = {n: torch.load(p / CHECKPOINT, map_location="cpu", weights_only=True) for n, p in zip("abcr", (a, b, c, r))}
    for name in ck["a"]["model"]:
        assert torch.equal(ck["a"]["model"][name], ck["b"]["model"][name]), name
        assert torch.equal(ck["a"]["model"][name], ck["r"]["model"][name]), name
    assert ck["a"]["history"] == ck["b"]["history"] == ck["r"]["history"]
    assert any(not torch.equal(ck["a"]["model"][k], ck["c"]["model"][k]) for k in ck["a"]["model"])


def test_cli_trains_moglow_and_logs_the_nll(real_data, tmp_path):
    from modiff.cli import main

    out = tmp_path / "run"
    rc = main(["train", "--model", "moglow", "--preset", "tiny", "--data", str(real_data), "--out", str(out),
               "--threads", "1", "--max-steps", "20", "--no-dropout", "--no-progress"])
    assert rc == 0
    text = (out / LOG_FILE).read_text()
    assert "training MoGlow tiny" in text and "validation nll" in text and "nats/dim" in text
    model, cfg, ck = load_moglow_run(out)
    assert ck["step"] == 20 and cfg.train.pose_dropout == 0.0 and cfg.flow.pose_dim == 45
    assert main(["train", "--model", "moglow", "--encoder", "lstm", "--data", str(real_data), "--out", str(out)]) == 2
    modiff = tmp_path / "modiff"
    assert main(["train", "--preset", "tiny", "--data", str(real_data), "--out", str(modiff), "--threads", "1",
                 "--max-steps", "2", "--no-progress"]) == 0
    assert main(["train", "--model", "moglow", "--resume", "--data", str(real_data), "--out", str(modiff)]) == 2
    with pytest.raises(ValueError, match="not a MoGlow checkpoint"):
        load_moglow_run(modiff)


def test_best_pt_holds_the_lowest_validation_nll_and_loads(real_data, tmp_path):
    """Early stopping: best.pt is rewritten only when a validation NLL beats every earlier one,
    survives a resume, and ``load_moglow_run`` reads it as a run."""
    trainer = MoGlowTrainer(tiny(), load_prepared(real_data), "h.npz", tmp_path, progress=False)
    for step, val in ((20, 3.0), (40, 2.0), (60, 2.5)):
        trainer.step = step
        trainer.save_if_best(val)
    _, _, ck = load_moglow_run(tmp_path / BEST)
    assert ck["step"] == 40 and ck["best_val"] == 2.0
    trainer.save()
    resumed = MoGlowTrainer(tiny(), load_prepared(real_data), "h.npz", tmp_path, progress=False)
    resumed.load(torch.load(tmp_path / CHECKPOINT, weights_only=True))
    resumed.step = 80
    resumed.save_if_best(2.2)  # worse than step 40's: best.pt stays
    assert load_moglow_run(tmp_path / BEST)[2]["step"] == 40
    resumed.save_if_best(1.5)
    assert load_moglow_run(tmp_path / BEST)[2]["step"] == 80


# ---------------------------------------------------------------------------------- sampling


def test_rollout_is_per_row_seeded_and_batch_independent(tiny_run):
    model, cfg, _ = load_moglow_run(tiny_run)
    rng = np.random.default_rng(0)
    hist = rng.standard_normal((3, 10, 45)).astype(np.float32)
    ctl = rng.standard_normal((3, 10 + 12, 3)).astype(np.float32)
    seeds = [5, 6, 7]
    out = sample(model, hist, ctl, [make_rng(s) for s in seeds])
    assert out.shape == (3, 12, 45) and np.isfinite(out).all()
    assert (out[..., list(cfg.flow.constant_dims)] == 0).all()
    again = sample(model, hist, ctl, [make_rng(s) for s in seeds])
    np.testing.assert_array_equal(out, again)
    alone = sample(model, hist[1:2], ctl[1:2], [make_rng(6)])
    np.testing.assert_allclose(alone[0], out[1], atol=1e-5)
    other = sample(model, hist, ctl, [make_rng(s + 100) for s in seeds])
    assert np.abs(other - out).max() > 1e-3
    cold = sample(model, hist, ctl, [make_rng(s) for s in seeds], eps_std=0.5)
    assert np.abs(cold - out).max() > 1e-3


def test_eval_source_gives_frames_in_data_units_for_the_protocol(tiny_run, real_data):
    from model.eval import protocol as P
    from model.eval.moglow_source import MoGlowSource
    from model.eval.sources import Setting

    src = MoGlowSource(tiny_run, "MoGlow")
    test = P.load_test_set(real_data, max_clips=2)
    T_h = src.history_frames
    poses, controls = test.poses[:, : T_h + 15], test.controls[:, : T_h + 15]
    seeds = np.array([1, 2])
    out = src.generate(poses[:, :T_h], controls, seeds, Setting())
    assert out.shape == (2, 15, 45) and np.isfinite(out).all()
    np.testing.assert_allclose(out[..., 0], src.pose_mean[0], atol=1e-6)  # constant root x at its mean
    assert 0.3 < np.median(out[..., 1]) < 2.0  # the root's height in metres, as the data
    np.testing.assert_array_equal(src.generate(poses[:, :T_h], controls, seeds, Setting("ddim", 10)), out)
    result = P.evaluate(test, [src], [Setting("ddim", 10)], P.Protocol(seeds=2, horizon=15), progress=False)
    entry = result.report["settings"][0]
    row = entry["incomplete"]["rows"][1]
    assert row["model"] == "MoGlow" and row["metrics"]["rmse_re"]["mean"] is None
    assert row["metrics"]["rmse_ge"]["mean"] > 0
    assert result.report["models"][0]["kind"] == "moglow"
