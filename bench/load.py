"""``python -m bench.load --out DIR``: the reliability runs against a live ``modiff serve`` (overload, soak,
long stream, shutdown) at full size, or ``--quick`` at the size CI runs them. The runs, the one load client
they all go through and their checks are test support (tests/fixtures/reliability.py, tests/fixtures/live.py):
tests/reliability runs the same code. What each run does and checks, and the figures: docs/RELIABILITY.md.
Writes ``DIR/load.json`` and ``DIR/load.md``; exit code 1 when a check fails."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from bench import SHIPPED
from bench.stats import markdown_table, write_outputs
from tests.fixtures.reliability import FULL, QUICK, SECTIONS, run_parts


def write_report(out: Path, result: dict) -> None:
    """``out/load.json`` (everything) and ``out/load.md``: each part's scalar numbers (nested keys joined
    with dots, the lists of samples left out) and every check."""
    def numbers(d: dict, prefix: str = "") -> list[tuple[str, str]]:
        rows = []
        for k, v in d.items():
            if isinstance(v, dict) and k != "checks":
                rows += numbers(v, f"{prefix}{k}.")
            elif not isinstance(v, (dict, list)):
                rows.append((prefix + str(k), str(v)))
        return rows

    lines = [f"# modiff load run ({result['size']})", "", f"command: `{result['command']}`"]
    for part in (p for p in SECTIONS if p in result):
        lines += ["", f"## {part}", "", markdown_table(["", ""], numbers(result[part]), align="ll")]
    lines += ["", "## Checks", ""] + [f"- {'PASS' if ok else 'FAIL'} {part}.{name}" for part in SECTIONS
                                       for name, ok in result.get(part, {}).get("checks", {}).items()]
    write_outputs(out, "load", result, "\n".join(lines) + "\n")


def run(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("load-out"), help="where load.json and load.md go")
    p.add_argument("--bundle", type=Path, default=SHIPPED, help="bundle directory (default: the shipped one)")
    p.add_argument("--quick", action="store_true", help="the CI-sized run (small limits, seconds)")
    p.add_argument("--only", choices=SECTIONS, action="append", help="run only these parts")
    p.add_argument("--overload-factor", type=float, help="open-loop arrivals over capacity (default 2)")
    p.add_argument("--soak-s", type=float, help="soak duration (default: 15 quick, 180 full)")
    p.add_argument("--stream-s", type=float, help="long stream duration (default: 20 quick, 1800 full)")
    p.add_argument("--grace-s", type=float, default=3.0, help="MODIFF_SHUTDOWN_GRACE_S of the shutdown run")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request would be most of the output
    sizes = dataclasses.replace(QUICK if args.quick else FULL, **{k: v for k, v in (
        ("soak_s", args.soak_s), ("stream_s", args.stream_s), ("overload_factor", args.overload_factor)) if v})
    result = {"size": "quick" if args.quick else "full", "frames": sizes.frames,
              "command": "python -m bench.load " + " ".join(argv if argv is not None else sys.argv[1:]),
              "bundle": "shipped" if args.bundle == SHIPPED else args.bundle.name,
              **run_parts(args.bundle, sizes, args.only or list(SECTIONS), args.grace_s)}
    write_report(args.out, result)
    for name in result["failed"]:
        logging.getLogger(__name__).error("check failed: %s", name)
    logging.getLogger(__name__).info("wrote %s", args.out / "load.md")
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(run())
