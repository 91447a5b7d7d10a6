"""``POST /bvh``: a take the client holds, and the engine's spec of it (the answer is BVH text)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from typing import Optional

from pydantic import ConfigDict, Field, StrictFloat

from service.schemas.common import ModelLimits, RequestModel, check_model_name, check_session_id, fail, rows_to_array

EXPORT_MAX_FRAMES = 12000  # frames of one POST /bvh take: 10 minutes at 20 fps


@dataclass(frozen=True)
class BvhSpec:
    """A validated ``POST /bvh`` take."""

    session_id: str
    frames: np.ndarray  # (N, P)
    trajectory: np.ndarray  # (N, 3) [x, z, heading]


class BvhRequest(RequestModel):
    """``POST /bvh``: frames a client already holds (a stream's take, a generation's ``frames`` and
    ``trajectory``) as a BVH file of the loaded model's skeleton; no model call."""

    model_config = ConfigDict(extra="forbid")
    session_id: str = Field("take", description="names the file (Content-Disposition); 1-128 characters "
                            "from [A-Za-z0-9._:-]", examples=["demo-take"])
    frames: list[list[StrictFloat]] = Field(description=f"N poses of pose_dim numbers, 1 <= N <= {EXPORT_MAX_FRAMES}")
    trajectory: list[list[StrictFloat]] = Field(description="N [x, z, heading]: the root state at each frame")
    model: Optional[str] = Field(None, description="the model whose skeleton the frames are (a name from "
                                 "GET /v1/models); absent: the default model")

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        check_model_name(self.model)
        if not 1 <= len(self.frames) <= EXPORT_MAX_FRAMES:
            fail(f"frames: expected 1 to {EXPORT_MAX_FRAMES} frames, got {len(self.frames)}")
        if len(self.trajectory) != len(self.frames):
            fail(f"trajectory: expected {len(self.frames)} rows (one per frame), got {len(self.trajectory)}")

    def to_spec(self, limits: ModelLimits) -> BvhSpec:
        return BvhSpec(self.session_id, rows_to_array(self.frames, limits.pose_dim, "frames", hint=limits.pose_hint(self.model is not None)),
                       rows_to_array(self.trajectory, 3, "trajectory"))
