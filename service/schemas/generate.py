"""``POST /generate``: the request, the engine's spec of it, the response."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt

from service.runtime_api import SamplerSpec
from service.schemas.common import (
    FORMATS, HistoryIn, ModelLimits, ModelRef, RequestModel, SamplerIn, SamplerOut, check_format,
    check_model_name, check_sampler, check_sampler_name, check_seed, check_session_id, check_style, history_arrays,
)
from service.schemas.controls import ControlsIn, controls_to_array


@dataclass(frozen=True)
class GenerateSpec:
    """A validated generation request in raw (not normalized) units, float32."""

    session_id: str
    history_poses: np.ndarray  # (T_h, P): the last history_frames poses
    history_controls: np.ndarray  # (T_h, 3)
    controls: np.ndarray  # (N, 3); for a stream, (0, 3) and controls arrive later
    seed: int | None  # None: derive from session_id
    sampler: SamplerSpec
    lookahead: int | None = None  # streams only: future controls awaited before a step (None: the server's)
    foot_lock: bool | None = None  # pin planted heels (None: the bundle's choice)
    model: str = ""  # the model it was validated against (ModelLimits.model), which runs it
    style: str | None = None  # a styled model's style at the first frame (None: the model's default)
    style_changes: tuple[tuple[int, str], ...] = ()  # (generated frame, style) changes that ramp from there
    max_frames_per_step: int | None = None  # streams only: the overload ladder's bound (None: the server's)


class GenerateRequest(RequestModel):
    """``POST /generate``: frames that follow ``history`` under ``controls`` (one per frame)."""

    model_config = ConfigDict(extra="forbid")
    session_id: str = Field(description="1-128 characters from [A-Za-z0-9._:-]", examples=["player-7"])
    history: HistoryIn
    controls: ControlsIn = Field(description="[dx, dz, dr] per frame to generate, or command segments "
                                 "{command, frames, speed?, turn_rate?} ramped from the last history control")
    seed: Optional[StrictInt] = Field(None, description="integer in [0, 2^53); absent: derived from session_id")
    sampler: Optional[SamplerIn] = Field(None, description="absent: the model's default sampler")
    format: str = Field("json", json_schema_extra={"enum": list(FORMATS)},
                        description="'json' (default) or 'bvh': the history and generated frames as a BVH file (text/plain)")
    foot_lock: Optional[StrictBool] = Field(None, description="pin planted heels (bending the knees to reach); "
                                            "absent: the model's choice (GET /model: foot_lock)")
    model: Optional[str] = Field(None, description="a name from GET /v1/models; absent: the default model")
    style: Optional[str] = Field(None, description="one of the model's styles (GET /v1/models); absent: its default")

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        check_model_name(self.model)
        check_seed(self.seed)
        check_sampler_name(self.sampler)
        check_format(self.format)

    def to_spec(self, limits: ModelLimits) -> GenerateSpec:
        """Checked against ``limits``, those of the model ``self.model`` names (the route looks it up)."""
        style = check_style(self.style, limits)
        poses, hist_controls = history_arrays(self.history, limits, named=self.model is not None)
        controls, changes = controls_to_array(self.controls, limits, "controls", start=hist_controls[-1],
                                              style=style or limits.default_style)
        return GenerateSpec(self.session_id, poses, hist_controls, controls, self.seed,
                            check_sampler(self.sampler, limits), foot_lock=self.foot_lock, model=limits.model,
                            style=style, style_changes=changes)


class GenerateResponse(BaseModel):
    """``POST /generate`` result: N frames and the root trajectory integrated from the controls."""

    session_id: str
    frames: list[list[float]] = Field(description="N poses of pose_dim numbers")
    trajectory: list[list[float]] = Field(description="N [x, z, heading]: root state at each frame")
    seed: int
    sampler: SamplerOut
    model: ModelRef
