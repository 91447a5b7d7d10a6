"""``POST /generate`` with command segments as ``controls`` (an addition to the contract)."""

from __future__ import annotations

import numpy as np
import pytest

from model.runtime.commands import Command, command_controls
from model.runtime.trajectory import dr_positive_from_words, generation_trajectory
from service_support import generate_body

SEGMENTS = [{"command": "walk", "frames": 6}, {"command": "turn-left", "frames": 5, "turn_rate": 0.9},
            {"command": "strafe-right", "frames": 3, "speed": 0.3}]


async def test_segments_give_the_same_frames_as_their_rows(http_app):
    async with http_app() as (app, client):
        engine = app.state.engine
        body = generate_body(engine, frames=14, seed=5)
        info = engine.model_info()
        start = np.array(body["history"]["controls"][-1], np.float32)
        rows = command_controls([Command("walk", 6), Command("turn-left", 5, turn_rate=0.9),
                                 Command("strafe-right", 3, speed=0.3)], info["fps"],
                                dr_positive_from_words(info["control_sign"]), start=start)
        by_rows = await client.post("/generate", json={**body, "controls": rows.tolist()})
        by_segments = await client.post("/generate", json={**body, "controls": SEGMENTS})
    assert by_rows.status_code == by_segments.status_code == 200, by_segments.text
    a, b = by_rows.json(), by_segments.json()
    np.testing.assert_allclose(b["frames"], a["frames"], atol=1e-6)
    np.testing.assert_allclose(b["trajectory"], generation_trajectory(start, rows), atol=1e-5)
    heading = np.array(b["trajectory"])[:, 2]
    assert heading[11] > heading[6]  # turn-left turns towards dr > 0 for this model's sign
    assert np.diff(heading[6:12]).min() > 0 and len(b["frames"]) == 14


@pytest.mark.parametrize("controls,message", [
    ([{"command": "jog", "frames": 2}], "controls[0].command: expected one of ['walk', 'run', 'stop'"),
    ([{"command": "walk", "frames": 0}], "controls[0].frames: expected an integer >= 1, got 0"),
    ([{"command": "walk"}], "controls[0].frames: required field missing"),
    ([{"command": "walk", "frames": 2}, {"command": "stop", "frames": 1, "speed": 1.0}],
     "controls[1].speed: stop takes no parameters"),
    ([{"command": "run", "frames": 2, "speed": -1.0}], "controls[0].speed: expected a number in [0, 12] m/s"),
    ([{"command": "walk", "frames": 2, "pace": 1}], "controls[0].pace: unknown field"),
    ([{"command": "walk", "frames": 2}, [0.0, 0.05, 0.0]], "controls[1]: expected an object, got a list"),
    ([{"command": "walk", "frames": 400}, {"command": "run", "frames": 400}],
     "controls (frames of all segments): expected 1 to 600 frames, got 800"),
    ([{"command": "walk", "frames": 10**12}], "controls (frames of all segments): expected 1 to 600 frames"),
    ([[0.0, 0.05]], "controls[0]: expected 3 numbers, got 2"),
])
async def test_bad_segments_are_422_naming_the_field(http_app, controls, message):
    async with http_app() as (app, client):
        body = {**generate_body(app.state.engine, frames=2), "controls": controls}
        r = await client.post("/generate", json=body)
    assert r.status_code == 422, r.text
    assert message in r.json()["message"], r.json()
