"""Reproducible performance benchmarks of modiff (``python -m bench.run --out docs/bench``).

Speed is measured, never asserted; the module map is bench/README.md. Nothing here runs at
import time; torch is imported only by the sections that need it.
"""
