"""``model.eval.styles``: the styled model's evaluation tools (one module per concern).

The pieces are checked where the answer is known by construction (a synthetic walk with a chosen
cadence and speed; two synthetic "styles" that differ in cadence and arm swing; takes cut into
clips and put back together), then the command runs end to end on a tiny styled bundle (trained a
few steps on the humanoid3d clips, one of seven style labels per take, as tests/model/nn/
test_styled_model.py does).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.clips import slice_clips
from model.data.dataset import PreparedData, load_prepared, save_prepared
from model.eval import metrics as M
from model.eval.styles.classifier import (SELECT_TOLERANCE, accuracy, balanced_accuracy, confusion_matrix,
                                          fit_classifier, recalls, select_classifier, shuffled_labels)
from model.eval.styles.figures import GIF_LIMIT_BYTES, plot_confusion
from model.eval.styles.gait import CADENCE_SENSITIVITY, alternating_steps, cadence, gait, root_speed
from model.eval.styles.generation import generate_rows
from model.eval.styles.rollout import rollout_measure
from model.eval.styles.takes import assemble_takes
from model.eval.styles.windows import body_features, cut_windows, features, window_starts, windows_of
from model.skeleton import HUMANOID3D
from tests.fixtures.poses import random_rest_pose

SK = HUMANOID3D
FPS = 20.0
ROOT = Path(__file__).resolve().parents[3]
PREPARED = ROOT / "data" / "prepared" / "humanoid3d.npz"
NAMES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")


def arm_joints(sk=SK) -> list[tuple[int, float]]:
    """(joint, side) of every joint at or below a shoulder; side +1 left, -1 right."""
    out = []
    for side, shoulder in zip((1.0, -1.0), sk.shoulders):
        chain = [shoulder]
        for j, p in enumerate(sk.parents):
            if p in chain:
                chain.append(j)
        out += [(j, side) for j in chain]
    return out


def walk(cadence: float, speed: float, frames: int, arm: float = 0.1, seed: int = 0, noise: float = 0.0,
         phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A straight walk at ``speed`` m/s with ``cadence`` steps per minute: local poses (frames, P)
    and controls (frames, 3). Each heel is planted (fixed in the world, on the floor) for 60% of
    its cycle and swings to its next plant (one stride = 2 steps = 2 * speed * 60 / cadence m) in
    the rest; the heels are half a cycle apart; the arms swing forward and back by ``arm`` m."""
    rest = random_rest_pose(SK, seed=3, std=0.12)
    rng = np.random.default_rng(seed)
    f = cadence / 60.0  # steps per second
    stride = 2.0 * speed / f
    t = np.arange(frames) / FPS
    root_z = speed * t
    pos = np.repeat(rest[None], frames, axis=0)  # (T, J, 3) local
    for side, heel in enumerate(SK.heels):
        cyc = t * f / 2.0 + phase + 0.5 * side  # cycles of this heel
        n, phi = np.floor(cyc), cyc % 1.0
        swing = np.clip((phi - 0.6) / 0.4, 0.0, 1.0)
        progress = np.where(phi < 0.6, 0.0, 0.5 - 0.5 * np.cos(np.pi * swing))
        world_z = stride * (n + progress) - stride * 0.3
        pos[:, heel, 2] = world_z - root_z
        pos[:, heel, 1] = 0.02 + 0.08 * np.sin(np.pi * swing) * (phi >= 0.6)
    for j, side in arm_joints():
        pos[:, j, 2] += side * arm * np.sin(np.pi * t * f)
    pos = pos + rng.normal(0.0, noise, pos.shape)
    controls = np.zeros((frames, 3), np.float32)
    controls[:, 1] = speed / FPS
    return pos.reshape(frames, -1).astype(np.float32), controls


# ---------------------------------------------------------------------------------------------
# Gait


@pytest.mark.parametrize("cadence,speed", [(96.0, 0.8), (118.0, 1.3), (131.0, 1.5)])
def test_gait_of_a_synthetic_walk_returns_its_cadence_speed_and_strides(cadence, speed):
    poses, controls = walk(cadence, speed, 400)
    g = gait([poses], [controls], SK, FPS, start=10)
    assert g.speed == pytest.approx(speed, rel=1e-5)  # the root trajectory's speed
    assert g.cadence == pytest.approx(cadence, rel=0.02)  # steps per minute from the heel contacts
    assert g.stride == pytest.approx(2 * speed * 60 / cadence, rel=0.02)
    assert g.stride_speed == pytest.approx(speed, rel=0.03)
    # the cadence does not depend on where the measurement starts or on the heading-free tolerance
    assert gait([poses], [controls], SK, FPS, start=57).cadence == pytest.approx(cadence, rel=0.03)
    for v in CADENCE_SENSITIVITY:
        assert gait([poses], [controls], SK, FPS, v_tol=v).cadence == pytest.approx(cadence, rel=0.02)


def test_a_heel_that_dips_twice_in_one_stance_is_one_step_and_a_missed_stance_is_no_step():
    T = 60
    sp = np.full((T, 2), 100.0)  # cm/s: both heels swinging
    sp[5:12, 0] = 0.0  # left stance
    sp[15:22, 1] = 0.0  # right stance
    sp[25:28, 0] = 0.0  # left stance ...
    sp[30:33, 0] = 0.0  # ... dipping below the tolerance a second time (jitter): no new step
    sp[45:52, 1] = 0.0  # right
    t, h = alternating_steps(sp, v_tol=20.0, min_frames=2)
    np.testing.assert_array_equal(t, [5, 15, 25, 45])
    np.testing.assert_array_equal(h, [0, 1, 0, 1])
    assert cadence(sp, FPS) == pytest.approx(60 * FPS * 3 / 40)  # 3 intervals over 40 samples
    only_left = sp.copy()
    only_left[:, 1] = 100.0  # the right heel never plants: one foot's stances are one step
    assert np.isnan(cadence(only_left, FPS))


def test_root_speed_is_the_controls_speed():
    c = np.tile([[0.03, 0.04, 0.1]], (11, 1))  # 5 cm per frame
    assert root_speed(c, FPS) == pytest.approx(0.05 * FPS)


# ---------------------------------------------------------------------------------------------
# Takes and windows


def test_takes_cut_into_clips_are_put_back_together():
    rng = np.random.default_rng(0)
    rows = []
    for seg, T in enumerate((95, 120, 80)):
        poses = rng.standard_normal((T, SK.pose_dim)).astype(np.float32)
        controls = rng.standard_normal((T, 3)).astype(np.float32)
        clips, starts = slice_clips(poses, controls, length=40, hop=20, tail=True)
        rows.append((poses, controls, clips, starts, seg))
    clips = np.concatenate([r[2] for r in rows])
    data = PreparedData(clips, SK, FPS, np.array([f"take{r[4]}.bvh" for r in rows for _ in r[3]]),
                        np.concatenate([[r[4]] * len(r[3]) for r in rows]), np.concatenate([r[3] for r in rows]),
                        style=np.concatenate([[NAMES[r[4]]] * len(r[3]) for r in rows]),
                        content=np.concatenate([["walk"] * len(r[3]) for r in rows]))
    takes = assemble_takes(data)
    assert len(takes) == 3
    for k, (poses, controls, _, _, seg) in enumerate(rows):
        np.testing.assert_array_equal(takes.poses[k], poses)
        np.testing.assert_array_equal(takes.controls[k][:-1], controls[:-1])  # every control the take knows ...
        np.testing.assert_array_equal(takes.controls[k][-1], controls[-2])  # ... the last repeats the previous
        assert takes.style[k] == NAMES[seg] and takes.segment[k] == seg
    # a subset of the clips: only those takes
    part = assemble_takes(data, np.flatnonzero(data.segment == 1))
    assert len(part) == 1 and part.segment[0] == 1 and len(part.poses[0]) == 120


def test_windows_and_body_features_are_invariant_to_where_the_walk_is_and_which_way_it_faces():
    poses, controls = walk(110.0, 1.1, 100)
    w = cut_windows(poses, 30, 10, skip=5)
    assert w.shape == (7, 30, SK.pose_dim)  # starts 5, 15, ..., 65
    np.testing.assert_array_equal(w[2], poses[25:55])
    f = body_features(w, FPS)
    turned = controls.copy()
    turned[:, 2] = 0.05  # the same local poses walked on a circle, started elsewhere: the same features
    np.testing.assert_array_equal(features(w, cut_windows(turned, 30, 10, 5), FPS, "body"), f)
    assert not np.allclose(features(w, cut_windows(turned, 30, 10, 5), FPS, "body+root")[:, -1],
                           features(w, cut_windows(controls, 30, 10, 5), FPS, "body+root")[:, -1])


# ---------------------------------------------------------------------------------------------
# The classifier


def two_style_takes(n: int, seed: int):
    """n takes of each of two synthetic styles: "slow" (cadence ~100, little arm swing) and "fast"
    (cadence ~125, wide arm swing), each take with its own cadence, speed, phase and noise."""
    rng = np.random.default_rng(seed)
    poses, controls, labels = [], [], []
    for i in range(2 * n):
        label = i % 2
        cad = (100.0 if label == 0 else 125.0) * rng.uniform(0.95, 1.05)
        p, c = walk(cad, rng.uniform(0.9, 1.2), 70, arm=(0.05 if label == 0 else 0.15) * rng.uniform(0.8, 1.2),
                    seed=int(rng.integers(1 << 30)), noise=0.01, phase=rng.uniform())
        poses.append(p)
        controls.append(c)
        labels.append(label)
    return poses, controls, np.array(labels)


def test_the_classifier_separates_two_styles_and_a_shuffled_label_control_falls_to_chance():
    names = ("slow", "fast")
    tr = windows_of(*two_style_takes(20, seed=1), window=30, stride=10)
    te = windows_of(*two_style_takes(20, seed=2), window=30, stride=10)
    Xtr, Xte = body_features(tr.poses, FPS), body_features(te.poses, FPS)
    for kind in ("logreg", "mlp"):
        clf = fit_classifier(Xtr, tr.label, names, kind, 1e-2)
        cm = confusion_matrix(te.label, clf.predict(Xte), 2)
        assert accuracy(cm) > 0.95, (kind, cm)
    shuffled = shuffled_labels(tr.label, tr.row, seed=0)
    for r in np.unique(tr.row):  # one label per take, and the labels are the takes' labels permuted
        assert len(set(shuffled[tr.row == r].tolist())) == 1
    first = np.unique(tr.row, return_index=True)[1]  # a window of each take
    assert sorted(shuffled[first]) == sorted(tr.label[first])
    control = fit_classifier(Xtr, shuffled, names, "logreg", 1e-2)
    acc = accuracy(confusion_matrix(te.label, control.predict(Xte), 2))
    assert 0.25 < acc < 0.75, acc  # chance is 0.5
    # deterministic for a seed
    a = fit_classifier(Xtr, tr.label, names, "mlp", 1e-2, seed=4)
    b = fit_classifier(Xtr, tr.label, names, "mlp", 1e-2, seed=4)
    np.testing.assert_array_equal(a.logits(Xte), b.logits(Xte))


def test_selection_uses_the_validation_windows_and_prefers_the_simplest_setting_near_the_best():
    names = ("slow", "fast")
    tr = windows_of(*two_style_takes(8, seed=1), window=30, stride=10)
    va = windows_of(*two_style_takes(8, seed=3), window=30, stride=10)
    Xtr, Xva = body_features(tr.poses, FPS), body_features(va.poses, FPS)
    grid = (("logreg", 1e-1), ("logreg", 1e-3))
    clf, table = select_classifier(Xtr, tr.label, Xva, va.label, names, grid=grid)
    assert [r["chosen"] for r in table].count(True) == 1
    best = max(r["val_balanced_accuracy"] for r in table)
    chosen = next(i for i, r in enumerate(table) if r["chosen"])
    assert table[chosen]["val_balanced_accuracy"] >= best - SELECT_TOLERANCE
    assert all(r["val_balanced_accuracy"] < best - SELECT_TOLERANCE for r in table[:chosen])
    assert (clf.kind, clf.l2) == grid[chosen]
    # validation labels that say the opposite make the selection pick by them (it reads them)
    _, flipped = select_classifier(Xtr, tr.label, Xva, 1 - va.label, names, grid=grid)
    for f, r in zip(flipped, table):
        assert f["val_balanced_accuracy"] == pytest.approx(1 - r["val_balanced_accuracy"])


def test_confusion_matrix_rows_sum_to_the_counts_and_accuracies_read_it(tmp_path):
    y = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    p = np.array([0, 1, 0, 1, 1, 2, 0, 2, 2])
    cm = confusion_matrix(y, p, 4)
    np.testing.assert_array_equal(cm.sum(1), [3, 2, 4, 0])
    np.testing.assert_array_equal(cm.sum(0), np.bincount(p, minlength=4))
    assert accuracy(cm) == pytest.approx(7 / 9)
    r = recalls(cm)
    np.testing.assert_allclose(r[:3], [2 / 3, 1.0, 3 / 4])
    assert np.isnan(r[3])
    assert balanced_accuracy(cm) == pytest.approx((2 / 3 + 1 + 3 / 4) / 3)
    plot_confusion(cm, ["a", "b", "c", "d"], tmp_path / "cm.png", "test")
    assert (tmp_path / "cm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------
# Rollout windows


def test_rollout_windows_report_the_cadence_of_each_window():
    T_h, cad = 10, 110.0
    poses, controls = walk(cad, 1.1, T_h + 200)
    slow, slow_c = walk(cad / 2, 0.55, T_h + 200)
    ref = M.reference_bone_lengths(poses[None, :T_h], SK)[0]
    rep = rollout_measure([poses, slow], [controls, slow_c], [ref] * 2, SK, FPS, T_h, cad, None)
    assert [(w["start_s"], w["end_s"]) for w in rep["windows"]] == [(0, 5), (5, 10)]
    per = np.array([w["cadence_spm_per_row"] for w in rep["windows"]])  # (windows, rows)
    np.testing.assert_allclose(per[:, 0], cad, rtol=0.05)
    np.testing.assert_allclose(per[:, 1], cad / 2, rtol=0.1)
    assert not rep["cadence_within_all_windows"]  # half the rows at half the cadence: 3/4 of it pooled
    fast = rollout_measure([poses, poses], [controls, controls], [ref] * 2, SK, FPS, T_h, cad, None)
    assert fast["cadence_within_all_windows"] and all(abs(w["ratio"] - 1) < 0.05 for w in fast["windows"])
    off = rollout_measure([slow], [slow_c], [ref], SK, FPS, T_h, cad, None)
    assert not any(w["within"] for w in off["windows"])
    assert all(w["ratio"] == pytest.approx(0.5, rel=0.1) for w in off["windows"])


def test_rollout_frames_with_a_bone_off_are_counted_per_window():
    T_h, F = 10, 200
    rest = random_rest_pose(SK, seed=3, std=0.12).reshape(-1)
    rigid = np.repeat(rest[None], T_h + F, axis=0).astype(np.float32)  # rigid bones, standing
    controls = np.zeros((T_h + F, 3), np.float32)
    broken = rigid.copy()
    heel = SK.heels[0]
    broken[T_h + 30:T_h + 33, 3 * heel + 1] -= 0.3  # the heel 30 cm lower: its bone far off, 3 frames
    broken[T_h + 150, 3 * heel + 1] += 0.01  # 1 cm: within 15%
    ref = M.reference_bone_lengths(rigid[None, :T_h], SK)[0]
    rep = rollout_measure([rigid, broken], [controls, controls], [ref] * 2, SK, FPS, T_h, 100.0, None)
    assert rep["frames"] == 2 * F and rep["frames_bone_off"] == 3 and not rep["no_bone_off"]
    assert [w["frames_bone_off"] for w in rep["windows"]] == [3, 0]
    assert rep["bone_worst"] > M.BONE_OFF
    clean = rollout_measure([rigid], [controls], [ref], SK, FPS, T_h, 100.0, None)
    assert clean["no_bone_off"] and clean["frames_bone_off"] == 0 and clean["bone_worst"] < 1e-6


# ---------------------------------------------------------------------------------------------
# The tiny styled bundle, end to end


@pytest.fixture(scope="module")
def styled_data(tmp_path_factory) -> Path:
    """The prepared humanoid3d clips, each take labelled with one of the seven styles (content walk)."""
    if not PREPARED.is_file():
        pytest.skip("data/prepared/humanoid3d.npz is not built")
    data = load_prepared(PREPARED)
    takes = np.unique(data.segment, return_inverse=True)[1]
    style = np.array([NAMES[t % len(NAMES)] for t in takes])
    path = tmp_path_factory.mktemp("styled") / "styled.npz"
    save_prepared(path, PreparedData(data.clips, data.skeleton, data.fps, data.source, data.segment, data.start,
                                     data.licence, style=style, content=np.full(len(style), "walk")))
    return path


@pytest.fixture(scope="module")
def styled_bundle(styled_data, tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    import torch

    from model.nn.config import get_preset
    from model.nn.export import export_run
    from model.nn.train import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run = tmp_path_factory.mktemp("styled_run")
        cfg = get_preset("tiny").replace(train={"max_steps": 4, "eval_every": 4, "checkpoint_every": 4})
        train(cfg, styled_data, run, threads=1, progress=False)
        out = tmp_path_factory.mktemp("styled_bundle")
        export_run(run, out, exporter="torchscript")
    finally:
        torch.set_num_threads(threads)
    return out


def test_the_lock_variant_is_what_generate_with_the_foot_lock_returns(styled_bundle, styled_data):
    from model.runtime.bundle import load_bundle
    from model.runtime.samplers import SamplerSpec
    from model.runtime.synthesis import generate

    bundle = load_bundle(styled_bundle)
    T_h, P = bundle.manifest.history_frames, bundle.manifest.pose_dim
    c = load_prepared(styled_data).clips[3]
    h, hc, u = c[:T_h, :P], c[:T_h, P:], c[T_h:T_h + 12, P:]
    sampler = SamplerSpec("ddim", 2)
    g = generate_rows(bundle, [h, h], [hc, hc], [u, u], [7, 7], ["elderly", "active"], sampler=sampler)
    for r, style in enumerate(["elderly", "active"]):
        for v, lock in (("network", False), ("lock", True)):
            want = generate(bundle, h, hc, u, seed=7, sampler=sampler, foot_lock=lock, style=style).frames
            np.testing.assert_array_equal(g.poses[v][r][T_h:], want)
            np.testing.assert_array_equal(g.poses[v][r][:T_h], h)
    assert np.abs(g.poses["network"][0] - g.poses["network"][1]).max() > 0  # the style changes the frames


def test_the_command_runs_end_to_end_on_the_tiny_bundle(styled_bundle, styled_data, tmp_path):
    from modiff.cli import main

    out = tmp_path / "styles"
    args = ["eval-styles", "--bundle", str(styled_bundle), "--data", str(styled_data), "--out", str(out),
            "--seeds", "2", "--sampler", "ddim:2", "--max-takes", "3", "--max-frames", "30", "--window", "10",
            "--stride", "5", "--skip", "2", "--rollout-seconds", "2", "--rollout-window", "1", "--gif-frames", "8",
            "--gif-step", "4", "--change", "normal:exhausted:3", "--log-level", "WARNING"]
    assert main(args) == 0
    r = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    names = r["model"]["styles"]
    assert names == list(NAMES) and r["seeds"] == 2 and r["sampler"].startswith("ddim-2")
    T_h = r["model"]["history_frames"]
    takes = r["data"]["split"]["test_takes_generated"]
    assert takes == 3
    # every generated row is windowed from generated frame --skip on: rows sum to the window counts
    data = load_prepared(styled_data)
    take_len = [int(data.start[data.segment == data.segment[c]].max() + data.clips.shape[1])
                for c in r["data"]["split"]["test_clips"]]  # the humanoid3d clips of a take leave no gap
    per_take = [len(window_starts(T_h + min(n - T_h, 30), 10, 5, T_h + 2)) for n in take_len]
    assert sum(per_take) > 0
    for v in ("network", "lock"):
        a = r["accuracy"][v]["body"]
        cm = np.array(a["confusion_generated"])
        np.testing.assert_array_equal(cm.sum(1), 2 * sum(per_take))  # each style requested from each take, 2 seeds
        assert a["generated_windows"] == cm.sum() == len(names) * 2 * sum(per_take)
        for k, seed_cm in enumerate(a["confusion_generated_per_seed"]):
            np.testing.assert_array_equal(np.array(seed_cm).sum(1), sum(per_take))
        assert 0.0 <= a["generated"]["mean"] <= 1.0 and len(a["generated"]["per_seed"]) == 2
    rec = np.array(r["classifier"]["confusion_recorded"])
    assert rec.sum() == r["accuracy"]["network"]["body"]["recorded_windows"]
    assert [x["chosen"] for x in r["classifier"]["selection_on_validation"]].count(True) == 1
    assert 0 <= r["classifier"]["shuffled_label_control"]["test_accuracy"] <= 1
    # the rollout: windows of 1 s over 2 s, both variants, labelled
    ro = r["rollout"]
    assert ro["frames"] == 40 and [c[0] for c in ro["commands"]] == ["walk", "turn-left", "walk", "turn-right"]
    for n in names:
        for v in ("network", "lock"):
            w = ro["per_style"][n][v]["windows"]
            assert [(x["start_s"], x["end_s"]) for x in w] == [(0, 1), (1, 2)]
            assert ro["per_style"][n][v]["frames"] == 2 * 40  # 1 history x 2 seeds x 40 frames
    for label in ("network alone (foot lock off)", "foot lock on"):
        assert md.count(f"| {label}") >= len(names)  # every gait and rollout row says which poses it measured
    assert "ddim-2" in md and "2 seed(s)" in md
    # figures and GIFs
    for f in ("confusion_recorded.png", "confusion_generated_network.png", "confusion_generated_lock.png"):
        assert (out / f).read_bytes()[:4] == b"\x89PNG"
    for f in ("styles_walk.gif", "style_change.gif", "styles_recorded.gif"):
        b = (out / f).read_bytes()
        assert b[:6] == b"GIF89a" and len(b) < GIF_LIMIT_BYTES
    assert r["gifs"]["styles"]["panels"] == len(names) and r["gifs"]["change"]["panels"] == 1
    # deterministic for a seed: the same command again gives the same report
    again = tmp_path / "again"
    assert args[5] == "--out" and main([*args[:6], str(again), *args[7:]]) == 0
    assert json.loads((again / "report.json").read_text()) == r


def test_part_val_generates_from_the_validation_takes_and_says_so(styled_bundle, styled_data, tmp_path):
    """``--part val``: the takes generated from are validation takes, none of them a test take, and
    the report says the validation takes stood in; ``--frames-per-step`` reaches the label."""
    from modiff.cli import main
    from model.eval.styles.takes import split_takes

    out = tmp_path / "val"
    args = ["eval-styles", "--bundle", str(styled_bundle), "--data", str(styled_data), "--out", str(out),
            "--seeds", "1", "--sampler", "ddim:2", "--max-takes", "2", "--max-frames", "30", "--window", "10",
            "--stride", "5", "--skip", "2", "--rollout-seconds", "1", "--rollout-window", "1", "--no-gifs",
            "--part", "val", "--frames-per-step", "2", "--log-level", "WARNING"]
    assert main(args) == 0
    r = json.loads((out / "report.json").read_text())
    parts = split_takes(load_prepared(styled_data), (0.8, 0.1, 0.1), 0)
    val_clips, test_clips = set(parts["val"].clip.tolist()), set(parts["test"].clip.tolist())
    used = set(r["data"]["split"]["test_clips"])
    assert used and used <= val_clips and not used & test_clips
    assert r["data"]["split"]["part"] == "val" and r["sampler"].startswith("ddim-2, 2 frame(s) per step")
    assert "validation takes stand in for the test takes" in (out / "report.md").read_text()
