"""Commands as controls (model.runtime.commands): calibrated speeds, ramps, signs, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.runtime.commands import (
    COMMAND_NAMES, DEFAULT_SPEEDS, Command, calibrate, command_controls, rounded, targets,
)
from model.runtime.trajectory import dr_positive_from_words, integrate, left_turn_sign

DATA = Path(__file__).resolve().parents[3] / "data" / "prepared" / "humanoid3d.npz"
LEFT = "left"  # a manifest's dr_positive: dr > 0 turns left


def test_default_speeds_are_the_ones_measured_on_the_recorded_data():
    with np.load(DATA, allow_pickle=False) as z:
        clips, fps = z["clips"], float(z["fps"])
    measured = calibrate(clips[..., -3:], fps)
    assert rounded(measured) == DEFAULT_SPEEDS
    # plausible human locomotion: walking about 1 m/s, running about 3x faster, turns of tens of deg/s
    assert 0.7 < measured.walk < 1.3 and 2.0 < measured.run / measured.walk < 5.0
    assert np.radians(20) < measured.turn_rate < np.radians(120)


def test_calibrate_recovers_known_speeds():
    fps = 30.0
    walk = np.tile([0.0, 1.1 / fps, 0.0], (200, 1))
    run = np.tile([0.0, 3.5 / fps, 0.0], (100, 1))
    turn = np.tile([0.0, 1.0 / fps, 0.9 / fps], (100, 1))
    s = calibrate(np.concatenate([walk, walk, run, turn])[None], fps)
    assert s.walk == pytest.approx(1.1) and s.run == pytest.approx(3.5) and s.turn_rate == pytest.approx(0.9)
    assert s.strafe == pytest.approx(0.55)


def test_a_change_of_command_ramps_within_the_acceleration_limit():
    fps = 20.0
    c = command_controls([Command("stop", 5), Command("run", 40), Command("stop", 40)], fps, LEFT)
    step = DEFAULT_SPEEDS.accel / fps**2
    dz = c[:, 1].astype(np.float64)
    jumps = np.abs(np.diff(np.concatenate([[0.0], dz])))
    assert jumps.max() <= step * (1 + 1e-5)
    assert dz[5] == pytest.approx(step, rel=1e-5)  # the first running frame moves one step, not to the target
    assert dz[44] == pytest.approx(DEFAULT_SPEEDS.run / fps, rel=1e-5)  # reached within 40 frames
    assert np.all(np.diff(dz[5:45]) >= -1e-9) and np.all(np.diff(dz[45:]) <= 1e-9)
    assert dz[-1] == pytest.approx(0.0, abs=1e-7)


def test_splitting_commands_one_frame_at_a_time_gives_the_same_rows():
    fps = 20.0
    whole = command_controls([Command("walk", 12), Command("turn-left", 9, turn_rate=1.2), Command("strafe-right", 6)],
                             fps, LEFT, start=[0.01, 0.02, -0.03])
    rows, last = [], [0.01, 0.02, -0.03]
    for name, n, kw in (("walk", 12, {}), ("turn-left", 9, {"turn_rate": 1.2}), ("strafe-right", 6, {})):
        for _ in range(n):
            rows.append(command_controls([Command(name, 1, **kw)], fps, LEFT, start=last)[0])
            last = rows[-1]
    np.testing.assert_allclose(np.array(rows), whole, atol=1e-7)


@pytest.mark.parametrize("sign_text,left", [("dr > 0 turns left (towards +x)", 1.0), ("dr > 0 turns right", -1.0),
                                            ("dr < 0 turns left", -1.0),
                                            ("dr < 0 turns right (towards -x)", 1.0)])
def test_turn_left_follows_the_manifest_sign(sign_text, left):
    dr_positive = dr_positive_from_words(sign_text)  # a manifest's control_sign words, or GET /model's
    assert left_turn_sign(dr_positive) == left
    c = command_controls([Command("turn-left", 60)], 20.0, dr_positive)
    assert np.sign(c[-1, 2]) == left and c[-1, 2] == pytest.approx(left * DEFAULT_SPEEDS.turn_rate / 20.0, rel=1e-5)
    heading = integrate(c)[:, 2]
    assert left * (heading[-1] - heading[0]) > 0.5  # 3 s at 39 deg/s, less the ramp


def test_unknown_sign_wording_is_refused():
    with pytest.raises(ValueError, match="control_sign"):
        dr_positive_from_words("positive is anticlockwise")
    with pytest.raises(ValueError, match="dr_positive"):  # the commands take the data, not the words
        command_controls([Command("turn-left", 5)], 20.0, "dr > 0 turns left")


def test_targets_are_physical_speeds_at_the_bundle_fps():
    for fps in (20.0, 30.0):
        t = targets([Command("walk", 1), Command("strafe-left", 1), Command("backward", 1), Command("spin-right", 1),
                     Command("run", 1, speed=2.0)], fps, LEFT)
        np.testing.assert_allclose(t * fps, [[0, DEFAULT_SPEEDS.walk, 0], [DEFAULT_SPEEDS.strafe, 0, 0],
                                             [0, -DEFAULT_SPEEDS.strafe, 0], [0, 0, -DEFAULT_SPEEDS.turn_rate],
                                             [0, 2.0, 0]], atol=1e-12)
    assert set(COMMAND_NAMES) >= {"walk", "run", "stop", "turn-left", "turn-right", "strafe-left", "strafe-right"}


@pytest.mark.parametrize("command,message", [
    (Command("jog", 3), r"controls\[0\]\.command: expected one of"),
    (Command("walk", 0), r"controls\[0\]\.frames: expected an integer >= 1, got 0"),
    (Command("stop", 3, speed=1.0), r"controls\[0\]\.speed: stop takes no parameters"),
    (Command("walk", 3, turn_rate=1.0), r"controls\[0\]\.turn_rate: walk takes speed"),
    (Command("run", 3, speed=-1.0), r"controls\[0\]\.speed: expected a number in \[0, 12\] m/s"),
    (Command("turn-left", 3, turn_rate=100.0), r"controls\[0\]\.turn_rate: expected a number in \[0, 12.566"),
])
def test_bad_commands_name_the_field(command, message):
    with pytest.raises(ValueError, match=message):
        command_controls([command], 20.0, LEFT, field="controls")
