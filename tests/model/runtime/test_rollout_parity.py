"""A whole autoregressive rollout through the ONNX runtime matches the PyTorch reference sampler.

Both take the same per-request ``np.random.Generator`` and draw in the CONTRACTS order, so with
one seed they must give the same frames up to float error (onnxruntime vs torch kernels).
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("model.nn.export")
reference = pytest.importorskip("model.nn.reference_sampler")

from model.runtime.bundle import load_bundle  # noqa: E402
from model.runtime.rollout import GenerationJob, run_to_completion  # noqa: E402
from model.runtime.samplers import SamplerSpec  # noqa: E402
from tests.fixtures.bundles import TINY_TORCH, make_tiny_bundle  # noqa: E402

TOL = 2e-4  # normalized units, over a whole rollout
pytestmark = pytest.mark.slow  # one real export (tens of seconds on a shared 2-core machine)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny random MoDiff exported through the real exporter, and its torch twin."""
    from model.nn.config import Config
    from model.nn.network import MoDiff

    path = make_tiny_bundle(tmp_path_factory.mktemp("tiny_bundle"))
    ck = torch.load(path / TINY_TORCH, map_location="cpu", weights_only=True)
    model = MoDiff(Config.from_dict(ck["config"]).model)
    model.load_state_dict(ck["model"])
    return model.eval(), load_bundle(path)


def _inputs(bundle, B, N, seed=0):
    m = bundle.manifest
    rng = np.random.default_rng(seed)
    hist = rng.normal(size=(B, m.history_frames, m.pose_dim)).astype(np.float32)  # normalized
    hctl = rng.normal(size=(B, m.history_frames, 3)).astype(np.float32)
    ctl = rng.normal(size=(B, N, 3)).astype(np.float32)
    return hist, hctl, ctl


@pytest.mark.parametrize("sampler,fps", [(SamplerSpec("ddpm", 20), 1), (SamplerSpec("ddim", 5), 1),
                                         (SamplerSpec("ddpm", 7), 3), (SamplerSpec("ddim", 20), 4)])
def test_runtime_rollout_matches_reference_sampler(tiny, sampler, fps):
    model, bundle = tiny
    m = bundle.manifest
    norm = m.normalization
    B, N, seeds = 3, 9, [11, 12, 13]
    hist, hctl, ctl = _inputs(bundle, B, N)
    want = reference.sample(model, m.schedule, hist, hctl, ctl, [np.random.Generator(np.random.PCG64(s)) for s in seeds],
                            sampler=sampler, frames_per_step=fps)  # (B, N, P) normalized
    jobs = [GenerationJob(m, norm.denormalize_pose(hist[b]), norm.denormalize_control(hctl[b]),
                          norm.denormalize_control(ctl[b]), seed=seeds[b], sampler=sampler, frames_per_step=fps)
            for b in range(B)]
    run_to_completion(bundle, jobs)  # batched, as the service runs them
    got = np.stack([j.frames_n for j in jobs])
    assert got.shape == want.shape == (B, N, m.pose_dim)
    assert np.abs(want).max() > 0.1  # the model says something
    np.testing.assert_allclose(got, want, atol=TOL)


def test_different_seeds_differ(tiny):
    model, bundle = tiny
    m = bundle.manifest
    hist, hctl, ctl = _inputs(bundle, 2, 4)
    want = reference.sample(model, m.schedule, hist[[0, 0]], hctl[[0, 0]], ctl[[0, 0]],
                            [np.random.Generator(np.random.PCG64(s)) for s in (1, 2)], sampler=SamplerSpec("ddpm", 20))
    assert np.abs(want[0] - want[1]).max() > 1e-2
