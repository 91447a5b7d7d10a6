"""``GET /model`` (and gRPC ``GetModelInfo``): the loaded model as a client sees it."""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, Field

from service.schemas.common import SamplerOut


class SkeletonOut(BaseModel):
    name: str
    joints: list[str]
    parents: list[int]
    heels: list[int]
    toes: list[int]


class PrecisionCheckOut(BaseModel):
    passed: bool
    tolerance: float = Field(description="relative error of any reference output beyond which the bundle fails")
    cpu: str = Field(description="the machine and its int8-relevant CPU flags")
    errors: dict[str, float] = Field(description="relative L2 error of each reference output against fp32")
    fallback_from: Optional[str] = Field(None, description="the int8 bundle that failed, when its fp32 source serves")


class PrecisionOut(BaseModel):
    serving: str = Field(description="the precision of the graphs serving: fp32 or int8")
    check: Optional[PrecisionCheckOut] = Field(None, description="a reduced-precision bundle's check on this CPU "
                                               "at start-up; null for an fp32 bundle")


class StyleOut(BaseModel):
    names: list[str]
    default: str = Field(description="the style of a request that names none")
    ramp_frames: int = Field(description="frames over which a change of style ramps (0: at once)")


class ModelInfoResponse(BaseModel):
    """``GET /model``: what a client needs to build requests for the loaded model."""

    name: str
    version: str
    skeleton: SkeletonOut
    fps: float
    history_frames: int
    horizon_frames: int
    pose_dim: int
    control_dim: int
    diffusion_steps: int
    default_sampler: SamplerOut
    frames_per_step: int = Field(description="frames committed per autoregressive step by default")
    control_sign: str = Field(description="the sign convention of dr, from the model card")
    foot_lock: Optional[dict[str, float | int | bool]] = Field(
        None, description="the planted-foot lock a request gets unless its foot_lock says otherwise (its thresholds); "
                          "null: off by default")
    precision: PrecisionOut
    limits: dict[str, float | int] = Field(description="the service's limits (settings)")
    license: str = Field(description="SPDX id of the model's licence (e.g. MIT, CC-BY-NC-4.0: non-commercial use "
                         "only); NOASSERTION when its bundle states none")
    styles: list[str] = Field(description="the model's styles, for a request's style (empty: a model without styles)")
    style: Optional[StyleOut] = Field(None, description="a styled model's default style and the frames over "
                                      "which a change of style ramps; null without styles")
    default: bool = Field(description="true for the model that requests naming none go to")
    bundle: str = Field(description="the name of the bundle's directory (a shipped bundle's name, e.g. default, "
                        "styles); requests may name the model by it too")


class ModelListResponse(BaseModel):
    """``GET /v1/models``: every model this server serves."""

    models: list[ModelInfoResponse]
