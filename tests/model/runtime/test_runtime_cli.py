"""``modiff generate`` / ``modiff reconstruct`` refuse bad input at the boundary, naming the flag or file.

The runtime below them keeps cheap assertions only, so these are the checks a user meets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modiff.cli import main

DATA = Path(__file__).resolve().parents[3] / "data" / "prepared" / "humanoid3d.npz"


def _generate(bundle_dir, out, *extra, history=f"{DATA}:0"):
    return main(["generate", "--bundle", str(bundle_dir), "--history", history, "--controls", "walk",
                 "--frames", "4", "--steps", "2", "--out", str(out), "--log-level", "WARNING", *extra])


def _clip_file(path: Path, clip: np.ndarray) -> str:
    np.savez(path, clips=clip[None].astype(np.float32))
    return f"{path}:0"


def test_a_valid_call_writes_its_frames(analytic_bundle_dir, tmp_path):
    assert _generate(analytic_bundle_dir, tmp_path / "ok.npz") == 0
    with np.load(tmp_path / "ok.npz") as z:
        assert z["frames"].shape == (4, 45) and np.isfinite(z["frames"]).all()


def test_a_clip_with_a_non_finite_value_is_refused(analytic_bundle_dir, tmp_path):
    with np.load(DATA) as z:
        clip = z["clips"][0].copy()
    clip[3, 7] = np.nan
    with pytest.raises(SystemExit, match=r"bad\.npz: clip 0 frame 3 has a value that is not a finite float32"):
        _generate(analytic_bundle_dir, tmp_path / "x.npz", history=_clip_file(tmp_path / "bad.npz", clip))


def test_a_clip_of_another_skeleton_is_refused(analytic_bundle_dir, tmp_path):
    with pytest.raises(SystemExit, match=r"clips have 60 pose values .* the bundle expects 45"):
        _generate(analytic_bundle_dir, tmp_path / "x.npz",
                  history=_clip_file(tmp_path / "wide.npz", np.zeros((80, 63), np.float32)))


@pytest.mark.parametrize("flags, message", [
    (["--frames-per-step", "0"], r"--frames-per-step: expected 1\.\.10 \(the model's horizon\), got 0"),
    (["--frames-per-step", "11"], r"--frames-per-step: expected 1\.\.10 \(the model's horizon\), got 11"),
    (["--history-start", "75"], r"--history-start: expected 0\.\.70, got 75"),
    (["--threads", "-1"], r"--threads: expected an integer >= 0"),
    (["--sampler", "ddim", "--steps", "0"], r"--steps: "),
    (["--sampler", "euler"], r"--sampler 'euler': expected ddpm\[:STEPS\] or ddim\[:STEPS\]"),
    (["--sampler", "ddim:x"], r"--sampler 'ddim:x': STEPS must be an integer"),
    (["--sampler", "ddim:3"], r"--steps: --sampler ddim:3 gives the steps already"),
])
def test_bad_flags_name_the_flag(analytic_bundle_dir, tmp_path, flags, message):
    with pytest.raises(SystemExit, match=message):
        _generate(analytic_bundle_dir, tmp_path / "x.npz", *flags)


def test_reconstructing_from_nothing_is_refused(analytic_bundle_dir, tmp_path):
    with pytest.raises(SystemExit, match="--missing: removes every joint of every frame"):
        main(["reconstruct", "--bundle", str(analytic_bundle_dir), "--input", f"{DATA}:0", "--missing", "frames:0-79",
              "--out", str(tmp_path / "x.npz")])


def test_sampler_name_and_steps_in_one_flag(analytic_bundle_dir, tmp_path):
    """``--sampler ddim:2`` is read by the runtime's one parser (``SamplerSpec.parse``) and runs as
    ``--sampler ddim --steps 2``."""
    def run(out, *flags):
        assert main(["generate", "--bundle", str(analytic_bundle_dir), "--history", f"{DATA}:0", "--controls", "walk",
                     "--frames", "4", "--out", str(out), "--log-level", "WARNING", *flags]) == 0
        with np.load(out) as z:
            return z["frames"], str(z["sampler"])

    one, sampler = run(tmp_path / "one.npz", "--sampler", "DDIM:2")
    two, _ = run(tmp_path / "two.npz", "--sampler", "ddim", "--steps", "2")
    np.testing.assert_array_equal(one, two)
    assert sampler == '{"name": "ddim", "steps": 2}'
