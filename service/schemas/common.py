"""What every request and response shares: field types, the model's limits, the checks that
need no resource of their own, and the response parts (sampler, model, error body)."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

from service.errors import InvalidRequest
from service.runtime_api import SAMPLER_NAMES, SamplerSpec

FORMATS = ("json", "bvh")  # response formats of POST /generate and /reconstruct (and gRPC `format`)
SESSION_ID_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")
SEED_LIMIT = 2**53
F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class ModelLimits:
    """What validation needs to know about the loaded model and the service's limits."""

    pose_dim: int
    control_dim: int
    history_frames: int
    diffusion_steps: int
    default_sampler: SamplerSpec
    max_frames: int
    horizon_frames: int  # T_p: a stream's lookahead is at most T_p - 1
    fps: float  # command speeds (per second) become per-frame controls at this rate
    dr_positive: str  # the manifest's: which way dr > 0 turns ("left" or "right")
    model: str = ""  # the model's name: a spec validated against these limits runs on it
    skeleton: str = ""  # its skeleton's name (named when a pose has the wrong width)
    styles: tuple[str, ...] = ()  # its styles (empty: a model without styles)
    default_style: str | None = None  # the style of a request that names none
    speeds: object = None  # its command speeds (the runtime's SpeedTable; None: the calibrated defaults)

    def pose_hint(self, named: bool) -> str:
        """What a pose of this model is, for a width error of a request that named the model (one
        that names none keeps the message it always had): model, skeleton and joints."""
        return f" (a pose of model {self.model!r}: skeleton {self.skeleton}, {self.pose_dim // 3} joints)" if named else ""


# --------------------------------------------------------------------------- request parts


class SamplerIn(BaseModel):
    """A sampler choice as JSON: ``ddpm`` (the paper's, with the model's diffusion steps) or
    ``ddim``; ``check_sampler`` turns it into the runtime's ``SamplerSpec``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="sampler name", json_schema_extra={"enum": list(SAMPLER_NAMES)})
    steps: StrictInt = Field(description="network calls per autoregressive step, 1..diffusion_steps")


class HistoryIn(BaseModel):
    """Past frames; only the last ``history_frames`` are used."""

    model_config = ConfigDict(extra="forbid")
    poses: list[list[StrictFloat]] = Field(description="at least history_frames poses of pose_dim numbers")
    controls: list[list[StrictFloat]] = Field(description="one [dx, dz, dr] per history pose")


class RequestModel(BaseModel):
    """A request model: JSON types by pydantic, then the checks that need no model (session id,
    seed, names) in its validator; ``to_spec(limits)`` adds the checks against the loaded model
    and returns the engine's numpy spec. Each check runs once, here."""

    @model_validator(mode="after")
    def _checked(self):
        self._context_free_checks()
        return self

    def _context_free_checks(self) -> None:
        raise NotImplementedError

    def to_spec(self, limits: ModelLimits):
        """The engine's spec, or InvalidRequest naming the field (lengths, finiteness, limits)."""
        raise NotImplementedError


# --------------------------------------------------------------------------- response parts


class SamplerOut(BaseModel):
    """A ``SamplerSpec`` as JSON (its ``to_dict``)."""

    name: str
    steps: int


class ModelRef(BaseModel):
    name: str
    version: str


class ErrorBody(BaseModel):
    """Every error response: a stable ``code``, a human ``message`` and, for 422, all ``errors``."""

    code: str
    message: str
    errors: list[str] = []


# --------------------------------------------------------------------------- checks


def fail(msg: str) -> None:
    """Raise InvalidRequest with ``msg`` (``field: expected ..., got ...``)."""
    raise InvalidRequest(msg)


def check_session_id(session_id: str, field: str = "session_id") -> str:
    """The session id, or InvalidRequest when it is not 1-128 of [A-Za-z0-9._:-]."""
    if not SESSION_ID_RE.fullmatch(session_id):
        shown = repr(session_id[:40] + ("..." if len(session_id) > 40 else ""))
        fail(f"{field}: expected 1-128 characters from [A-Za-z0-9._:-], got {shown} ({len(session_id)} characters)")
    return session_id


def check_seed(seed: int | None, field: str = "seed") -> int | None:
    """The seed, or InvalidRequest when outside [0, 2^53)."""
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        fail(f"{field}: expected an integer in [0, 2^53), got {seed}")
    return seed


def check_format(fmt: str, field: str = "format") -> str:
    """The response format, or InvalidRequest for anything but FORMATS."""
    if fmt not in FORMATS:
        fail(f"{field}: expected one of {list(FORMATS)}, got {fmt[:40]!r}")
    return fmt


def check_sampler_name(sampler: SamplerIn | None, field: str = "sampler") -> None:
    """InvalidRequest for a sampler name other than SAMPLER_NAMES (``SamplerSpec.check_name``)."""
    if sampler is not None:
        try:
            SamplerSpec.check_name(sampler.name, field)
        except ValueError as e:
            fail(str(e))


def check_sampler(sampler: SamplerIn | None, limits: ModelLimits, field: str = "sampler") -> SamplerSpec:
    """The runtime's ``SamplerSpec`` of a request (the model's default when absent), its name and
    steps checked against the model (``SamplerSpec.checked``)."""
    if sampler is None:
        return limits.default_sampler
    try:
        return SamplerSpec.from_dict(sampler.model_dump(), field).checked(limits.diffusion_steps, field)
    except ValueError as e:
        fail(str(e))


def check_model_name(model: str | None, field: str = "model") -> None:
    """InvalidRequest for a model name that cannot be one (which names exist is the engine's to say)."""
    if model is not None and not SESSION_ID_RE.fullmatch(model):
        fail(f"{field}: expected a model name from GET /v1/models (1-128 characters from [A-Za-z0-9._:-]), "
             f"got {model[:40]!r}")


def check_style(style: str | None, limits: ModelLimits, field: str = "style") -> str | None:
    """The request's style (None: the model's default), or InvalidRequest naming the allowed ones."""
    if style is None:
        return None
    if not limits.styles:
        fail(f"{field}: model {limits.model!r} has no styles, got {style[:40]!r} (leave {field} out)")
    if style not in limits.styles:
        fail(f"{field}: expected one of {list(limits.styles)} (the styles of model {limits.model!r}), got {style[:40]!r}")
    return style


def check_frame_count(n: int, field: str, limits: ModelLimits, minimum: int = 1) -> None:
    """InvalidRequest unless minimum <= n <= limits.max_frames."""
    if not minimum <= n <= limits.max_frames:
        fail(f"{field}: expected {minimum} to {limits.max_frames} frames, got {n}")


def rows_to_array(rows: list, width: int, field: str, allow_missing: bool = False, hint: str = "") -> np.ndarray:
    """A list of rows of ``width`` numbers -> float32 (len, width) array, every value finite as float32.

    With ``allow_missing``, ``None`` becomes NaN (missing); a NaN, an infinity or a value beyond
    float32 given as a number is still rejected (JSON marks a missing value with ``null``; the gRPC
    servicer turns its NaNs into ``None`` first). Raises InvalidRequest naming the first bad row or
    value; ``hint`` follows a width error (what a row of this width is).
    """
    for i, row in enumerate(rows):
        if len(row) != width:
            fail(f"{field}[{i}]: expected {width} numbers, got {len(row)}{hint}")
    if not rows:
        return np.zeros((0, width), np.float32)
    if allow_missing:
        a = np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=np.float64)
        missing = np.array([[v is None for v in row] for row in rows], dtype=bool)
        bad = ~missing & ~(np.abs(a) <= F32_MAX)
    else:
        a = np.asarray(rows, dtype=np.float64)
        bad = ~(np.abs(a) <= F32_MAX)  # NaN compares False: caught too
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        fail(f"{field}[{i}][{j}]: expected a finite float32 number, got {float(a[i, j])!r}")
    return a.astype(np.float32)


def history_arrays(history: HistoryIn, limits: ModelLimits, field: str = "history",
                   named: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The last history_frames poses (T_h, P) and controls (T_h, C) of a history, checked."""
    T_h, P, C = limits.history_frames, limits.pose_dim, limits.control_dim
    poses = rows_to_array(history.poses, P, f"{field}.poses", hint=limits.pose_hint(named))
    if len(history.poses) < T_h:
        fail(f"{field}.poses: expected at least {T_h} frames (history_frames), got {len(history.poses)}")
    controls = rows_to_array(history.controls, C, f"{field}.controls")
    if len(history.controls) != len(history.poses):
        fail(f"{field}.controls: expected {len(history.poses)} controls (one per history pose), got {len(history.controls)}")
    return poses[-T_h:], controls[-T_h:]
