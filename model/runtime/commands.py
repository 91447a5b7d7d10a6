"""Commands as controls: named tokens (walk, run, turn-left, ...) -> ramped controls ``[dx, dz, dr]``.

The one place where a command becomes a control trajectory: ``modiff generate --controls``, the
``controls`` segments of ``POST /generate``, the ``/v1/stream`` WebSocket and the browser demo all
call ``command_controls``. Each command sets a target control per frame (metres and radians per
frame at the bundle's fps, ``dr`` with the manifest's ``dr_positive``); the trajectory follows the
target under an acceleration limit per axis, so a change of command ramps instead of stepping, and
splitting a command list anywhere (one frame per message, as a game sends them) gives the same rows.

Default speeds come from the recorded data (``calibrate``; ``python -m model.runtime.commands
data/prepared/humanoid3d.npz`` prints them) and are listed in ``docs/API.md``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from typing import Iterable, Sequence

import numpy as np

from model.runtime.trajectory import left_turn_sign

# target (lateral, forward, yaw) as multiples of (speed, speed, turn_rate); the params a command takes
_TABLE: dict[str, tuple[tuple[float, float, float], str, tuple[str, ...]]] = {
    # name:          (unit target,       default speed, params)
    "walk":          ((0.0, 1.0, 0.0),   "walk",   ("speed",)),
    "run":           ((0.0, 1.0, 0.0),   "run",    ("speed",)),
    "stop":          ((0.0, 0.0, 0.0),   "",       ()),
    "turn-left":     ((0.0, 1.0, 1.0),   "walk",   ("speed", "turn_rate")),
    "turn-right":    ((0.0, 1.0, -1.0),  "walk",   ("speed", "turn_rate")),
    "strafe-left":   ((1.0, 0.0, 0.0),   "strafe", ("speed",)),  # the character's left is +x
    "strafe-right":  ((-1.0, 0.0, 0.0),  "strafe", ("speed",)),
    "backward":      ((0.0, -1.0, 0.0),  "strafe", ("speed",)),
    "spin-left":     ((0.0, 0.0, 1.0),   "",       ("turn_rate",)),
    "spin-right":    ((0.0, 0.0, -1.0),  "",       ("turn_rate",)),
}
COMMAND_NAMES = tuple(_TABLE)  # the names of the motion commands, in the table's order
MAX_SPEED = 12.0  # m/s: a sprinter's top speed; beyond it a request is a mistake
MAX_TURN_RATE = 4 * np.pi  # rad/s: two turns a second


@dataclass(frozen=True)
class CommandSpeeds:
    """Speeds of the commands in physical units; ``calibrate`` measures them from recorded controls."""

    walk: float  # m/s, forward speed of walk (and of turn-left/right)
    run: float  # m/s, forward speed of run
    strafe: float  # m/s, sideways speed of strafe-left/right (and of backward)
    turn_rate: float  # rad/s, yaw rate of turn-left/right and spin-left/right
    accel: float  # m/s^2, largest change of the lateral or forward speed (the ramp)
    yaw_accel: float  # rad/s^2, largest change of the yaw rate (the ramp)

    def to_dict(self) -> dict:
        return {k: round(float(v), 4) for k, v in self.__dict__.items()}


# Measured by ``calibrate`` on data/prepared/humanoid3d.npz (20 fps; tests/model/runtime/test_commands.py
# checks that it still gives these). The data holds no side-stepping: strafe is half the walk.
DEFAULT_SPEEDS = CommandSpeeds(walk=0.88, run=2.91, strafe=0.44, turn_rate=0.68, accel=2.24, yaw_accel=1.08)


@dataclass(frozen=True)
class Command:
    """One segment: ``name`` held for ``frames`` frames; ``speed`` (m/s) and ``turn_rate`` (rad/s)
    override the command's default where it takes them."""

    name: str
    frames: int
    speed: float | None = None
    turn_rate: float | None = None


def takes(name: str) -> tuple[str, ...]:
    """The parameters command ``name`` takes (``speed``, ``turn_rate``); KeyError for an unknown name."""
    return _TABLE[name][2]


def check_commands(commands: Sequence[Command], field: str = "commands") -> None:
    """ValueError naming ``field[i].key`` for an unknown command, a parameter it does not take,
    a frame count below 1 or a speed / turn rate outside [0, MAX_SPEED] / [0, MAX_TURN_RATE]."""
    for i, c in enumerate(commands):
        at = f"{field}[{i}]"
        if c.name not in _TABLE:
            raise ValueError(f"{at}.command: expected one of {list(COMMAND_NAMES)}, got {str(c.name)[:40]!r}")
        if isinstance(c.frames, bool) or not isinstance(c.frames, (int, np.integer)) or c.frames < 1:
            raise ValueError(f"{at}.frames: expected an integer >= 1, got {c.frames!r}")
        takes = _TABLE[c.name][2]
        for key, top, unit in (("speed", MAX_SPEED, "m/s"), ("turn_rate", MAX_TURN_RATE, "rad/s")):
            value = getattr(c, key)
            if value is None:
                continue
            if key not in takes:
                raise ValueError(f"{at}.{key}: {c.name} takes {' and '.join(takes) or 'no parameters'}, got {key}")
            if not 0.0 <= float(value) <= top:
                raise ValueError(f"{at}.{key}: expected a number in [0, {top:g}] {unit}, got {value!r}")


def targets(commands: Sequence[Command], fps: float, dr_positive: str,
            speeds: CommandSpeeds = DEFAULT_SPEEDS) -> np.ndarray:
    """The unramped target control of every frame: (sum of frames, 3) float64, per frame at ``fps``."""
    sign = left_turn_sign(dr_positive)
    rows = []
    for c in commands:
        (a, b, y), default, _ = _TABLE[c.name]
        v = (c.speed if c.speed is not None else getattr(speeds, default) if default else 0.0) / fps
        w = (c.turn_rate if c.turn_rate is not None else speeds.turn_rate) / fps
        rows.append(np.tile([a * v, b * v, sign * y * w], (c.frames, 1)))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def command_controls(commands: Sequence[Command], fps: float, dr_positive: str,
                     start: Iterable[float] | None = None, speeds: CommandSpeeds = DEFAULT_SPEEDS,
                     field: str = "commands") -> np.ndarray:
    """Controls for a list of commands, ramped from ``start``.

    Args:
        commands: the segments, in order; each holds its command for ``frames`` frames.
        fps: the bundle's frame rate (per-frame units = per-second units / fps).
        dr_positive: the manifest's ``dr_positive``: which way dr > 0 turns ("left" or "right").
        start: the control the trajectory ramps from (the last history control, or the last
            control of a stream); default standing still.
        speeds: the command speeds and the acceleration limits of the ramp.
        field: the name error messages give the list (``controls`` in the API).
    Returns:
        (sum of frames, 3) float32 rows [dx, dz, dr]: each axis moves towards its target by at most
        ``accel / fps**2`` (``yaw_accel / fps**2`` for dr) per frame.
    Raises:
        ValueError naming ``field[i].key`` (see ``check_commands``).
    """
    check_commands(commands, field)
    goal = targets(commands, fps, dr_positive, speeds)  # (N, 3)
    step = np.array([speeds.accel, speeds.accel, speeds.yaw_accel]) / fps**2  # largest change per frame
    u = np.zeros(3) if start is None else np.asarray(list(start), np.float64).reshape(3)
    out = np.empty_like(goal)
    for i, g in enumerate(goal):
        u = u + np.clip(g - u, -step, step)
        out[i] = u
    return out.astype(np.float32)


def calibrate(controls: np.ndarray, fps: float) -> CommandSpeeds:
    """Command speeds measured from recorded per-frame controls (F, 3) at ``fps`` (metres, radians).

    walk: median forward speed of the frames that walk (0.5-1.5 m/s); run: median of those faster
    than 2 m/s; turn_rate: median |yaw rate| of the walking frames that turn (above 15 deg/s);
    accel, yaw_accel: 90th percentile of |frame-to-frame change| of forward speed and yaw rate;
    strafe: half the walk (recorded locomotion rarely steps sideways). Frame-to-frame changes are
    taken inside each clip when ``controls`` is (clips, frames, 3).
    """
    c = np.asarray(controls, np.float64)
    clips = c.reshape(-1, c.shape[-2], 3) if c.ndim == 3 else c[None]
    flat = clips.reshape(-1, 3) * fps  # per second
    fwd, yaw = flat[:, 1], np.abs(flat[:, 2])
    walking = (fwd > 0.5) & (fwd < 1.5)
    turning = walking & (yaw > np.radians(15.0))
    d = np.abs(np.diff(clips, axis=1)).reshape(-1, 3) * fps**2
    walk = float(np.median(fwd[walking]))
    return CommandSpeeds(
        walk=walk, run=float(np.median(fwd[fwd > 2.0])), strafe=walk / 2,
        turn_rate=float(np.median(yaw[turning])),
        accel=float(np.percentile(d[:, 1], 90)), yaw_accel=float(np.percentile(d[:, 2], 90)),
    )


def rounded(speeds: CommandSpeeds, digits: int = 2) -> CommandSpeeds:
    """The speeds rounded as ``DEFAULT_SPEEDS`` writes them."""
    return replace(speeds, **{k: round(float(v), digits) for k, v in speeds.__dict__.items()})


def main(argv: list[str] | None = None) -> int:
    """``python -m model.runtime.commands FILE.npz``: print the speeds calibrated from a prepared file."""
    p = argparse.ArgumentParser(description="Calibrate the command speeds from a prepared clip file's controls.")
    p.add_argument("data", help="prepared .npz (clips (N, F, P + 3), fps)")
    args = p.parse_args(argv)
    with np.load(args.data, allow_pickle=False) as z:
        clips, fps = z["clips"], float(z["fps"])
    s = calibrate(clips[..., -3:], fps)
    print(f"from {clips.shape[0]} clips at {fps:g} fps:")
    print(f"  walk {s.walk:.2f} m/s, run {s.run:.2f} m/s, strafe {s.strafe:.2f} m/s, "
          f"turn {s.turn_rate:.2f} rad/s ({np.degrees(s.turn_rate):.0f} deg/s), "
          f"ramp {s.accel:.2f} m/s^2 and {s.yaw_accel:.2f} rad/s^2")
    print(f"  as written: {rounded(s)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
