from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Pose(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("dx", "dz", "dr")
    DX_FIELD_NUMBER: _ClassVar[int]
    DZ_FIELD_NUMBER: _ClassVar[int]
    DR_FIELD_NUMBER: _ClassVar[int]
    dx: float
    dz: float
    dr: float
    def __init__(self, dx: _Optional[float] = ..., dz: _Optional[float] = ..., dr: _Optional[float] = ...) -> None: ...

class RootState(_message.Message):
    __slots__ = ("x", "z", "heading")
    X_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    x: float
    z: float
    heading: float
    def __init__(self, x: _Optional[float] = ..., z: _Optional[float] = ..., heading: _Optional[float] = ...) -> None: ...

class History(_message.Message):
    __slots__ = ("poses", "controls")
    POSES_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    poses: _containers.RepeatedCompositeFieldContainer[Pose]
    controls: _containers.RepeatedCompositeFieldContainer[Control]
    def __init__(self, poses: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., controls: _Optional[_Iterable[_Union[Control, _Mapping]]] = ...) -> None: ...

class Sampler(_message.Message):
    __slots__ = ("name", "steps")
    NAME_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    name: str
    steps: int
    def __init__(self, name: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("name", "version")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class GenerateRequest(_message.Message):
    __slots__ = ("session_id", "history", "controls", "seed", "sampler", "format", "foot_lock", "model", "style")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    FOOT_LOCK_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    history: History
    controls: _containers.RepeatedCompositeFieldContainer[Control]
    seed: int
    sampler: Sampler
    format: str
    foot_lock: bool
    model: str
    style: str
    def __init__(self, session_id: _Optional[str] = ..., history: _Optional[_Union[History, _Mapping]] = ..., controls: _Optional[_Iterable[_Union[Control, _Mapping]]] = ..., seed: _Optional[int] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., format: _Optional[str] = ..., foot_lock: _Optional[bool] = ..., model: _Optional[str] = ..., style: _Optional[str] = ...) -> None: ...

class GenerateResponse(_message.Message):
    __slots__ = ("session_id", "frames", "trajectory", "seed", "sampler", "model", "bvh")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    BVH_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frames: _containers.RepeatedCompositeFieldContainer[Pose]
    trajectory: _containers.RepeatedCompositeFieldContainer[RootState]
    seed: int
    sampler: Sampler
    model: ModelRef
    bvh: str
    def __init__(self, session_id: _Optional[str] = ..., frames: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., trajectory: _Optional[_Iterable[_Union[RootState, _Mapping]]] = ..., seed: _Optional[int] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., model: _Optional[_Union[ModelRef, _Mapping]] = ..., bvh: _Optional[str] = ...) -> None: ...

class ReconstructRequest(_message.Message):
    __slots__ = ("session_id", "poses", "controls", "method", "seed", "sampler", "format", "model")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    poses: _containers.RepeatedCompositeFieldContainer[Pose]
    controls: _containers.RepeatedCompositeFieldContainer[Control]
    method: str
    seed: int
    sampler: Sampler
    format: str
    model: str
    def __init__(self, session_id: _Optional[str] = ..., poses: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., controls: _Optional[_Iterable[_Union[Control, _Mapping]]] = ..., method: _Optional[str] = ..., seed: _Optional[int] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., format: _Optional[str] = ..., model: _Optional[str] = ...) -> None: ...

class JointMask(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, joints: _Optional[_Iterable[bool]] = ...) -> None: ...

class ReconstructResponse(_message.Message):
    __slots__ = ("session_id", "poses", "filled", "seed", "model", "sampler", "bvh")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    FILLED_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    BVH_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    poses: _containers.RepeatedCompositeFieldContainer[Pose]
    filled: _containers.RepeatedCompositeFieldContainer[JointMask]
    seed: int
    model: ModelRef
    sampler: Sampler
    bvh: str
    def __init__(self, session_id: _Optional[str] = ..., poses: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., filled: _Optional[_Iterable[_Union[JointMask, _Mapping]]] = ..., seed: _Optional[int] = ..., model: _Optional[_Union[ModelRef, _Mapping]] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., bvh: _Optional[str] = ...) -> None: ...

class StreamStart(_message.Message):
    __slots__ = ("session_id", "history", "seed", "sampler", "lookahead", "foot_lock", "model", "style", "max_frames_per_step")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    LOOKAHEAD_FIELD_NUMBER: _ClassVar[int]
    FOOT_LOCK_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_PER_STEP_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    history: History
    seed: int
    sampler: Sampler
    lookahead: int
    foot_lock: bool
    model: str
    style: str
    max_frames_per_step: int
    def __init__(self, session_id: _Optional[str] = ..., history: _Optional[_Union[History, _Mapping]] = ..., seed: _Optional[int] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., lookahead: _Optional[int] = ..., foot_lock: _Optional[bool] = ..., model: _Optional[str] = ..., style: _Optional[str] = ..., max_frames_per_step: _Optional[int] = ...) -> None: ...

class ControlChunk(_message.Message):
    __slots__ = ("controls", "style")
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    controls: _containers.RepeatedCompositeFieldContainer[Control]
    style: str
    def __init__(self, controls: _Optional[_Iterable[_Union[Control, _Mapping]]] = ..., style: _Optional[str] = ...) -> None: ...

class StreamRequest(_message.Message):
    __slots__ = ("start", "controls")
    START_FIELD_NUMBER: _ClassVar[int]
    CONTROLS_FIELD_NUMBER: _ClassVar[int]
    start: StreamStart
    controls: ControlChunk
    def __init__(self, start: _Optional[_Union[StreamStart, _Mapping]] = ..., controls: _Optional[_Union[ControlChunk, _Mapping]] = ...) -> None: ...

class StreamResponse(_message.Message):
    __slots__ = ("index", "pose", "root")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    ROOT_FIELD_NUMBER: _ClassVar[int]
    index: int
    pose: Pose
    root: RootState
    def __init__(self, index: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., root: _Optional[_Union[RootState, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: str
    def __init__(self, model: _Optional[str] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "joints", "parents", "heels", "toes", "fps", "history_frames", "horizon_frames", "pose_dim", "control_dim", "diffusion_steps", "default_sampler", "foot_lock", "precision", "license", "styles", "default")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    PARENTS_FIELD_NUMBER: _ClassVar[int]
    HEELS_FIELD_NUMBER: _ClassVar[int]
    TOES_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FRAMES_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FRAMES_FIELD_NUMBER: _ClassVar[int]
    POSE_DIM_FIELD_NUMBER: _ClassVar[int]
    CONTROL_DIM_FIELD_NUMBER: _ClassVar[int]
    DIFFUSION_STEPS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_SAMPLER_FIELD_NUMBER: _ClassVar[int]
    FOOT_LOCK_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    LICENSE_FIELD_NUMBER: _ClassVar[int]
    STYLES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    joints: _containers.RepeatedScalarFieldContainer[str]
    parents: _containers.RepeatedScalarFieldContainer[int]
    heels: _containers.RepeatedScalarFieldContainer[int]
    toes: _containers.RepeatedScalarFieldContainer[int]
    fps: float
    history_frames: int
    horizon_frames: int
    pose_dim: int
    control_dim: int
    diffusion_steps: int
    default_sampler: Sampler
    foot_lock: bool
    precision: str
    license: str
    styles: _containers.RepeatedScalarFieldContainer[str]
    default: bool
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., joints: _Optional[_Iterable[str]] = ..., parents: _Optional[_Iterable[int]] = ..., heels: _Optional[_Iterable[int]] = ..., toes: _Optional[_Iterable[int]] = ..., fps: _Optional[float] = ..., history_frames: _Optional[int] = ..., horizon_frames: _Optional[int] = ..., pose_dim: _Optional[int] = ..., control_dim: _Optional[int] = ..., diffusion_steps: _Optional[int] = ..., default_sampler: _Optional[_Union[Sampler, _Mapping]] = ..., foot_lock: _Optional[bool] = ..., precision: _Optional[str] = ..., license: _Optional[str] = ..., styles: _Optional[_Iterable[str]] = ..., default: _Optional[bool] = ...) -> None: ...

class ListModelsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelList(_message.Message):
    __slots__ = ("models",)
    MODELS_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    def __init__(self, models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ...) -> None: ...
