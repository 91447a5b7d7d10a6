"""Which precision serves: the int8 bundle's check at start-up, the refusal, and the fp32 fallback."""

from __future__ import annotations

import asyncio
from importlib import resources
from pathlib import Path

import pytest

from model.runtime.bundle import PrecisionError
from model.runtime.precision import cpu_features
from service_support import build_settings
from tests.fixtures.bundles import broken_int8_copy

SHIPPED = Path(str(resources.files("modiff").joinpath("bundles")))


def _start(bundle: Path, **overrides) -> dict:
    """Start an engine on ``bundle`` and return its GET /model answer."""
    from service.engine import Engine
    from service.metrics import Metrics

    async def run():
        engine = Engine(build_settings(bundle, **overrides), Metrics())
        try:
            await engine.start()
            return engine.model_info()
        finally:
            engine.begin_drain()
            await engine.stop()

    return asyncio.run(run())


def test_the_shipped_int8_bundle_says_it_serves_int8_and_passed_its_check():
    info = _start(SHIPPED / "default-int8")
    assert info["precision"]["serving"] == "int8"
    check = info["precision"]["check"]
    assert check["passed"] and check["cpu"] == cpu_features() and check["fallback_from"] is None
    assert all(0 < e <= check["tolerance"] for e in check["errors"].values())
    fp32 = _start(SHIPPED / "default")
    assert fp32["precision"] == {"serving": "fp32", "check": None}


def test_a_failing_int8_bundle_stops_start_up_or_serves_its_fp32_source(tmp_path):
    broken = broken_int8_copy(SHIPPED / "default-int8", tmp_path / "broken-int8")
    with pytest.raises(PrecisionError, match="broken-int8") as refused:
        _start(broken)
    assert cpu_features() in str(refused.value)
    info = _start(broken, precision_fallback=True)  # the shipped default has the recorded graph hashes
    assert info["precision"]["serving"] == "fp32" and info["name"] == "modiff-humanoid3d-cpu"
    check = info["precision"]["check"]
    assert check["fallback_from"] == "broken-int8" and not check["passed"]
    assert max(check["errors"].values()) > check["tolerance"]
