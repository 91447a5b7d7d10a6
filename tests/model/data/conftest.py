"""Fixtures of the data tests: ``take``, each real take of the module's ``TAKES`` in the MoGlow representation."""

from __future__ import annotations

import pytest

from model.data.bvh import read_bvh
from model.data.deepmimic import read_deepmimic
from model.data.representation import to_representation


def pytest_generate_tests(metafunc):
    if "take" in metafunc.fixturenames:
        metafunc.parametrize("take", sorted(metafunc.module.TAKES), indirect=True, scope="module")


@pytest.fixture(scope="module")
def take(request):
    """(Take, skeleton, Representation) of ``TAKES[name]``: name -> (path, skeleton)."""
    path, skeleton = request.module.TAKES[request.param]
    t = read_bvh(path) if path.suffix == ".bvh" else read_deepmimic(path)
    return t, skeleton, to_representation(t.positions, skeleton, t.fps)
