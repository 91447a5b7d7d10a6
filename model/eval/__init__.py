"""``modiff eval``: the paper's footstep and bone-length evaluation (Tables I and II, Fig. 3).

``metrics`` (numpy only), ``protocol`` (test split, batched generation, per-seed metrics),
``sources`` (bundles through the runtime, runs through the PyTorch reference sampler),
``report`` (report.md, report.json, matplotlib figures), ``cli``. Definitions: docs/EVALUATION.md.
"""
