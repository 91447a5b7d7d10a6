"""The CI-sized reliability runs (``tests.fixtures.reliability`` at ``QUICK``, what ``python -m bench.load
--quick`` runs): overload at twice the measured capacity, a mixed soak, a long stream and SIGTERM under
load, each against a fresh ``modiff serve`` of the shipped bundle on loopback. The full runs
(``python -m bench.load``) are the figures of docs/RELIABILITY.md."""

from __future__ import annotations

import json

import pytest

from tests.fixtures.live import REPO
from tests.fixtures.reliability import QUICK, run_parts


@pytest.mark.slow
@pytest.mark.parametrize("part", ["overload", "soak", "long_stream", "shutdown"])
def test_quick_load_run(part):
    result = run_parts(REPO / "modiff" / "bundles" / "default", QUICK, [part])
    assert not result["failed"], (result["failed"], json.dumps(result.get(part), indent=1, default=str)[:4000])
    assert result[part]["checks"] and all(result[part]["checks"].values())
    if part != "shutdown":
        assert result["exit_code"] == 0 and not result["server_log_has_traceback"]
