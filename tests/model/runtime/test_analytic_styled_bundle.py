"""The styled analytic test bundle (tests/fixtures/bundles.py): a real styled bundle whose outputs
the numpy ``AnalyticModel`` predicts, on both skeletons; and bundles without styles unchanged."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from model.runtime.bundle import STYLE_INPUT, load_bundle
from model.runtime.rollout import GenerationJob, run_to_completion
from model.runtime.samplers import SamplerSpec
from model.skeleton import CMU21, HUMANOID3D
from tests.fixtures.bundles import AnalyticModel, make_analytic_bundle

NAMES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
T_H = T_P = 10
RAMP = 4
DDIM = SamplerSpec("ddim", 5)

# sha256 of the graphs ``make_analytic_bundle(dir)`` wrote before styles existed (onnx 1.24): a
# bundle without styles must stay byte for byte what every other test was written against.
UNSTYLED_SHA256 = {
    "humanoid3d": {"encoder.onnx": "2b1184d59b6289173887dd939d39f034af3cc0156bd76174701a0b69c9966ee2",
                   "decoder.onnx": "cf54a90ac23ac0536b06a5e09bc854de8b09c7bd74c7b1a598ccc0d9808ecc34"},
    "cmu21": {"encoder.onnx": "51e6f640902d7c73bce6f30d1142fd0e6b8e3e4fb6838a61e727b809c8bbff34",
              "decoder.onnx": "86ecafc46bae14fd52ae3208fdf680e0eb8ec7bd4bfa3417e4b50dc69bd1dbbf"},
}


@pytest.fixture(scope="module", params=[HUMANOID3D, CMU21], ids=lambda s: s.name)
def styled(request, tmp_path_factory):
    path = make_analytic_bundle(tmp_path_factory.mktemp(f"styled-{request.param.name}"), skeleton=request.param,
                                styles=NAMES, style_ramp_frames=RAMP)
    return load_bundle(path), AnalyticModel.from_dir(path)


def _request(bundle, n=12, seed=0):
    rng = np.random.default_rng(seed)
    norm, P = bundle.manifest.normalization, bundle.pose_dim
    return (norm.denormalize_pose(rng.normal(size=(T_H, P))), norm.denormalize_control(rng.normal(size=(T_H, 3))),
            norm.denormalize_control(rng.normal(size=(n, 3))))


def _one_hot(name):
    w = np.zeros(len(NAMES))
    w[NAMES.index(name)] = 1.0
    return w


def _weights(frames, first, change=None):
    """Style weights of ``frames`` by hand: ``first``, then a change ``(f, name)`` ramping over RAMP frames."""
    w = np.tile(_one_hot(first), (len(frames), 1))
    if change is not None:
        f, name = change
        alpha = np.clip((np.asarray(frames) - f) / RAMP, 0.0, 1.0)[:, None]
        w = w + alpha * (_one_hot(name) - _one_hot(first))
    return w


def _reference(bundle, am, hist, hctl, ctl, first, change=None):
    """The perfect predictor's rollout (one frame a step): frame j is x0 of window j's first frame."""
    norm = bundle.manifest.normalization
    m = norm.normalize_pose(hist).astype(np.float64)
    c = np.concatenate([norm.normalize_control(hctl), norm.normalize_control(ctl)]).astype(np.float64)
    out = []
    for j in range(len(ctl)):
        window = c[np.minimum(np.arange(j, j + T_H + T_P), len(c) - 1)]  # extra frames repeat the last control
        w = _weights(np.arange(j - T_H, j + T_P), first, change)
        x0 = am.target(m[None], window[None], w[None])[0]  # (T_p, P)
        out.append(x0[0])
        m = np.concatenate([m[1:], x0[:1]])
    return norm.denormalize_pose(np.array(out))


def _run(bundle, hist, hctl, ctl, **kw):
    job = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=0, sampler=DDIM, **kw)
    run_to_completion(bundle, [job])
    return job.frames


def test_a_styled_bundle_loads_with_its_style_section_and_input(styled):
    bundle, am = styled
    m = bundle.manifest
    assert m.style is not None and m.style.names == NAMES and m.style.default == "normal"
    assert m.style.ramp_frames == RAMP and m.encoder.inputs == ("motion", "control", STYLE_INPUT)
    assert bundle.extra_encoder_inputs() == {STYLE_INPUT: (T_H + T_P, len(NAMES))}
    assert am.Ws.shape == (len(NAMES), bundle.pose_dim) and am.styles == NAMES and am.default_style == "normal"


def test_the_encoder_adds_the_future_style_weights_through_ws(styled):
    bundle, am = styled
    rng = np.random.default_rng(3)
    motion = rng.normal(size=(3, T_H, bundle.pose_dim)).astype(np.float32)
    control = rng.normal(size=(3, T_H + T_P, 3)).astype(np.float32)
    style = rng.dirichlet(np.ones(len(NAMES)), size=(3, T_H + T_P)).astype(np.float32)  # blends, per frame
    got = bundle.encode(motion, control, style=style)["memory"]
    np.testing.assert_allclose(got, am.target(motion, control, style), atol=1e-4)
    # None is the default style on every frame; the history frames' weights are not read
    np.testing.assert_allclose(bundle.encode(motion, control)["memory"], am.target(motion, control, "normal"), atol=1e-4)
    style[:, :T_H] = rng.dirichlet(np.ones(len(NAMES)), size=(3, T_H))
    np.testing.assert_allclose(bundle.encode(motion, control, style=style)["memory"], got, atol=1e-5)


def test_two_styles_give_the_rollouts_the_analytic_model_predicts(styled):
    bundle, am = styled
    hist, hctl, ctl = _request(bundle)
    a = _run(bundle, hist, hctl, ctl, style="elderly")
    b = _run(bundle, hist, hctl, ctl, style="youthful")
    np.testing.assert_allclose(a, _reference(bundle, am, hist, hctl, ctl, "elderly"), atol=1e-4)
    np.testing.assert_allclose(b, _reference(bundle, am, hist, hctl, ctl, "youthful"), atol=1e-4)
    # the first frame differs by exactly (w_A - w_B) @ Ws, in raw units
    std = bundle.manifest.normalization.pose_std
    expected = ((_one_hot("elderly") - _one_hot("youthful")) @ am.Ws) * std
    np.testing.assert_allclose(a[0] - b[0], expected, atol=1e-4)
    assert np.abs(a - b).min(axis=1).max() > 0 and np.abs(a - b).max() > 0.05
    # no style is the manifest's default
    np.testing.assert_allclose(_run(bundle, hist, hctl, ctl), _run(bundle, hist, hctl, ctl, style="normal"), atol=0)


def test_a_style_change_ramps_in_the_rollout_as_predicted(styled):
    bundle, am = styled
    hist, hctl, ctl = _request(bundle, n=20, seed=1)
    f = 12
    job = GenerationJob(bundle.manifest, hist, hctl, ctl, seed=0, sampler=DDIM, style="active")
    job.set_style("exhausted", at_frame=f)
    run_to_completion(bundle, [job])
    expected = _reference(bundle, am, hist, hctl, ctl, "active", change=(f, "exhausted"))
    np.testing.assert_allclose(job.frames, expected, atol=1e-4)
    unchanged = _reference(bundle, am, hist, hctl, ctl, "active")
    # a committed frame is its window's first: frames up to f (which still has the old style) are unmoved
    diff = np.abs(job.frames - unchanged).max(axis=1)
    first = f + 1
    assert diff[:first].max() < 1e-4 and diff[first] > 1e-3 and diff[-1] > 0.05


def test_license_and_name_go_into_the_manifest(tmp_path):
    path = make_analytic_bundle(tmp_path / "b", styles=["elderly", "youthful"], license="CC-BY-NC-4.0",
                                name="styled-analytic")
    d = json.loads((path / "manifest.json").read_text())
    assert d["license"] == "CC-BY-NC-4.0" and d["model"]["name"] == "styled-analytic"
    assert d["style"] == {"names": ["elderly", "youthful"], "default": "elderly", "ramp_frames": 10}
    assert d["encoder"]["inputs"] == ["motion", "control", "style"]
    plain = json.loads((make_analytic_bundle(tmp_path / "p") / "manifest.json").read_text())
    assert "license" not in plain and "style" not in plain and plain["model"]["name"] == "analytic-humanoid3d"


@pytest.mark.parametrize("skeleton", [HUMANOID3D, CMU21], ids=lambda s: s.name)
def test_a_bundle_without_styles_is_unchanged(tmp_path, skeleton):
    ref = make_analytic_bundle(tmp_path / "ref", skeleton=skeleton)
    none = make_analytic_bundle(tmp_path / "none", skeleton=skeleton, styles=None)
    for f in ("encoder.onnx", "decoder.onnx", "manifest.json"):
        assert (none / f).read_bytes() == (ref / f).read_bytes(), f
    for f, sha in UNSTYLED_SHA256[skeleton.name].items():
        assert hashlib.sha256((ref / f).read_bytes()).hexdigest() == sha, f"{f} of an unstyled analytic bundle changed"
    am = AnalyticModel.from_dir(ref)
    assert am.Ws is None and am.styles == () and "Ws" not in np.load(ref / "analytic.npz").files
    # the styled bundle draws Ws apart: its other parameters and its decoder are the unstyled ones
    styled = make_analytic_bundle(tmp_path / "styled", skeleton=skeleton, styles=NAMES)
    sm = AnalyticModel.from_dir(styled)
    for k in ("W", "W2", "bias", "alpha_bars"):
        np.testing.assert_array_equal(getattr(sm, k), getattr(am, k))
    assert (styled / "decoder.onnx").read_bytes() == (ref / "decoder.onnx").read_bytes()
    assert (styled / "encoder.onnx").read_bytes() != (ref / "encoder.onnx").read_bytes()
