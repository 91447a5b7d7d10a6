"""``modiff eval`` on a styled model: each test clip is generated (and reconstructed) in its
recorded style, ``--by-style`` rows per style, and the right-arm case of the reconstruction
comparison on the 21-joint cmu21 skeleton.

Everything runs on a perfect analytic bundle (tests/fixtures/bundles.py) whose target pose
depends on the style (``x0 += style @ Ws``), on a tiny synthetic prepared file with per-clip
style and content labels: three styles, three takes each, two clips per take.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.eval import protocol as P
from model.eval import reconstruction_compare as RC
from model.eval.sources import BundleSource, Setting, reconstruct_styled
from model.runtime.bundle import load_bundle
from model.runtime.reconstruction import reconstruct_many
from model.runtime.synthesis import generate
from model.skeleton import CMU21, HUMANOID3D
from tests.fixtures.bundles import make_analytic_bundle
from tests.fixtures.poses import random_rest_pose

SK = CMU21
FPS = 20.0
T = 40  # frames per clip
NAMES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
DATA_STYLES = ("active", "elderly", "normal")  # the styles of the synthetic file's takes
TAKES_PER_STYLE, CLIPS_PER_TAKE = 3, 2
SETTING = Setting("ddim", 4, 5)


def walk_clip(speed: float, seed: int) -> np.ndarray:
    """(T, P + 3): a rest pose (with a little seeded jitter) carried forward at ``speed`` m/s."""
    rest = random_rest_pose(SK, seed=1, std=0.12)
    rng = np.random.default_rng(seed)
    pos = np.repeat(rest[None], T, axis=0) + rng.normal(0.0, 0.003, (T, SK.num_joints, 3))
    controls = np.tile([0.0, speed / FPS, 0.0], (T, 1))
    return np.concatenate([pos.reshape(T, -1), controls], axis=1).astype(np.float32)


def write_styled_data(path: Path, labels: bool = True) -> Path:
    """A prepared file of DATA_STYLES x TAKES_PER_STYLE takes (one segment each) x CLIPS_PER_TAKE
    clips, with per-clip ``style`` and ``content`` labels (``labels=False``: none)."""
    clips, source, segment, start, style = [], [], [], [], []
    for s, name in enumerate(DATA_STYLES):
        for t in range(TAKES_PER_STYLE):
            take = s * TAKES_PER_STYLE + t
            for c in range(CLIPS_PER_TAKE):
                clips.append(walk_clip(0.8 + 0.1 * t + 0.3 * s, seed=10 * take + c))
                source.append(f"walk_{name}_{t:03d}.bvh")
                segment.append(take)
                start.append(T * c)
                style.append(name)
    data = dict(clips=np.stack(clips), skeleton=np.array(json.dumps(SK.to_dict())), fps=np.array(FPS),
                source=np.array(source), segment=np.array(segment), start=np.array(start))
    if labels:
        data.update(style=np.array(style), content=np.array(["walk"] * len(clips)))
    np.savez(path, **data)
    return path


@pytest.fixture(scope="module")
def styled(tmp_path_factory):
    """(styled cmu21 bundle, the same bundle with "elderly" as its default style, data file)."""
    root = tmp_path_factory.mktemp("by-style")
    bundle = make_analytic_bundle(root / "styled", skeleton=SK, styles=NAMES, steps=8, kind="cosine",
                                  default_sampler=("ddim", 4))
    elderly = root / "styled-elderly-default"
    shutil.copytree(bundle, elderly)
    manifest = json.loads((elderly / "manifest.json").read_text())
    manifest["style"]["default"] = "elderly"
    (elderly / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return bundle, elderly, write_styled_data(root / "styled.npz")


class Spy(BundleSource):
    """A BundleSource that records every call's styles and outputs."""

    def __init__(self, path):
        super().__init__(path, "styled")
        self.calls = []

    def generate(self, history, controls, seeds, setting, styles=None):
        out = super().generate(history, controls, seeds, setting, styles=styles)
        self.calls.append(("generate", history, controls, seeds, styles, out))
        return out

    def reconstruct(self, poses, controls, seeds, setting, styles=None):
        out = super().reconstruct(poses, controls, seeds, setting, styles=styles)
        self.calls.append(("reconstruct", poses, controls, seeds, styles, out))
        return out


def test_the_take_split_keeps_each_clips_style(styled):
    _, _, data = styled
    test = P.load_test_set(data, split="take")
    with np.load(data) as z:
        labels = z["style"].astype(str)
    assert test.styles == [str(labels[i]) for i in test.indices]
    assert sorted(set(test.styles)) == sorted(DATA_STYLES)  # a test take of every style (stratified)
    assert len(test.indices) == len(DATA_STYLES) * CLIPS_PER_TAKE


def test_each_clip_is_generated_in_its_recorded_style(styled):
    bundle_dir, _, data = styled
    test = P.load_test_set(data, split="take")
    spy = Spy(bundle_dir)
    K, N = 2, len(test.indices)
    P.evaluate(test, [spy], [SETTING], P.Protocol(seeds=K), progress=False)
    gen = [c for c in spy.calls if c[0] == "generate"]
    assert len(gen) == 1  # complete and incomplete contexts in one batch
    _, history, controls, seeds, styles, out = gen[0]
    assert styles == list(test.styles) * K * 2  # (context, seed, clip) rows, each clip's own style
    assert all(c[4] == list(test.styles) * K for c in spy.calls if c[0] == "reconstruct")
    bundle = load_bundle(bundle_dir)
    T_h = bundle.manifest.history_frames
    for row in (0, N - 1, N + 1, 2 * K * N - 1):  # rows of both seeds and both contexts
        want = generate(bundle, history[row], controls[row, :T_h], controls[row, T_h:], seed=int(seeds[row]),
                        sampler={"name": "ddim", "steps": 4}, frames_per_step=5, style=styles[row]).frames
        np.testing.assert_allclose(out[row], want, rtol=0, atol=1e-5)  # batched vs one row: float error only
    # the style matters: a clip not in the default style differs from its default-style generation
    row = next(i for i, s in enumerate(styles) if s != bundle.manifest.style.default)
    default = generate(bundle, history[row], controls[row, :T_h], controls[row, T_h:], seed=int(seeds[row]),
                       sampler={"name": "ddim", "steps": 4}, frames_per_step=5).frames
    assert np.abs(out[row] - default).max() > 1e-3


@pytest.mark.parametrize("method", ["paper", "inpaint"])
def test_a_styled_reconstruction_is_the_runtimes_in_that_style(styled, method):
    """In the default style it is ``reconstruct_many`` bit for bit; in "elderly" it is
    ``reconstruct_many`` on the same bundle with "elderly" as its default style."""
    bundle_dir, elderly_dir, data = styled
    bundle, elderly = load_bundle(bundle_dir), load_bundle(elderly_dir)
    test = P.load_test_set(data, split="take")
    poses = test.poses[:2, :30].copy()
    poses[:, :10, 3 * 17:] = np.nan  # the right arm (RightArm and below) of the first 10 frames
    poses[:, 15:20] = np.nan  # and 5 whole frames
    controls, seeds = list(test.controls[:2, :30]), [3, 4]
    kw = dict(method=method, seeds=seeds, sampler={"name": "ddim", "steps": 4}, frames_per_step=5)
    base = [r.poses for r in reconstruct_many(bundle, list(poses), controls, **kw)]
    same = [r.poses for r in reconstruct_styled(bundle, list(poses), controls, styles=["normal", "normal"], **kw)]
    np.testing.assert_array_equal(np.stack(same), np.stack(base))
    styled_ = [r.poses for r in reconstruct_styled(bundle, list(poses), controls, styles=["elderly", None], **kw)]
    want = [r.poses for r in reconstruct_many(elderly, list(poses), controls, **kw)]
    np.testing.assert_array_equal(styled_[0], want[0])
    np.testing.assert_array_equal(styled_[1], base[1])  # None: the bundle's default
    assert np.nanmax(np.abs(styled_[0] - base[0])) > 1e-3
    observed = ~np.isnan(poses[0])
    np.testing.assert_array_equal(styled_[0][observed], poses[0][observed])


def test_unlabelled_data_and_unstyled_models_are_called_as_before(styled, tmp_path):
    bundle_dir, _, _ = styled
    test = P.load_test_set(write_styled_data(tmp_path / "plain.npz", labels=False), split="take", test_fraction=0.3)
    assert test.styles is None
    spy = Spy(bundle_dir)
    P.evaluate(test, [spy], [SETTING], P.Protocol(seeds=1), progress=False)
    assert spy.calls and all(c[4] is None for c in spy.calls)
    with pytest.raises(ValueError, match="no style labels"):
        P.evaluate(test, [spy], [SETTING], P.Protocol(seeds=1, by_style=True), progress=False)


def test_labelled_data_on_a_model_without_styles_gets_no_style(styled, tmp_path):
    _, _, data = styled
    plain = BundleSource(make_analytic_bundle(tmp_path / "plain", skeleton=SK, steps=8, kind="cosine",
                                                    default_sampler=("ddim", 4)), "plain")
    assert plain.styles == ()
    seen = []
    orig = plain.generate

    def spy(*args, **kw):
        seen.append(kw)
        return orig(*args, **kw)

    plain.generate = spy
    test = P.load_test_set(data, split="take")
    result = P.evaluate(test, [plain], [SETTING], P.Protocol(seeds=1, by_style=True, incomplete=False),
                        progress=False)
    assert seen == [{}]
    assert [g["style"] for g in result.report["settings"][0]["by_style"]] == sorted(DATA_STYLES)


def test_a_style_the_model_does_not_take_is_refused(styled, tmp_path):
    _, _, data = styled
    two = BundleSource(make_analytic_bundle(tmp_path / "two", skeleton=SK, steps=8, styles=["active", "normal"],
                                               default_sampler=("ddim", 4)))
    with pytest.raises(ValueError, match=r"\['elderly'\] are not styles of this model"):
        P.evaluate(P.load_test_set(data, split="take"), [two], [SETTING], P.Protocol(seeds=1), progress=False)


def test_by_style_rows_are_the_rows_of_each_styles_clips_alone(styled):
    bundle_dir, _, data = styled
    test = P.load_test_set(data, split="take")
    src = BundleSource(bundle_dir, "styled")
    protocol = P.Protocol(seeds=2, by_style=True)
    entry = P.evaluate(test, [src], [SETTING], protocol, progress=False).report["settings"][0]
    groups = entry["by_style"]
    assert [g["style"] for g in groups] == sorted(DATA_STYLES)
    for g in groups:
        keep = [i for i, s in enumerate(test.styles) if s == g["style"]]
        assert g["clips"] == len(keep) == CLIPS_PER_TAKE and g["clip_indices"] == test.indices[keep].tolist()
        assert [r["model"] for r in g["complete"]["rows"]] == ["Recorded data", "styled"]
        assert [r["model"] for r in g["incomplete"]["rows"]] == ["Recorded data", "styled"]
        # the same as evaluating that style's clips alone (seeds follow the clip's index in the file)
        alone = dataclasses.replace(test, clips=test.clips[keep], indices=test.indices[keep],
                                    sources=[test.sources[i] for i in keep], styles=[test.styles[i] for i in keep],
                                    training_parts=[test.training_parts[i] for i in keep])
        ref = P.evaluate(alone, [src], [SETTING], P.Protocol(seeds=2), progress=False).report["settings"][0]
        for cond in ("complete", "incomplete"):
            for got, want in zip(g[cond]["rows"], ref[cond]["rows"]):
                for key in ("rmse", "f_est", "v_tol95", "skate", "bones_off_15", "f_est_rel", "rmse_ge", "rmse_re"):
                    if key in want["metrics"]:
                        assert got["metrics"][key] == want["metrics"][key], (g["style"], cond, key)


def test_modiff_eval_by_style_end_to_end(styled, tmp_path):
    from model.eval import cli

    bundle_dir, _, data = styled
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "report"
    args = parser.parse_args([
        "--bundle", f"styled={bundle_dir}", "--data", str(data), "--out", str(out), "--split", "take",
        "--by-style", "--sampler", "default", "--foot-lock", "model", "--foot-lock", "off", "--seeds", "2",
        "--no-progress",
    ])
    assert cli.run(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["protocol"]["by_style"] is True
    assert report["data"]["styles"] == {s: CLIPS_PER_TAKE for s in DATA_STYLES}
    assert report["models"][0]["styles"] == list(NAMES)
    assert len(report["settings"]) == 2  # served (the bundle's lock choice) and the network alone
    for entry in report["settings"]:
        assert [(g["style"], g["clips"]) for g in entry["by_style"]] == [(s, CLIPS_PER_TAKE) for s in DATA_STYLES]
    md = (out / "report.md").read_text()
    assert "## By style: every model under every sampler setting" in md
    assert "Recorded styles of the test clips: active 2, elderly 2, normal 2 clips; styled generated each clip" in md
    for s in DATA_STYLES:
        assert f"| {s}: Recorded data ({CLIPS_PER_TAKE} clips) |" in md
        # served (the bundle's own sampler and lock choice) and the network alone, each row labelled
        assert f"| {s}: styled, ddim:4, 1 frame(s) per step [default] |" in md
        assert f"| {s}: styled, ddim:4, 1 frame(s) per step, no foot lock [default] |" in md
    assert "### By style: Table II" in md
    # --by-style on data without labels is refused
    plain = write_styled_data(tmp_path / "plain.npz", labels=False)
    args = parser.parse_args(["--bundle", str(bundle_dir), "--data", str(plain), "--out", str(tmp_path / "x"),
                              "--by-style", "--split", "take", "--no-progress"])
    assert cli.run(args) == 2


# --- the reconstruction comparison on cmu21 -------------------------------------------------


def test_the_right_arm_comes_from_the_skeleton():
    def arm(sk):
        return [sk.joints[j] for j in np.flatnonzero(RC.scenarios(sk, 30, 10, 10)["right arm, past"][0])]

    assert arm(CMU21) == ["RightArm", "RightForeArm", "RightHand", "RightHandIndex1"]
    assert arm(HUMANOID3D) == ["right_shoulder", "right_elbow", "right_wrist"]
    masks = RC.scenarios(CMU21, 30, 10, 10)
    assert masks["right arm, past"][10:].sum() == 0 and masks["right arm, all frames"].sum() == 30 * 4
    assert masks["10 frames dropped"][10:20].all() and masks["10 frames dropped"].sum() == 10 * CMU21.num_joints


def test_reconstruction_compare_on_a_styled_cmu21_bundle_by_take(styled, tmp_path):
    bundle_dir, _, data = styled
    out = tmp_path / "recon.md"
    assert RC.main(["--bundle", str(bundle_dir), "--data", str(data), "--split", "take", "--max-clips", "0",
                    "--seeds", "1", "--gap", "10", "--gap-target", "0.7", "--methods", "paper,inpaint,naive,mean",
                    "--sampler", "ddim", "--steps", "4", "--out", str(out)]) == 0
    text = out.read_text()
    assert "right arm (cmu21): RightArm, RightForeArm, RightHand, RightHandIndex1" in text
    assert "each clip filled in its recorded style (active 2, elderly 2, normal 2 clips)" in text
    assert f"{len(DATA_STYLES) * CLIPS_PER_TAKE} held-back test clips (whole test takes of the split by take)" in text
    rows = json.loads(out.with_suffix(".json").read_text())
    by = {(r["scenario"], r["method"]): r for r in rows}
    assert by[("10 frames dropped", "inpaint")]["target"] == 0.7 and by[("10 frames dropped", "paper")]["target"] == 0.7
    assert by[("right arm, past", "paper")]["baseline"] == "mean"
    assert by[("right arm, past", "inpaint")]["target"] == 0.5
    assert "| 10 frames dropped | inpaint |" in text and "<= 0.7 |" in text


# --- a styled training run (PyTorch) --------------------------------------------------------


def test_a_styled_training_run_generates_and_reconstructs_in_each_rows_style(tmp_path):
    torch = pytest.importorskip("torch")
    from model.eval.sources import RunSource
    from model.nn.config import get_preset
    from model.nn.run_dir import CHECKPOINT
    from model.nn.network import MoDiff
    from tests.fixtures.bundles import analytic_normalization

    cfg = get_preset("tiny").replace(model={"pose_dim": SK.pose_dim, "styles": NAMES})
    torch.manual_seed(0)
    net = MoDiff(cfg.model).eval()
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"config": cfg.to_dict(), "model": net.state_dict(), "skeleton": SK.to_dict(), "fps": FPS,
                "normalization": analytic_normalization(SK), "step": 0, "seconds": 0.0}, run / CHECKPOINT)
    src = RunSource(run, "styled run")
    assert src.styles == NAMES and src.bundle.manifest.style.default == "normal"
    clips = np.stack([walk_clip(1.0, seed=i) for i in range(2)])
    hist, ctl, seeds = clips[:, :10, :SK.pose_dim], clips[:, :20, SK.pose_dim:], np.array([1, 2])
    setting = Setting("ddim", 2, 5)
    default = src.generate(hist, ctl, seeds, setting)
    np.testing.assert_array_equal(src.generate(hist, ctl, seeds, setting, styles=["normal", None]), default)
    mixed = src.generate(hist, ctl, seeds, setting, styles=["elderly", "normal"])
    assert np.abs(mixed[0] - default[0]).max() > 1e-4
    np.testing.assert_array_equal(mixed[1], default[1])  # rows are independent
    alone = src.generate(hist[:1], ctl[:1], seeds[:1], setting, styles=["elderly"])
    np.testing.assert_allclose(alone[0], mixed[0], rtol=0, atol=1e-5)
    window = clips[:, :20, :SK.pose_dim].copy()
    window[:, :10, 3 * 17:] = np.nan
    filled = src.reconstruct(window, ctl, seeds, setting, styles=["elderly", "active"])
    assert np.isfinite(filled).all()
    np.testing.assert_array_equal(filled[:, :, :51], window[:, :, :51])  # observed values kept
    assert np.abs(filled - src.reconstruct(window, ctl, seeds, setting)).max() > 1e-4


def test_a_streamed_styled_bundle_streams_each_row_in_its_style(styled):
    from model.runtime.synthesis import stream_many

    bundle_dir, _, data = styled
    test = P.load_test_set(data, split="take")
    src = BundleSource(bundle_dir)
    setting = Setting("ddim", 4, 5, stream=True, stream_lookahead=0)
    hist, ctl, seeds = test.poses[:2, :10], test.controls[:2, :30], np.array([5, 6])
    got = src.generate(hist, ctl, seeds, setting, styles=["elderly", "active"])
    want = stream_many(src.bundle, list(hist), list(ctl[:, :10]), list(ctl[:, 10:]), seeds=[5, 6],
                       sampler={"name": "ddim", "steps": 4}, frames_per_step=5, lookahead=0,
                       styles=["elderly", "active"])
    np.testing.assert_array_equal(got, np.stack([w.frames for w in want]))
    assert np.abs(got - src.generate(hist, ctl, seeds, setting)).max() > 1e-3
