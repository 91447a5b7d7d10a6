"""The PyTorch reference sampler: window logic, the randomness contract, and parity with the runtime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.nn.reference_sampler import control_window, sample
from model.runtime.samplers import SamplerSpec
from model.runtime.schedule import NoiseSchedule, ScheduleConfig
from tests.fixtures.bundles import make_tiny_bundle
from tests.model.nn.test_export import torch_model

SCHEDULE = NoiseSchedule(ScheduleConfig(steps=20, beta_start=1e-3, beta_end=0.3))


class _Cfg:
    history_frames, horizon_frames = 4, 3


class AnalyticTorch(torch.nn.Module):
    """A perfect noise predictor for the target x0[k] = last history pose + future control k (dx) + bias.

    ``scale`` multiplies eps (1 = perfect); 0 gives eps = 0, whose samplers are easy to write by hand.
    """

    cfg = _Cfg()

    def __init__(self, schedule: NoiseSchedule, scale: float = 1.0):
        super().__init__()
        self.ab = torch.from_numpy(np.concatenate([[1.0], schedule.alpha_bars])).float()
        self.scale = scale

    def encode(self, motion, control):
        Th = self.cfg.history_frames
        x0 = motion[:, -1:, :] + control[:, Th:, :1] + 0.5  # (B, T_p, P)
        return {"x0": x0}

    def denoise(self, y_s, step, context):
        ab = self.ab[step].view(-1, 1, 1)
        return self.scale * (y_s - ab.sqrt() * context["x0"]) / (1 - ab).sqrt()


def test_control_window_repeats_the_last_control():
    hist = np.zeros((4, 3), np.float32)
    ctrl = np.arange(5 * 3, dtype=np.float32).reshape(5, 3)
    w = control_window(hist, ctrl, done=3, horizon=4)
    assert w.shape == (8, 3)
    np.testing.assert_array_equal(w[4:], ctrl[[3, 4, 4, 4]])


@pytest.mark.parametrize("name,steps", [("ddim", 5), ("ddim", 20), ("ddpm", 20)])
@pytest.mark.parametrize("frames_per_step", [1, 3])
def test_perfect_predictor_follows_the_autoregressive_window(name, steps, frames_per_step):
    """With a perfect predictor every loop lands on x0, so frames follow the window/commit rules exactly."""
    model = AnalyticTorch(SCHEDULE)
    P, N = 2, 8
    hist = np.full((4, P), 1.0, np.float32)
    hist_ctrl = np.zeros((4, 3), np.float32)
    ctrl = np.zeros((N, 3), np.float32)
    ctrl[:, 0] = np.arange(1, N + 1)
    out = sample(model, SCHEDULE, hist, hist_ctrl, ctrl, np.random.default_rng(0), SamplerSpec(name, steps), frames_per_step)
    want, last, done = [], hist[-1].copy(), 0
    while done < N:
        k = min(frames_per_step, N - done)
        block = [last + ctrl[min(done + j, N - 1), 0] + 0.5 for j in range(k)]
        want += block
        last, done = block[-1], done + k
    np.testing.assert_allclose(out, np.array(want), atol=1e-4)


def test_randomness_contract_draw_order():
    """y_S first, then (DDPM) one z before each update with s_prev > 0; the same generator is shared across steps."""
    model = AnalyticTorch(SCHEDULE, scale=0.0)  # eps = 0
    P, N, fps = 2, 5, 2
    hist, hist_ctrl, ctrl = np.zeros((4, P), np.float32), np.zeros((4, 3), np.float32), np.zeros((N, 3), np.float32)
    for name, steps in (("ddim", 4), ("ddpm", 20), ("ddpm", 6)):
        spec = SamplerSpec(name, steps)
        out = sample(model, SCHEDULE, hist, hist_ctrl, ctrl, np.random.default_rng(7), spec, fps)
        rng = np.random.default_rng(7)
        plan = spec.timesteps(SCHEDULE)
        prev = np.concatenate([plan[1:], [0]])
        want = []
        for _ in range(3):  # ceil(5 / 2) autoregressive steps
            y = rng.standard_normal((3, P), dtype=np.float32)
            for s, sp in zip(plan, prev):
                ab, ab_prev = SCHEDULE.alpha_bar(s), SCHEDULE.alpha_bar(sp)
                if name == "ddim":
                    y = np.sqrt(ab_prev) * y / np.sqrt(ab)
                else:
                    a = ab / ab_prev
                    y = y / np.sqrt(a)
                    if sp > 0:
                        y = y + np.sqrt(1 - a) * rng.standard_normal((3, P), dtype=np.float32)
            want.append(y[:fps])
        np.testing.assert_allclose(out, np.concatenate(want)[:N], rtol=1e-5, atol=1e-5, err_msg=f"{name} {steps}")


def test_batched_rows_equal_separate_requests():
    model = AnalyticTorch(SCHEDULE, scale=0.7)  # imperfect: the result depends on the noise
    rng = np.random.default_rng(0)
    hist = rng.standard_normal((2, 4, 2)).astype(np.float32)
    hctl = rng.standard_normal((2, 4, 3)).astype(np.float32)
    ctrl = rng.standard_normal((2, 6, 3)).astype(np.float32)
    spec = SamplerSpec("ddpm", 20)
    both = sample(model, SCHEDULE, hist, hctl, ctrl, [np.random.default_rng(1), np.random.default_rng(2)], spec, 2)
    for b, seed in enumerate((1, 2)):
        one = sample(model, SCHEDULE, hist[b], hctl[b], ctrl[b], np.random.default_rng(seed), spec, 2)
        np.testing.assert_allclose(both[b], one, atol=1e-6)


def test_argument_errors():
    model = AnalyticTorch(SCHEDULE)
    hist, hctl, ctrl = np.zeros((4, 2), np.float32), np.zeros((4, 3), np.float32), np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="frames_per_step"):
        sample(model, SCHEDULE, hist, hctl, ctrl, np.random.default_rng(0), frames_per_step=4)
    with pytest.raises(ValueError, match="history"):
        sample(model, SCHEDULE, hist[:2], hctl[:2], ctrl, np.random.default_rng(0))
    with pytest.raises(ValueError, match="sampler.steps"):
        sample(model, SCHEDULE, hist, hctl, ctrl, np.random.default_rng(0), SamplerSpec("ddim", 50))


@pytest.fixture(scope="module", params=["transformer", "lstm"])
def tiny_bundle(request, tmp_path_factory) -> Path:
    return make_tiny_bundle(tmp_path_factory.mktemp(f"ref_{request.param}"), encoder=request.param)


@pytest.mark.parametrize("name,steps,frames_per_step", [("ddpm", 20, 1), ("ddim", 5, 3), ("ddpm", 7, 10)])
def test_matches_the_onnx_runtime_with_the_same_seed(tiny_bundle, name, steps, frames_per_step):
    """Reference sampler (torch) == model.runtime.synthesis.generate (onnxruntime) for one seed."""
    from model.runtime.bundle import load_bundle
    from model.runtime.synthesis import generate

    bundle = load_bundle(tiny_bundle)
    model, cfg = torch_model(tiny_bundle)
    norm = bundle.normalization
    rng = np.random.default_rng(3)
    P = bundle.pose_dim
    hist = norm.denormalize_pose(rng.standard_normal((12, P)).astype(np.float32))  # raw poses, 12 >= T_h
    hctl = norm.denormalize_control(rng.standard_normal((12, 3)).astype(np.float32))
    ctrl = norm.denormalize_control(rng.standard_normal((7, 3)).astype(np.float32))
    spec = SamplerSpec(name, steps)
    got = generate(bundle, hist, hctl, ctrl, seed=11, sampler=spec, frames_per_step=frames_per_step).frames
    ref = sample(model, bundle.schedule, norm.normalize_pose(hist), norm.normalize_control(hctl), norm.normalize_control(ctrl),
                 np.random.default_rng(np.random.PCG64(11)), spec, frames_per_step)
    assert got.shape == (7, P)
    np.testing.assert_allclose(got, norm.denormalize_pose(ref), atol=1e-4)
