"""Reproducible performance benchmarks of modiff (``python -m bench.run --out docs/bench``).

Speed is measured, never asserted: ``bench.run`` times the model calls, the machine's matmul
limit, sampling through the service engine against a naive PyTorch loop, a live ``modiff serve``
over loopback, and runs ``modiff eval`` for the quality of each sampler setting; it writes the
tables, a plot and ``docs/BENCHMARKS.md``. Modules:

- ``flops``: analytic FLOP counts of the networks and of one generated frame per sampler setting.
- ``stats``: medians, spreads, percentiles; ``tables``: markdown formatting.
- ``machine``: machine description and the measured fp32 matmul peak.
- ``models``: the bundles under test (random ``paper``/``cpu`` exports, the shipped bundle).
- ``calls``, ``sampling``, ``e2e``, ``quality``: the sections of the report; ``report``: writing it.

Nothing here runs at import time; torch is imported only by the sections that need it.
"""
