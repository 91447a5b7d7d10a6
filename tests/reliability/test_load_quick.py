"""The CI-sized load runs of bench/load.py (``--quick``): overload at twice the measured capacity,
a mixed soak, and SIGTERM under load, each against a fresh ``modiff serve`` on loopback. The full
runs (``python -m bench.load``) are the figures of docs/RELIABILITY.md."""

from __future__ import annotations

import json

import pytest

from bench import load


@pytest.mark.slow
@pytest.mark.parametrize("part", ["overload", "soak", "long_stream", "shutdown"])
def test_quick_load_run(tmp_path, part):
    code = load.run(["--quick", "--only", part, "--out", str(tmp_path)])
    result = json.loads((tmp_path / "load.json").read_text())
    assert code == 0, (result["failed"], json.dumps(result.get(part), indent=1)[:4000])
    assert (tmp_path / "load.md").read_text().count("PASS") == len(result[part]["checks"])
    if part != "shutdown":
        assert result["exit_code"] == 0 and not result["server_log_has_traceback"]
