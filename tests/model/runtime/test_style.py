"""Style as a per-frame control, torch-free: the ramp of a change, the manifest's ``style`` section,
and the refusals (an unknown style name, a style for a bundle without styles)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.runtime.bundle import BundleError, Manifest, load_bundle, read_manifest
from model.runtime.rollout import GenerationJob
from model.runtime.style import StyleError, StyleSpec, StyleTrack, default_style
from modiff.cli import main

NAMES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
DATA = Path(__file__).resolve().parents[3] / "data" / "prepared" / "humanoid3d.npz"


def one_hot(name: str) -> np.ndarray:
    w = np.zeros(len(NAMES), np.float32)
    w[NAMES.index(name)] = 1.0
    return w


def spec(ramp: int = 10) -> StyleSpec:
    return StyleSpec(NAMES, default_style(NAMES), ramp)


def test_the_default_style_is_normal_when_present_else_the_first():
    assert default_style(NAMES) == "normal"
    assert default_style(("elderly", "youthful")) == "elderly"
    assert StyleSpec.from_dict({"names": list(NAMES), "ramp_frames": 4}).default == "normal"


@pytest.mark.parametrize("ramp", [1, 4, 10])
def test_a_change_ramps_linearly_over_exactly_ramp_frames_from_its_frame(ramp):
    track = StyleTrack(spec(ramp), "normal")
    f = 25
    track.set_style("exhausted", f)
    frames = np.arange(-10, f + ramp + 8)
    w = track.weights(frames)
    a, b = one_hot("normal"), one_hot("exhausted")
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(w[frames <= f], np.tile(a, (int((frames <= f).sum()), 1)))  # history too
    np.testing.assert_array_equal(w[frames >= f + ramp], np.tile(b, (int((frames >= f + ramp).sum()), 1)))
    for i in range(ramp + 1):  # frame f + i is i/R of the way from A to B
        np.testing.assert_allclose(w[frames == f + i][0], a + (i / ramp) * (b - a), atol=1e-6)
    # only the two styles take part, and B's weight grows by the same 1/R every frame
    inside = w[(frames >= f) & (frames <= f + ramp)]
    others = np.delete(np.arange(len(NAMES)), [NAMES.index("normal"), NAMES.index("exhausted")])
    assert not inside[:, others].any()
    np.testing.assert_allclose(np.diff(inside[:, NAMES.index("exhausted")]), 1.0 / ramp, atol=1e-6)


def test_ramp_frames_zero_switches_at_the_change_frame():
    track = StyleTrack(spec(0), "active")
    track.set_style("elderly", 7)
    w = track.weights(np.arange(5, 10))
    np.testing.assert_array_equal(w, [one_hot("active")] * 2 + [one_hot("elderly")] * 3)


def test_an_interrupted_ramp_starts_from_the_blend_where_it_is():
    track = StyleTrack(spec(10), "normal")
    track.set_style("exhausted", 20)
    blend = track.weights(np.array([24]))[0]  # 40 % of the way to exhausted
    np.testing.assert_allclose(blend, 0.6 * one_hot("normal") + 0.4 * one_hot("exhausted"), atol=1e-6)
    track.set_style("youthful", 24)
    w = track.weights(np.arange(20, 40))
    np.testing.assert_allclose(w[4], blend, atol=1e-6)  # no jump at the interruption
    np.testing.assert_allclose(w[4 + 5], 0.5 * blend + 0.5 * one_hot("youthful"), atol=1e-6)
    np.testing.assert_array_equal(w[4 + 10], one_hot("youthful"))
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    assert np.abs(np.diff(w, axis=0)).max() <= 0.1 + 1e-6  # never more than 1/R per frame


def test_changes_must_come_in_frame_order_and_old_ones_are_forgotten():
    track = StyleTrack(spec(2), "normal")
    for k, name in enumerate(["active", "elderly", "normal"] * 20):  # a stream with a change every 5 frames
        track.set_style(name, 5 * k)
        track.forget_before(5 * k - 10)
        assert track.changes <= 4
    later = track.weights(np.arange(285, 300))  # frames from the last forget_before on are intact
    fresh = StyleTrack(spec(2), "normal")
    for k, name in enumerate(["active", "elderly", "normal"] * 20):
        fresh.set_style(name, 5 * k)
    np.testing.assert_array_equal(later, fresh.weights(np.arange(285, 300)))
    with pytest.raises(ValueError, match="before the previous change"):
        track.set_style("active", 3)


def test_unknown_style_names_list_the_known_ones():
    with pytest.raises(StyleError, match=r"unknown style 'sleepy' \(this model's styles: active, elderly, "
                                         r"exhausted, feminine, masculine, normal, youthful\)"):
        StyleTrack(spec(), "sleepy")
    track = StyleTrack(spec())
    with pytest.raises(StyleError, match="unknown style 'Normal'"):
        track.set_style("Normal", 3)
    assert issubclass(StyleError, ValueError)


@pytest.mark.parametrize("section, message", [
    ({"names": [], "ramp_frames": 3}, "names: expected at least one style"),
    ({"names": ["a", "a"], "ramp_frames": 3}, "each style at most once"),
    ({"names": ["a", "b"], "default": "c", "ramp_frames": 3}, "default: 'c' is not one of"),
    ({"names": ["a", "b"], "ramp_frames": -1}, "ramp_frames: expected an integer >= 0"),
    ({"names": ["a", "b"]}, "ramp_frames: missing"),
    ({"names": "ab", "ramp_frames": 1}, "names: expected a list"),
])
def test_a_bad_style_section_names_its_field(section, message):
    with pytest.raises(ValueError, match=message):
        StyleSpec.from_dict(section)


def _styled_manifest_dict(bundle_dir: Path, names=NAMES, inputs=("motion", "control", "style")) -> dict:
    d = json.loads((bundle_dir / "manifest.json").read_text())
    d["style"] = {"names": list(names), "default": default_style(names), "ramp_frames": 6}
    d["encoder"]["inputs"] = list(inputs)
    return d


def test_an_unstyled_manifest_parses_and_round_trips_exactly_as_before(analytic_bundle_dir):
    raw = json.loads((analytic_bundle_dir / "manifest.json").read_text())
    m = Manifest.from_dict(raw)
    assert m.style is None and m.encoder.inputs == ("motion", "control")
    assert "style" not in m.to_dict() and m.to_dict() == raw


def test_a_styled_manifest_round_trips_its_style_section(analytic_bundle_dir):
    d = _styled_manifest_dict(analytic_bundle_dir)
    m = Manifest.from_dict(d)
    assert m.style == StyleSpec(NAMES, "normal", 6) and m.style.width == 7
    assert m.encoder.inputs == ("motion", "control", "style")
    assert Manifest.from_dict(json.loads(json.dumps(m.to_dict()))).to_dict() == m.to_dict()
    assert m.to_dict()["style"] == {"names": list(NAMES), "default": "normal", "ramp_frames": 6}


def test_the_style_section_and_the_style_input_go_together(analytic_bundle_dir):
    with pytest.raises(ValueError, match=r"encoder\.inputs: expected \['motion', 'control', 'style'\]"):
        Manifest.from_dict(_styled_manifest_dict(analytic_bundle_dir, inputs=("motion", "control")))
    d = _styled_manifest_dict(analytic_bundle_dir)
    del d["style"]
    with pytest.raises(ValueError, match="a style input needs the manifest's style section"):
        Manifest.from_dict(d)
    d = _styled_manifest_dict(analytic_bundle_dir)
    d["style"]["ramp_frames"] = "ten"
    with pytest.raises(ValueError, match="style: ramp_frames"):
        Manifest.from_dict(d)


def test_a_styled_manifest_over_a_graph_without_the_style_input_is_refused(analytic_bundle_dir, tmp_path):
    dst = tmp_path / "b"
    shutil.copytree(analytic_bundle_dir, dst)
    (dst / "manifest.json").write_text(json.dumps(_styled_manifest_dict(dst)))
    with pytest.raises(BundleError, match=r"encoder\.onnx: input 'style' missing"):
        load_bundle(dst)


def _job(manifest, **kw):
    P = manifest.pose_dim
    hist = np.tile(manifest.normalization.pose_mean, (10, 1))
    ctl = np.tile([0.0, 0.05, 0.0], (10, 1)).astype(np.float32)
    return GenerationJob(manifest, hist, ctl, ctl[:4], seed=0, **kw), P


def test_a_style_for_a_bundle_without_styles_is_refused(analytic_bundle_dir):
    m = read_manifest(analytic_bundle_dir)
    with pytest.raises(StyleError, match="style 'normal': this model has no styles"):
        _job(m, style="normal")
    job, _ = _job(m)
    assert job.style_window() is None
    with pytest.raises(StyleError, match="this model has no styles"):
        job.set_style("exhausted", 2)


def test_an_unstyled_bundle_is_called_exactly_as_before(analytic_bundle_dir):
    """The encoder call of a bundle without styles takes motion and control only."""
    from model.runtime.rollout import tick

    bundle = load_bundle(analytic_bundle_dir)
    calls = []

    class Spy:
        def __getattr__(self, name):
            return getattr(bundle, name)

        def encode(self, *args, **kwargs):
            calls.append((len(args), sorted(kwargs)))
            return bundle.encode(*args, **kwargs)

    job, _ = _job(bundle.manifest)
    while not job.done:
        tick(Spy(), [job])
    assert calls and all(c == (2, []) for c in calls)


def test_the_cli_refuses_a_style_for_a_bundle_without_styles(analytic_bundle_dir, tmp_path):
    base = ["generate", "--bundle", str(analytic_bundle_dir), "--history", f"{DATA}:0", "--controls", "walk",
            "--frames", "4", "--steps", "2", "--out", str(tmp_path / "x.npz"), "--log-level", "WARNING"]
    with pytest.raises(SystemExit, match="--style: style 'normal': this model has no styles"):
        main(base + ["--style", "normal"])
    with pytest.raises(SystemExit, match="--style-change: style 'elderly': this model has no styles"):
        main(base + ["--style-change", "2:elderly"])
    with pytest.raises(SystemExit, match=r"--style-change: '2-elderly': expected FRAME:NAME"):
        main(base + ["--style-change", "2-elderly"])
    assert main(base) == 0
    with np.load(tmp_path / "x.npz") as z:
        assert "style_weights" not in z.files
