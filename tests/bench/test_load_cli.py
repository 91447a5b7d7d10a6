"""``python -m bench.load``'s own parts: the command line (one CI-sized run, the shortest: SIGTERM under
load) and its files, ``load.json`` (every number) and ``load.md`` (each part's numbers and every check).
The runs themselves are tests/fixtures/reliability.py's, tested in tests/reliability/test_load_quick.py."""

from __future__ import annotations

import json

import pytest

from bench import load


def test_report_lists_every_scalar_and_every_check(tmp_path):
    result = {"size": "quick", "command": "python -m bench.load --quick", "failed": ["overload.bad"],
              "overload": {"capacity": {"requests": 3, "outcomes": {"200": 3}, "problems": []}, "samples": [1, 2],
                           "factor": 2.0, "checks": {"ok": True, "bad": False}},
              "soak": {"soak": {"seconds": 1.0, "samples": [{"rss_kb": 1}]}, "checks": {"rss_flat": True}}}
    load.write_report(tmp_path, result)
    md = (tmp_path / "load.md").read_text()
    assert json.loads((tmp_path / "load.json").read_text()) == result
    for row in ("| capacity.requests | 3 |", "| capacity.outcomes.200 | 3 |", "| factor | 2.0 |", "| soak.seconds | 1.0 |"):
        assert row in md
    assert "samples" not in md and "problems" not in md  # the lists are left out
    assert md.endswith("- PASS overload.ok\n- FAIL overload.bad\n- PASS soak.rss_flat\n")


@pytest.mark.slow
def test_quick_shutdown_run_from_the_command_line(tmp_path):
    code = load.run(["--quick", "--only", "shutdown", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "load.json").read_text())
    assert code == 0, (result["failed"], json.dumps(result["shutdown"], indent=1)[:4000])
    assert result["size"] == "quick" and result["command"] == f"python -m bench.load --quick --only shutdown --out {tmp_path}"
    assert (tmp_path / "load.md").read_text().count("PASS") == len(result["shutdown"]["checks"])
