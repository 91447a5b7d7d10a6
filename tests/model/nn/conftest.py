"""Fixtures of the PyTorch tests: one torch thread, and the prepared clips to train on."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]
PREPARED = ROOT / "data" / "prepared" / "humanoid3d.npz"


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks, many calls: one torch thread avoids OpenMP stalls on a shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def real_data(tmp_path_factory) -> Path:
    """The prepared humanoid3d clips (built from data/mocap with model.data when the file is absent)."""
    if PREPARED.is_file():
        return PREPARED
    from model.data.prepare import find_sources, prepare
    from model.skeleton import HUMANOID3D

    sources = find_sources([ROOT / "data" / "mocap" / "deepmimic", ROOT / "data" / "mocap" / "pybullet_walker"])
    path = tmp_path_factory.mktemp("prepared") / "humanoid3d.npz"
    save_prepared(path, prepare(sources, HUMANOID3D))
    return path
