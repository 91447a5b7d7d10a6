"""generate / generate_many / stream_many on the analytic bundle."""

import numpy as np
import pytest

from model.runtime.bundle import load_bundle
from model.runtime.rollout import GenerationJob, run_to_completion, tick
from model.runtime.samplers import SamplerSpec
from model.runtime.synthesis import generate, generate_many, stream_many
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
                            m.dr_positive, start=start)
    np.testing.assert_array_equal(c, same)  # the CLI's named controls are the runtime's commands
    assert np.all(np.diff(c[5:8, 2]) > 0) and np.all(np.diff(c[7:, 2]) < 0)  # dr > 0 turns left; ramped
    np.testing.assert_allclose(named_controls("stop", 3, m), 0.0)
    held = named_controls("strafe-left:2", 40, m)  # the last segment is held
    assert held[39, 0] > held[1, 0] > 0
    fast = named_controls("run", 60, m, speed=1.5)
    assert fast[-1, 1] == pytest.approx(1.5 / m.fps, rel=1e-5)
    with pytest.raises(SystemExit):
        named_controls("jog", 3, m)


# --- stream_many: what joystick clients of StreamGenerate get -------------------------------------

DDIM3 = SamplerSpec("ddim", 3)


def _stream_job(bundle, req, seed, frames_per_step):
    return GenerationJob(bundle.manifest, req[0], req[1], None, seed=seed, sampler=DDIM3,
                         frames_per_step=frames_per_step, streaming=True)


def test_stream_many_is_streaming_jobs_fed_one_control_per_frame(bundle):
    reqs = [_req(bundle, i, n=6) for i in range(3)]
    seeds = [21, 22, 23]
    out = stream_many(bundle, [r[0] for r in reqs], [r[1] for r in reqs], [r[2] for r in reqs], seeds,
                      sampler=DDIM3, frames_per_step=1, lookahead=0)
    # The same streams driven by hand: a control each, then tick while any job has work.
    jobs = [_stream_job(bundle, r, s, 1) for r, s in zip(reqs, seeds)]
    for i in range(6):
        for job, r in zip(jobs, reqs):
            job.push_controls(r[2][i])
        while any(j.runnable for j in jobs):
            tick(bundle, jobs)
        assert [j.frames_done for j in jobs] == [i + 1] * 3  # one frame per control, as it arrives
    for job in jobs:
        job.close()
    run_to_completion(bundle, jobs)
    for job, r, s, res in zip(jobs, reqs, seeds, out):
        assert job.done and res.frames.shape == (6, P) and res.seed == s and res.frames_per_step == 1
        np.testing.assert_array_equal(res.frames, job.frames)
        np.testing.assert_allclose(res.trajectory, generation_trajectory(r[1][-1], r[2]))


def test_a_stream_does_not_know_its_future_controls(bundle):
    reqs = [_req(bundle, 10 + i, n=6) for i in range(2)]
    seeds = [31, 32]
    args = ([r[0] for r in reqs], [r[1] for r in reqs], [r[2] for r in reqs])
    full = generate_many(bundle, *args, seeds=seeds, sampler=DDIM3, frames_per_step=1)
    # A stream that has every control before its first frame is encoded is the finite request.
    jobs = [_stream_job(bundle, r, s, 1) for r, s in zip(reqs, seeds)]
    for job, r in zip(jobs, reqs):
        job.push_controls(r[2])
        job.close()
    run_to_completion(bundle, jobs)
    for job, f in zip(jobs, full):
        np.testing.assert_allclose(job.frames, f.frames, atol=1e-6)
    # One control per frame: the look-ahead is the last control held, so the frames differ.
    streamed = stream_many(bundle, *args, seeds, sampler=DDIM3, frames_per_step=1)
    for s, f in zip(streamed, full):
        assert s.frames.shape == f.frames.shape
        np.testing.assert_allclose(s.trajectory, f.trajectory)  # the root follows the controls either way
        assert np.abs(s.frames - f.frames).max() > 1e-4


def test_stream_many_holds_the_first_control_for_the_rest_of_the_first_step(bundle):
    hist, hctl, ctl = _req(bundle, 5, n=9)
    res = stream_many(bundle, [hist], [hctl], [ctl], [7], sampler=DDIM3, frames_per_step=4)[0]
    # Steps at frames 0, 4 and 8 commit 12 frames; the 3 past the half-close are dropped.
    assert res.frames.shape == (9, P) and res.trajectory.shape == (9, 3) and res.frames_per_step == 4
    held = generate(bundle, hist, hctl, np.repeat(ctl[:1], 4, axis=0), seed=7, sampler=DDIM3, frames_per_step=4)
    np.testing.assert_allclose(res.frames[:4], held.frames, atol=1e-6)  # frames 1..3 under control 0 held
    full = generate(bundle, hist, hctl, ctl, seed=7, sampler=DDIM3, frames_per_step=4)
    assert np.abs(res.frames[1:4] - full.frames[1:4]).max() > 1e-4  # not their own controls


def test_stream_many_lookahead_waits_for_future_controls(bundle):
    hist, hctl, ctl = _req(bundle, 6, n=5)
    a = stream_many(bundle, [hist], [hctl], [ctl], [3], sampler=DDIM3, frames_per_step=1, lookahead=0)[0]
    b = stream_many(bundle, [hist], [hctl], [ctl], [3], sampler=DDIM3, frames_per_step=1, lookahead=2)[0]
    assert a.frames.shape == b.frames.shape == (5, P)
    assert np.abs(a.frames - b.frames).max() > 1e-4  # frame 0 saw controls 0..2 with lookahead 2


def test_stream_many_errors(bundle):
    hist, hctl, ctl = _req(bundle, 0)
    with pytest.raises(ValueError, match="seeds"):
        stream_many(bundle, [hist], [hctl], [ctl], [1, 2])
    with pytest.raises(ValueError, match="finite"):
        stream_many(bundle, [hist], [hctl], [np.full((2, 3), np.nan)], [1])
