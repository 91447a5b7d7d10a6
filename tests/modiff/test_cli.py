"""The ``modiff`` command as a user meets it: shipped bundle names, and a missing extra explained."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from modiff.cli import main

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "data" / "prepared" / "humanoid3d.npz"

# torch absent as in the serving install: importing it raises ModuleNotFoundError
NO_TORCH = textwrap.dedent("""
    import sys
    class _Missing:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None
    sys.meta_path.insert(0, _Missing())
""")


@pytest.mark.parametrize("command", ["generate", "reconstruct"])
def test_a_shipped_bundle_by_name(command, tmp_path):
    """``--bundle default-int8`` means the shipped int8 bundle for every command, as for serve."""
    out = tmp_path / "out.npz"
    args = ["--history", f"{DATA}:0", "--controls", "walk", "--frames", "3"] if command == "generate" else \
        ["--input", f"{DATA}:0", "--missing", "right-arm@0-3", "--method", "naive"]
    rc = main([command, "--bundle", "default-int8", *args, "--out", str(out), "--log-level", "WARNING"])
    assert rc == 0
    with np.load(out) as z:
        assert '"precision": "int8"' in str(z["model"])


def test_an_unknown_bundle_name_is_a_clear_error(tmp_path, caplog):
    rc = main(["generate", "--bundle", "no-such-bundle", "--history", f"{DATA}:0", "--controls", "walk",
               "--out", str(tmp_path / "x.npz")])
    assert rc == 1
    assert "no-such-bundle: bundle directory not found" in caplog.text


def test_train_without_torch_names_the_extra(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(NO_TORCH)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO), os.environ.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, "-m", "modiff.cli", "train", "--preset", "tiny"], env=env,
                         capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    assert "modiff train: needs the Python package 'torch'" in run.stderr
    assert "pip install 'modiff[train]'" in run.stderr
