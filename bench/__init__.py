"""Reproducible performance benchmarks of modiff (``python -m bench.run --out docs/bench``).

Speed is measured, never asserted; the module map is bench/README.md. Nothing here runs at
import time; torch is imported only by the sections that need it.
"""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "modiff" / "bundles" / "default"  # the shipped default bundle (when it holds a manifest)
