"""Reproducible performance benchmarks of modiff, measured, never asserted (the module map:
bench/README.md). Nothing here runs at import time; torch loads only with the sections that need it."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "modiff" / "bundles" / "default"  # the shipped default bundle (when it holds a manifest)
GRAPHS = ("encoder", "decoder")


def sessions(bundle_dir, so) -> dict:
    """An onnxruntime session with options ``so`` of each graph file of a bundle directory."""
    import onnxruntime as ort

    return {g: ort.InferenceSession(str(Path(bundle_dir) / f"{g}.onnx"), so, providers=["CPUExecutionProvider"])
            for g in GRAPHS}
