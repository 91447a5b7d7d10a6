"""The long-rollout check on a constructed gait whose footstep rate is known by hand."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from model.eval import long_rollout as L
from model.eval import protocol as P
from model.eval.sources import Setting, Source
from model.skeleton import HUMANOID3D
from tests.fixtures.poses import random_rest_pose

SK = HUMANOID3D
FPS = 20.0
T_H = 10
STEP = 0.05  # m per frame: 1 m/s
PERIOD, STANCE, OFFSET = 10, 6, 3  # frames: one footstep per heel every 0.5 s


def gait(first: int, frames: int, stop: int | None = None) -> np.ndarray:
    """Local poses (frames, P) of absolute frames first .. first + frames - 1 of a straight walk:
    each heel planted (world-fixed, on the floor) for STANCE frames of every PERIOD, then swung to
    its next plant; from absolute frame ``stop`` on the heels ride with the root (no contact)."""
    rest = random_rest_pose(SK, seed=5, std=0.15)
    out = np.repeat(rest[None], frames, axis=0)
    for i, t in enumerate(range(first, first + frames)):
        for side, heel in enumerate(SK.heels):
            c = (t - OFFSET - side * PERIOD // 2) % PERIOD
            plant = (t - c) * STEP  # world z where this cycle's stance stands
            if stop is not None and t >= stop:
                z, y = t * STEP + 0.1, 0.1
            elif c < STANCE:
                z, y = plant, 0.0
            else:
                z, y = plant + (c - STANCE + 1) / (PERIOD - STANCE) * PERIOD * STEP, 0.1
            out[i, heel] = [rest[heel, 0], y, z - t * STEP]  # local: minus the root's ground point
    return out.reshape(frames, -1)


class GaitSource(Source):
    """Continues the gait for as many frames as it gets controls (optionally stopping)."""

    kind = "bundle"

    def __init__(self, stop: int | None = None):
        self.label, self.path, self.stop = "gait", Path("gait"), stop
        self.skeleton, self.fps = SK, FPS
        self.history_frames, self.horizon_frames = T_H, 10
        self.schedule_steps, self.default_frames_per_step = 100, 4
        self.default_sampler = ("ddim", 10)
        self.pose_mean = np.zeros(SK.pose_dim)
        self.info = {}
        self.calls = []

    def generate(self, history, controls, seeds, setting):
        self.calls.append((history.shape, controls.shape, list(seeds), setting))
        np.testing.assert_allclose(controls[:, :, 1], STEP)  # the recorded controls, repeated
        F = controls.shape[1] - history.shape[1]
        return np.stack([gait(T_H, F, self.stop) for _ in seeds])


def recorded(clips: int = 3, frames: int = 50) -> P.TestSet:
    one = np.concatenate([gait(0, frames), np.tile([0.0, STEP, 0.0], (frames, 1))], axis=1)
    return P.TestSet(np.stack([one] * clips).astype(np.float32), SK, FPS, np.arange(clips) * 7,
                   ["walk"] * clips, "walk.npz")


def test_rollout_controls_repeat_the_clip_after_its_history():
    c = np.arange(15 * 3, dtype=float).reshape(15, 3)
    out = L.rollout_controls(c, 10, 12)
    assert out.shape == (12, 3)
    np.testing.assert_array_equal(out[:5], c[10:])
    np.testing.assert_array_equal(out[5:10], c[10:])
    np.testing.assert_array_equal(out[10:], c[10:12])
    with pytest.raises(ValueError):
        L.rollout_controls(c, 15, 4)


def test_a_steady_gait_stays_within_the_recorded_rate():
    src = GaitSource()
    report = L.run_rollout(src, recorded(), 20.0, Setting("default", 0, 0, name="default"), seeds=2)
    # Recorded: 40 measured samples (2 s) per clip, one footstep per heel every 10 frames: 4 /s.
    assert report["recorded_rate"] == pytest.approx(4.0)
    assert report["v_tol95_recorded"] == 1.0  # planted heels are exactly still
    assert report["frames"] == 400 and report["whole_rate"] == pytest.approx(4.0)
    assert report["window_starts_s"] == [float(s) for s in range(17)]
    np.testing.assert_allclose(report["window_rate_mean"], 4.0)
    assert report["stays_within"] and report["whole_within"] and report["windows_within"]
    assert report["first_window_out_s"] is None
    # Stances (>= 3 frames below 8 cm/s): the same 6-frame plants, so the same rate.
    st = report["stance_rate"]
    assert st["recorded_rate"] == pytest.approx(4.0) and st["whole_rate"] == pytest.approx(4.0)
    (hist_shape, ctl_shape, seeds, setting), = src.calls  # one batched call: clips x seeds rows
    assert hist_shape == (6, T_H, SK.pose_dim) and ctl_shape == (6, T_H + 400, 3)
    assert seeds == P.row_seeds(np.arange(3) * 7, 2).reshape(-1).tolist()
    assert setting == Setting("ddim", 10, 4)  # "default": the model's own sampler


def test_a_gait_that_stops_after_10_s_fails_and_says_when():
    report = L.run_rollout(GaitSource(stop=T_H + 200), recorded(), 20.0, Setting(), seeds=1, window_s=4.0,
                           step_s=1.0, tolerance=0.2)
    assert report["whole_rate"] == pytest.approx(2.0)  # 40 footsteps in 20 s
    assert report["window_rate_mean"][:7] == [pytest.approx(4.0)] * 7
    assert report["window_rate_mean"][7] == pytest.approx(3.0)  # 7-11 s: 12 footsteps
    assert not report["stays_within"] and not report["whole_within"] and not report["windows_within"]
    assert report["first_window_out_s"] == 7.0
    assert report["band"] == [pytest.approx(3.2), pytest.approx(4.8)]
    # the right heel's plant at frames 208-209 (its stance began two frames before the stop) is
    # too short for a stance: 39 in 20 s
    assert report["stance_rate"]["whole_rate"] == pytest.approx(39 / 20)


def test_eval_rollout_command_on_a_bundle(tmp_path, analytic_bundle_dir):
    from tests.model.eval.test_eval_report import write_data

    data = write_data(tmp_path / "clips.npz", n_segments=10)
    parser = argparse.ArgumentParser()
    L.add_arguments(parser)
    out = tmp_path / "rollout"
    args = parser.parse_args(["--bundle", str(analytic_bundle_dir), "--data", str(data), "--out", str(out),
                              "--seconds", "3", "--sampler", "ddim:2", "--frames-per-step", "5", "--max-clips", "2"])
    assert L.run(args) == 0
    report = json.loads((out / "rollout.json").read_text())
    assert report["frames"] == 60 and report["data"]["clips"] == 2
    assert report["sampler"]["sampler"] == "ddim" and report["sampler"]["frames_per_step"] == 5
    assert len(report["window_starts_s"]) == 0  # a 3 s rollout holds no 4 s window
    assert report["windows_within"] is False and report["stays_within"] is False
    assert (out / "rollout_rate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Long rollout" in (out / "rollout.md").read_text()
    bad = parser.parse_args(["--bundle", str(analytic_bundle_dir), "--data", str(data), "--out", str(out),
                             "--sampler", "euler"])
    assert L.run(bad) == 2
