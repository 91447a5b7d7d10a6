"""``POST /reconstruct``: the request, the engine's spec of it, the response."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt

from service.runtime_api import MODEL_METHODS, SamplerSpec
from service.schemas.common import (
    FORMATS, ModelLimits, ModelRef, RequestModel, SamplerIn, SamplerOut, check_format,
    check_frame_count, check_model_name, check_sampler, check_sampler_name, check_seed, check_session_id, fail,
    rows_to_array,
)


@dataclass(frozen=True)
class ReconstructSpec:
    """A validated reconstruction request: NaN marks a missing value in ``poses``."""

    session_id: str
    poses: np.ndarray  # (F, P), NaN where missing (a joint's three values all NaN)
    controls: np.ndarray  # (F, 3)
    method: str
    seed: int | None
    sampler: SamplerSpec
    model: str = ""  # the model it was validated against (ModelLimits.model), which runs it


class ReconstructRequest(RequestModel):
    """``POST /reconstruct``: fill the missing joints (any ``null`` of its three values) and frames."""

    model_config = ConfigDict(extra="forbid")
    session_id: str = Field(description="1-128 characters from [A-Za-z0-9._:-]", examples=["clip-3"])
    poses: list[list[Optional[StrictFloat]]] = Field(description="F poses, null where missing")
    controls: list[list[StrictFloat]] = Field(description="one [dx, dz, dr] per pose")
    method: str = Field("paper", json_schema_extra={"enum": list(MODEL_METHODS)},
                        description="'paper' (generate forward, reverse time, fill) or 'inpaint'")
    seed: Optional[StrictInt] = Field(None, description="integer in [0, 2^53); absent: derived from session_id")
    sampler: Optional[SamplerIn] = None
    format: str = Field("json", json_schema_extra={"enum": list(FORMATS)},
                        description="'json' (default) or 'bvh': the reconstructed clip as a BVH file (text/plain)")
    model: Optional[str] = Field(None, description="a name from GET /v1/models; absent: the default model")

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        check_model_name(self.model)
        check_seed(self.seed)
        check_sampler_name(self.sampler)
        check_format(self.format)
        if self.method not in MODEL_METHODS:
            fail(f"method: expected one of {list(MODEL_METHODS)}, got {self.method[:40]!r}")

    def to_spec(self, limits: ModelLimits) -> ReconstructSpec:
        check_frame_count(len(self.poses), "poses", limits)
        poses = rows_to_array(self.poses, limits.pose_dim, "poses", allow_missing=True, hint=limits.pose_hint(self.model is not None))
        if len(self.controls) != len(self.poses):
            fail(f"controls: expected {len(self.poses)} controls (one per pose), got {len(self.controls)}")
        controls = rows_to_array(self.controls, limits.control_dim, "controls")
        F = len(poses)
        missing = np.isnan(poses).reshape(F, -1, 3).any(axis=2)  # (F, J)
        if missing.all():
            fail("poses: expected at least one observed joint (three numbers), got none")
        poses = poses.reshape(F, -1, 3)
        poses[missing] = np.nan  # a joint with any missing value is missing as a whole
        return ReconstructSpec(self.session_id, poses.reshape(F, -1), controls, self.method, self.seed,
                               check_sampler(self.sampler, limits), model=limits.model)


class ReconstructResponse(BaseModel):
    """``POST /reconstruct`` result: complete poses (observed values unchanged) and what was filled."""

    session_id: str
    poses: list[list[float]]
    filled: list[list[bool]] = Field(description="per frame, per joint: true where the value was filled")
    seed: int
    sampler: SamplerOut
    model: ModelRef
