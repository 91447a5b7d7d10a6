"""Protocol and report on a tiny case: synthetic walking clips and models whose outputs are known."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from model.eval import protocol as P
from model.eval import report as R
from model.eval.sources import Setting, Source, parse_sampler, parse_source_arg, settings_from
from model.skeleton import HUMANOID3D
from tests.fixtures.poses import random_rest_pose

SK = HUMANOID3D
FPS = 20.0
T = 40  # frames per clip
STANCE, SWING = 12, 8  # frames: a 1 s gait cycle at 20 fps


def walking_clip(speed: float, phase: int) -> np.ndarray:
    """(T, P + 3) straight walk at ``speed`` m/s: heels planted (world-fixed, on the floor) for
    STANCE frames, then swung forward and up for SWING frames; the other joints ride with the root."""
    rest = random_rest_pose(SK, seed=1, std=0.15)
    step = speed / FPS  # root advance per frame (m)
    cycle = STANCE + SWING
    root_z = np.arange(T) * step
    world = np.repeat(rest[None], T, axis=0)
    world[:, :, 2] += root_z[:, None]
    for side, heel in enumerate(SK.heels):
        z, y = np.zeros(T), np.zeros(T)
        for t in range(T):
            c = (t + phase + side * cycle // 2) % cycle
            start = t - c  # first frame of this cycle: the heel lands at the root's position then
            plant = start * step
            if c < STANCE:
                z[t], y[t] = plant, 0.0
            else:
                u = (c - STANCE + 1) / SWING  # 0..1 across the swing
                z[t] = plant + u * cycle * step
                y[t] = 0.06 + 0.1 * np.sin(np.pi * u)  # above the 5 cm skating height
        world[:, heel, 2], world[:, heel, 1] = z, y
        world[:, heel, 0] = rest[heel, 0]
    local = world.copy()
    local[:, :, 2] -= root_z[:, None]  # facing +z, no turn: local = world - root ground point
    controls = np.tile([0.0, step, 0.0], (T, 1))
    return np.concatenate([local.reshape(T, -1), controls], axis=1).astype(np.float32)


def write_data(path: Path, n_segments: int = 6, clips_per_segment: int = 2) -> Path:
    clips, segment, start, source = [], [], [], []
    for s in range(n_segments):
        for c in range(clips_per_segment):
            clips.append(walking_clip(0.8 + 0.1 * s + 0.05 * c, phase=3 * c + s))
            segment.append(s)
            start.append(20 * c)
            source.append(f"walk{s}.txt")
    np.savez(path, clips=np.stack(clips), skeleton=np.array(json.dumps(SK.to_dict())), fps=np.array(FPS),
             source=np.array(source), segment=np.array(segment), start=np.array(start))
    return path


class OracleSource(Source):
    """Returns the recorded continuation of the clip whose controls it is given, plus seeded
    Gaussian noise of ``noise`` metres (0: a perfect model)."""

    kind = "bundle"

    def __init__(self, clips: np.ndarray, label: str, noise: float = 0.0):
        self.clips = clips
        self.label, self.path, self.noise = label, Path(label), noise
        self.skeleton, self.fps = SK, FPS
        self.history_frames, self.horizon_frames = 10, 10
        self.schedule_steps, self.default_frames_per_step = 100, 1
        self.pose_mean = clips[..., : SK.pose_dim].reshape(-1, SK.pose_dim).mean(axis=0)
        self.info = {}
        self.calls = []

    def _match(self, controls: np.ndarray) -> int:
        P_ = SK.pose_dim
        d = np.abs(self.clips[:, : len(controls), P_:] - controls[None]).sum(axis=(1, 2))
        return int(np.argmin(d))

    def generate(self, history, controls, seeds, setting):
        self.calls.append(("generate", len(seeds), setting))
        t_h = history.shape[1]
        out = []
        for c, s in zip(controls, seeds):
            clip = self.clips[self._match(c)]
            rng = np.random.default_rng(int(s))
            out.append(clip[t_h: len(c), : SK.pose_dim] + self.noise * rng.standard_normal((len(c) - t_h, SK.pose_dim)))
        return np.stack(out)

    def reconstruct(self, poses, controls, seeds, setting):
        self.calls.append(("reconstruct", len(seeds), setting))
        out = []
        for p, c, s in zip(poses, controls, seeds):
            clip = self.clips[self._match(c)][: len(p), : SK.pose_dim]
            rng = np.random.default_rng(int(s))
            guess = clip + self.noise * rng.standard_normal(clip.shape)
            out.append(np.where(np.isnan(p), guess, p))
        return np.stack(out)


# --- table logic -------------------------------------------------------------------------------


def test_closest_rows_picks_the_value_nearest_the_recorded_one():
    assert R.closest_rows([280, 284, 253, 314], 289, 0) == {1}
    assert R.closest_rows([284, 294], 289, 0) == {0, 1}  # tie: both bold
    assert R.closest_rows([0.0721, 0.0724, 0.089], 0.0, 3) == {0, 1}  # equal as displayed (0.072)
    assert R.closest_rows([None, float("nan"), 5.0], 5.0, 0) == {2}
    assert R.closest_rows([None], 5.0, 0) == set()
    assert R.closest_rows([1.0, 2.0], None, 0) == set()


def _row(name, recorded=False, **values):
    return {"model": name, "recorded": recorded,
            "metrics": {k: {"mean": v, "std": 0.5 if v is not None else None, "per_seed": [v, v]}
                        for k, v in values.items()}}


def test_markdown_table_layout_and_bold():
    rows = [_row("Recorded data", True, f_est=289, rmse=0.0, v_tol95=5.0),
            _row("MoDiff (drop)", f_est=284, rmse=0.072, v_tol95=5.0),
            _row("LSTM (drop)", f_est=281, rmse=0.115, v_tol95=5.0)]
    rows[0]["metrics"]["rmse"]["per_seed"] = [0.0]  # one value: no spread
    table = R.markdown_table(rows, ("f_est", "v_tol95", "rmse")).splitlines()
    assert table[0].startswith("| Model | f_est | v_tol^95 (cm/s) | RMSE (cm) |")
    assert table[2].startswith("| Recorded data | 289 ± 0.5 | 5 ± 0.5 | 0.000 |")
    assert "**284 ± 0.5**" in table[3] and "**0.072 ± 0.500**" in table[3]
    assert "**5 ± 0.5**" in table[3] and "**5 ± 0.5**" in table[4]  # tied: both bold
    assert "**281" not in table[4] and "**0.115" not in table[4]


def test_sampler_settings_parse():
    assert parse_sampler("ddpm:100") == ("ddpm", 100)
    assert parse_sampler("DDIM") == ("ddim", 0)
    with pytest.raises(ValueError):
        parse_sampler("euler:10")
    with pytest.raises(ValueError):
        parse_sampler("ddim:0")
    s = settings_from(["ddpm:100", "ddim:20"], [1, 5])
    assert [x.slug for x in s] == ["ddpm100_k1", "ddpm100_k5", "ddim20_k1", "ddim20_k5"]
    assert settings_from(None, None) == [Setting("ddpm", 0, 1)]
    assert Setting("ddpm", 0, 1).resolve(100, 2) == ("ddpm", 100, 1)
    assert Setting("ddim", 20, 0).resolve(100, 2) == ("ddim", 20, 2)
    assert parse_source_arg("MoDiff-drop=bundles/a") == ("MoDiff-drop", "bundles/a")
    assert parse_source_arg("some/dir=x") == (None, "some/dir=x")


# --- protocol and report files -----------------------------------------------------------------


def test_test_set_is_the_training_splits_test_part(tmp_path):
    from model.data.clips import split

    path = write_data(tmp_path / "clips.npz")
    test = P.load_test_set(path)
    with np.load(path) as z:
        segment = z["segment"]
    assert test.indices.tolist() == split(segment, (0.8, 0.1, 0.1), 0)[2].tolist()
    held = set(segment[test.indices])
    assert set(np.nonzero(np.isin(segment, list(held)))[0]) == set(test.indices)  # whole segments
    other = P.load_test_set(path, val_fraction=0.2, test_fraction=0.3, seed=1)
    assert other.indices.tolist() == split(segment, (0.5, 0.2, 0.3), 1)[2].tolist()
    assert len(P.load_test_set(path, max_clips=1, test_fraction=0.3).indices) == 1
    assert len(P.load_test_set(path, all_clips=True).indices) == 12
    with pytest.raises(ValueError):
        P.load_test_set(path, test_fraction=0.0)
    # the validation part (where the foot lock is tuned) is the split's, and never a test clip
    val = P.load_test_set(path, val_fraction=0.2, test_fraction=0.3, part="val")
    assert val.indices.tolist() == split(segment, (0.5, 0.2, 0.3), 0)[1].tolist()
    assert not set(val.indices) & set(P.load_test_set(path, val_fraction=0.2, test_fraction=0.3).indices)
    with pytest.raises(ValueError, match="part"):
        P.load_test_set(path, part="holdout")


def test_row_seeds_are_distinct_and_paired():
    s = P.row_seeds(np.array([3, 7]), 3)
    assert s.shape == (3, 2) and len(set(s.ravel())) == 6
    assert s[0].tolist() == [3, 7]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    test = P.load_test_set(write_data(tmp / "clips.npz"), all_clips=True)
    oracle = OracleSource(test.clips, "oracle")
    noisy = OracleSource(test.clips, "noisy", noise=0.01)
    settings = [Setting("ddpm", 0, 1), Setting("ddim", 5, 1)]
    protocol = P.Protocol(seeds=2, v_tols=tuple(float(v) for v in range(1, 31)))
    result = P.evaluate(test, [oracle, noisy], settings, protocol, progress=False)
    written = R.write_report(result, tmp / "report", SK)
    return test, result, written, tmp / "report", (oracle, noisy)


def expected_footsteps(test) -> int:
    """Runs of zero world heel speed over the measured samples (T_h - 1 .. T - 2), counted directly."""
    total = 0
    for clip in test.clips:
        heels = clip[:, : SK.pose_dim].reshape(T, -1, 3)[:, list(SK.heels)]  # (T, 2, 3) local
        step = clip[0, SK.pose_dim + 1]  # the root's forward advance per frame
        world_speed = np.linalg.norm(np.diff(heels[..., [0, 2]], axis=0) + np.array([0.0, step]), axis=-1)
        stopped = (world_speed[10 - 1:] < 1e-6).astype(int)  # (F, H)
        total += int(np.sum(np.diff(np.concatenate([np.zeros((1, 2), int), stopped]), axis=0) == 1))
    return total


def test_recorded_row_and_a_perfect_model_agree(evaluated):
    test, result, _, _, _ = evaluated
    table = result.report["settings"][0]["complete"]["rows"]
    recorded, oracle, noisy = table
    assert recorded["model"] == "Recorded data" and recorded["recorded"]
    assert recorded["metrics"]["f_est"]["mean"] == expected_footsteps(test) > 0
    assert recorded["metrics"]["v_tol95"]["mean"] == 1.0  # planted heels are exactly still
    assert recorded["metrics"]["skate"]["mean"] == pytest.approx(0.0, abs=1e-3)  # float32 data
    for k in ("f_est", "v_tol95", "mu", "sigma", "rmse", "skate"):
        assert oracle["metrics"][k]["mean"] == pytest.approx(recorded["metrics"][k]["mean"], abs=1e-6), k
    assert oracle["metrics"]["diversity"]["mean"] == pytest.approx(0.0)
    assert noisy["metrics"]["rmse"]["mean"] > 0.5  # 1 cm noise per coordinate stretches bones
    assert noisy["metrics"]["diversity"]["mean"] > 1.0
    assert len(noisy["metrics"]["f_est"]["per_seed"]) == 2


def test_incomplete_table(evaluated):
    _, result, _, _, (oracle_src, _) = evaluated
    rows = result.report["settings"][0]["incomplete"]["rows"]
    recorded, oracle, noisy = rows
    assert recorded["metrics"]["rmse_ge"]["mean"] is None
    assert oracle["metrics"]["rmse_re"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert oracle["metrics"]["pos_rmse_re"]["mean"] == pytest.approx(0.0, abs=1e-6)
    # 1 cm of noise on every filled coordinate: position RMSE about 1 cm.
    assert noisy["metrics"]["pos_rmse_re"]["mean"] == pytest.approx(1.0, rel=0.2)
    assert noisy["metrics"]["rmse_re"]["mean"] > 0.3
    # Per setting: the mean-fed reconstruction, the zero-fed one (forward, then backward) and one
    # generate call (complete + incomplete contexts together).
    kinds = [c[0] for c in oracle_src.calls]
    assert kinds == ["reconstruct", "reconstruct", "reconstruct", "generate"] * 2
    n_rows = 2 * 12  # seeds x clips
    assert [c[1] for c in oracle_src.calls] == [n_rows, n_rows, n_rows, 2 * n_rows] * 2
    entry = result.report["settings"][0]["incomplete"]
    assert entry["context"] == "zero" and entry["reconstruction"] == "zero"
    assert "raw zeros" in entry["reconstruction_description"]


def test_report_files(evaluated):
    _, _, written, out, _ = evaluated
    names = {p.name for p in written}
    assert {"report.md", "report.json"} <= names
    for slug in ("ddpmS_k1", "ddim5_k1"):
        for cond in ("complete", "incomplete"):
            for kind in ("footsteps", "bones", "snapshots"):
                f = out / f"{kind}_{slug}_{cond}.png"
                assert f.is_file() and f.stat().st_size > 5000, f
                assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert md.count("### Table I: complete input") == 2 and md.count("### Table II") == 2
    assert "| Model | f_est | v_tol^95 (cm/s) | μ (s) | σ (s) | RMSE (cm) |" in md
    assert "| RMSE_ge, raw zeros (cm) | RMSE_re, fed raw zeros (cm) |" in md
    assert "RMSE_re: fed raw zeros" in md  # the Table II heading names both
    lines = [l for l in md.splitlines() if l.startswith("| oracle |")]
    assert lines and all("**" in l for l in lines)
    first_table = md.split("### Table I")[1].split("\n\n")[1].splitlines()
    assert first_table[2].startswith("| Recorded data |")
    report = json.loads((out / "report.json").read_text())
    assert report["data"]["missing_joints"] == ["right_shoulder", "right_elbow", "right_wrist"]
    assert len(report["settings"]) == 2 and report["protocol"]["seeds"] == 2
    assert report["figures"]["ddpmS_k1/complete"][0] == "footsteps_ddpmS_k1_complete.png"


def test_mismatched_models_are_refused(tmp_path):
    test = P.load_test_set(write_data(tmp_path / "clips.npz"), all_clips=True)
    a, b = OracleSource(test.clips, "a"), OracleSource(test.clips, "b")
    b.history_frames = 5
    with pytest.raises(ValueError, match="T_h"):
        P.evaluate(test, [a, b], [Setting()], P.Protocol(seeds=1), progress=False)
    with pytest.raises(ValueError, match="no model"):
        P.evaluate(test, [], [Setting()], P.Protocol(seeds=1), progress=False)


def test_cli_arguments_parse():
    from model.eval import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--bundle", "x=b1", "--bundle", "b2", "--run", "r", "--data", "d.npz", "--out", "o",
                              "--sampler", "ddpm:100", "--sampler", "ddim:20", "--frames-per-step", "2", "--seeds", "3",
                              "--max-clips", "10"])
    assert args.bundle == ["x=b1", "b2"] and args.run == ["r"] and args.sampler == ["ddpm:100", "ddim:20"]
    assert args.frames_per_step == [2] and args.seeds == 3 and args.max_clips == 10
    assert cli.run(parser.parse_args(["--data", "d.npz", "--out", "o"])) == 2  # no model given


def test_modiff_eval_end_to_end_on_an_analytic_bundle(tmp_path, analytic_bundle_dir):
    from model.eval import cli
    from tests.fixtures.bundles import make_analytic_bundle

    other = make_analytic_bundle(tmp_path / "noisy-bundle", imperfection=0.2, seed=1)
    data = write_data(tmp_path / "clips.npz", n_segments=10)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "report"
    args = parser.parse_args([
        "--bundle", f"perfect={analytic_bundle_dir}", "--bundle", str(other), "--data", str(data), "--out", str(out),
        "--sampler", "ddim:2", "--frames-per-step", "5", "--seeds", "2", "--max-clips", "3", "--split-test", "0.3",
        "--incomplete-context", "reconstructed", "--no-progress",
    ])
    assert cli.run(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert [m["label"] for m in report["models"]] == ["perfect", "noisy-bundle"]
    assert report["data"]["clips"] == 3 and report["data"]["generated_frames"] == T - 10
    rows = report["settings"][0]["incomplete"]["rows"]
    assert [r["model"] for r in rows] == ["Recorded data", "perfect", "noisy-bundle"]
    assert all(r["metrics"]["rmse_re"]["mean"] is not None for r in rows[1:])
    md = (out / "report.md").read_text()
    assert "| perfect |" in md and "| noisy-bundle |" in md
    assert (out / "snapshots_ddim2_k5_incomplete.png").is_file()


def test_the_evaluation_never_imports_torch():
    import subprocess
    import sys

    code = ("import sys, model.eval.cli, model.eval.protocol, model.eval.report, model.eval.sources, "
            "model.eval.metrics, model.eval.long_rollout; "
            "sys.exit('torch' in sys.modules or 'matplotlib' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[3]).returncode == 0


def test_a_training_run_through_the_reference_sampler(tmp_path):
    pytest.importorskip("torch")
    from model.eval.sources import RunSource
    from model.nn.config import get_preset
    from model.nn.train import train

    data = write_data(tmp_path / "clips.npz", n_segments=10)
    cfg = get_preset("tiny")
    cfg = cfg.replace(train={"max_steps": 2, "val_windows": 8, "eval_every": 2, "checkpoint_every": 2})
    train(cfg, data, tmp_path / "run", threads=1, progress=False)
    run = RunSource(tmp_path / "run", "tiny run")
    assert run.data_file == "clips.npz" and run.test_indices
    test = P.load_test_set(data, max_clips=2)
    assert set(test.indices) <= set(run.test_indices)
    setting = Setting("ddim", 2, 5)
    seeds = np.array([1, 2])
    gen = run.generate(test.poses[:, :10], test.controls[:, :20], seeds, setting)
    assert gen.shape == (2, 10, SK.pose_dim) and np.isfinite(gen).all()
    again = run.generate(test.poses[:, :10], test.controls[:, :20], seeds, setting)
    np.testing.assert_array_equal(gen, again)  # seeded
    window = test.poses[:, :20].copy()
    window[:, :10, 18:27] = np.nan
    filled = run.reconstruct(window, test.controls[:, :20], seeds, setting)
    assert np.isfinite(filled).all()
    np.testing.assert_array_equal(filled[:, :, :18], test.poses[:, :20, :18])  # observed values kept
    result = P.evaluate(test, [run], [setting], P.Protocol(seeds=1), progress=False)
    assert result.report["models"][0]["kind"] == "run"


# --- named samplers, Table II contexts, frames, worst frames, unpeaked curves -------------


def test_named_sampler_settings():
    s = settings_from(["default", "paper", "ddim:20"], [1, 4])
    assert [x.slug for x in s] == ["default", "paper", "ddim20_k1", "ddim20_k4"]  # named: not crossed with K
    src = OracleSource(np.zeros((1, T, SK.pose_dim + 3), np.float32), "m")
    src.default_sampler, src.default_frames_per_step = ("ddim", 10), 4
    assert s[0].concrete(src) == Setting("ddim", 10, 4)
    assert s[1].concrete(src) is s[1] and s[1].resolve(100, 4) == ("ddpm", 100, 1)  # DDPM-100, one frame kept
    assert s[2].concrete(src) is s[2]
    src.default_sampler = ("ddim", 100)  # the full schedule
    assert s[0].concrete(src).resolve(100, 4) == ("ddim", 100, 4)
    assert settings_from(["ddpm:100"], [2]) == [Setting("ddpm", 100, 2)]  # NAME:STEPS unchanged
    with pytest.raises(ValueError, match="default, paper"):
        settings_from(["fast"], None)


class RecordingOracle(OracleSource):
    """An oracle that keeps the histories and settings it was asked to generate from."""

    def generate(self, history, controls, seeds, setting):
        self.histories = np.array(history)
        return super().generate(history, controls, seeds, setting)


def test_table_two_contexts_zero_is_raw_zero_and_mean_is_the_mean_pose(tmp_path):
    test = P.load_test_set(write_data(tmp_path / "clips.npz"), all_clips=True)
    src = RecordingOracle(test.clips, "oracle")
    src.default_sampler, src.default_frames_per_step = ("ddim", 10), 4
    protocol = P.Protocol(seeds=1, incomplete_context="zero", extra_contexts=("mean",))
    result = P.evaluate(test, [src], [Setting("default", 0, 0, name="default")], protocol, progress=False)
    n = len(test.indices)
    arm = np.zeros(SK.pose_dim, bool)
    for j in (6, 7, 8):  # right shoulder, elbow, wrist
        arm[3 * j: 3 * j + 3] = True
    complete, zero, mean = np.split(src.histories, 3)  # one batch: complete, then each context
    assert zero.shape[0] == mean.shape[0] == n
    np.testing.assert_array_equal(complete, test.poses[:, :10])
    assert np.all(zero[..., arm] == 0.0) and np.array_equal(zero[..., ~arm], complete[..., ~arm])
    np.testing.assert_allclose(mean[..., arm], np.broadcast_to(src.pose_mean[arm], mean[..., arm].shape), rtol=1e-6)
    # "default" ran as the model's own sampler, and the rows say so.
    assert [c[2] for c in src.calls] == [Setting("ddim", 10, 4)] * 4  # 3 reconstruct calls (mean, zero), 1 generate
    entry = result.report["settings"][0]
    assert entry["incomplete"]["context"] == "zero" and "raw coordinates 0" in entry["incomplete"]["description"]
    assert entry["incomplete_mean"]["context"] == "mean" and "mean pose" in entry["incomplete_mean"]["description"]
    assert entry["complete"]["rows"][1]["sampler"]["label"].startswith("ddim:10, 4 frame")
    with pytest.raises(ValueError):
        P.Protocol(incomplete_context="mean", extra_contexts=("mean",))


def standing_data(path: Path, clips: int = 4) -> Path:
    """Clips of a rigid standing pose (every bone exactly its length in every frame), no motion."""
    rng = np.random.default_rng(3)
    rest = np.zeros((SK.num_joints, 3))
    for j, p in enumerate(SK.parents):
        if p >= 0:
            rest[j] = rest[p] + rng.normal(0.0, 0.2, 3)
    rest[:, 1] += 1.0 - rest[list(SK.heels), 1].min()
    one = np.concatenate([np.tile(rest.reshape(1, -1), (T, 1)), np.zeros((T, 3))], axis=1)
    np.savez(path, clips=np.stack([one] * clips).astype(np.float32), skeleton=np.array(json.dumps(SK.to_dict())),
             fps=np.array(FPS), source=np.array([f"stand{i}" for i in range(clips)]), segment=np.arange(clips),
             start=np.zeros(clips, int))
    return path


class StretchingOracle(OracleSource):
    """The recorded continuation, except the frames of ``stretch`` {(row, frame): factor}, whose
    pose is scaled about the root by ``factor`` (every bone ``factor`` times its length)."""

    stretch: dict = {}

    def generate(self, history, controls, seeds, setting):
        out = super().generate(history, controls, seeds, setting)
        for (row, frame), factor in self.stretch.items():
            pos = out[row, frame].reshape(-1, 3)
            out[row, frame] = (pos[0] + factor * (pos - pos[0])).reshape(-1)
        return out


def test_frames_off_and_the_worst_frames_are_located(tmp_path):
    test = P.load_test_set(standing_data(tmp_path / "stand.npz"), all_clips=True)
    src = StretchingOracle(test.clips, "stretchy")
    N, F, K = len(test.indices), T - 10, 2
    seeds = P.row_seeds(test.indices, K)
    # Row r of the generate batch is seed r // N, clip r % N (the complete context comes first).
    src.stretch = {(1 * N + 2, 5): 1.5, (0 * N + 1, 7): 1.1}  # seed 1 clip 2: 50% long; seed 0 clip 1: 10%
    result = P.evaluate(test, [src], [Setting()], P.Protocol(seeds=K, incomplete=False), progress=False)
    written = R.write_report(result, tmp_path / "report", SK)
    recorded, row = result.report["settings"][0]["complete"]["rows"]
    assert recorded["metrics"]["bones_off_15"]["mean"] == 0.0
    assert recorded["metrics"]["bone_worst"]["mean"] == pytest.approx(0.0, abs=1e-6)  # float32 data
    assert row["metrics"]["bones_off_15"]["per_seed"] == [0.0, pytest.approx(1 / (N * F))]
    assert row["metrics"]["bone_worst"]["per_seed"] == [pytest.approx(0.1), pytest.approx(0.5)]
    worst = row["worst_frames"]
    assert worst[0]["clip"] == int(test.indices[2]) and worst[0]["seed"] == int(seeds[1, 2])
    assert worst[0]["generated_frame"] == 5 and worst[0]["clip_frame"] == 15
    assert worst[0]["rel_error"] == pytest.approx(0.5)
    assert (worst[1]["clip"], worst[1]["seed"], worst[1]["generated_frame"]) == (int(test.indices[1]), int(seeds[0, 1]), 7)
    assert worst[2]["rel_error"] == pytest.approx(0.0, abs=1e-6)
    figure = tmp_path / "report" / "worst_ddpmS_k1_complete.png"
    assert figure in written and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tmp_path / "report" / "report.md").read_text()
    assert f"clip {test.indices[2]} seed {seeds[1, 2]} frame 15" in md and "50% off" in md


def test_an_unpeaked_curve_is_marked_and_f_est_relative_to_the_recorded_peak(evaluated):
    _, result, _, out, _ = evaluated
    recorded, oracle, _ = result.report["settings"][0]["complete"]["rows"]
    assert recorded["footstep_curve"]["not_peaked_seeds"] == 0  # flat curve: planted heels are exactly still
    assert oracle["metrics"]["f_est_rel"]["mean"] == pytest.approx(1.0)  # f_est = the recorded peak
    rising = {"model": "jittery", "metrics": {"f_est": {"mean": 40.0, "std": 0.0, "per_seed": [40.0]},
                                               "v_tol95": {"mean": 38.0, "std": 0.0, "per_seed": [38.0]}},
              "footstep_curve": {"peaked_per_seed": [False, True], "not_peaked_seeds": 1}}
    rows = [dict(recorded), oracle, rising]
    table = R.markdown_table(rows, ("f_est", "v_tol95", "rmse")).splitlines()
    assert table[-1].startswith("| jittery | 40 † | 38 † | - |")
    assert "†" not in table[-2] and "†" not in table[2]
    note = R._not_peaked_note(rows, 40.0)
    assert len(note) == 2 and "jittery (1/2 seeds)" in note[1] and "oracle" not in note[1]


def test_report_puts_every_sampler_in_one_summary_and_states_units(evaluated):
    _, _, _, out, _ = evaluated
    md = (out / "report.md").read_text()
    summary = md.split("## Summary")[1].split("\n## ")[0]
    lines = [l for l in summary.splitlines() if l.startswith("| ")]
    assert lines[1].startswith("| Recorded data |")  # lines[0]: the header ("|---|" is not "| ")
    assert [l.split(" | ")[0] for l in lines[2:]] == [
        "| oracle, ddpm:S, 1 frame(s) per step", "| noisy, ddpm:S, 1 frame(s) per step",
        "| oracle, ddim:5, 1 frame(s) per step", "| noisy, ddim:5, 1 frame(s) per step"]
    assert "GMD skating ratio" in lines[0] and "DART skate (m/s)" in lines[0]
    assert "at 20 fps, positions in metres" in md and "its toes are its ankles" in md
    report = json.loads((out / "report.json").read_text())
    assert report["data"]["toe_joints"] == ["left_ankle", "right_ankle"]
    noisy = report["settings"][0]["complete"]["rows"][2]["metrics"]
    for k in ("skate_camdm", "skate_gmd", "skate_dart", "jerk", "bones_off_15", "bone_worst", "f_est_rel"):
        assert len(noisy[k]["per_seed"]) == 2, k
    assert noisy["bones_off_15"]["mean"] > 0.5  # 1 cm noise on every joint of short bones


def test_cli_incomplete_contexts_and_named_samplers_parse():
    from model.eval import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--bundle", "b", "--data", "d.npz", "--out", "o", "--sampler", "default",
                              "--sampler", "paper", "--incomplete-context", "zero", "--incomplete-context", "mean"])
    assert args.sampler == ["default", "paper"] and args.incomplete_context == ["zero", "mean"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--data", "d", "--out", "o", "--incomplete-context", "half"])


# --- --stream: settings evaluated as a joystick client of StreamGenerate sees them ---------------


def test_streamed_settings_are_labelled_and_kept_apart():
    s = settings_from(["ddim:20", "default"], [1, 4], stream=True)
    assert [x.slug for x in s] == ["ddim20_k1_stream", "ddim20_k4_stream", "default_stream"]
    assert all(x.stream for x in s)
    assert s[1].label == "ddim:20, 4 frame(s) per step, streamed one control per frame (prefetch)"
    assert s[2].label.endswith(", streamed one control per frame (prefetch)") and s[2].label.startswith("default (")
    assert s[1].to_dict() == {"sampler": "ddim", "steps": 20, "frames_per_step": 4, "stream": True,
                              "stream_lookahead": -1}
    la0 = settings_from(["ddim:20"], [4], stream=True, stream_lookahead=0)[0]
    assert la0.slug == "ddim20_k4_stream_la0" and la0.label.endswith("streamed one control per frame, look-ahead 0")
    assert la0 != s[1]
    assert "stream" not in Setting("ddim", 20, 4).to_dict() and Setting("ddim", 20, 4) != s[1]
    src = OracleSource(np.zeros((1, T, SK.pose_dim + 3), np.float32), "m")
    src.default_sampler, src.default_frames_per_step = ("ddim", 10), 4
    assert s[2].concrete(src) == Setting("ddim", 10, 4, stream=True)  # "default" stays streamed
    # The summary keeps tagging the streamed default setting as the default.
    rec = {"model": "Recorded data", "metrics": {}}
    row = {"model": "m", "metrics": {}, "sampler": {"label": s[2].concrete(src).label}}
    entry = {"setting": s[2].to_dict(), "label": s[2].label, "slug": s[2].slug, "complete": {"rows": [rec, row]}}
    _, names = R.summary_rows({"settings": [entry]})
    assert names[1] == "m, ddim:10, 4 frame(s) per step, streamed one control per frame (prefetch) [default]"


def test_a_streamed_bundle_source_is_stream_many(analytic_bundle_dir):
    from model.eval.sources import BundleSource
    from model.runtime.synthesis import stream_many

    src = BundleSource(analytic_bundle_dir)
    rng = np.random.default_rng(0)
    norm = src.bundle.manifest.normalization
    history = norm.denormalize_pose(rng.normal(size=(2, 10, SK.pose_dim))).astype(np.float32)
    controls = norm.denormalize_control(rng.normal(size=(2, 16, 3))).astype(np.float32)  # changing controls
    seeds = np.array([4, 5])
    streamed = src.generate(history, controls, seeds, Setting("ddim", 2, 2, stream=True))
    assert streamed.shape == (2, 6, SK.pose_dim)
    direct = stream_many(src.bundle, list(history), list(controls[:, :10]), list(controls[:, 10:]), [4, 5],
                         sampler={"name": "ddim", "steps": 2}, frames_per_step=2, lookahead=-1)
    np.testing.assert_array_equal(streamed, np.stack([d.frames for d in direct]))
    finite = src.generate(history, controls, seeds, Setting("ddim", 2, 2))
    assert np.abs(streamed - finite).max() > 1e-4  # the finite request knows the future controls


def test_only_bundles_are_streamed():
    from model.eval import cli
    from model.eval.sources import RunSource

    run = object.__new__(RunSource)  # refused before the network is touched
    run.label = "tiny run"
    with pytest.raises(ValueError, match="--stream: only bundles are evaluated as streams"):
        run.generate(np.zeros((1, 10, SK.pose_dim)), np.zeros((1, 12, 3)), np.array([0]), Setting(stream=True))
    with pytest.raises(ValueError, match="--foot-lock on: only bundles are locked"):
        run.generate(np.zeros((1, 10, SK.pose_dim)), np.zeros((1, 12, 3)), np.array([0]), Setting(foot_lock=True))
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--run", "r", "--data", "missing.npz", "--out", "o", "--stream"])
    assert args.stream and cli.run(args) == 2
    assert not parser.parse_args(["--bundle", "b", "--data", "d", "--out", "o"]).stream


def test_modiff_eval_stream_on_an_analytic_bundle(tmp_path, analytic_bundle_dir):
    from model.eval import cli

    data = write_data(tmp_path / "clips.npz", n_segments=10)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "report"
    args = parser.parse_args([
        "--bundle", f"analytic={analytic_bundle_dir}", "--data", str(data), "--out", str(out), "--stream",
        "--sampler", "ddim:2", "--frames-per-step", "4", "--seeds", "1", "--max-clips", "2", "--split-test", "0.3",
        "--no-progress",
    ])
    assert cli.run(args) == 0
    report = json.loads((out / "report.json").read_text())
    entry = report["settings"][0]
    assert entry["slug"] == "ddim2_k4_stream" and entry["setting"]["stream"] is True
    row = entry["complete"]["rows"][1]
    assert row["model"] == "analytic" and "streamed" in row["sampler"]["label"]
    assert "streamed" in entry["incomplete"]["rows"][1]["sampler"]["label"]  # Table II's generation too
    assert entry["incomplete"]["rows"][1]["metrics"]["rmse_re"]["mean"] is not None  # reconstructed, unstreamed
    md = (out / "report.md").read_text()
    assert "## Sampler ddim:2, 4 frame(s) per step, streamed one control per frame" in md
    assert "| analytic, ddim:2, 4 frame(s) per step, streamed one control per frame (prefetch) |" in md
    assert (out / "snapshots_ddim2_k4_stream_complete.png").is_file()


def test_foot_lock_choices_cross_every_setting_and_stay_apart():
    s = settings_from(["default", "ddim:4"], [4], foot_locks=[True, False])
    assert [x.slug for x in s] == ["default_lock", "default_nolock", "ddim4_k4_lock", "ddim4_k4_nolock"]
    assert s[2].label == "ddim:4, 4 frame(s) per step, foot lock" and s[3].label.endswith(", no foot lock")
    assert s[0].to_dict()["foot_lock"] is True and "foot_lock" not in Setting("ddim", 4, 4).to_dict()
    src = OracleSource(np.zeros((1, T, SK.pose_dim + 3), np.float32), "m")
    src.default_sampler, src.default_frames_per_step = ("ddim", 10), 1
    assert s[1].concrete(src) == Setting("ddim", 10, 1, foot_lock=False)  # "default" keeps its lock choice
    streamed = settings_from(["ddim:4"], [4], stream=True, foot_locks=[None, True])
    assert [x.slug for x in streamed] == ["ddim4_k4_stream", "ddim4_k4_stream_lock"]
    parser = argparse.ArgumentParser()
    from model.eval import cli

    cli.add_arguments(parser)
    args = parser.parse_args(["--data", "d", "--out", "o", "--foot-lock", "on", "--foot-lock", "off"])
    assert args.foot_lock == ["on", "off"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--data", "d", "--out", "o", "--foot-lock", "maybe"])


# --- Table II: the reconstruction is fed the context it is reported under ----------------------------


class FeedRecordingOracle(OracleSource):
    """An oracle that keeps every reconstruct window it is given."""

    def reconstruct(self, poses, controls, seeds, setting):
        self.windows = getattr(self, "windows", []) + [np.array(poses)]
        return super().reconstruct(poses, controls, seeds, setting)


def test_table_two_rmse_re_is_fed_the_named_context(tmp_path):
    test = P.load_test_set(write_data(tmp_path / "clips.npz"), all_clips=True)
    src = FeedRecordingOracle(test.clips, "oracle", noise=0.01)
    protocol = P.Protocol(seeds=1, incomplete_context="zero", extra_contexts=("mean", "reconstructed"))
    result = P.evaluate(test, [src], [Setting()], protocol, progress=False)
    arm = np.zeros(SK.pose_dim, bool)
    for j in (6, 7, 8):
        arm[3 * j: 3 * j + 3] = True
    mean_fed, zero_forward, zero_backward = src.windows
    # the mean-fed window: the arm missing, the future missing (the runtime feeds them as the mean pose)
    assert np.isnan(mean_fed[:, :10][..., arm]).all() and np.isnan(mean_fed[:, 10:]).all()
    assert not np.isnan(mean_fed[:, :10][..., ~arm]).any()
    # zero-fed: the forward pass sees the arm as observed raw zeros ...
    assert np.all(zero_forward[:, :10][..., arm] == 0.0) and np.isnan(zero_forward[:, 10:]).all()
    # ... and the backward pass fills the arm from that forward pass's frames
    assert np.isnan(zero_backward[:, :10][..., arm]).all() and not np.isnan(zero_backward[:, 10:]).any()
    entry = result.report["settings"][0]
    assert [entry[k]["reconstruction"] for k in ("incomplete", "incomplete_mean", "incomplete_reconstructed")] == [
        "zero", "mean", "mean"]
    mean_re = entry["incomplete_mean"]["rows"][1]["metrics"]["pos_rmse_re"]["mean"]
    assert entry["incomplete_reconstructed"]["rows"][1]["metrics"]["pos_rmse_re"]["mean"] == mean_re
    md = R.markdown_report(result.report)
    table = md.split("### Table II by context")[1]
    assert ("| RMSE_ge, raw zeros (cm) | RMSE_ge, mean pose (cm) | RMSE_ge, reconstructed first (cm) "
            "| RMSE_re, fed raw zeros (cm) | RMSE_re, fed the mean pose (cm) |") in table
    assert "| RMSE_ge, mean pose (cm) | RMSE_re, fed the mean pose (cm) |" in md


def test_zero_fed_reconstruction_is_the_runtimes_procedure_with_another_forward_context(analytic_bundle_dir):
    """Split in two calls, the reconstruction given its own mean-fed forward frames is the one-call
    reconstruction bit for bit: the two-call procedure changes the forward pass's context only."""
    from model.eval.sources import BundleSource

    src = BundleSource(analytic_bundle_dir)
    rng = np.random.default_rng(0)
    norm = src.bundle.manifest.normalization
    poses = norm.denormalize_pose(rng.normal(size=(2, 20, SK.pose_dim))).astype(np.float32)
    controls = norm.denormalize_control(rng.normal(size=(2, 20, 3))).astype(np.float32)
    seeds, setting = np.array([3, 4]), Setting("ddim", 2, 1)
    arm = np.zeros(SK.pose_dim, bool)
    arm[18:27] = True
    window = poses.copy()
    window[:, :10, arm] = np.nan
    window[:, 10:] = np.nan
    one = src.reconstruct(window, controls, seeds, setting)
    second = window.copy()
    second[:, 10:] = one[:, 10:]
    np.testing.assert_array_equal(src.reconstruct(second, controls, seeds, setting), one)


def test_split_by_take_holds_back_whole_takes(tmp_path):
    path = tmp_path / "clips.npz"
    write_data(path, n_segments=8)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["source"] = np.array([f"take{s // 2}.txt" for s in data["segment"]])  # two segments per take
    np.savez(path, **data)
    by_segment, by_take = P.load_test_set(path, test_fraction=0.25), P.load_test_set(path, test_fraction=0.25,
                                                                                    split="take")
    takes = set(by_take.sources)
    assert by_take.split == "take" and by_segment.split == "segment"
    assert set(np.flatnonzero(np.isin(data["source"], list(takes)))) == set(by_take.indices)  # whole takes
    from model.data.clips import split

    take = P.take_index(data["source"])
    assert by_take.indices.tolist() == split(take, (0.65, 0.1, 0.25), 0)[2].tolist()
    # where the take split's clips lie in the training's (segment) split, clip by clip
    seg_parts = split(data["segment"], (0.65, 0.1, 0.25), 0)
    part_of = {int(i): name for name, idx in zip(("train", "val", "test"), seg_parts) for i in idx}
    assert by_take.training_parts == [part_of[int(i)] for i in by_take.indices]
    assert by_segment.training_parts == ["test"] * len(by_segment.indices)
    with pytest.raises(ValueError, match="split"):
        P.load_test_set(path, split="clip")


def test_report_says_which_test_clips_the_training_split_trained_on(tmp_path):
    path = tmp_path / "clips.npz"
    write_data(path, n_segments=10)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["source"] = np.array([f"take{s // 2}.txt" for s in data["segment"]])
    np.savez(path, **data)
    test = P.load_test_set(path, split="take", test_fraction=0.2)
    result = P.evaluate(test, [OracleSource(test.clips, "oracle")], [Setting()],
                        P.Protocol(seeds=1, incomplete=False), progress=False)
    d = result.report["data"]
    assert d["split"] == "take" and sorted(sum(d["training_split"].values(), [])) == sorted(test.indices.tolist())
    trained = [int(i) for i, q in zip(test.indices, test.training_parts) if q == "train"]
    assert d["training_split"]["train"] == trained
    md = R.markdown_report(result.report)
    assert "the test takes of a split by take" in md
    if trained:
        assert f"**{len(trained)} of these {len(test.indices)} clips are in the training part" in md


def test_cli_split_option(tmp_path, analytic_bundle_dir):
    from model.eval import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    assert parser.parse_args(["--data", "d", "--out", "o"]).split == "segment"
    assert parser.parse_args(["--data", "d", "--out", "o", "--split", "take"]).split == "take"
    with pytest.raises(SystemExit):
        parser.parse_args(["--data", "d", "--out", "o", "--split", "clip"])
    data = write_data(tmp_path / "clips.npz", n_segments=10)
    out = tmp_path / "report"
    args = parser.parse_args(["--bundle", f"analytic={analytic_bundle_dir}", "--data", str(data), "--out", str(out),
                              "--sampler", "ddim:2", "--seeds", "1", "--split", "take", "--split-test", "0.3",
                              "--no-incomplete", "--no-progress"])
    assert cli.run(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["data"]["split"] == "take"


def test_paper_sampler_rows_and_moglow_rows_say_what_ran():
    report = {"models": [{"label": "m", "kind": "bundle", "path": "m", "diffusion_steps": 8,
                          "model": {"name": "x", "version": "2.0.0", "preset": "cpu"}, "training": {"steps": 9300}},
                         {"label": "g", "kind": "moglow", "path": "g", "diffusion_steps": None,
                          "model": {"name": "moglow", "preset": "cpu", "flow_steps": 16, "hidden": 128,
                                    "lstm_layers": 2, "pose_dropout": 0.7}, "training": {"steps": 2400}}]}
    note = R.paper_sampler_note(report)
    assert "m: DDPM over S = 8 steps" in note and "DDPM-8" in note and "not the paper's 100-step sampler" in note
    assert "width 128 (the published model: 512)" in R.model_details(report["models"][1])
    assert "2400 training steps" in R.model_details(report["models"][1])
    rec = {"model": "Recorded data", "metrics": {}}
    row = {"model": "m", "metrics": {}, "sampler": {"label": "paper (DDPM over the full schedule, 1 frame per step)"}}
    entry = {"setting": {"name": "paper"}, "label": "paper", "slug": "paper", "complete": {"rows": [rec, row]}}
    _, names = R.summary_rows({**report, "settings": [entry]})
    assert names[1].endswith("[DDPM-8]")
