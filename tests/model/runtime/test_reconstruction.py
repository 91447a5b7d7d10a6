"""Reconstruction: observed values kept exactly, every hole filled, the paper's reversal, inpainting."""

import numpy as np
import pytest

from model.runtime.bundle import load_bundle
from model.runtime.reconstruction import missing_joints, naive_fill, reconstruct, reconstruct_many
from model.runtime.rollout import GenerationJob
from model.runtime.samplers import SamplerSpec
from model.runtime.synthesis import generate
from tests.fixtures.bundles import make_analytic_bundle

P, J, T_H = 45, 15, 10
RIGHT_ARM = [6, 7, 8]  # humanoid3d right shoulder, elbow, wrist
FAST = SamplerSpec("ddim", 4)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(make_analytic_bundle(tmp_path_factory.mktemp("recon"), imperfection=0.3, seed=3))


@pytest.fixture(scope="module")
def perfect(analytic_bundle_dir):
    return load_bundle(analytic_bundle_dir)


def _motion(bundle, F=40, seed=0):
    rng = np.random.default_rng(seed)
    norm = bundle.manifest.normalization
    poses = norm.denormalize_pose(rng.normal(size=(F, P)) * 0.5)
    controls = norm.denormalize_control(rng.normal(size=(F, 3)) * 0.5)
    return poses, controls


def _remove(poses, frames, joints):
    out = poses.copy()
    out.reshape(len(out), J, 3)[np.ix_(frames, joints)] = np.nan
    return out


SCENARIOS = {
    "right-arm-everywhere": lambda F: (np.arange(F), RIGHT_ARM),
    "right-arm-history+future": None,  # the evaluation's window: arm missing in T_h frames, then T_h frames gone
    "frames-in-the-middle": lambda F: (np.arange(15, 24), list(range(J))),
    "trailing-frames": lambda F: (np.arange(F - 7, F), list(range(J))),
    "leading-frames": lambda F: (np.arange(0, 6), list(range(J))),
}


def _damaged(poses, name):
    F = len(poses)
    if name == "right-arm-history+future":
        d = _remove(poses, np.arange(T_H), RIGHT_ARM)
        d[T_H:2 * T_H] = np.nan
        return d[: 2 * T_H]
    frames, joints = SCENARIOS[name](F)
    return _remove(poses, frames, joints)


@pytest.mark.parametrize("method", ["paper", "inpaint", "naive"])
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_observed_values_kept_and_holes_filled(bundle, method, scenario):
    poses, controls = _motion(bundle)
    damaged = _damaged(poses, scenario)
    F = len(damaged)
    res = reconstruct(bundle, damaged, controls[:F], method=method, seed=4, sampler=FAST)
    assert res.poses.shape == (F, P) and res.filled.shape == (F, J)
    assert np.isfinite(res.poses).all()
    observed = ~np.isnan(damaged)
    np.testing.assert_array_equal(res.poses[observed], damaged[observed])  # bit for bit
    np.testing.assert_array_equal(res.filled, missing_joints(damaged))


@pytest.mark.parametrize("method", ["paper", "inpaint"])
def test_short_motion(bundle, method):
    poses, controls = _motion(bundle, F=4)
    damaged = _remove(poses, np.arange(4), RIGHT_ARM)
    res = reconstruct(bundle, damaged, controls, method=method, seed=0, sampler=FAST)
    assert np.isfinite(res.poses).all()
    np.testing.assert_array_equal(res.poses[~np.isnan(damaged)], damaged[~np.isnan(damaged)])


def test_partial_joint_is_missing_as_a_whole(bundle):
    poses, controls = _motion(bundle, F=20)
    damaged = poses.copy()
    damaged[3, 7 * 3 + 1] = np.nan  # only y of joint 7
    res = reconstruct(bundle, damaged, controls, method="paper", seed=0, sampler=FAST)
    assert res.filled[3, 7] and res.filled.sum() == 1
    assert res.poses[3, 7 * 3] != damaged[3, 7 * 3]  # x was regenerated with the joint
    np.testing.assert_array_equal(np.delete(res.poses[3], [21, 22, 23]), np.delete(damaged[3], [21, 22, 23]))


@pytest.mark.parametrize("method", ["paper", "inpaint"])
def test_trailing_frames_of_a_generated_motion_are_its_continuation(perfect, method):
    """With a perfect predictor, frames missing after the last observation are the model's own
    continuation of the motion, which the forward pass reproduces exactly."""
    rng = np.random.default_rng(1)
    norm = perfect.manifest.normalization
    hist = norm.denormalize_pose(rng.normal(size=(T_H, P)) * 0.5)
    ctl = norm.denormalize_control(rng.normal(size=(T_H + 20, 3)) * 0.5)
    gen = generate(perfect, hist, ctl[:T_H], ctl[T_H:], seed=0, sampler=FAST)
    truth = np.concatenate([hist, gen.frames])  # (30, P)
    damaged = truth.copy()
    damaged[22:] = np.nan
    res = reconstruct(perfect, damaged, ctl, method=method, seed=5, sampler=FAST)
    np.testing.assert_allclose(res.poses[22:], truth[22:], atol=2e-4)


def test_seed_reproducibility_and_batching(bundle):
    motions = [_motion(bundle, F=25, seed=i) for i in range(3)]
    damaged = [_remove(p, np.arange(25), RIGHT_ARM) for p, _ in motions]
    controls = [c for _, c in motions]
    for method in ("paper", "inpaint"):
        alone = [reconstruct(bundle, d, c, method=method, seed=s, sampler=FAST) for d, c, s in zip(damaged, controls, [1, 2, 3])]
        again = reconstruct(bundle, damaged[0], controls[0], method=method, seed=1, sampler=FAST)
        np.testing.assert_array_equal(again.poses, alone[0].poses)
        many = reconstruct_many(bundle, damaged, controls, method=method, seeds=[1, 2, 3], sampler=FAST)
        for a, b in zip(alone, many):
            np.testing.assert_allclose(b.poses, a.poses, atol=1e-5)
        other = reconstruct(bundle, damaged[0], controls[0], method=method, seed=9, sampler=FAST)
        assert np.abs(other.poses - alone[0].poses).max() > 1e-4


def test_inpaint_replaces_known_entries_with_diffused_observations(bundle):
    """Before each network call the known entries are sqrt(a_bar) x_obs + sqrt(1 - a_bar) n."""
    m = bundle.manifest
    poses, controls = _motion(bundle, F=30)
    observed = m.normalization.normalize_pose(poses[T_H:T_H + 12]).copy()
    observed[:, 18:27] = np.nan  # right arm unknown
    job = GenerationJob(m, poses[:T_H], controls[:T_H], controls[T_H:T_H + 12], seed=8, sampler=SamplerSpec("ddpm", 10),
                        observed=observed, inpaint=True)
    motion, control = job.window()
    job.start_step(bundle.encode(motion[None], control[None]))
    y = job.sample_for_network()
    ref = np.random.Generator(np.random.PCG64(8))
    y_S = ref.standard_normal((10, P), dtype=np.float32)
    n = ref.standard_normal((10, P), dtype=np.float32)
    ab = bundle.schedule.alpha_bar(100)
    known = ~np.isnan(observed[:10])
    np.testing.assert_allclose(y[known], (np.sqrt(ab) * observed[:10] + np.sqrt(1 - ab) * n)[known], atol=1e-6)
    np.testing.assert_array_equal(y[~known], y_S[~known])


def test_naive_fill_is_linear_interpolation():
    t = np.arange(12, dtype=np.float64)[:, None]
    poses = (t * np.linspace(-1, 1, P)[None] + 0.5).astype(np.float32)  # linear in time
    damaged = poses.copy()
    damaged[3:8] = np.nan
    damaged[:, 0:3] = np.nan  # joint 0 never observed
    mean = np.full(P, 7.0, np.float32)
    out = naive_fill(damaged, mean)
    np.testing.assert_allclose(out[:, 3:], poses[:, 3:], atol=1e-5)
    np.testing.assert_array_equal(out[:, :3], 7.0)
    damaged[10:] = np.nan
    np.testing.assert_allclose(naive_fill(damaged, mean)[10:, 3:], np.repeat(poses[9:10, 3:], 2, 0), atol=1e-6)  # held


def test_naive_method_uses_the_bundle_mean_pose(bundle):
    poses, controls = _motion(bundle, F=10)
    damaged = _remove(poses, np.arange(10), [4])
    res = reconstruct(bundle, damaged, controls, method="naive")
    np.testing.assert_allclose(res.poses[:, 12:15], np.tile(bundle.manifest.normalization.pose_mean[12:15], (10, 1)))


def test_errors(bundle):
    """Programming errors; bad motion is refused at the boundary (tests/model/runtime/test_runtime_cli.py)."""
    poses, controls = _motion(bundle, F=10)
    with pytest.raises(AssertionError, match="nothing is observed"):
        reconstruct(bundle, np.full_like(poses, np.nan), controls, seed=0)
    with pytest.raises(AssertionError):
        reconstruct(bundle, poses, controls[:-1], seed=0)
    with pytest.raises(ValueError, match="method"):
        reconstruct(bundle, poses, controls, method="magic", seed=0)
    with pytest.raises(ValueError, match="seed"):
        reconstruct(bundle, _remove(poses, [0], [1]), controls)


def test_missing_specs_for_the_cli():
    from model.runtime.cli import missing_mask
    from model.skeleton import CMU21, HUMANOID3D

    m = missing_mask(["right-arm@0-4", "frames:8-9"], HUMANOID3D, 12)
    assert m.shape == (12, J)
    np.testing.assert_array_equal(np.flatnonzero(m[0]), RIGHT_ARM)
    assert not m[5:8].any() and m[8:10].all() and not m[10:].any()
    cmu = missing_mask(["right-arm"], CMU21, 3)
    assert [CMU21.joints[j] for j in np.flatnonzero(cmu[0])] == ["RightArm", "RightForeArm", "RightHand", "RightHandIndex1"]
    np.testing.assert_array_equal(np.flatnonzero(missing_mask(["joints:neck+0"], HUMANOID3D, 1)[0]), [0, 2])
    with pytest.raises(SystemExit):
        missing_mask(["left-tail"], HUMANOID3D, 3)
