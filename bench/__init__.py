"""Reproducible performance benchmarks of modiff, measured, never asserted (the module map:
bench/README.md). Nothing here runs at import time; torch loads only with the sections that need it."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "modiff" / "bundles" / "default"  # the shipped default bundle (when it holds a manifest)
