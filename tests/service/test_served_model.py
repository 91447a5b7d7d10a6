"""``Engine.model()``: the handle transports use instead of the bundle (service/served_model.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.runtime.commands import COMMAND_NAMES, DEFAULT_SPEEDS
from service import bvh_export
from service.engine import Engine
from service.errors import NotFound, NotReady
from service.metrics import Metrics


async def test_the_handle_is_the_loaded_model_and_only_it(make_settings, loaded_bundle):
    engine = Engine(make_settings(), Metrics(), bundle=loaded_bundle)
    with pytest.raises(NotReady):
        engine.model()
    await engine.start()
    try:
        model = engine.model()
        assert engine.model(model.name) is model
        with pytest.raises(NotFound, match="model: expected 'analytic-humanoid3d'"):
            engine.model("another-model")
        assert model.ref() == {"name": "analytic-humanoid3d", "version": "0.0.1"}
        assert model.limits == engine.limits and model.limits.pose_dim == loaded_bundle.manifest.pose_dim
        facts, served = model.info(), engine.model_info()
        assert facts.pop("limits").items() <= served.pop("limits").items() and facts == served
        assert model.commands() == {"names": list(COMMAND_NAMES), "defaults": DEFAULT_SPEEDS.to_dict()}
    finally:
        await engine.stop()


async def test_the_handle_writes_the_runtime_bvh_of_its_own_skeleton(make_settings, loaded_bundle):
    engine = Engine(make_settings(), Metrics(), bundle=loaded_bundle)
    await engine.start()
    try:
        model, m = engine.model(), loaded_bundle.manifest
        rng = np.random.default_rng(0)
        hist_p = rng.normal(size=(m.history_frames, m.pose_dim)).astype(np.float32)
        hist_c = np.tile(np.float32([0.0, 0.05, 0.01]), (m.history_frames, 1))
        frames = rng.normal(size=(3, m.pose_dim)).astype(np.float32)
        trajectory = np.float32([[0.0, 0.1, 0.0], [0.0, 0.2, 0.0], [0.0, 0.3, 0.0]])
        assert model.generation_bvh(hist_p, hist_c, frames, trajectory) == bvh_export.generation_bvh(
            m, hist_p, hist_c, frames, trajectory)
        assert model.take_bvh(frames, trajectory) == bvh_export.take_bvh(m, frames, trajectory)
        filled = np.zeros((3, m.skeleton.num_joints), bool)
        assert model.reconstruction_bvh(frames, hist_c[:3], filled) == bvh_export.reconstruction_bvh(
            m, frames, hist_c[:3], filled)
    finally:
        await engine.stop()
