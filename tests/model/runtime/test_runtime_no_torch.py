"""The runtime imports and runs with torch made unimportable (as in the service image)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]

GUARD = textwrap.dedent("""
    import sys
    class _Block:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch.") or name.startswith("model.nn"):
                raise ImportError(f"blocked import of {name} (the runtime must not need it)")
            return None
    sys.meta_path.insert(0, _Block())
    for name in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
        del sys.modules[name]
""")

SCRIPT = textwrap.dedent("""
    import logging, sys
    import numpy as np
    bundle_dir, out_dir = sys.argv[1], sys.argv[2]
    from model.runtime import bundle as B, cli, reconstruction, rollout, samplers, schedule, synthesis, trajectory
    b = B.load_bundle(bundle_dir)
    m = b.manifest
    hist = np.tile(m.normalization.pose_mean, (10, 1))
    ctl = np.tile([0.0, 0.05, 0.01], (10, 1)).astype(np.float32)
    res = synthesis.generate(b, hist, ctl, ctl[:5], seed=1, sampler=samplers.SamplerSpec("ddpm", 5))
    assert res.frames.shape == (5, m.pose_dim) and np.isfinite(res.frames).all()
    poses = np.tile(m.normalization.pose_mean, (20, 1))
    poses[3:7] = np.nan
    rec = reconstruction.reconstruct(b, poses, np.tile(ctl[:1], (20, 1)), seed=0, sampler={"name": "ddim", "steps": 3})
    assert not np.isnan(rec.poses).any()
    from modiff.cli import main
    clip = np.concatenate([np.tile(m.normalization.pose_mean, (30, 1)), np.tile(ctl[:1], (30, 1))], axis=1)
    np.savez(out_dir + "/clips.npz", clips=clip[None].astype(np.float32))
    rc = main(["generate", "--bundle", bundle_dir, "--history", out_dir + "/clips.npz:0", "--controls", "walk,turn-left:3",
               "--frames", "6", "--steps", "2", "--out", out_dir + "/gen.npz", "--log-level", "WARNING"])
    assert rc == 0, rc
    rc = main(["reconstruct", "--bundle", bundle_dir, "--input", out_dir + "/clips.npz", "--missing", "right-arm@0-4",
               "--steps", "2", "--out", out_dir + "/rec.npz", "--log-level", "WARNING"])
    assert rc == 0, rc
    assert "torch" not in sys.modules
    print("ok")
""")


def test_runtime_runs_without_torch(analytic_bundle_dir, tmp_path):
    (tmp_path / "guard").mkdir()
    (tmp_path / "guard" / "sitecustomize.py").write_text(GUARD)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path / "guard"), str(REPO), env.get("PYTHONPATH", "")])
    # The guard really blocks torch.
    probe = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True, text=True, cwd=REPO)
    assert probe.returncode != 0 and "blocked import of torch" in probe.stderr
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(analytic_bundle_dir), str(tmp_path)], env=env,
                         capture_output=True, text=True, cwd=REPO, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip().endswith("ok")
    with np.load(tmp_path / "gen.npz") as z:
        assert z["frames"].shape == (6, 45) and z["trajectory"].shape == (6, 3)
        assert z["controls"][-1, 2] > 0  # turn-left: dr > 0
    with np.load(tmp_path / "rec.npz") as z:
        assert z["filled"][:5, 6:9].all() and not z["filled"][5:].any()
        assert not np.isnan(z["poses"]).any()
