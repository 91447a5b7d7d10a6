"""GenerationJob and tick: exact rollouts, the contract's draw order, batching, streaming."""

import math
import pickle

import numpy as np
import pytest

from model.runtime.bundle import load_bundle
from model.runtime.rollout import GenerationJob, Phase, run_to_completion, seed_for, tick
from model.runtime.samplers import SamplerSpec
from tests.fixtures.bundles import AnalyticModel, make_analytic_bundle

T_H = T_P = 10
P = 45


@pytest.fixture(scope="module")
def perfect(analytic_bundle_dir):
    return load_bundle(analytic_bundle_dir), AnalyticModel.from_dir(analytic_bundle_dir)


@pytest.fixture(scope="module")
def imperfect(tmp_path_factory):
    path = make_analytic_bundle(tmp_path_factory.mktemp("imperfect"), imperfection=0.3, seed=1)
    return load_bundle(path), AnalyticModel.from_dir(path)


def _request(bundle, seed=0, n=12, h=10):
    rng = np.random.default_rng(seed)
    norm = bundle.manifest.normalization
    hist = norm.denormalize_pose(rng.normal(size=(h, P)))
    hctl = norm.denormalize_control(rng.normal(size=(h, 3)))
    ctl = norm.denormalize_control(rng.normal(size=(n, 3)))
    return hist, hctl, ctl


def reference_rollout(bundle, am, hist, hctl, ctl, seed, sampler, frames_per_step=1, frames=None, streamed=False):
    """The rollout written out by hand: Algorithm 2 / DDIM formulas, CONTRACTS draw order.

    ``streamed``: frame j was generated when only controls 0..j had arrived."""
    norm, sched = bundle.manifest.normalization, bundle.schedule
    rng = np.random.Generator(np.random.PCG64(seed))
    m = norm.normalize_pose(hist)[-T_H:].astype(np.float64)
    c = np.concatenate([norm.normalize_control(hctl)[-T_H:], norm.normalize_control(ctl)]).astype(np.float64)
    N = len(ctl) if frames is None else frames
    plan = sampler.timesteps(sched)
    prevs = list(plan[1:]) + [0]
    ab = lambda s: 1.0 if s == 0 else float(np.prod(1 - sched.betas[:s]))  # noqa: E731
    out = []
    while len(out) < N:
        j = len(out)
        last = T_H + j if streamed else len(c) - 1
        window = c[np.minimum(np.arange(j, j + T_H + T_P), last)]
        x0 = am.target(m[None].astype(np.float32), window[None].astype(np.float32))  # (1, T_p, P)
        y = rng.standard_normal((T_P, P), dtype=np.float32).astype(np.float64)[None]
        for s, sp in zip(plan, prevs):
            eps = am.eps(y, np.array([s]), x0)
            if sampler.name == "ddpm":
                a = ab(s) / ab(sp)
                y = (y - (1 - a) / math.sqrt(1 - ab(s)) * eps) / math.sqrt(a)
                if sp > 0:
                    y = y + math.sqrt(1 - a) * rng.standard_normal((T_P, P), dtype=np.float32)
            else:
                x0_hat = (y - math.sqrt(1 - ab(s)) * eps) / math.sqrt(ab(s))
                y = math.sqrt(ab(sp)) * x0_hat + math.sqrt(1 - ab(sp)) * eps
        k = min(frames_per_step, N - j)
        out.extend(y[0, :k])
        m = np.concatenate([m, y[0, :k]])[-T_H:]
    return norm.denormalize_pose(np.array(out))


@pytest.mark.parametrize("sampler", [SamplerSpec("ddpm", 100), SamplerSpec("ddim", 20), SamplerSpec("ddpm", 9),
                                     SamplerSpec("ddim", 1)])
@pytest.mark.parametrize("fps", [1, 4])
def test_rollout_matches_hand_written_loop(imperfect, sampler, fps):
    bundle, am = imperfect
    hist, hctl, ctl = _request(bundle, n=9)
    job = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=7, sampler=sampler, frames_per_step=fps)
    run_to_completion(bundle, [job])
    assert job.done and job.frames.shape == (9, P)
    expected = reference_rollout(bundle, am, hist, hctl, ctl, 7, sampler, fps)
    np.testing.assert_allclose(job.frames, expected, rtol=1e-4, atol=1e-4)


def test_perfect_predictor_commits_the_targets(perfect):
    """With a perfect predictor every sampler commits x0 of each window exactly."""
    bundle, am = perfect
    hist, hctl, ctl = _request(bundle, n=6)
    results = []
    for sampler in (SamplerSpec("ddpm", 100), SamplerSpec("ddim", 3)):
        job = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=1, sampler=sampler)
        run_to_completion(bundle, [job])
        results.append(job.frames)
    np.testing.assert_allclose(results[0], results[1], atol=1e-4)
    norm = bundle.manifest.normalization
    x0 = am.target(norm.normalize_pose(hist)[None], np.concatenate([norm.normalize_control(hctl), norm.normalize_control(ctl),
                                                                    np.repeat(norm.normalize_control(ctl[-1:]), 4, 0)])[None, :20])
    np.testing.assert_allclose(results[0][0], norm.denormalize_pose(x0[0, 0]), atol=1e-4)


def test_seed_reproducibility(imperfect):
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=4)
    runs = []
    for seed in (3, 3, 4):
        job = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=seed, sampler=SamplerSpec("ddpm", 20))
        run_to_completion(bundle, [job])
        runs.append(job.frames)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0] - runs[2]).max() > 1e-3


def test_batched_equals_alone_and_tick_counts(imperfect):
    bundle, _ = imperfect
    specs = [(SamplerSpec("ddpm", 100), 1, 5), (SamplerSpec("ddim", 7), 3, 8), (SamplerSpec("ddpm", 13), 2, 3),
             (SamplerSpec("ddim", 20), 1, 6)]
    def make():
        return [GenerationJob(bundle.manifest, *_request(bundle, seed=i, n=n), seed=100 + i, sampler=s, frames_per_step=f)
                for i, (s, f, n) in enumerate(specs)]
    alone = []
    for job in make():
        run_to_completion(bundle, [job])
        alone.append(job.frames)
    jobs = make()
    committed = {j: [] for j in jobs}
    saw_mixed = False
    first = tick(bundle, jobs)
    assert first.encoder_batch == 4 and first.decoder_batch == 4
    while not all(j.done for j in jobs):
        steps = {j.step for j in jobs if j.phase is Phase.DENOISE}
        saw_mixed |= len(steps) > 1
        encoding = sum(j.phase is Phase.ENCODE for j in jobs)
        active = sum(j.phase is not Phase.DONE for j in jobs)
        res = tick(bundle, jobs)
        assert res.encoder_batch == encoding and res.decoder_batch == active
        for j, frames in res.items():
            committed[j].append(frames)
    assert saw_mixed
    for job, ref in zip(jobs, alone):
        np.testing.assert_allclose(job.frames, ref, atol=1e-5)
        np.testing.assert_allclose(np.concatenate(committed[job]), ref[len(ref) - sum(len(c) for c in committed[job]):], atol=1e-5)


def test_tick_result_frames_sum_to_job(imperfect):
    bundle, _ = imperfect
    job = GenerationJob(bundle.manifest, *_request(bundle, n=5), seed=1, sampler=SamplerSpec("ddim", 4), frames_per_step=2)
    got, ticks = [], 0
    while not job.done:
        res = tick(bundle, [job])
        ticks += 1
        if job in res:
            got.append(res[job])
            assert res.frames_committed == len(res[job])
    assert [len(g) for g in got] == [2, 2, 1]
    assert ticks == 3 * 4  # one tick per plan entry, the encoder call shares the first
    np.testing.assert_allclose(np.concatenate(got), job.frames, atol=1e-6)


def test_frames_beyond_controls_repeat_the_last(perfect):
    bundle, _ = perfect
    hist, hctl, ctl = _request(bundle, n=3)
    long = np.concatenate([ctl, np.repeat(ctl[-1:], 5, axis=0)])
    a = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=0, frames=8)
    b = GenerationJob(bundle.manifest, hist, hctl, long, seed=0)
    run_to_completion(bundle, [a, b])
    np.testing.assert_allclose(a.frames, b.frames, atol=1e-6)


def test_job_asserts_its_contract(perfect):
    """The job asserts what its callers promise (input is validated at the boundary: the
    service's request models, ``synthesis``, ``reconstruction``); the sampler and the seed it
    cannot run without are still ValueErrors."""
    bundle, _ = perfect
    m = bundle.manifest
    hist, hctl, ctl = _request(bundle, n=3)
    with pytest.raises(AssertionError, match="frames_per_step"):
        GenerationJob(m, hist, hctl, ctl, seed=0, frames_per_step=11)
    with pytest.raises(AssertionError, match="lookahead"):
        GenerationJob(m, hist, hctl, streaming=True, seed=0, lookahead=T_P)
    with pytest.raises(ValueError, match="sampler.steps"):
        GenerationJob(m, hist, hctl, ctl, seed=0, sampler=SamplerSpec("ddim", 101))
    with pytest.raises(ValueError, match="seed"):
        GenerationJob(m, hist, hctl, ctl)
    with pytest.raises(AssertionError, match="history controls"):
        GenerationJob(m, hist, hctl[:-1], ctl, seed=0)


# ----- streaming -------------------------------------------------------------------------------
def test_streaming_starves_resumes_and_closes(imperfect):
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=4)
    job = GenerationJob(bundle.manifest, hist, hctl, streaming=True, seed=5, sampler=SamplerSpec("ddim", 3))
    assert job.phase is Phase.STARVED
    assert tick(bundle, [job]).decoder_batch == 0
    job.push_controls(ctl[:1])
    assert job.phase is Phase.ENCODE
    run_to_completion(bundle, [job])
    assert job.frames_done == 1 and job.phase is Phase.STARVED
    job.push_controls(ctl[1:4])
    run_to_completion(bundle, [job])
    assert job.frames_done == 4 and job.phase is Phase.STARVED
    job.close()
    assert job.done
    with pytest.raises(RuntimeError):
        job.push_controls(ctl[:1])


def test_stream_with_all_controls_equals_batch_request(imperfect):
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=6)
    batch = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=9, sampler=SamplerSpec("ddpm", 10), frames_per_step=2)
    stream = GenerationJob(bundle.manifest, hist, hctl, streaming=True, seed=9, sampler=SamplerSpec("ddpm", 10),
                           frames_per_step=2)
    stream.push_controls(ctl)
    stream.close()
    run_to_completion(bundle, [batch, stream])
    np.testing.assert_allclose(stream.frames, batch.frames, atol=1e-6)


def test_stream_pads_lookahead_with_last_received_control(imperfect):
    """Frame j is generated once control j arrived; its look-ahead repeats the latest control."""
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=3)
    stream = GenerationJob(bundle.manifest, hist, hctl, streaming=True, seed=2, sampler=SamplerSpec("ddim", 5))
    for i in range(3):
        stream.push_controls(ctl[i:i + 1])
        run_to_completion(bundle, [stream])
        assert stream.frames_done == i + 1
    expected = reference_rollout(bundle, imperfect[1], hist, hctl, ctl, 2, SamplerSpec("ddim", 5), streamed=True)
    np.testing.assert_allclose(stream.frames, expected, rtol=1e-4, atol=1e-4)
    full = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=2, sampler=SamplerSpec("ddim", 5))
    run_to_completion(bundle, [full])
    assert np.abs(full.frames[0] - stream.frames[0]).max() > 1e-4  # full look-ahead differs


def test_stream_lookahead_waits_for_future_controls(imperfect):
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=4)
    job = GenerationJob(bundle.manifest, hist, hctl, streaming=True, lookahead=2, seed=0, sampler=SamplerSpec("ddim", 2))
    job.push_controls(ctl[:2])
    assert job.phase is Phase.STARVED
    job.push_controls(ctl[2:3])
    assert job.phase is Phase.ENCODE
    run_to_completion(bundle, [job])
    assert job.frames_done == 1
    job.close()  # closed: the rest may go without look-ahead
    run_to_completion(bundle, [job])
    assert job.done and job.frames_done == 3


def test_stream_holds_the_last_control_for_the_rest_of_its_step(imperfect):
    """Hold policy: an open stream commits frames_per_step frames once the step's first control is
    in; those whose control has not come are the frames of that control held (the frames of a
    finite request whose controls repeat it), and the next step waits for the next new control."""
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=6)
    spec = SamplerSpec("ddim", 2)
    job = GenerationJob(bundle.manifest, hist, hctl, streaming=True, frames_per_step=4, seed=0, sampler=spec)
    job.push_controls(ctl[:2])
    run_to_completion(bundle, [job])
    assert job.frames_done == 4 and job.phase is Phase.STARVED  # 2 frames ahead of the controls
    held = GenerationJob(bundle.manifest, hist, hctl, np.concatenate([ctl[:2], ctl[1:2], ctl[1:2]]), seed=0,
                         sampler=spec, frames_per_step=4)
    run_to_completion(bundle, [held])
    np.testing.assert_array_equal(job.frames, held.frames)
    job.push_controls(ctl[2:4])  # frames 2 and 3 exist already: nothing to run
    assert job.phase is Phase.STARVED
    job.push_controls(ctl[4:5])  # frame 4's control starts the next step
    assert job.phase is Phase.ENCODE
    run_to_completion(bundle, [job])
    assert job.frames_done == 8
    job.close()  # 5 controls: done; frames 5-7 are past them (the caller drops them)
    assert job.done and job.total == 5


def test_stream_prefetch_starts_each_step_one_frame_early(imperfect):
    """lookahead -1 (the service's stream_prefetch): the first step waits for control 0; every
    later step starts once the control before it is in, its first frame generated with that
    control held; a finite job cannot prefetch."""
    bundle, _ = imperfect
    hist, hctl, ctl = _request(bundle, n=8)
    spec = SamplerSpec("ddim", 2)
    job = GenerationJob(bundle.manifest, hist, hctl, streaming=True, frames_per_step=4, lookahead=-1, seed=0,
                        sampler=spec)
    assert job.phase is Phase.STARVED  # no control yet: nothing to prefetch from
    job.push_controls(ctl[:1])
    run_to_completion(bundle, [job])
    assert job.frames_done == 4
    job.push_controls(ctl[1:3])
    assert job.phase is Phase.STARVED  # control 3 (the one before frame 4) is not in yet
    job.push_controls(ctl[3:4])
    assert job.phase is Phase.ENCODE  # frame 4's step starts without control 4
    run_to_completion(bundle, [job])
    assert job.frames_done == 8
    # the same stream without prefetch, whose control 4 repeats control 3, waits for it and then
    # encodes the same window: the prefetched frames 4-7 are control 3 held
    late = GenerationJob(bundle.manifest, hist, hctl, streaming=True, frames_per_step=4, seed=0, sampler=spec)
    late.push_controls(ctl[:1])
    run_to_completion(bundle, [late])
    late.push_controls(ctl[1:4])
    run_to_completion(bundle, [late])
    assert late.frames_done == 4  # it waits for control 4
    late.push_controls(ctl[3:4])
    run_to_completion(bundle, [late])
    np.testing.assert_array_equal(job.frames, late.frames)
    with pytest.raises(AssertionError, match="prefetch"):
        GenerationJob(bundle.manifest, hist, hctl, ctl, lookahead=-1, seed=0, sampler=spec)


def test_seed_for_session_ids():
    import hashlib

    digest = hashlib.sha256(b"player-7").digest()
    assert seed_for("player-7") == int.from_bytes(digest[:8], "big") % 2**53
    assert 0 <= seed_for("x") < 2**53 and seed_for("a") != seed_for("b")


class _RecordingBundle:
    """The bundle, recording the encoder's outputs and checking each decoder call's context rows."""

    def __init__(self, bundle):
        self._b = bundle
        self.jobs: list[GenerationJob] = []
        self.encoded: list[dict] = []
        self.contexts: list[dict] = []

    def __getattr__(self, name):
        return getattr(self._b, name)

    def encode(self, motion, control):
        out = self._b.encode(motion, control)
        self.encoded.append(out)
        return out

    def denoise(self, y, s, context):
        den = [j for j in self.jobs if j.phase is Phase.DENOISE]  # phases change only after this call
        for n in self._b.context_inputs:  # row i is job i's own encoding
            np.testing.assert_array_equal(context[n], np.concatenate([j.context[n] for j in den]))
        self.contexts.append(context)
        return self._b.denoise(y, s, context)


def test_decoder_context_rows_follow_the_jobs_and_are_not_rebuilt_per_call(imperfect):
    bundle, _ = imperfect
    names = bundle.context_inputs
    rec = _RecordingBundle(bundle)
    sampler = SamplerSpec("ddim", 6)

    def job(seed, n):
        return GenerationJob(bundle.manifest, *_request(bundle, seed=seed, n=n), seed=seed, sampler=sampler,
                             frames_per_step=2)

    # Three jobs encoded together, the shortest finishing first; a fourth joins at tick ``join``.
    join = 4
    specs = [(0, 6), (1, 2), (2, 4), (9, 4)]
    jobs = [job(*sp) for sp in specs]
    ticks = 0
    while not all(j.done for j in jobs):
        rec.jobs = [j for j in jobs[: 3 if ticks < join else 4] if not j.done]
        tick(rec, rec.jobs)
        ticks += 1
    for j, sp in zip(jobs, specs):  # the same frames as each job ticked alone
        alone = job(*sp)
        run_to_completion(bundle, [alone])
        np.testing.assert_allclose(j.frames, alone.frames, atol=1e-5)
    # While the three first jobs were denoised together, their calls took the encoder's batch
    # output itself (no copy); later, one rebuilt batch served calls until the set changed.
    first = rec.encoded[0]
    assert sum(all(c[n] is first[n] for n in names) for c in rec.contexts) == join
    assert len({id(c[names[0]]) for c in rec.contexts}) <= len(rec.contexts) / 2


def test_long_stream_holds_a_bounded_window_and_matches_the_full_request(imperfect):
    """Pushing controls one at a time for many frames keeps what the job holds bounded (the
    controls its windows still read, no committed frames), and gives the frames of the same
    request made at once (a stream that has every control before each encode)."""
    bundle, _ = imperfect
    n = 300
    hist, hctl, ctl = _request(bundle, seed=3, n=n)
    sampler = SamplerSpec("ddim", 2)
    full = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=4, sampler=sampler)
    run_to_completion(bundle, [full])
    stream = GenerationJob(bundle.manifest, hist, hctl, streaming=True, lookahead=T_P - 1, seed=4, sampler=sampler,
                           keep_frames=False)
    got, held = [], []
    for i in range(n):
        stream.push_controls(ctl[i:i + 1])
        held.append(len(pickle.dumps(stream)))  # the bytes of everything the job holds
        while stream.runnable:
            got.extend(tick(bundle, [stream]).get(stream, []))
    stream.close()
    while stream.runnable:
        got.extend(tick(bundle, [stream]).get(stream, []))
    assert stream.done and len(got) == n
    # keeping every control would add 12 bytes a control (2400 over the last 200); its counters
    # take a few bytes more once they pass 255
    assert max(held[2 * n // 3:]) <= max(held[:n // 3]) + 16, (max(held[:n // 3]), max(held[2 * n // 3:]))
    np.testing.assert_allclose(np.array(got), full.frames, atol=1e-6)
    with pytest.raises(RuntimeError, match="keep_frames"):
        stream.frames
