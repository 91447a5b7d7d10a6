"""DDPM / DDIM updates: plans, the paper's Algorithm 2 by hand, perfect-predictor recovery."""

import math

import numpy as np
import pytest

from model.runtime.samplers import DDIMSampler, SamplerSpec, as_sampler, ddpm_step, next_steps, predict_x0
from model.runtime.schedule import NoiseSchedule, ScheduleConfig

SCHED = NoiseSchedule()
COSINE = NoiseSchedule(ScheduleConfig(steps=40, kind="cosine"))


def perfect_eps(schedule, y, x0, s):
    ab = schedule.alpha_bar(s).reshape(-1, *([1] * (y.ndim - 1)))
    return (y - np.sqrt(ab) * x0) / np.sqrt(1 - ab)


def test_full_plan_is_every_step():
    plan = SamplerSpec("ddpm", 100).timesteps(SCHED)
    np.testing.assert_array_equal(plan, np.arange(100, 0, -1))
    np.testing.assert_array_equal(next_steps(plan), np.arange(99, -1, -1))


@pytest.mark.parametrize("n", [2, 3, 7, 10, 20, 33, 50, 99])
def test_strided_plans_include_S_and_1(n):
    plan = SamplerSpec("ddim", n).timesteps(SCHED)
    assert len(plan) == n
    assert plan[0] == 100 and plan[-1] == 1
    assert np.all(np.diff(plan) < 0)
    assert plan.dtype == np.int64


def test_one_step_plan_starts_from_pure_noise():
    np.testing.assert_array_equal(SamplerSpec("ddim", 1).timesteps(SCHED), [100])
    np.testing.assert_array_equal(next_steps(np.array([100])), [0])


@pytest.mark.parametrize("spec", [SamplerSpec("ddim", 0), SamplerSpec("ddim", 101), SamplerSpec("euler", 10)])
def test_invalid_specs(spec):
    with pytest.raises(ValueError):
        spec.timesteps(SCHED)


def test_as_sampler():
    assert as_sampler({"name": "ddim", "steps": 5}) == SamplerSpec("ddim", 5)
    assert as_sampler(None) is None
    with pytest.raises(TypeError):
        as_sampler("ddim")


@pytest.mark.parametrize("schedule", [SCHED, COSINE])
@pytest.mark.parametrize("n", [1, 2, 5, 17, "full"])
def test_ddim_with_perfect_predictor_recovers_x0(schedule, n):
    sampler = DDIMSampler(schedule, schedule.steps if n == "full" else n)  # an eps-predicting decoder
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=(3, 4, 5))
    y = rng.standard_normal(x0.shape)
    for s, sp in zip(sampler.timesteps(), sampler.next_steps()):
        ss, spp = np.full(3, s), np.full(3, sp)
        y = sampler.step(y, perfect_eps(schedule, y, x0, ss), ss, spp).astype(np.float64)
    np.testing.assert_allclose(y, x0, atol=2e-5)


def test_ddpm_step_is_algorithm_2():
    """y_{s-1} = (y_s - beta_s / sqrt(1 - a_bar_s) eps) / sqrt(alpha_s) + sqrt(beta_s) z, z = 0 at s = 1."""
    betas = np.linspace(1e-4, 0.1, 100)
    rng = np.random.default_rng(2)
    for s in (100, 57, 2, 1):
        a_bar = np.prod(1 - betas[:s])
        y, eps, z = (rng.standard_normal((1, 6)) for _ in range(3))
        expected = (y - betas[s - 1] / math.sqrt(1 - a_bar) * eps) / math.sqrt(1 - betas[s - 1])
        if s > 1:
            expected = expected + math.sqrt(betas[s - 1]) * z
        got = ddpm_step(SCHED, y, eps, np.array([s]), np.array([s - 1]), z)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_ddpm_mean_with_exact_noise_is_the_posterior_mean():
    """With eps the true noise, the DDPM mean is mu_tilde(y_s, y_0) of the paper (eq. 7)."""
    rng = np.random.default_rng(3)
    x0 = rng.normal(size=(1, 8))
    for s in (80, 10, 2):
        ab, ab_prev, beta = SCHED.alpha_bar(s), SCHED.alpha_bar(s - 1), SCHED.betas[s - 1]
        y = SCHED.add_noise(x0, rng.standard_normal(x0.shape), s)
        mu_tilde = math.sqrt(ab_prev) * beta / (1 - ab) * x0 + math.sqrt(1 - beta) * (1 - ab_prev) / (1 - ab) * y
        got = ddpm_step(SCHED, y, perfect_eps(SCHED, y, x0, np.array([s])), np.array([s]), np.array([s - 1]), np.zeros_like(y))
        np.testing.assert_allclose(got, mu_tilde, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("n", [100, 13])
def test_ddpm_loop_with_perfect_predictor_ends_on_x0(n):
    plan = SamplerSpec("ddpm", n).timesteps(SCHED)
    rng = np.random.default_rng(4)
    x0 = rng.normal(size=(2, 10, 3))
    y = rng.standard_normal(x0.shape)
    for s, sp in zip(plan, next_steps(plan)):
        ss, spp = np.full(2, s), np.full(2, sp)
        z = rng.standard_normal(x0.shape)
        y = ddpm_step(SCHED, y, perfect_eps(SCHED, y, x0, ss), ss, spp, z).astype(np.float64)
    np.testing.assert_allclose(y, x0, atol=1e-4)


def test_final_ddpm_step_ignores_z():
    y, eps = np.ones((1, 3)), np.zeros((1, 3))
    a = ddpm_step(SCHED, y, eps, np.array([1]), np.array([0]), np.full((1, 3), 5.0))
    b = ddpm_step(SCHED, y, eps, np.array([1]), np.array([0]), np.zeros((1, 3)))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kind", ["ddpm", "ddim"])
def test_mixed_step_batch_equals_per_row_updates(kind):
    rng = np.random.default_rng(5)
    s = np.array([100, 61, 7, 1])
    s_prev = np.array([99, 40, 3, 0])
    y, eps, z = (rng.standard_normal((4, 10, 6)).astype(np.float32) for _ in range(3))
    if kind == "ddpm":
        batch = ddpm_step(SCHED, y, eps, s, s_prev, z)
        rows = [ddpm_step(SCHED, y[i:i + 1], eps[i:i + 1], s[i:i + 1], s_prev[i:i + 1], z[i:i + 1]) for i in range(4)]
    else:
        ddim = DDIMSampler(SCHED, 100)
        batch = ddim.step(y, eps, s, s_prev)
        rows = [ddim.step(y[i:i + 1], eps[i:i + 1], s[i:i + 1], s_prev[i:i + 1]) for i in range(4)]
    np.testing.assert_array_equal(batch, np.concatenate(rows))
    assert batch.dtype == np.float32


def test_predict_x0_inverts_add_noise():
    rng = np.random.default_rng(6)
    x0, noise = rng.normal(size=(3, 5)), rng.normal(size=(3, 5))
    s = np.array([3, 50, 100])
    np.testing.assert_allclose(predict_x0(SCHED, SCHED.add_noise(x0, noise, s), noise, s), x0, atol=1e-9)


# ----------------------------------------------------------------------------- sampler objects
from model.runtime.samplers import SAMPLERS, DDPMSampler, ddpm_step_x0, predict_eps  # noqa: E402

NATIVE8 = NoiseSchedule(ScheduleConfig(steps=8, kind="cosine"))


def test_registry_names_every_sampler_once():
    assert set(SAMPLERS) == {"ddpm", "ddim"}
    assert isinstance(SamplerSpec("ddpm", 8).build(NATIVE8, "x0"), DDPMSampler)
    assert isinstance(SamplerSpec("ddim", 4).build(NATIVE8, "eps"), DDIMSampler)
    with pytest.raises(ValueError, match="sampler.name"):
        SamplerSpec("euler", 4).build(NATIVE8)
    with pytest.raises(ValueError, match="prediction"):
        SamplerSpec("ddim", 4).build(NATIVE8, "v")


@pytest.mark.parametrize("schedule", [SCHED, COSINE, NATIVE8])
def test_x0_form_of_the_ancestral_step_equals_the_eps_form(schedule):
    rng = np.random.default_rng(3)
    B = 6
    s = rng.integers(1, schedule.steps + 1, size=B)
    s_prev = np.maximum(0, s - rng.integers(1, 3, size=B))
    y = rng.standard_normal((B, 4, 5))
    x0 = rng.standard_normal((B, 4, 5))
    z = rng.standard_normal((B, 4, 5))
    eps = predict_eps(schedule, y, x0, s)
    np.testing.assert_allclose(ddpm_step_x0(schedule, y, x0, s, s_prev, z), ddpm_step(schedule, y, eps, s, s_prev, z),
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", ["ddpm", "ddim"])
def test_perfect_x0_predictor_lands_on_x0_without_noise(name):
    """With the clean sample predicted exactly and z = 0, both samplers end on x0 over the native
    8-step cosine plan, which starts at a_bar_S ~ 4e-5 (an eps-model would divide by its root)."""
    sampler = SamplerSpec(name, 8).build(NATIVE8, "x0")
    rng = np.random.default_rng(4)
    x0 = rng.standard_normal((2, 3, 4))
    y = rng.standard_normal(x0.shape).astype(np.float32)
    for s, sp in zip(sampler.timesteps(), sampler.next_steps()):
        ss, spp = np.full(2, s), np.full(2, sp)
        y = sampler.step(y, x0, ss, spp, np.zeros_like(y) if sampler.needs_noise(sp) else None)
    np.testing.assert_allclose(y, x0, atol=1e-5)


def test_split_returns_consistent_estimates():
    rng = np.random.default_rng(5)
    y = rng.standard_normal((3, 2, 2))
    s = np.array([1, 4, 8])
    for prediction in ("eps", "x0"):
        out = rng.standard_normal(y.shape)
        x0, eps = SamplerSpec("ddim", 8).build(NATIVE8, prediction).split(y, out, s)
        ab = NATIVE8.alpha_bar_rows(s, y)
        np.testing.assert_allclose(np.sqrt(ab) * x0 + np.sqrt(1 - ab) * eps, y, atol=1e-9)


def test_only_the_ancestral_sampler_draws_noise():
    ddpm, ddim = SamplerSpec("ddpm", 8).build(NATIVE8, "x0"), SamplerSpec("ddim", 8).build(NATIVE8, "x0")
    assert [ddpm.needs_noise(sp) for sp in ddpm.next_steps()] == [True] * 7 + [False]
    assert not any(ddim.needs_noise(sp) for sp in ddim.next_steps())


# ----------------------------------------------------------------------------- the one sampler choice
from model.runtime.samplers import SAMPLER_NAMES  # noqa: E402


def test_sampler_spec_parses_text_and_json_with_one_list_of_names():
    assert SAMPLER_NAMES == tuple(SAMPLERS) == ("ddpm", "ddim")
    assert SamplerSpec.parse("ddim:4") == SamplerSpec("ddim", 4) == SamplerSpec.parse(" DDIM : 4 ")
    assert SamplerSpec.parse("ddpm", default_steps=0) == SamplerSpec("ddpm", 0)  # a placeholder, kept
    for text, message in (("euler:10", r"sampler 'euler:10': expected ddpm\[:STEPS\] or ddim\[:STEPS\]"),
                          ("ddim:0", "STEPS must be >= 1"), ("ddim:x", "STEPS must be an integer"),
                          ("ddim", "expected NAME:STEPS"), ("ddim:", "expected NAME:STEPS")):
        with pytest.raises(ValueError, match=message):
            SamplerSpec.parse(text)
    with pytest.raises(ValueError, match="^--sampler 'x'"):
        SamplerSpec.parse("x", field="--sampler")
    spec = SamplerSpec("ddim", 5)
    assert SamplerSpec.from_dict(spec.to_dict()) == spec
    for bad in ({"name": "ddim"}, {"name": "ddim", "steps": 2, "eta": 0}, {"name": "ddim", "steps": True},
                {"name": 3, "steps": 2}, "ddim:2"):
        with pytest.raises(ValueError, match="^sampler: expected"):
            SamplerSpec.from_dict(bad)


def test_sampler_spec_checks_name_and_steps_with_the_messages_the_service_answers():
    with pytest.raises(ValueError) as e:
        SamplerSpec("euler" * 10, 4).checked(100, "start.sampler")
    assert str(e.value) == f"start.sampler.name: expected one of ['ddpm', 'ddim'], got {('euler' * 10)[:40]!r}"
    with pytest.raises(ValueError) as e:
        SamplerSpec("ddim", 101).checked(100)
    assert str(e.value) == "sampler.steps: expected an integer in [1, 100], got 101"
    assert SamplerSpec("ddim", 100).checked(100) == SamplerSpec("ddim", 100)
    with pytest.raises(ValueError, match=r"sampler.steps: expected an integer in \[1, 100\], got 0"):
        SamplerSpec("ddpm", 0).validate(SCHED)
