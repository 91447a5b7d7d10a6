"""The operations endpoints' answers: ``/healthz`` and ``/readyz``."""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, Field

from service.schemas.common import ModelRef


class HealthResponse(BaseModel):
    """``GET /healthz``: the process serves."""

    status: str = Field(description="always 'ok'")


class ReadyResponse(BaseModel):
    """``GET /readyz``: 'ready' with the model (200), or the engine's state (503)."""

    status: str = Field(description="ready, or created / loading / draining / stopped")
    model: Optional[ModelRef] = None
