"""``controls`` of a generation or a stream: one ``[dx, dz, dr]`` per frame, or command segments
that ramp from the last control (an addition to the contract, docs/API.md)."""

from __future__ import annotations

from typing import Annotated, Any, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, StrictFloat, StrictInt, Tag

from service.runtime_api import COMMAND_NAMES, Command, check_commands, command_controls, segment_styles
from service.schemas.common import ModelLimits, check_frame_count, check_style, fail, rows_to_array

StyleChanges = tuple[tuple[int, str], ...]  # (offset into the controls, style name) of each change, in order


class CommandIn(BaseModel):
    """A command segment: ``command`` held for ``frames`` frames (``model.runtime.commands``)."""

    model_config = ConfigDict(extra="forbid")
    command: str = Field(description="command token", json_schema_extra={"enum": list(COMMAND_NAMES)})
    frames: StrictInt = Field(description="frames the command is held, >= 1")
    speed: Optional[StrictFloat] = Field(None, description="m/s (walk, run, turn-*, strafe-*, backward); "
                                         "absent: the command's calibrated default")
    turn_rate: Optional[StrictFloat] = Field(None, description="rad/s (turn-*, spin-*); absent: the calibrated default")
    style: Optional[str] = Field(None, description="a styled model's style from this segment's first frame on "
                                 "(later segments keep it); its speeds are that style's, calibrated from the data")


def _controls_kind(value: Any) -> str:
    """'commands' when the list holds objects (command segments), else 'rows' ([dx, dz, dr] per frame)."""
    if isinstance(value, list) and value and isinstance(value[0], dict):
        return "commands"
    return "rows"


ControlsIn = Annotated[
    Union[Annotated[list[list[StrictFloat]], Tag("rows")], Annotated[list[CommandIn], Tag("commands")]],
    Discriminator(_controls_kind),
]
UNION_TAGS = ("rows", "commands")  # the branch tags of ControlsIn, left out of error paths


def controls_to_array(controls: list, limits: ModelLimits, field: str, start: np.ndarray | None = None,
                      check_rows_count: bool = True, style: str | None = None) -> tuple[np.ndarray, StyleChanges]:
    """Validated ``controls`` (rows, or ``CommandIn`` segments) -> float32 (N, control_dim) and the
    style changes the segments make.

    Segments become controls through ``model.runtime.commands.command_controls`` at the model's fps
    and sign, ramped from ``start``, at the speeds of the style in effect (``style``, the one the
    controls start in, until a segment names another); their frames add up to at most
    ``max_frames``. Rows are counted against ``max_frames`` too unless ``check_rows_count`` is
    False (a stream's rows are bounded by ``max_stream_pending`` instead).
    """
    if controls and isinstance(controls[0], CommandIn):
        commands = [Command(c.command, c.frames, c.speed, c.turn_rate, style=c.style) for c in controls]
        try:
            check_commands(commands, field)
        except ValueError as e:
            fail(str(e))
        for i, c in enumerate(controls):
            check_style(c.style, limits, f"{field}[{i}].style")
        check_frame_count(sum(c.frames for c in commands), f"{field} (frames of all segments)", limits)
        kw = {} if limits.speeds is None else {"speeds": limits.speeds}
        rows = command_controls(commands, limits.fps, limits.dr_positive, start=start, field=field, style=style, **kw)
        return rows, tuple(segment_styles(commands, style))
    if check_rows_count:
        check_frame_count(len(controls), field, limits)
    return rows_to_array(controls, limits.control_dim, field), ()
