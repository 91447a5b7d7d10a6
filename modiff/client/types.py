"""What the client takes and returns: plain frozen dataclasses and numpy arrays, the same for
both transports (``RestClient``, ``GrpcClient``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple

import numpy as np

from modiff.client.errors import NotFound


@dataclass(frozen=True)
class Sampler:
    """A sampler choice: ``ddpm`` (the paper's, ``steps`` = the model's diffusion steps) or ``ddim``."""

    name: str
    steps: int

    @classmethod
    def of(cls, value) -> "Sampler | None":
        """A Sampler from ``"ddim:4"``, ``{"name", "steps"}``, ``("ddim", 4)`` or a Sampler; None stays None."""
        if value is None or isinstance(value, Sampler):
            return value
        if isinstance(value, str):
            name, sep, steps = value.partition(":")
            if not sep or not steps.strip().isdigit():
                raise ValueError(f"sampler: expected 'NAME:STEPS' such as 'ddim:10', got {value!r}")
            return cls(name.strip(), int(steps))
        if isinstance(value, Mapping):
            return cls(str(value["name"]), int(value["steps"]))
        name, steps = value
        return cls(str(name), int(steps))

    def to_dict(self) -> dict:
        return {"name": self.name, "steps": int(self.steps)}

    def __str__(self) -> str:
        return f"{self.name}:{self.steps}"


@dataclass(frozen=True)
class ModelRef:
    """The model that answered: its name and version."""

    name: str
    version: str


@dataclass(frozen=True)
class Skeleton:
    """Joint names and parents (-1: the root), and the heel and toe joints' indices."""

    joints: tuple[str, ...]
    parents: tuple[int, ...]
    heels: tuple[int, ...] = ()
    toes: tuple[int, ...] = ()
    name: str | None = None  # GET /model's skeleton name; gRPC's ModelInfo has none


@dataclass(frozen=True)
class ModelInfo:
    """One served model, as ``GET /v1/models`` / ``ListModels`` describe it.

    ``license`` is None and ``styles`` empty where the server does not say (a server from before
    several models); ``raw`` is the server's whole description (over HTTP with ``limits``,
    ``control_sign``, ``precision``, the foot lock's thresholds).
    """

    name: str
    version: str
    default: bool  # the model a request that names none goes to
    license: str | None  # an SPDX id (MIT, CC-BY-NC-4.0)
    styles: tuple[str, ...]
    skeleton: Skeleton
    fps: float
    history_frames: int  # T_h: a history needs at least this many frames
    horizon_frames: int  # T_p
    pose_dim: int  # 3 * joints
    control_dim: int
    diffusion_steps: int
    default_sampler: Sampler
    foot_lock: bool  # whether a request gets the planted-foot lock unless it says otherwise
    raw: dict = field(default_factory=dict, compare=False, repr=False)


@dataclass(frozen=True)
class Command:
    """A command segment: ``command`` held for ``frames`` frames (docs/API.md, "Command segments").

    ``speed`` (m/s) and ``turn_rate`` (rad/s) override the command's default; ``style`` changes
    the style from this segment's first frame on (a server with styled models)."""

    command: str
    frames: int
    speed: float | None = None
    turn_rate: float | None = None
    style: str | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"command": self.command, "frames": self.frames}
        out.update({k: v for k, v in (("speed", self.speed), ("turn_rate", self.turn_rate), ("style", self.style))
                    if v is not None})
        return out


@dataclass(frozen=True)
class History:
    """Past frames a generation follows: ``poses`` (T, P) and one control ``[dx, dz, dr]`` per pose
    (T, 3); the server uses the last ``history_frames``."""

    poses: Any
    controls: Any

    @classmethod
    def of(cls, value) -> "History | None":
        """A History from a History, ``{"poses", "controls"}`` (a request body's ``history``, or a
        whole ``/generate`` body) or ``(poses, controls)``; None stays None."""
        if value is None or isinstance(value, History):
            return value
        if isinstance(value, Mapping):
            value = value.get("history", value)
            return cls(value["poses"], value["controls"])
        poses, controls = value
        return cls(poses, controls)


@dataclass(frozen=True)
class Generation:
    """A ``generate`` answer: ``frames`` (N, P) float32, ``trajectory`` (N, 3) float32 rows
    ``[x, z, heading]`` (the root, from the origin facing +z at the last history frame)."""

    frames: np.ndarray
    trajectory: np.ndarray
    seed: int
    sampler: Sampler
    model: ModelRef
    session_id: str


@dataclass(frozen=True)
class Reconstruction:
    """A ``reconstruct`` answer: ``poses`` (F, P) float32 with the missing values filled (observed
    ones unchanged) and ``filled`` (F, J) bool, true where a joint was filled."""

    poses: np.ndarray
    filled: np.ndarray
    seed: int
    sampler: Sampler
    model: ModelRef
    session_id: str


class Root(NamedTuple):
    """The root's ground position and heading (radians) at a frame."""

    x: float
    z: float
    heading: float


@dataclass(frozen=True)
class Frame:
    """One streamed frame: ``index`` from 0 (one per control sent), ``pose`` (P,) float32, ``root``."""

    index: int
    pose: np.ndarray
    root: Root


def served(models: list[ModelInfo], name: str, status: int | None = 404) -> ModelInfo:
    """The model called ``name`` among ``models``; ``NotFound`` naming the served ones (a server from
    before several models, which cannot say so itself)."""
    for m in models:
        if m.name == name:
            return m
    raise NotFound(f"model: expected one of {[m.name for m in models]}, got {name!r}", status=status)
