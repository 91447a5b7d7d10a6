"""generate / generate_many on the analytic bundle."""

import numpy as np
import pytest

from model.runtime.bundle import load_bundle
from model.runtime.samplers import SamplerSpec
from model.runtime.synthesis import generate, generate_many
from model.runtime.trajectory import generation_trajectory
from tests.fixtures.bundles import make_analytic_bundle

P = 45


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(make_analytic_bundle(tmp_path_factory.mktemp("synth"), imperfection=0.3, seed=2))


def _req(bundle, seed, h=10, n=7):
    rng = np.random.default_rng(seed)
    norm = bundle.manifest.normalization
    return (norm.denormalize_pose(rng.normal(size=(h, P))), norm.denormalize_control(rng.normal(size=(h, 3))),
            norm.denormalize_control(rng.normal(size=(n, 3))))


def test_shapes_and_trajectory(bundle):
    hist, hctl, ctl = _req(bundle, 0)
    res = generate(bundle, hist, hctl, ctl, seed=1, sampler=SamplerSpec("ddim", 5))
    assert res.frames.shape == (7, P) and res.frames.dtype == np.float32 and np.isfinite(res.frames).all()
    np.testing.assert_allclose(res.trajectory, generation_trajectory(hctl[-1], ctl))
    assert res.sampler == SamplerSpec("ddim", 5) and res.frames_per_step == 1 and res.seed == 1


def test_defaults_come_from_the_manifest(bundle):
    res = generate(bundle, *_req(bundle, 0), seed=1)
    assert res.sampler == bundle.manifest.default_sampler
    assert res.frames_per_step == bundle.manifest.frames_per_step


def test_only_the_last_history_frames_are_used(bundle):
    hist, hctl, ctl = _req(bundle, 0)
    longer_p = np.concatenate([np.full((5, P), 123.0, np.float32), hist])
    longer_c = np.concatenate([np.full((5, 3), 7.0, np.float32), hctl])
    a = generate(bundle, hist, hctl, ctl, seed=3, sampler={"name": "ddpm", "steps": 10})
    b = generate(bundle, longer_p, longer_c, ctl, seed=3, sampler={"name": "ddpm", "steps": 10})
    np.testing.assert_array_equal(a.frames, b.frames)


def test_generate_many_equals_generate(bundle):
    reqs = [_req(bundle, i, n=3 + i) for i in range(3)]
    many = generate_many(bundle, [r[0] for r in reqs], [r[1] for r in reqs], [r[2] for r in reqs],
                         seeds=[10, 11, 12], sampler={"name": "ddpm", "steps": 8}, frames_per_step=2)
    for r, s, out in zip(reqs, [10, 11, 12], many):
        one = generate(bundle, *r, seed=s, sampler=SamplerSpec("ddpm", 8), frames_per_step=2)
        assert out.frames.shape == (len(r[2]), P)
        np.testing.assert_allclose(out.frames, one.frames, atol=1e-5)
        np.testing.assert_allclose(out.trajectory, one.trajectory)


def test_rng_argument_is_used_as_given(bundle):
    a = generate(bundle, *_req(bundle, 0), rng=np.random.Generator(np.random.PCG64(5)), sampler=SamplerSpec("ddim", 3))
    b = generate(bundle, *_req(bundle, 0), seed=5, sampler=SamplerSpec("ddim", 3))
    np.testing.assert_array_equal(a.frames, b.frames)


def test_frames_beyond_controls(bundle):
    hist, hctl, ctl = _req(bundle, 0, n=2)
    res = generate(bundle, hist, hctl, ctl, seed=0, frames=5, sampler=SamplerSpec("ddim", 2))
    assert res.frames.shape == (5, P) and res.trajectory.shape == (5, 3)
    np.testing.assert_allclose(res.trajectory, generation_trajectory(hctl[-1], np.concatenate([ctl, np.repeat(ctl[-1:], 3, 0)])))


def test_errors(bundle):
    """Programming errors; bad motion is refused at the boundary (tests/model/runtime/test_runtime_cli.py)."""
    hist, hctl, ctl = _req(bundle, 0)
    with pytest.raises(AssertionError, match="history"):
        generate(bundle, hist[:9], hctl[:9], ctl, seed=0)
    with pytest.raises(ValueError, match="seed"):
        generate(bundle, hist, hctl, ctl)
    with pytest.raises(ValueError, match="sampler"):
        generate(bundle, hist, hctl, ctl, seed=0, sampler={"name": "ddim", "steps": 0})
    with pytest.raises(AssertionError, match="history controls"):
        generate(bundle, hist, hctl[:-1], ctl, seed=0)
    with pytest.raises(AssertionError, match="controls"):
        generate(bundle, hist, hctl, np.full((2, 3), np.nan), seed=0)


def test_named_controls_for_the_cli(bundle):
    from model.runtime.cli import named_controls
    from model.runtime.commands import Command, command_controls

    m = bundle.manifest
    start = np.array([0.0, 0.03, 0.01], np.float32)
    c = named_controls("walk,turn-left:3,turn-right:2", 10, m, start=start)
    assert c.shape == (10, 3)
    same = command_controls([Command("walk", 5), Command("turn-left", 3), Command("turn-right", 2)], m.fps,
                            m.control_sign, start=start)
    np.testing.assert_array_equal(c, same)  # the CLI's named controls are the runtime's commands
    assert np.all(np.diff(c[5:8, 2]) > 0) and np.all(np.diff(c[7:, 2]) < 0)  # dr > 0 turns left; ramped
    np.testing.assert_allclose(named_controls("stop", 3, m), 0.0)
    held = named_controls("strafe-left:2", 40, m)  # the last segment is held
    assert held[39, 0] > held[1, 0] > 0
    fast = named_controls("run", 60, m, speed=1.5)
    assert fast[-1, 1] == pytest.approx(1.5 / m.fps, rel=1e-5)
    with pytest.raises(SystemExit):
        named_controls("jog", 3, m)
