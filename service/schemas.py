"""Request and response models of the public API, validated against the loaded model.

The request models check everything a client can get wrong, once, for both transports: JSON
types (pydantic; FastAPI runs it on the body), session ids, seeds and names (each model's
validator), then, in ``to_spec(limits)``, what depends on the loaded model: sampler steps,
finiteness as float32 (so ``1e308`` is rejected), pose and control lengths, history length,
frame limits, and that a reconstruction observes something. ``to_spec`` returns the numpy
``*Spec`` the engine takes; nothing downstream checks the same things again.

Every failure is an ``InvalidRequest`` whose messages read ``field.path[i]: expected ..., got ...``,
for example ``history.poses[3]: expected 63 numbers, got 60``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated, Any, Optional, Union

import numpy as np
from pydantic import (
    BaseModel, ConfigDict, Discriminator, Field, StrictBool, StrictFloat, StrictInt, Tag, ValidationError,
    model_validator,
)

from model.runtime.commands import COMMANDS, Command, check_commands, command_controls
from model.runtime.reconstruction import MODEL_METHODS as METHODS
from service.errors import InvalidRequest

SAMPLER_NAMES = ("ddpm", "ddim")
FORMATS = ("json", "bvh")  # response formats of POST /generate and /reconstruct (and gRPC `format`)
SESSION_ID_RE = re.compile(r"[A-Za-z0-9._:-]{1,128}")
SEED_LIMIT = 2**53
EXPORT_MAX_FRAMES = 12000  # frames of one POST /bvh take: 10 minutes at 20 fps
F32_MAX = float(np.finfo(np.float32).max)

# --------------------------------------------------------------------------- request models


class SamplerIn(BaseModel):
    """A sampler choice: ``ddpm`` (the paper's, with the model's diffusion steps) or ``ddim``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="sampler name", json_schema_extra={"enum": list(SAMPLER_NAMES)})
    steps: StrictInt = Field(description="network calls per autoregressive step, 1..diffusion_steps")


class HistoryIn(BaseModel):
    """Past frames; only the last ``history_frames`` are used."""

    model_config = ConfigDict(extra="forbid")
    poses: list[list[StrictFloat]] = Field(description="at least history_frames poses of pose_dim numbers")
    controls: list[list[StrictFloat]] = Field(description="one [dx, dz, dr] per history pose")


class CommandIn(BaseModel):
    """A command segment: ``command`` held for ``frames`` frames (``model.runtime.commands``)."""

    model_config = ConfigDict(extra="forbid")
    command: str = Field(description="command token", json_schema_extra={"enum": list(COMMANDS)})
    frames: StrictInt = Field(description="frames the command is held, >= 1")
    speed: Optional[StrictFloat] = Field(None, description="m/s (walk, run, turn-*, strafe-*, backward); "
                                         "absent: the command's calibrated default")
    turn_rate: Optional[StrictFloat] = Field(None, description="rad/s (turn-*, spin-*); absent: the calibrated default")


def _controls_kind(value: Any) -> str:
    """'commands' when the list holds objects (command segments), else 'rows' ([dx, dz, dr] per frame)."""
    if isinstance(value, list) and value and isinstance(value[0], dict):
        return "commands"
    return "rows"


# ``controls``: one [dx, dz, dr] per frame, or a list of command segments that ramp from the last
# history control (an addition to the contract, docs/API.md).
ControlsIn = Annotated[
    Union[Annotated[list[list[StrictFloat]], Tag("rows")], Annotated[list[CommandIn], Tag("commands")]],
    Discriminator(_controls_kind),
]
_UNION_TAGS = ("rows", "commands")


class _Request(BaseModel):
    """A request model: JSON types by pydantic, then the checks that need no model (session id,
    seed, names) in its validator; ``to_spec(limits)`` adds the checks against the loaded model
    and returns the engine's numpy spec. Each check runs once, here."""

    @model_validator(mode="after")
    def _checked(self):
        self._context_free_checks()
        return self

    def _context_free_checks(self) -> None:
        raise NotImplementedError

    def to_spec(self, limits: "ModelLimits"):
        """The engine's spec, or InvalidRequest naming the field (lengths, finiteness, limits)."""
        raise NotImplementedError


class GenerateRequest(_Request):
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

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        check_seed(self.seed)
        check_sampler_name(self.sampler)
        check_format(self.format)

    def to_spec(self, limits: "ModelLimits") -> "GenerateSpec":
        poses, hist_controls = _history(self.history, limits)
        controls = controls_to_array(self.controls, limits, "controls", start=hist_controls[-1])
        return GenerateSpec(self.session_id, poses, hist_controls, controls, self.seed,
                            check_sampler(self.sampler, limits), foot_lock=self.foot_lock)


class StreamStartIn(_Request):
    """The first message of a stream (gRPC ``StreamStart``); messages name fields ``start.*``."""

    model_config = ConfigDict(extra="forbid")
    session_id: str
    history: HistoryIn
    seed: Optional[StrictInt] = None
    sampler: Optional[SamplerIn] = None
    lookahead: Optional[StrictInt] = None
    foot_lock: Optional[StrictBool] = None

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id, "start.session_id")
        check_seed(self.seed, "start.seed")
        check_sampler_name(self.sampler, "start.sampler")

    def to_spec(self, limits: "ModelLimits") -> "GenerateSpec":
        poses, hist_controls = _history(self.history, limits, "start.history")
        return GenerateSpec(self.session_id, poses, hist_controls, np.zeros((0, limits.control_dim), np.float32),
                            self.seed, check_sampler(self.sampler, limits, "start.sampler"),
                            check_lookahead(self.lookahead, limits, "start.lookahead"), foot_lock=self.foot_lock)


class StreamControlsIn(_Request):
    """A control message of the ``/v1/stream`` WebSocket: rows or command segments."""

    model_config = ConfigDict(extra="forbid")
    controls: ControlsIn

    def _context_free_checks(self) -> None:
        if not self.controls:
            _fail("controls: expected at least one control, got 0")

    def to_spec(self, limits: "ModelLimits", start: np.ndarray | None = None) -> np.ndarray:
        """The controls (k, C); command segments ramp from ``start``, the stream's last control so far."""
        return controls_to_array(self.controls, limits, "controls", start=start, check_rows_count=False)


class ReconstructRequest(_Request):
    """``POST /reconstruct``: fill the missing joints (any ``null`` of its three values) and frames."""

    model_config = ConfigDict(extra="forbid")
    session_id: str = Field(description="1-128 characters from [A-Za-z0-9._:-]", examples=["clip-3"])
    poses: list[list[Optional[StrictFloat]]] = Field(description="F poses, null where missing")
    controls: list[list[StrictFloat]] = Field(description="one [dx, dz, dr] per pose")
    method: str = Field("paper", json_schema_extra={"enum": list(METHODS)},
                        description="'paper' (generate forward, reverse time, fill) or 'inpaint'")
    seed: Optional[StrictInt] = Field(None, description="integer in [0, 2^53); absent: derived from session_id")
    sampler: Optional[SamplerIn] = None
    format: str = Field("json", json_schema_extra={"enum": list(FORMATS)},
                        description="'json' (default) or 'bvh': the reconstructed clip as a BVH file (text/plain)")

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        check_seed(self.seed)
        check_sampler_name(self.sampler)
        check_format(self.format)
        if self.method not in METHODS:
            _fail(f"method: expected one of {list(METHODS)}, got {self.method[:40]!r}")

    def to_spec(self, limits: "ModelLimits") -> "ReconstructSpec":
        check_frame_count(len(self.poses), "poses", limits)
        poses = rows_to_array(self.poses, limits.pose_dim, "poses", allow_missing=True)
        if len(self.controls) != len(self.poses):
            _fail(f"controls: expected {len(self.poses)} controls (one per pose), got {len(self.controls)}")
        controls = rows_to_array(self.controls, limits.control_dim, "controls")
        F = len(poses)
        missing = np.isnan(poses).reshape(F, -1, 3).any(axis=2)  # (F, J)
        if missing.all():
            _fail("poses: expected at least one observed joint (three numbers), got none")
        poses = poses.reshape(F, -1, 3)
        poses[missing] = np.nan  # a joint with any missing value is missing as a whole
        return ReconstructSpec(self.session_id, poses.reshape(F, -1), controls, self.method, self.seed,
                               check_sampler(self.sampler, limits))


class BvhRequest(_Request):
    """``POST /bvh``: frames a client already holds (a stream's take, a generation's ``frames`` and
    ``trajectory``) as a BVH file of the loaded model's skeleton; no model call."""

    model_config = ConfigDict(extra="forbid")
    session_id: str = Field("take", description="names the file (Content-Disposition); 1-128 characters "
                            "from [A-Za-z0-9._:-]", examples=["demo-take"])
    frames: list[list[StrictFloat]] = Field(description=f"N poses of pose_dim numbers, 1 <= N <= {EXPORT_MAX_FRAMES}")
    trajectory: list[list[StrictFloat]] = Field(description="N [x, z, heading]: the root state at each frame")

    def _context_free_checks(self) -> None:
        check_session_id(self.session_id)
        if not 1 <= len(self.frames) <= EXPORT_MAX_FRAMES:
            _fail(f"frames: expected 1 to {EXPORT_MAX_FRAMES} frames, got {len(self.frames)}")
        if len(self.trajectory) != len(self.frames):
            _fail(f"trajectory: expected {len(self.frames)} rows (one per frame), got {len(self.trajectory)}")

    def to_spec(self, limits: "ModelLimits") -> "BvhSpec":
        return BvhSpec(self.session_id, rows_to_array(self.frames, limits.pose_dim, "frames"),
                       rows_to_array(self.trajectory, 3, "trajectory"))


# --------------------------------------------------------------------------- response models


class SamplerOut(BaseModel):
    name: str
    steps: int


class ModelRef(BaseModel):
    name: str
    version: str


class GenerateResponse(BaseModel):
    """``POST /generate`` result: N frames and the root trajectory integrated from the controls."""

    session_id: str
    frames: list[list[float]] = Field(description="N poses of pose_dim numbers")
    trajectory: list[list[float]] = Field(description="N [x, z, heading]: root state at each frame")
    seed: int
    sampler: SamplerOut
    model: ModelRef


class ReconstructResponse(BaseModel):
    """``POST /reconstruct`` result: complete poses (observed values unchanged) and what was filled."""

    session_id: str
    poses: list[list[float]]
    filled: list[list[bool]] = Field(description="per frame, per joint: true where the value was filled")
    seed: int
    sampler: SamplerOut
    model: ModelRef


class SkeletonOut(BaseModel):
    name: str
    joints: list[str]
    parents: list[int]
    heels: list[int]
    toes: list[int]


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
    limits: dict[str, float | int] = Field(description="the service's limits (settings)")


class HealthResponse(BaseModel):
    """``GET /healthz``: the process serves."""

    status: str = Field(description="always 'ok'")


class ReadyResponse(BaseModel):
    """``GET /readyz``: 'ready' with the model (200), or the engine's state (503)."""

    status: str = Field(description="ready, or created / loading / draining / stopped")
    model: Optional[ModelRef] = None


class ErrorBody(BaseModel):
    """Every error response: a stable ``code``, a human ``message`` and, for 422, all ``errors``."""

    code: str
    message: str
    errors: list[str] = []


# --------------------------------------------------------------------------- validated specs


@dataclass(frozen=True)
class ModelLimits:
    """What validation needs to know about the loaded model and the service's limits."""

    pose_dim: int
    control_dim: int
    history_frames: int
    diffusion_steps: int
    default_sampler: tuple[str, int]
    max_frames: int
    horizon_frames: int  # T_p: a stream's lookahead is at most T_p - 1
    fps: float  # command speeds (per second) become per-frame controls at this rate
    control_sign: str  # the manifest's: which sign of dr turns left


@dataclass(frozen=True)
class SamplerChoice:
    """A validated sampler: name in SAMPLER_NAMES, 1 <= steps <= diffusion steps."""

    name: str
    steps: int

    def to_dict(self) -> dict:
        return {"name": self.name, "steps": self.steps}


@dataclass(frozen=True)
class GenerateSpec:
    """A validated generation request in raw (not normalized) units, float32."""

    session_id: str
    history_poses: np.ndarray  # (T_h, P): the last history_frames poses
    history_controls: np.ndarray  # (T_h, 3)
    controls: np.ndarray  # (N, 3); for a stream, (0, 3) and controls arrive later
    seed: int | None  # None: derive from session_id
    sampler: SamplerChoice
    lookahead: int | None = None  # streams only: future controls awaited before a step (None: the server's)
    foot_lock: bool | None = None  # pin planted heels (None: the bundle's choice)


@dataclass(frozen=True)
class ReconstructSpec:
    """A validated reconstruction request: NaN marks a missing value in ``poses``."""

    session_id: str
    poses: np.ndarray  # (F, P), NaN where missing (a joint's three values all NaN)
    controls: np.ndarray  # (F, 3)
    method: str
    seed: int | None
    sampler: SamplerChoice


@dataclass(frozen=True)
class BvhSpec:
    """A validated ``POST /bvh`` take."""

    session_id: str
    frames: np.ndarray  # (N, P)
    trajectory: np.ndarray  # (N, 3) [x, z, heading]


# --------------------------------------------------------------------------- formatting


def format_loc(loc: tuple) -> str:
    """('history', 'poses', 3) -> 'history.poses[3]' (drops FastAPI's leading 'body')."""
    out = ""
    for i, part in enumerate(loc):
        if i == 0 and part == "body":
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("float", "int", "none", "str") + _UNION_TAGS:  # union branch tags
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def _type_name(v: Any) -> str:
    return {bool: "a boolean", str: "a string", dict: "an object", list: "a list", type(None): "null",
            int: "an integer", float: "a number"}.get(type(v), type(v).__name__)


_EXPECTED = {
    "float_type": "a number", "float_parsing": "a number", "int_type": "an integer",
    "int_parsing": "an integer", "int_from_float": "an integer", "string_type": "a string",
    "list_type": "a list", "model_type": "an object", "dict_type": "an object",
    "model_attributes_type": "an object", "bool_type": "a boolean",
}


def format_pydantic_errors(errors: list[dict]) -> list[str]:
    """Turn pydantic/FastAPI error dicts into ``field: expected X, got Y`` lines (deduplicated)."""
    lines: list[str] = []
    for e in errors:
        loc, kind = format_loc(tuple(e.get("loc", ()))), e.get("type", "")
        if kind == "missing" and loc == "body":  # FastAPI: an empty body
            msg = "body: expected a JSON object (the body is not valid JSON)"
        elif kind == "missing":
            msg = f"{loc}: required field missing"
        elif kind == "extra_forbidden":
            msg = f"{loc}: unknown field"
        elif kind in ("json_invalid", "json_type"):
            msg = "body: expected a JSON object (the body is not valid JSON)"
        elif kind in _EXPECTED:
            msg = f"{loc}: expected {_EXPECTED[kind]}, got {_type_name(e.get('input'))}"
        else:
            msg = f"{loc}: {e.get('msg', 'invalid value')}"
        if msg not in lines:
            lines.append(msg)
    return lines


def parse_request(model: type[_Request], data: Any, limits: "ModelLimits", prefix: str = ""):
    """``parse_model`` then ``to_spec``: the engine's numpy spec of a request dict."""
    return parse_model(model, data, prefix).to_spec(limits)


def parse_model(model: type[_Request], data: Any, prefix: str = "") -> _Request:
    """Validate a request dict (the gRPC servicer's, built from a protobuf message) into its spec.

    Args:
        model: GenerateRequest, ReconstructRequest or StreamStartIn.
        data: the request as a dict of JSON values.
        prefix: prepended to field paths of type errors (``start.`` for a stream's start).
    Returns:
        The validated request model (``to_spec(limits)`` gives the engine's numpy spec).
    Raises:
        InvalidRequest with messages formatted as the HTTP API's.
    """
    try:
        return model.model_validate(data)
    except ValidationError as e:
        lines = [prefix + line if not line.startswith("body") else line
                 for line in format_pydantic_errors(e.errors(include_url=False))]
        raise InvalidRequest(lines[0], lines) from None


# --------------------------------------------------------------------------- checks


def _fail(msg: str) -> None:
    raise InvalidRequest(msg)


def check_lookahead(lookahead: int | None, limits: "ModelLimits", field: str = "lookahead") -> int | None:
    """A stream's lookahead (absent: None, the server's choice), or InvalidRequest outside [0, T_p - 1]."""
    if lookahead is None:
        return None
    if not 0 <= lookahead < limits.horizon_frames:
        _fail(f"{field}: expected an integer in [0, {limits.horizon_frames - 1}] (future controls awaited "
              f"before each frame, below the model's horizon of {limits.horizon_frames} frames), got {lookahead}")
    return int(lookahead)


def check_session_id(session_id: str, field: str = "session_id") -> str:
    """The session id, or InvalidRequest when it is not 1-128 of [A-Za-z0-9._:-]."""
    if not SESSION_ID_RE.fullmatch(session_id):
        shown = repr(session_id[:40] + ("..." if len(session_id) > 40 else ""))
        _fail(f"{field}: expected 1-128 characters from [A-Za-z0-9._:-], got {shown} ({len(session_id)} characters)")
    return session_id


def check_seed(seed: int | None, field: str = "seed") -> int | None:
    """The seed, or InvalidRequest when outside [0, 2^53)."""
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        _fail(f"{field}: expected an integer in [0, 2^53), got {seed}")
    return seed


def check_format(fmt: str, field: str = "format") -> str:
    """The response format, or InvalidRequest for anything but FORMATS."""
    if fmt not in FORMATS:
        _fail(f"{field}: expected one of {list(FORMATS)}, got {fmt[:40]!r}")
    return fmt


def check_sampler_name(sampler: SamplerIn | None, field: str = "sampler") -> None:
    """InvalidRequest for a sampler name other than SAMPLER_NAMES."""
    if sampler is not None and sampler.name not in SAMPLER_NAMES:
        _fail(f"{field}.name: expected one of {list(SAMPLER_NAMES)}, got {sampler.name[:40]!r}")


def check_sampler(sampler: SamplerIn | None, limits: ModelLimits, field: str = "sampler") -> SamplerChoice:
    """The sampler choice (the model's default when absent), range-checked against the model."""
    if sampler is None:
        name, steps = limits.default_sampler
        return SamplerChoice(name, int(steps))
    check_sampler_name(sampler, field)
    if not 1 <= sampler.steps <= limits.diffusion_steps:
        _fail(f"{field}.steps: expected an integer in [1, {limits.diffusion_steps}], got {sampler.steps}")
    return SamplerChoice(sampler.name, int(sampler.steps))


def rows_to_array(rows: list, width: int, field: str, allow_missing: bool = False) -> np.ndarray:
    """A list of rows of ``width`` numbers -> float32 (len, width) array, every value finite as float32.

    With ``allow_missing``, ``None`` becomes NaN (missing); a NaN, an infinity or a value beyond
    float32 given as a number is still rejected (JSON marks a missing value with ``null``; the gRPC
    servicer turns its NaNs into ``None`` first). Raises InvalidRequest naming the first bad row or value.
    """
    for i, row in enumerate(rows):
        if len(row) != width:
            _fail(f"{field}[{i}]: expected {width} numbers, got {len(row)}")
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
        _fail(f"{field}[{i}][{j}]: expected a finite float32 number, got {float(a[i, j])!r}")
    return a.astype(np.float32)


def controls_to_array(controls: list, limits: ModelLimits, field: str, start: np.ndarray | None = None,
                      check_rows_count: bool = True) -> np.ndarray:
    """Validated ``controls`` (rows, or ``CommandIn`` segments) -> float32 (N, control_dim).

    Segments become controls through ``model.runtime.commands.command_controls`` at the model's fps
    and sign, ramped from ``start``; their frames add up to at most ``max_frames``. Rows are
    counted against ``max_frames`` too unless ``check_rows_count`` is False (a stream's rows are
    bounded by ``max_stream_pending`` instead).
    """
    if controls and isinstance(controls[0], CommandIn):
        commands = [Command(c.command, c.frames, c.speed, c.turn_rate) for c in controls]
        try:
            check_commands(commands, field)
        except ValueError as e:
            _fail(str(e))
        check_frame_count(sum(c.frames for c in commands), f"{field} (frames of all segments)", limits)
        return command_controls(commands, limits.fps, limits.control_sign, start=start, field=field)
    if check_rows_count:
        check_frame_count(len(controls), field, limits)
    return rows_to_array(controls, limits.control_dim, field)


def check_frame_count(n: int, field: str, limits: ModelLimits, minimum: int = 1) -> None:
    """InvalidRequest unless minimum <= n <= limits.max_frames."""
    if not minimum <= n <= limits.max_frames:
        _fail(f"{field}: expected {minimum} to {limits.max_frames} frames, got {n}")


def _history(history: HistoryIn, limits: ModelLimits, field: str = "history") -> tuple[np.ndarray, np.ndarray]:
    T_h, P, C = limits.history_frames, limits.pose_dim, limits.control_dim
    poses = rows_to_array(history.poses, P, f"{field}.poses")
    if len(history.poses) < T_h:
        _fail(f"{field}.poses: expected at least {T_h} frames (history_frames), got {len(history.poses)}")
    controls = rows_to_array(history.controls, C, f"{field}.controls")
    if len(history.controls) != len(history.poses):
        _fail(f"{field}.controls: expected {len(history.poses)} controls (one per history pose), got {len(history.controls)}")
    return poses[-T_h:], controls[-T_h:]
