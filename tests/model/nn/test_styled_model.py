"""Style as a per-frame control through training, export and the runtime.

A tiny styled prepared file (the real humanoid3d clips, each take labelled with one of three
styles) is trained a few steps, exported, and run: the manifest lists the names, the encoder
graph has the ``style`` input, onnxruntime matches torch with style, the output follows the style
alone, a change ramps into the encoder's window aligned with the controls, and the runtime
rollout matches the PyTorch reference sampler through a change. Unlabelled data keeps training the
unstyled model it always did.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.dataset import PreparedData, load_prepared, save_prepared
from model.nn.config import Config, get_preset
from model.nn.network import MoDiff
from model.runtime.bundle import load_bundle
from model.runtime.samplers import SamplerSpec
from model.runtime.style import StyleError, StyleTrack

STYLES = ("elderly", "exhausted", "normal")  # sorted: the one-hot order training gives them
ATOL = 1e-4


@pytest.fixture(scope="module")
def styled_data(real_data, tmp_path_factory) -> Path:
    """The real prepared clips with a style per take (segment), as the Bandai data has one per file."""
    data = load_prepared(real_data)
    takes = np.unique(data.segment, return_inverse=True)[1]
    order = ("normal", "elderly", "exhausted")  # not sorted: training must sort the names itself
    style = np.array([order[t % 3] for t in takes])
    path = tmp_path_factory.mktemp("styled") / "styled.npz"
    save_prepared(path, PreparedData(data.clips, data.skeleton, data.fps, data.source, data.segment, data.start,
                                     data.licence, style=style))
    return path


@pytest.fixture(scope="module")
def styled_run(styled_data, tmp_path_factory) -> Path:
    from model.nn.train import train

    out = tmp_path_factory.mktemp("styled_run")
    cfg = get_preset("tiny").replace(train={"max_steps": 12, "eval_every": 12, "checkpoint_every": 12})
    train(cfg, styled_data, out, threads=1, progress=False)
    return out


@pytest.fixture(scope="module")
def styled_bundle(styled_run, tmp_path_factory) -> Path:
    from model.nn.export import export_run

    out = tmp_path_factory.mktemp("styled_bundle")
    export_run(styled_run, out, exporter="torchscript")
    return out


def checkpoint(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)


def history(bundle, data_path: Path, clip: int = 0):
    m = bundle.manifest
    c = load_prepared(data_path).clips[clip]
    T_h, P = m.history_frames, m.pose_dim
    return c[:T_h, :P], c[:T_h, P:], c[T_h:, P:]


def test_style_names_flow_from_the_prepared_file_to_the_manifest_and_the_graph(styled_run, styled_bundle):
    import onnx

    cfg = Config.from_dict(checkpoint(styled_run)["config"])
    assert cfg.model.styles == STYLES and cfg.model.style_dim == 3
    m = json.loads((styled_bundle / "manifest.json").read_text())
    assert m["style"] == {"names": list(STYLES), "default": "normal", "ramp_frames": cfg.model.style_ramp_frames}
    assert m["encoder"]["inputs"] == ["motion", "control", "style"] and m["format_version"] == 1
    enc = onnx.load(str(styled_bundle / "encoder.onnx")).graph
    assert [i.name for i in enc.input] == ["motion", "control", "style"]
    dims = enc.input[2].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [20, 3]  # (B, T_h + T_p, K)
    bundle = load_bundle(styled_bundle)  # the runtime's checks, the style input's shape included
    assert bundle.manifest.style.names == STYLES and bundle.manifest.style.default == "normal"


def test_torch_and_onnxruntime_agree_with_style(styled_run, styled_bundle):
    from model.nn.export import load_run

    bundle = load_bundle(styled_bundle)
    model, _, _ = load_run(styled_run)
    rng = np.random.default_rng(3)
    B = 5
    motion = rng.standard_normal((B, 10, 45), dtype=np.float32)
    control = rng.standard_normal((B, 20, 3), dtype=np.float32)
    hot = np.eye(3, dtype=np.float32)[rng.integers(0, 3, (B, 20))]  # one-hots, then blends
    blend = rng.dirichlet(np.ones(3), (B, 20)).astype(np.float32)
    for style in (hot, blend):
        ctx = bundle.encode(motion, control, style)
        with torch.no_grad():
            want = model.encode(torch.from_numpy(motion), torch.from_numpy(control), torch.from_numpy(style))
        for name in ("cross_k", "cross_v"):
            np.testing.assert_allclose(ctx[name], want[name].numpy(), atol=ATOL)
    y_s, step = rng.standard_normal((B, 10, 45), dtype=np.float32), np.array([1, 20, 4, 9, 15], np.int64)
    with torch.no_grad():
        want = model.denoise(torch.from_numpy(y_s), torch.from_numpy(step),
                             {k: torch.from_numpy(v) for k, v in ctx.items()}).numpy()
    np.testing.assert_allclose(bundle.denoise(y_s, step, ctx), want, atol=ATOL)


def test_the_output_follows_the_style_alone(styled_bundle, styled_data):
    from model.runtime.synthesis import generate

    bundle = load_bundle(styled_bundle)
    hp, hc, ctl = history(bundle, styled_data)
    run = lambda **kw: generate(bundle, hp, hc, ctl[:16], seed=5, sampler=SamplerSpec("ddim", 3), frames_per_step=2,
                                **kw).frames
    base = run(style="elderly")
    np.testing.assert_array_equal(run(style="elderly"), base)  # same seed, same style: the same frames
    assert np.abs(run(style="exhausted") - base).max() > 1e-3  # same seed, another style: other frames
    np.testing.assert_array_equal(run(), run(style="normal"))  # no style: the manifest's default
    # A change at frame 12 first weighs on frame 13. The steps at frames 0 and 2 read frames up
    # to 2 + T_p - 1 = 11 and keep the old style; the step at frame 4 reads frame 13 (T_p = 10).
    changed = run(style="elderly", style_changes=[(12, "exhausted")])
    np.testing.assert_array_equal(changed[:4], base[:4])
    assert np.abs(changed[4:6] - base[4:6]).max() > 0


class Spy:
    """A bundle that records what each encoder call was given."""

    def __init__(self, bundle):
        self._b, self.calls = bundle, []

    def __getattr__(self, name):
        return getattr(self._b, name)

    def encode(self, motion, control, style=None):
        self.calls.append((control.copy(), None if style is None else style.copy()))
        return self._b.encode(motion, control, style=style)


def test_a_change_reaches_the_encoder_ramped_and_aligned_with_the_controls(styled_bundle, styled_data):
    """Each frame's style row sits beside the same frame's control row, and at the frame of the
    change the encoder still sees the old style."""
    from model.runtime.rollout import GenerationJob, run_to_completion

    bundle = load_bundle(styled_bundle)
    m = bundle.manifest
    T_h, T_p, R = m.history_frames, m.horizon_frames, m.style.ramp_frames
    hp, _, _ = history(bundle, styled_data)
    N, f = 14, 3
    frame_ctl = lambda t: np.stack([np.zeros_like(t), 0.001 * t, np.zeros_like(t)], -1).astype(np.float32)
    hc, ctl = frame_ctl(np.arange(-T_h, 0.0)), frame_ctl(np.arange(0.0, N))  # dz tells the frame
    job = GenerationJob(m, hp, hc, ctl, seed=0, sampler=SamplerSpec("ddim", 2), frames_per_step=1, style="elderly")
    job.set_style("exhausted", f)
    spy = Spy(bundle)
    run_to_completion(spy, [job])
    assert len(spy.calls) == N
    a, b = np.eye(3, dtype=np.float32)[[0, 1]]  # elderly, exhausted
    for j, (control, style) in enumerate(spy.calls):
        control, style = control[0], style[0]  # (T_h + T_p, 3), (T_h + T_p, K)
        frames = np.rint(m.normalization.denormalize_control(control)[:, 1] / 0.001).astype(int)
        frames = np.where(np.arange(T_h + T_p) - T_h + j < N, frames, np.arange(T_h + T_p) - T_h + j)  # past the last control it repeats
        np.testing.assert_array_equal(frames, np.arange(j - T_h, j + T_p))  # row r is frame j - T_h + r
        alpha = np.clip((frames - f) / R, 0.0, 1.0)[:, None]
        np.testing.assert_allclose(style, a + alpha * (b - a), atol=1e-6)
        np.testing.assert_allclose(style.sum(-1), 1.0, atol=1e-6)
    at_change = spy.calls[f][1][0, T_h]  # the window generating frame f, frame f's row
    np.testing.assert_array_equal(at_change, a)
    assert not np.array_equal(at_change, b)


def test_a_change_without_a_frame_starts_at_the_first_frame_whose_step_has_not_started(styled_bundle, styled_data):
    from model.runtime.rollout import GenerationJob, Phase, tick

    bundle = load_bundle(styled_bundle)
    hp, hc, ctl = history(bundle, styled_data)
    job = GenerationJob(bundle.manifest, hp, hc, ctl[:8], seed=0, sampler=SamplerSpec("ddim", 3), frames_per_step=2,
                        style="elderly")
    job.set_style("normal")  # before any step: from frame 0
    tick(bundle, [job])  # encoded frames 0-1's step, denoising it
    assert job.phase is Phase.DENOISE and job.frames_done == 0
    job.set_style("exhausted")  # frames 0 and 1 are being generated: the change starts at frame 2
    ref = StyleTrack(bundle.manifest.style, "elderly")
    ref.set_style("normal", 0)
    ref.set_style("exhausted", 2)
    frames = np.arange(-10, 30)
    np.testing.assert_array_equal(job.style_track.weights(frames), ref.weights(frames))


def test_the_runtime_rollout_matches_the_reference_sampler_through_a_change(styled_run, styled_bundle, styled_data):
    from model.nn.export import load_run
    from model.nn.reference_sampler import sample
    from model.runtime.synthesis import generate

    bundle = load_bundle(styled_bundle)
    m = bundle.manifest
    norm = m.normalization
    model, cfg, _ = load_run(styled_run)
    hp, hc, ctl = history(bundle, styled_data, clip=7)
    N, sampler = 16, SamplerSpec("ddim", 4)
    changes = [(2, "exhausted"), (6, "normal")]  # the second interrupts the first's ramp
    got = generate(bundle, hp, hc, ctl[:N], seed=9, sampler=sampler, frames_per_step=2, style="elderly",
                   style_changes=changes).frames
    track = StyleTrack(m.style, "elderly")
    for frame, name in changes:
        track.set_style(name, frame)
    want = sample(model, m.schedule, norm.normalize_pose(hp), norm.normalize_control(hc), norm.normalize_control(ctl[:N]),
                  np.random.Generator(np.random.PCG64(9)), sampler=sampler, frames_per_step=2,
                  prediction=cfg.diffusion.prediction, style=track.weights(np.arange(-m.history_frames, N + m.horizon_frames)))
    np.testing.assert_allclose(norm.normalize_pose(got), want, atol=2e-4)


def test_the_cli_generates_with_a_style_and_its_changes(styled_bundle, styled_data, tmp_path):
    from modiff.cli import main

    base = ["generate", "--bundle", str(styled_bundle), "--history", f"{styled_data}:0", "--controls", "walk",
            "--frames", "16", "--steps", "2", "--log-level", "WARNING"]
    assert main(base + ["--style", "elderly", "--style-change", "3:exhausted", "--out", str(tmp_path / "a.npz")]) == 0
    with np.load(tmp_path / "a.npz") as z:
        w, names = z["style_weights"], json.loads(str(z["style_names"]))
        frames = z["frames"]
    assert names == list(STYLES) and w.shape == (16, 3)
    np.testing.assert_array_equal(w[:4], np.tile([1.0, 0.0, 0.0], (4, 1)))
    np.testing.assert_array_equal(w[13:], np.tile([0.0, 1.0, 0.0], (3, 1)))
    assert main(base + ["--style", "elderly", "--out", str(tmp_path / "b.npz")]) == 0
    with np.load(tmp_path / "b.npz") as z:
        assert np.abs(z["frames"] - frames).max() > 1e-3
    with pytest.raises(SystemExit, match=r"--style: unknown style 'sleepy' \(this model's styles: elderly, exhausted, normal\)"):
        main(base + ["--style", "sleepy", "--out", str(tmp_path / "c.npz")])
    with pytest.raises(SystemExit, match=r"--style-change: unknown style 'Normal'"):
        main(base + ["--style-change", "2:Normal", "--out", str(tmp_path / "c.npz")])
    with pytest.raises(SystemExit, match=r"--style-change: '20:normal': frame 20 is not generated"):
        main(base + ["--style-change", "20:normal", "--out", str(tmp_path / "c.npz")])


def test_unknown_styles_are_refused_by_the_runtime(styled_bundle, styled_data):
    from model.runtime.synthesis import generate

    bundle = load_bundle(styled_bundle)
    hp, hc, ctl = history(bundle, styled_data)
    with pytest.raises(StyleError, match=r"unknown style 'active' \(this model's styles: elderly, exhausted, normal\)"):
        generate(bundle, hp, hc, ctl[:4], seed=0, style="active")
    with pytest.raises(ValueError, match="unknown style 'youthful'"):  # a ValueError: the CLI's exit 2, a 4xx
        generate(bundle, hp, hc, ctl[:4], seed=0, style_changes=[(1, "youthful")])


def test_augmented_training_copies_keep_their_clip_style(styled_data):
    """Each mirrored / reversed copy is recognised by its poses (the multiset of heights is kept by
    both), and carries the style of the clip it came from."""
    from model.nn.data import make_splits

    data = load_prepared(styled_data)
    clips = data.clips.copy()  # some recorded clips repeat: lift clip i by i mm so that each is its own
    clips[..., 1:data.pose_dim:3] += 1e-3 * np.arange(len(clips))[:, None, None]
    data = PreparedData(clips, data.skeleton, data.fps, data.source, data.segment, data.start, style=data.style)
    splits = make_splits(data, (0.8, 0.1, 0.1), 0, do_augment=True, styles=STYLES)
    tr = np.asarray(splits.indices["train"])
    raw = splits.normalization.denormalize_clips(splits.train)  # (4 N, F, P + 3)
    assert len(raw) == 4 * len(tr) and splits.train_style.shape == (len(raw), 3)
    heights = lambda c: np.sort(c[..., 1:data.pose_dim:3].reshape(len(c), -1), axis=1)
    source = heights(data.clips[tr])  # (N, F J)
    copies = heights(raw)  # (4 N, F J)
    dist = ((copies[:, None, :] - source[None]) ** 2).mean(-1)  # (4 N, N)
    origin = dist.argmin(1)
    assert dist.min(1).max() < 1e-8  # every copy is one clip's
    np.testing.assert_array_equal(np.bincount(origin, minlength=len(tr)), 4)  # four copies of each clip
    labels = np.array(STYLES)[splits.train_style.argmax(1)]
    np.testing.assert_array_equal(labels, data.style[tr][origin])
    np.testing.assert_array_equal(splits.val_style.sum(1), 1.0)
    np.testing.assert_array_equal(np.array(STYLES)[splits.val_style.argmax(1)], data.style[splits.indices["val"]])


def test_no_window_of_a_held_back_take_is_trained_on_and_eval_finds_the_same_test_takes(styled_run, styled_data):
    from model.eval.protocol import load_test_set

    ck = checkpoint(styled_run)
    data = load_prepared(styled_data)
    idx = {k: np.asarray(v, int) for k, v in ck["data"]["indices"].items()}
    takes = {k: set(data.segment[v].tolist()) for k, v in idx.items()}
    assert takes["train"] and takes["val"] and takes["test"]
    assert not takes["train"] & takes["val"] and not takes["train"] & takes["test"] and not takes["val"] & takes["test"]
    assert sorted(np.concatenate(list(idx.values())).tolist()) == list(range(len(data.clips)))
    for part in ("val", "test"):  # stratified: every style is held back in each part
        assert set(data.style[idx[part]].tolist()) == set(STYLES)
    np.testing.assert_array_equal(load_test_set(styled_data).indices, idx["test"])
    np.testing.assert_array_equal(load_test_set(styled_data, part="val").indices, idx["val"])


def test_unlabelled_data_and_old_configs_give_the_unstyled_model(real_data, tmp_path):
    from model.nn.data import make_splits

    old = get_preset("tiny").to_dict()
    del old["model"]["styles"], old["model"]["style_ramp_frames"]  # a checkpoint written before styles
    cfg = Config.from_dict(old)
    assert cfg.model.styles == () and cfg.model.style_dim == 0 and cfg == get_preset("tiny")
    splits = make_splits(load_prepared(real_data), (0.8, 0.1, 0.1), 0, do_augment=True, styles=())
    assert splits.train_style is None and splits.val_style is None
    for encoder in ("transformer", "lstm"):
        plain = MoDiff(cfg.replace(model={"encoder": encoder}).model).state_dict()
        styled = MoDiff(cfg.replace(model={"encoder": encoder, "styles": STYLES}).model).state_dict()
        assert list(plain) == list(styled)  # the same parameters ...
        differ = {k: (tuple(plain[k].shape), tuple(styled[k].shape)) for k in plain if plain[k].shape != styled[k].shape}
        P, D = cfg.model.pose_dim, cfg.model.width
        # ... and only the first layer of the control path is wider, by K inputs
        assert differ == ({"encoder.control_in.weight": ((D, 3), (D, 6))} if encoder == "transformer" else
                          {"encoder.lstm.weight_ih_l0": ((4 * D, P + 4), (4 * D, P + 7))})


def test_the_network_refuses_a_missing_or_unexpected_style():
    cfg = get_preset("tiny").model
    motion, control = torch.zeros(2, 10, 45), torch.zeros(2, 20, 3)
    with pytest.raises(ValueError, match="this model has no styles"):
        MoDiff(cfg).encode(motion, control, torch.zeros(2, 20, 3))
    styled = MoDiff(get_preset("tiny").replace(model={"styles": STYLES}).model)
    with pytest.raises(ValueError, match=r"style: this model takes \(B, T_h\+T_p, 3\) weights"):
        styled.encode(motion, control)


def test_a_resumed_run_keeps_its_styles(styled_run, styled_data, real_data, tmp_path):
    """A styled checkpoint cannot resume on unlabelled data, nor an unstyled one on labelled data."""
    import shutil

    from model.nn.train import train

    run = tmp_path / "run"
    shutil.copytree(styled_run, run)
    cfg = Config.from_dict(checkpoint(run)["config"]).replace(train={"max_steps": 13})
    with pytest.raises(ValueError, match="the model takes styles .* but the data has no style labels"):
        train(cfg, real_data, run, resume=True, threads=1, progress=False)
    plain = get_preset("tiny").replace(train={"max_steps": 1, "eval_every": 1, "checkpoint_every": 1})
    train(plain, real_data, tmp_path / "plain", threads=1, progress=False)
    cfg = Config.from_dict(checkpoint(tmp_path / "plain")["config"]).replace(train={"max_steps": 2})
    with pytest.raises(ValueError, match=r"resume: the checkpoint's styles \[\] differ from the data's"):
        train(cfg, styled_data, tmp_path / "plain", resume=True, threads=1, progress=False)


@pytest.mark.slow
def test_the_styled_encoder_exports_with_dynamo(styled_run, tmp_path):
    """``modiff export`` with its default exporter: the style input, parity checked on blends."""
    from modiff.cli import main

    assert main(["export", str(styled_run), "--out", str(tmp_path), "--style-ramp-frames", "6"]) == 0
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["training"]["exporter"] == "dynamo" and m["training"]["parity_max_abs_error"] <= ATOL
    assert m["style"]["ramp_frames"] == 6 and m["encoder"]["inputs"] == ["motion", "control", "style"]
    assert load_bundle(tmp_path).manifest.style.width == 3
