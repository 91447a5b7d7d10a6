"""Diffusion data dropout (Algorithm 1) and its rate scheduler."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.nn.config import DropoutConfig
from model.nn.dropout import DropoutScheduler, diffusion_dropout
from model.nn.train import diffusion_loss
from model.runtime.schedule import NoiseSchedule

SCHEDULE = NoiseSchedule()
ALPHA_BARS = torch.from_numpy(SCHEDULE.alpha_bars)


def batch(B: int = 8, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 10, 45, generator=g), torch.randint(1, 101, (B,), generator=g), torch.randn(B, 10, 45, generator=g)


def test_rate_zero_leaves_context_untouched():
    x, s, _ = batch()
    out, dropped = diffusion_dropout(x, s, 0.0, ALPHA_BARS, generator=torch.Generator().manual_seed(1))
    assert out is x and not dropped.any()


def test_rate_one_diffuses_every_row_at_its_step():
    """x_d = schedule.add_noise(x, noise, s): the same step as the target, the numpy schedule's formula."""
    x, s, noise = batch()
    out, dropped = diffusion_dropout(x, s, 1.0, ALPHA_BARS, noise=noise)
    assert dropped.all()
    want = SCHEDULE.add_noise(x.numpy(), noise.numpy(), s.numpy())
    np.testing.assert_allclose(out.numpy(), want, atol=1e-6)


def test_partial_rate_replaces_exactly_the_rows_drawn():
    x, s, noise = batch(B=6)
    u = torch.tensor([0.05, 0.5, 0.29, 0.31, 0.0, 0.99])
    out, dropped = diffusion_dropout(x, s, 0.3, ALPHA_BARS, noise=noise, u=u)
    assert dropped.tolist() == [True, False, True, False, True, False]
    want = SCHEDULE.add_noise(x.numpy(), noise.numpy(), s.numpy())
    for b in range(6):
        np.testing.assert_allclose(out[b].numpy(), want[b] if dropped[b] else x[b].numpy(), atol=1e-6)


def test_empirical_rate_and_generator_determinism():
    x, s, _ = batch(B=4000)
    _, d1 = diffusion_dropout(x, s, 0.25, ALPHA_BARS, generator=torch.Generator().manual_seed(3))
    out2, d2 = diffusion_dropout(x, s, 0.25, ALPHA_BARS, generator=torch.Generator().manual_seed(3))
    assert torch.equal(d1, d2)
    assert abs(d1.float().mean().item() - 0.25) < 0.03
    # a diffused row at a large step is mostly noise, one at a small step mostly signal
    assert not torch.equal(out2[d2], x[d2])


def test_training_loss_feeds_the_dropped_context_to_the_network():
    """Inside diffusion_loss, rate 1 hands the network x_s at the target's step, rate 0 the clean x."""
    seen = {}

    class Spy(torch.nn.Module):
        def forward(self, motion, control, y_s, step, repeat=1):
            seen.update(motion=motion, y_s=y_s, step=step)
            return torch.zeros_like(y_s)

    x, s, noise = batch(B=5)
    control, y0 = torch.randn(5, 20, 3), torch.randn(5, 10, 45)
    ab = ALPHA_BARS.float()
    diffusion_loss(Spy(), x, control, y0, ab, 0.0, torch.Generator().manual_seed(0), s=s, noise=noise)
    assert torch.equal(seen["motion"], x)
    np.testing.assert_allclose(seen["y_s"].numpy(), SCHEDULE.add_noise(y0.numpy(), noise.numpy(), s.numpy()), atol=1e-5)
    g = torch.Generator().manual_seed(0)
    diffusion_loss(Spy(), x, control, y0, ab, 1.0, g, s=s, noise=noise)
    g2 = torch.Generator().manual_seed(0)
    torch.rand(5, generator=g2)  # the dropout's u draw comes first, then its own noise
    ctx_noise = torch.randn(x.shape, generator=g2)
    np.testing.assert_allclose(seen["motion"].numpy(), SCHEDULE.add_noise(x.numpy(), ctx_noise.numpy(), s.numpy()),
                               atol=1e-5)
    assert torch.equal(seen["step"], s)


@pytest.mark.parametrize(
    "epoch,rate",
    [(0, 0.0), (250, 0.0), (499, 0.0), (500, 0.05), (599, 0.05), (600, 0.10), (699, 0.10), (700, 0.15),
     (800, 0.20), (899, 0.20), (900, 0.25), (999, 0.25), (1000, 0.25)],
)
def test_paper_dropout_schedule(epoch, rate):
    """Paper: 0 until epoch 500 of 1000, then 0.05, 0.10, ..., 0.25, +0.05 every 100 epochs."""
    assert DropoutScheduler(DropoutConfig()).rate(epoch / 1000) == pytest.approx(rate)


def test_schedule_scales_to_max_steps_and_switches_off():
    sched = DropoutScheduler(DropoutConfig())
    total = 4000
    assert sched.rate_at_step(1999, total) == 0.0
    assert sched.rate_at_step(2000, total) == pytest.approx(0.05)
    assert sched.rate_at_step(2400, total) == pytest.approx(0.10)
    assert sched.rate_at_step(3999, total) == pytest.approx(0.25)
    off = DropoutScheduler(DropoutConfig(enabled=False))
    assert all(off.rate(p) == 0.0 for p in np.linspace(0, 1, 11))
    custom = DropoutScheduler(DropoutConfig(start=0.0, every=0.5, increment=0.1, max_rate=0.15))
    assert [custom.rate(p) for p in (0.0, 0.49, 0.5, 0.99)] == pytest.approx([0.1, 0.1, 0.15, 0.15])
