"""A stream's messages: its start (gRPC ``StreamStart``, the WebSocket's ``start``) and the
WebSocket's control messages."""

from __future__ import annotations

from typing import Optional

import numpy as np
from pydantic import ConfigDict, StrictBool, StrictInt

from service.schemas.common import (
    HistoryIn, ModelLimits, RequestModel, SamplerIn, check_model_name, check_sampler, check_sampler_name, check_seed,
    check_session_id, check_style, fail, history_arrays,
)
from service.schemas.controls import ControlsIn, StyleChanges, controls_to_array
from service.schemas.generate import GenerateSpec


class StreamStartIn(RequestModel):
    """The first message of a stream (gRPC ``StreamStart``); messages name fields ``start.*``."""

    model_config = ConfigDict(extra="forbid")
    session_id: str
    history: HistoryIn
    seed: Optional[StrictInt] = None
    sampler: Optional[SamplerIn] = None
    lookahead: Optional[StrictInt] = None
    foot_lock: Optional[StrictBool] = None
    model: Optional[str] = None  # a name from GET /v1/models; absent: the default model
    style: Optional[str] = None  # one of the model's styles; absent: its default
    max_frames_per_step: Optional[StrictInt] = None  # the ladder raises this stream's steps at most to it

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id, "start.session_id")
        check_model_name(self.model, "start.model")
        check_seed(self.seed, "start.seed")
        check_sampler_name(self.sampler, "start.sampler")

    def to_spec(self, limits: ModelLimits) -> GenerateSpec:
        style = check_style(self.style, limits, "start.style")
        poses, hist_controls = history_arrays(self.history, limits, "start.history", named=self.model is not None)
        return GenerateSpec(self.session_id, poses, hist_controls, np.zeros((0, limits.control_dim), np.float32),
                            self.seed, check_sampler(self.sampler, limits, "start.sampler"),
                            check_lookahead(self.lookahead, limits, "start.lookahead"), foot_lock=self.foot_lock,
                            model=limits.model, style=style,
                            max_frames_per_step=check_max_frames_per_step(self.max_frames_per_step, limits,
                                                                          "start.max_frames_per_step"))


class StreamControlsIn(RequestModel):
    """A control message of the ``/v1/stream`` WebSocket (gRPC ``ControlChunk``): rows or command
    segments, and optionally the style from its first control on."""

    model_config = ConfigDict(extra="forbid")
    controls: ControlsIn
    style: Optional[str] = None

    def _context_free_checks(self) -> None:
        if not self.controls:
            fail("controls: expected at least one control, got 0")

    def to_spec(self, limits: ModelLimits, start: np.ndarray | None = None,
                style: str | None = None) -> tuple[np.ndarray, StyleChanges]:
        """The controls (k, C) and the style changes they start (offset, name); command segments
        ramp from ``start``, the stream's last control so far, at the speeds of the style in effect
        (``style``, the stream's current one, until this message or a segment names another)."""
        changes: StyleChanges = ()
        if self.style is not None:
            changes = ((0, check_style(self.style, limits)),)
            style = self.style
        rows, segment_changes = controls_to_array(self.controls, limits, "controls", start=start,
                                                  check_rows_count=False, style=style)
        return rows, changes + segment_changes


def check_max_frames_per_step(k: int | None, limits: ModelLimits, field: str) -> int | None:
    """A stream's bound on the frames per step the overload ladder may raise it to (absent: None, the
    server's), or InvalidRequest outside [1, T_p]."""
    if k is None:
        return None
    if not 1 <= k <= limits.horizon_frames:
        fail(f"{field}: expected an integer in [1, {limits.horizon_frames}] (frames one step may commit, at most "
             f"the model's horizon), got {k}")
    return int(k)


def check_lookahead(lookahead: int | None, limits: ModelLimits, field: str = "lookahead") -> int | None:
    """A stream's lookahead (absent: None, the server's choice), or InvalidRequest outside [0, T_p - 1]."""
    if lookahead is None:
        return None
    if not 0 <= lookahead < limits.horizon_frames:
        fail(f"{field}: expected an integer in [0, {limits.horizon_frames - 1}] (future controls awaited "
             f"before each frame, below the model's horizon of {limits.horizon_frames} frames), got {lookahead}")
    return int(lookahead)
