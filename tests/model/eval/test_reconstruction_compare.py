"""model/eval/reconstruction_compare.py: the target ratios against each scenario's baseline."""

from __future__ import annotations


import pytest

from model.eval import reconstruction_compare as RC


def _row(scenario, method, pos):
    return {"scenario": scenario, "method": method, "pos_rmse": pos}


def test_ratios_take_each_scenario_against_its_baseline():
    rows = [_row("right arm, past", "paper", [3.0, 5.0]), _row("right arm, past", "mean", [8.0]),
            _row("right arm, past", "naive", [2.0]),
            _row("10 frames dropped", "inpaint", [2.0]), _row("10 frames dropped", "naive", [2.0]),
            _row("10 frames dropped", "paper", [1.5])]
    RC.ratios(rows)
    paper_arm, mean_arm, naive_arm, inpaint_gap, naive_gap, paper_gap = rows
    assert paper_arm["ratio"] == pytest.approx(0.5) and paper_arm["baseline"] == "mean" and paper_arm["meets_target"]
    assert naive_arm["ratio"] == pytest.approx(0.25)  # naive is a method here, measured against the mean pose
    assert "ratio" not in mean_arm and "ratio" not in naive_gap  # a baseline has no ratio to itself
    assert inpaint_gap["ratio"] == pytest.approx(1.0) and not inpaint_gap["meets_target"]  # target 0.8x
    assert paper_gap["ratio"] == pytest.approx(0.75) and paper_gap["baseline"] == "naive" and paper_gap["meets_target"]


def test_reconstruction_compare_on_a_bundle(tmp_path, analytic_bundle_dir):
    from tests.model.eval.test_eval_report import write_data

    data = write_data(tmp_path / "clips.npz", n_segments=10)
    out = tmp_path / "recon.md"
    assert RC.main(["--bundle", str(analytic_bundle_dir), "--data", str(data), "--clips", "2", "--seeds", "1",
                    "--gap", "10", "--sampler", "ddim", "--steps", "2", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| 10 frames dropped | paper |" in text and "x naive" in text and "x mean" in text
    assert "## Targets: position RMSE as a ratio to the baseline" in text
    # The mean baseline pastes the bundle's mean pose: on an arm missing in every frame it is
    # exactly the naive baseline (never observed -> mean pose).
    import json
    rows = json.loads(out.with_suffix(".json").read_text())
    by = {(r["scenario"], r["method"]): r for r in rows}
    assert by[("right arm, all frames", "mean")]["pos_rmse"] == pytest.approx(by[("right arm, all frames", "naive")]["pos_rmse"])
