"""The operations endpoints' answers: ``/healthz`` and ``/readyz``."""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, Field

from service.schemas.common import ModelRef


class StreamHealth(BaseModel):
    """One model's live stream limit (``service.admission``)."""

    model: str
    open: int = Field(description="streams of this model open now")
    limit: int = Field(description="streams of this model alone admitted at once now (the models share the machine)")
    source: str = Field(description="where the first limit came from: self-benchmark or settings")
    adaptive: bool = Field(description="whether the limit follows measurements (false: stream_capacity fixes it)")
    reason: str = Field(description="why the limit last moved, with what was measured")
    changed_s_ago: float = Field(description="seconds since it moved")
    level: str = Field(description="the overload ladder: normal, not_admitting, frames_per_step_raised, ending_streams")
    busy: float = Field(description="share of the last window the model's worker spent working")
    late: float = Field(description="share of the last window's stream frames given out late")
    frames_per_step: int = Field(description="frames a stream's step commits now")
    base_frames_per_step: int = Field(description="... when not raised by the ladder")


class HealthResponse(BaseModel):
    """``GET /healthz``: the process serves; addition to API.md: each model's live stream limit."""

    status: str = Field(description="always 'ok'")
    streams: list[StreamHealth] = Field(default_factory=list, description="addition to API.md: each served model's "
                                        "live stream limit and why it moved (empty while loading)")


class ReadyResponse(BaseModel):
    """``GET /readyz``: 'ready' with the model (200), or the engine's state (503)."""

    status: str = Field(description="ready, or created / loading / draining / stopped")
    model: Optional[ModelRef] = None
