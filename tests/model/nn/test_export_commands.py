"""``modiff export --license SPDX --calibrate-commands PREPARED.npz``: the manifest's ``license`` and its
``commands`` section, measured on the run's training clips (per style for labelled data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.dataset import PreparedData, load_prepared, save_prepared
from model.nn.config import get_preset
from model.runtime.bundle import load_bundle
from model.runtime.commands import DEFAULT_TABLE, SpeedTable, calibrate, calibrate_by_style
from modiff.cli import main

STYLES = ("elderly", "normal")
CONTENTS = ("walk", "walk-turn-left", "run")


@pytest.fixture(scope="module")
def labelled_data(real_data, tmp_path_factory) -> Path:
    """The real clips, each take labelled with a style and a content, as the Bandai data is."""
    data = load_prepared(real_data)
    takes = np.unique(data.segment, return_inverse=True)[1]
    style = np.array([STYLES[t % 2] for t in takes])
    content = np.array([CONTENTS[(t // 2) % 3] for t in takes])
    path = tmp_path_factory.mktemp("labelled") / "labelled.npz"
    save_prepared(path, PreparedData(data.clips, data.skeleton, data.fps, data.source, data.segment, data.start,
                                     data.licence, style=style, content=content))
    return path


@pytest.fixture(scope="module")
def labelled_run(labelled_data, tmp_path_factory) -> Path:
    from model.nn.train import train

    out = tmp_path_factory.mktemp("labelled_run")
    cfg = get_preset("tiny").replace(train={"max_steps": 4, "eval_every": 4, "checkpoint_every": 4})
    train(cfg, labelled_data, out, threads=1, progress=False)
    return out


def _train_indices(run: Path) -> np.ndarray:
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    return np.asarray(ck["data"]["indices"]["train"])


def _export(run, out, *extra) -> int:
    return main(["export", str(run), "--out", str(out), "--exporter", "torchscript", "--log-level", "WARNING", *extra])


def test_export_writes_the_license_and_per_style_speeds_of_the_training_clips(labelled_run, labelled_data, tmp_path):
    assert _export(labelled_run, tmp_path / "b", "--license", "CC-BY-NC-4.0", "--calibrate-commands",
                   str(labelled_data)) == 0
    m = load_bundle(tmp_path / "b").manifest
    assert m.license == "CC-BY-NC-4.0" and m.style is not None and m.style.names == STYLES
    data = load_prepared(labelled_data)
    tr = _train_indices(labelled_run)
    assert 0 < len(tr) < len(data.clips)  # the held-back clips are not measured
    want = calibrate_by_style(data.clips[tr], data.style[tr], data.content[tr], data.fps)
    assert m.command_speeds == SpeedTable.from_dict(want.to_dict())  # as the manifest rounds them
    assert sorted(m.command_speeds.styles) == list(STYLES)
    everything = calibrate_by_style(data.clips, data.style, data.content, data.fps)
    assert m.command_speeds.to_dict() != SpeedTable.from_dict(everything.to_dict()).to_dict()


def test_unlabelled_data_gives_the_default_row_only(real_data, tmp_path):
    from model.nn.train import train

    run = tmp_path / "run"
    cfg = get_preset("tiny").replace(train={"max_steps": 2, "eval_every": 2, "checkpoint_every": 2})
    train(cfg, real_data, run, threads=1, progress=False)
    assert _export(run, tmp_path / "b", "--calibrate-commands", str(real_data)) == 0
    d = json.loads((tmp_path / "b" / "manifest.json").read_text())
    clips = load_prepared(real_data).clips[_train_indices(run)]
    assert d["commands"] == {"speeds": calibrate(clips[..., -3:], 20.0).to_dict(), "styles": {}}
    assert "license" not in d
    assert _export(run, tmp_path / "plain") == 0  # without the flags: no section, the runtime's defaults
    plain = load_bundle(tmp_path / "plain").manifest
    assert plain.commands is None and plain.command_speeds == DEFAULT_TABLE


@pytest.mark.parametrize("args, message", [
    (["--license", "MIT License"], "--license: expected an SPDX identifier"),
    (["--calibrate-commands", "no-such.npz"], "--calibrate-commands: no-such.npz: no such file"),
])
def test_bad_flags_exit_2_before_exporting(labelled_run, tmp_path, caplog, args, message):
    assert _export(labelled_run, tmp_path / "b", *args) == 2
    assert message in caplog.text and not (tmp_path / "b" / "manifest.json").exists()
