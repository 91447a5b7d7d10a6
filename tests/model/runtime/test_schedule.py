"""NoiseSchedule against closed-form values (paper eq. 1-2)."""

import math

import numpy as np
import pytest

from model.runtime.schedule import NoiseSchedule, ScheduleConfig


def test_linear_betas_and_alpha_bar_products():
    s = NoiseSchedule(ScheduleConfig(steps=100, beta_start=1e-4, beta_end=0.1))
    betas = [1e-4 + (0.1 - 1e-4) * i / 99 for i in range(100)]
    np.testing.assert_allclose(s.betas, betas, rtol=1e-12)
    prod = 1.0
    for i, b in enumerate(betas, start=1):
        prod *= 1.0 - b
        assert s.alpha_bar(i) == pytest.approx(prod, rel=1e-12)
    assert s.alpha_bar(0) == 1.0
    # The TimeGrad linear schedule for S = 100 leaves y_S close to N(0, I).
    assert 0.005 < s.alpha_bar(100) < 0.01
    np.testing.assert_array_equal(s.alpha_bars_prev[1:], s.alpha_bars[:-1])


def test_cosine_schedule_follows_its_closed_form():
    S = 50
    s = NoiseSchedule(ScheduleConfig(steps=S, kind="cosine"))
    f = lambda t: math.cos((t / S + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    for step in (1, 10, 25, 40):  # unclipped region
        assert s.alpha_bar(step) == pytest.approx(f(step) / f(0), rel=1e-9)
    assert np.all(np.diff(s.alpha_bars) < 0)


def test_alpha_bar_vectorized_and_range_checked():
    s = NoiseSchedule()
    steps = np.array([0, 1, 50, 100])
    np.testing.assert_allclose(s.alpha_bar(steps), [1.0, s.alpha_bars[0], s.alpha_bars[49], s.alpha_bars[99]])
    with pytest.raises(ValueError):
        s.alpha_bar(101)
    with pytest.raises(ValueError):
        s.alpha_bar(-1)


def test_add_noise_statistics_per_row_step():
    s = NoiseSchedule()
    rng = np.random.default_rng(0)
    steps = np.array([1, 30, 100])
    x0 = np.full((3, 200_000), 2.0)
    noise = rng.standard_normal(x0.shape)
    y = s.add_noise(x0, noise, steps)
    for row, step in enumerate(steps):
        ab = s.alpha_bar(step)
        assert y[row].mean() == pytest.approx(2.0 * math.sqrt(ab), abs=0.01)
        assert y[row].var() == pytest.approx(1.0 - ab, rel=0.02, abs=1e-5)
    # Exact formula, row by row.
    np.testing.assert_allclose(y[1], math.sqrt(s.alpha_bar(30)) * 2.0 + math.sqrt(1 - s.alpha_bar(30)) * noise[1])


def test_add_noise_keeps_dtype():
    s = NoiseSchedule()
    x0 = np.ones((2, 3, 4), np.float32)
    assert s.add_noise(x0, np.zeros_like(x0), np.array([5, 6])).dtype == np.float32


def test_config_round_trip_and_validation():
    s = NoiseSchedule(ScheduleConfig(steps=20, beta_start=1e-3, beta_end=0.2, kind="linear"))
    assert NoiseSchedule.from_dict(s.to_dict()).config == s.config
    with pytest.raises(ValueError):
        NoiseSchedule(ScheduleConfig(steps=0))
    with pytest.raises(ValueError):
        NoiseSchedule(ScheduleConfig(kind="quadratic"))
    with pytest.raises(ValueError):
        NoiseSchedule(ScheduleConfig(beta_start=0.0))
