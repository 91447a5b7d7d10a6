"""Commands as controls: named tokens (walk, run, turn-left, ...) -> ramped controls ``[dx, dz, dr]``.

The one place where a command becomes a control trajectory: ``modiff generate --controls``, the
``controls`` segments of ``POST /generate``, the ``/v1/stream`` WebSocket and the browser demo all
call ``command_controls``. Each command sets a target control per frame (metres and radians per
frame at the bundle's fps, ``dr`` with the manifest's ``dr_positive``); the trajectory follows the
target under an acceleration limit per axis, so a change of command ramps instead of stepping, and
splitting a command list anywhere (one frame per message, as a game sends them) gives the same rows.

Default speeds come from the recorded data (``calibrate``; ``python -m model.runtime.commands
data/prepared/humanoid3d.npz`` prints them) and are listed in ``docs/API.md``. A styled model's
manifest may carry a ``SpeedTable`` (its ``commands`` section): a default row and one row per style,
measured per style by ``calibrate_by_style``; a segment naming a style switches the speeds (and the
ramp limits) to that style's from its first frame on.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field as dataclass_field, replace
from typing import Iterable, Sequence

import numpy as np

from model.runtime.style import StyleError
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
TURNING = float(np.radians(15.0))  # rad/s: a frame turning faster than this is a turning frame (``calibrate``)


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

    @classmethod
    def from_dict(cls, d, field: str = "speeds") -> "CommandSpeeds":
        """Parse ``to_dict``'s form: every field a finite number > 0; ValueError naming ``field.key``."""
        if not isinstance(d, dict):
            raise ValueError(f"{field}: expected an object with {', '.join(SPEED_FIELDS)}, got {d!r:.60}")
        unknown = sorted(set(d) - set(SPEED_FIELDS))
        if unknown:
            raise ValueError(f"{field}: unknown field(s) {unknown} (expected {', '.join(SPEED_FIELDS)})")
        values = {}
        for key in SPEED_FIELDS:
            v = d.get(key)
            if v is None:
                raise ValueError(f"{field}.{key}: missing")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{field}.{key}: expected a finite number > 0, got {v!r}")
            values[key] = float(v)
        return cls(**values)


SPEED_FIELDS = ("walk", "run", "strafe", "turn_rate", "accel", "yaw_accel")  # CommandSpeeds' fields, in order


# Measured by ``calibrate`` on data/prepared/humanoid3d.npz (20 fps; tests/model/runtime/test_commands.py
# checks that it still gives these). The data holds no side-stepping: strafe is half the walk.
DEFAULT_SPEEDS = CommandSpeeds(walk=0.88, run=2.91, strafe=0.44, turn_rate=0.68, accel=2.24, yaw_accel=1.08)


@dataclass(frozen=True)
class SpeedTable:
    """A model's command speeds: a default row and one per style (empty for a model without styles).

    The manifest's ``commands`` section is ``to_dict()``: ``{"speeds": {...}, "styles": {NAME: {...}}}``.
    """

    default: CommandSpeeds
    styles: dict[str, CommandSpeeds] = dataclass_field(default_factory=dict)

    def __hash__(self) -> int:
        return hash((self.default, tuple(sorted(self.styles.items()))))

    def for_style(self, style: str | None) -> CommandSpeeds:
        """The speeds of ``style``: its own row, else (None, or a style without one) the default."""
        return self.styles.get(style, self.default) if style is not None else self.default

    def to_dict(self) -> dict:
        return {"speeds": self.default.to_dict(), "styles": {k: v.to_dict() for k, v in self.styles.items()}}

    @classmethod
    def from_dict(cls, d) -> "SpeedTable":
        """Parse ``to_dict``'s form (``styles`` may be absent); ValueError naming the field."""
        if not isinstance(d, dict):
            raise ValueError(f"expected an object with speeds and styles, got {d!r:.60}")
        unknown = sorted(set(d) - {"speeds", "styles"})
        if unknown:
            raise ValueError(f"unknown field(s) {unknown} (expected speeds and styles)")
        if "speeds" not in d:
            raise ValueError("speeds: missing (the default row)")
        styles = d.get("styles", {})
        if not isinstance(styles, dict):
            raise ValueError(f"styles: expected an object of style name -> speeds, got {styles!r:.60}")
        rows = {}
        for name, row in styles.items():
            if not name:
                raise ValueError("styles: expected non-empty style names")
            rows[name] = CommandSpeeds.from_dict(row, f"styles.{name}")
        return cls(CommandSpeeds.from_dict(d["speeds"], "speeds"), rows)


DEFAULT_TABLE = SpeedTable(DEFAULT_SPEEDS, {})  # a manifest without a ``commands`` section


@dataclass(frozen=True)
class Command:
    """One segment: ``name`` held for ``frames`` frames; ``speed`` (m/s) and ``turn_rate`` (rad/s)
    override the command's default where it takes them; ``style`` (a styled model's style name)
    changes the style from the segment's first frame on (later segments without one keep it)."""

    name: str
    frames: int
    speed: float | None = None
    turn_rate: float | None = None
    style: str | None = None


def takes(name: str) -> tuple[str, ...]:
    """The parameters command ``name`` takes (``speed``, ``turn_rate``); KeyError for an unknown name."""
    return _TABLE[name][2]


def check_commands(commands: Sequence[Command], field: str = "commands") -> None:
    """ValueError naming ``field[i].key`` for an unknown command, a parameter it does not take,
    a frame count below 1, a speed / turn rate outside [0, MAX_SPEED] / [0, MAX_TURN_RATE], or a
    ``style`` that is not a non-empty string (whether the model has it: ``check_styles``)."""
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
        if c.style is not None and (not isinstance(c.style, str) or not c.style):
            raise ValueError(f"{at}.style: expected a non-empty style name, got {c.style!r:.40}")


def check_styles(commands: Sequence[Command], names: Sequence[str], field: str = "commands") -> None:
    """StyleError (a ValueError) naming ``field[i].style`` for a style not in ``names`` (the
    model's styles, listed in the message; empty: the model has no styles)."""
    names = tuple(names)
    for i, c in enumerate(commands):
        if c.style is None or c.style in names:
            continue
        if not names:
            raise StyleError(f"{field}[{i}].style: {c.style!r:.40}: this model has no styles")
        raise StyleError(f"{field}[{i}].style: unknown style {c.style!r:.40} (this model's styles: {', '.join(names)})")


def segment_styles(commands: Sequence[Command], style: str | None = None) -> list[tuple[int, str]]:
    """(frame offset, style) of each change of style the segments make, in order, for
    ``StyleTrack.set_style``: a segment whose ``style`` differs from the one in effect before it
    (the last one named, else ``style``, the style the controls start in; None: any named style
    is a change)."""
    changes, current, offset = [], style, 0
    for c in commands:
        if c.style is not None and c.style != current:
            changes.append((offset, c.style))
            current = c.style
        offset += int(c.frames)
    return changes


def _segment_speeds(commands: Sequence[Command], speeds: "CommandSpeeds | SpeedTable",
                    style: str | None) -> list[CommandSpeeds]:
    """The speeds of each segment: those of the style in effect there (its own, else the last one
    named, else ``style``) when ``speeds`` is a table; ``speeds`` itself otherwise."""
    if isinstance(speeds, CommandSpeeds):
        return [speeds] * len(commands)
    out, current = [], style
    for c in commands:
        current = c.style if c.style is not None else current
        out.append(speeds.for_style(current))
    return out


def targets(commands: Sequence[Command], fps: float, dr_positive: str,
            speeds: CommandSpeeds | SpeedTable = DEFAULT_SPEEDS, style: str | None = None) -> np.ndarray:
    """The unramped target control of every frame: (sum of frames, 3) float64, per frame at ``fps``
    (a table's speeds per segment as in ``command_controls``)."""
    sign = left_turn_sign(dr_positive)
    rows = []
    for c, sp in zip(commands, _segment_speeds(commands, speeds, style)):
        (a, b, y), default, _ = _TABLE[c.name]
        v = (c.speed if c.speed is not None else getattr(sp, default) if default else 0.0) / fps
        w = (c.turn_rate if c.turn_rate is not None else sp.turn_rate) / fps
        rows.append(np.tile([a * v, b * v, sign * y * w], (c.frames, 1)))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def command_controls(commands: Sequence[Command], fps: float, dr_positive: str,
                     start: Iterable[float] | None = None, speeds: CommandSpeeds | SpeedTable = DEFAULT_SPEEDS,
                     field: str = "commands", style: str | None = None) -> np.ndarray:
    """Controls for a list of commands, ramped from ``start``.

    Args:
        commands: the segments, in order; each holds its command for ``frames`` frames.
        fps: the bundle's frame rate (per-frame units = per-second units / fps).
        dr_positive: the manifest's ``dr_positive``: which way dr > 0 turns ("left" or "right").
        start: the control the trajectory ramps from (the last history control, or the last
            control of a stream); default standing still.
        speeds: the command speeds and the acceleration limits of the ramp; a ``SpeedTable`` gives
            each segment the row of the style in effect there (its own ``style``, else the last
            one named, else ``style``).
        field: the name error messages give the list (``controls`` in the API).
        style: the style the controls start in (None: the table's default row).
    Returns:
        (sum of frames, 3) float32 rows [dx, dz, dr]: each axis moves towards its target by at most
        ``accel / fps**2`` (``yaw_accel / fps**2`` for dr) per frame, with the limits of the
        frame's segment.
    Raises:
        ValueError naming ``field[i].key`` (see ``check_commands``).
    """
    check_commands(commands, field)
    per_segment = _segment_speeds(commands, speeds, style)
    goal = targets(commands, fps, dr_positive, speeds, style)  # (N, 3)
    limits = [np.array([sp.accel, sp.accel, sp.yaw_accel]) / fps**2 for sp in per_segment]  # largest change per frame
    step = np.repeat(np.stack(limits), [c.frames for c in commands], axis=0) if limits else np.zeros((0, 3))
    u = np.zeros(3) if start is None else np.asarray(list(start), np.float64).reshape(3)
    out = np.empty_like(goal)
    for i, g in enumerate(goal):
        u = u + np.clip(g - u, -step[i], step[i])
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
    turning = walking & (yaw > TURNING)
    d = np.abs(np.diff(clips, axis=1)).reshape(-1, 3) * fps**2
    walk = float(np.median(fwd[walking]))
    return CommandSpeeds(
        walk=walk, run=float(np.median(fwd[fwd > 2.0])), strafe=walk / 2,
        turn_rate=float(np.median(yaw[turning])),
        accel=float(np.percentile(d[:, 1], 90)), yaw_accel=float(np.percentile(d[:, 2], 90)),
    )


WALK_CONTENT = "walk"  # content label of straight walking clips (Bandai: walk)
RUN_CONTENT = "run"  # content label of running clips
TURN_PREFIX = "walk-turn"  # content labels of turning walks start with it (walk-turn-left, walk-turn-right)
_MEASURED_ON = {"walk": f"content {WALK_CONTENT!r}", "run": f"content {RUN_CONTENT!r}",
                "turn_rate": f"turning frames of content {TURN_PREFIX}-*"}


def calibrate_by_style(clips, styles_per_clip, contents_per_clip, fps: float) -> SpeedTable:
    """Command speeds per style, measured from labelled clips (the Bandai data's style and content).

    Per style: walk = median forward speed of its ``walk`` clips, run = median forward speed of its
    ``run`` clips, turn_rate = median |yaw rate| of the turning frames (above ``TURNING``, as
    ``calibrate``) of its turning walks (``walk-turn-*``; a take walks straight before and after
    its turn), strafe = walk / 2, accel / yaw_accel = 90th percentile of |frame-to-frame change|
    of forward speed and yaw rate inside each of its clips (as ``calibrate``). A style without
    clips (or turning frames) of a content takes the all-styles value of that content; the
    default row is the same over all clips.

    Args:
        clips: each clip's controls (F_i, 3), or prepared clips (N, F, P + 3) whose last three
            columns are the controls [dx, dz, dr] (metres, radians per frame).
        styles_per_clip, contents_per_clip: (N,) labels of each clip.
        fps: the clips' frame rate.
    Raises:
        ValueError when the labels do not match the clips or no clip at all has one of the
        contents (walk, run, a turning walk).
    """
    controls = [np.asarray(c, np.float64)[:, -3:] for c in clips]
    styles = np.asarray(styles_per_clip).astype(str)
    contents = np.asarray(contents_per_clip).astype(str)
    if not len(controls) == len(styles) == len(contents):
        raise ValueError(f"{len(controls)} clips but {len(styles)} style and {len(contents)} content labels")
    kinds = {"walk": contents == WALK_CONTENT, "run": contents == RUN_CONTENT,
             "turn_rate": np.char.startswith(contents, TURN_PREFIX)}
    every = np.ones(len(controls), bool)
    default = _labelled_row(controls, every, kinds, fps, None)
    rows = {str(name): _labelled_row(controls, styles == name, kinds, fps, default) for name in sorted(set(styles))}
    return SpeedTable(default, rows)


def _labelled_row(controls: list[np.ndarray], sel: np.ndarray, kinds: dict[str, np.ndarray], fps: float,
                  fallback: CommandSpeeds | None) -> CommandSpeeds:
    """The speeds of the clips ``sel``: medians per content, a content they lack from ``fallback``."""
    values = {}
    for key, of_kind in kinds.items():
        pick = sel & of_kind
        col = 2 if key == "turn_rate" else 1
        x = np.concatenate([c[:, col] for c, k in zip(controls, pick) if k] or [np.zeros(0)]) * fps
        if key == "turn_rate":
            x = np.abs(x)
            x = x[x > TURNING]
        if not x.size:
            if fallback is None:
                raise ValueError(f"no clip has the content {key} is measured on ({_MEASURED_ON[key]})")
            values[key] = getattr(fallback, key)
            continue
        values[key] = float(np.median(x))
    d = np.concatenate([np.abs(np.diff(c, axis=0)) for c, k in zip(controls, sel) if k]) * fps**2
    return CommandSpeeds(walk=values["walk"], run=values["run"], strafe=values["walk"] / 2,
                         turn_rate=values["turn_rate"], accel=float(np.percentile(d[:, 1], 90)),
                         yaw_accel=float(np.percentile(d[:, 2], 90)))


def calibrate_table(clips: np.ndarray, fps: float, style=None, content=None) -> SpeedTable:
    """A prepared file's table: ``calibrate_by_style`` when it has style and content labels, else
    ``calibrate`` over every clip as the default row (no style rows). ``clips`` (N, F, P + 3)."""
    if style is not None and content is not None:
        return calibrate_by_style(clips, style, content, fps)
    return SpeedTable(calibrate(np.asarray(clips)[..., -3:], fps), {})


def rounded(speeds: CommandSpeeds, digits: int = 2) -> CommandSpeeds:
    """The speeds rounded as ``DEFAULT_SPEEDS`` writes them."""
    return replace(speeds, **{k: round(float(v), digits) for k, v in speeds.__dict__.items()})


def _describe(s: CommandSpeeds) -> str:
    return (f"walk {s.walk:.2f} m/s, run {s.run:.2f} m/s, strafe {s.strafe:.2f} m/s, "
            f"turn {s.turn_rate:.2f} rad/s ({np.degrees(s.turn_rate):.0f} deg/s), "
            f"ramp {s.accel:.2f} m/s^2 and {s.yaw_accel:.2f} rad/s^2")


def main(argv: list[str] | None = None) -> int:
    """``python -m model.runtime.commands FILE.npz``: print the speeds calibrated from a prepared
    file (every clip; per style too when the file has style and content labels)."""
    p = argparse.ArgumentParser(description="Calibrate the command speeds from a prepared clip file's controls.")
    p.add_argument("data", help="prepared .npz (clips (N, F, P + 3), fps; optional style and content labels)")
    args = p.parse_args(argv)
    with np.load(args.data, allow_pickle=False) as z:
        clips, fps = z["clips"], float(z["fps"])
        style = z["style"].astype(str) if "style" in z.files else None
        content = z["content"].astype(str) if "content" in z.files else None
    labelled = style is not None and content is not None
    s = calibrate(clips[..., -3:], fps)
    print(f"from {clips.shape[0]} clips at {fps:g} fps:")
    print(f"  {_describe(s)}")
    print(f"  as written: {rounded(s)}")
    if labelled:
        table = calibrate_by_style(clips, style, content, fps)
        print("by content label (walk, run, walk-turn-*), the manifest's commands section:")
        print(f"  {'all':<10} {_describe(table.default)}")
        for name, row in table.styles.items():
            print(f"  {name:<10} {_describe(row)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
