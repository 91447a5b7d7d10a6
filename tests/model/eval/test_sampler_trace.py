"""model/eval/sampler_trace.py with its defaults on the shipped bundle (docs/eval/ddim-failure.md)."""

from __future__ import annotations

import json
from pathlib import Path

from model.eval import sampler_trace

REPO = Path(__file__).resolve().parents[3]


def test_defaults_trace_the_shipped_bundle_with_its_own_sampler(capsys, monkeypatch):
    """The default is the manifest's sampler: a fixed ``ddim:10`` did not fit the shipped bundle's 8-step schedule."""
    from model.runtime.bundle import read_manifest

    monkeypatch.chdir(REPO)  # the defaults are the repository's paths
    assert sampler_trace.main(["--frames", "4"]) == 0
    res = json.loads(capsys.readouterr().out)
    ds = read_manifest(REPO / "modiff/bundles/default").default_sampler
    assert res["sampler"] == f"{ds.name}:{ds.steps}"
    assert res["worst"] and all(len(f["trace"]) == ds.steps for f in res["worst"])
