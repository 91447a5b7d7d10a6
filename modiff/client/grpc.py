"""``GrpcClient``: the service over gRPC (grpcio's sync API and the stubs in ``modiff.v1``).

gRPC carries controls as rows ``[dx, dz, dr]`` only: command segments are the server's to turn
into controls (at the model's calibrated speeds, per style), so here they are an
``InvalidArgument`` naming ``RestClient``. Fields of the contract's multi-model addition
(``model``, ``style``) are set only when the caller gives them.
"""

from __future__ import annotations

import math
import queue
import time
from typing import Iterator

import grpc
import numpy as np
from google.protobuf.json_format import MessageToDict

from modiff.client import errors, inputs
from modiff.client.inputs import DEFAULT_SESSION_ID
from modiff.client.stream import Stream
from modiff.client.tls import pem
from modiff.client.types import (
    Frame, Generation, History, ModelInfo, ModelRef, Reconstruction, Root, Sampler, Skeleton, served,
)
from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc

ADMISSION_KEY, FRAMES_PER_STEP_KEY = "modiff-admission", "modiff-frames-per-step"  # the stream's handshake
SERVICE = "modiff.v1.MotionService"
_END = object()  # the half-close, in a stream's request queue


def error(e: grpc.RpcError) -> errors.ModiffError:
    """The typed error of a failed call."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    return errors.from_grpc(code.name, e.details() if hasattr(e, "details") else str(e),
                            e.trailing_metadata() if hasattr(e, "trailing_metadata") else None)


def _set(message, name: str, value) -> None:
    """``message.name = value`` when value is given; ``Unimplemented`` when these stubs lack the field."""
    if value is None:
        return
    try:
        setattr(message, name, value)
    except AttributeError:
        raise errors.Unimplemented(f"{name}: this client's modiff.v1 stubs have no {type(message).__name__}.{name} "
                                   "(regenerate them from proto/modiff/v1/modiff.proto)") from None
    except (TypeError, ValueError):
        if name == "seed":
            raise errors.InvalidArgument(f"{name}: expected an integer in [0, 2^53), got {value!r}") from None
        raise errors.InvalidArgument(f"{name}: expected a {type(getattr(message, name)).__name__}, got {value!r}") from None


def _sampler(message, sampler) -> None:
    s = Sampler.of(sampler)
    if s is not None:
        message.sampler.CopyFrom(pb.Sampler(name=s.name, steps=s.steps))


def _rows(controls, field: str = "controls") -> list:
    """Control rows; ``InvalidArgument`` for command segments, which gRPC does not carry."""
    if inputs.is_segments(controls):
        raise errors.InvalidArgument(f"{field}: gRPC carries one [dx, dz, dr] per frame; command segments are "
                                     "turned into controls by the server: use RestClient (HTTP, WebSocket) for them")
    return inputs.rows(controls)


def _controls(rows, field: str) -> list:
    out = []
    for i, row in enumerate(rows):
        if len(row) != 3:
            raise errors.InvalidArgument(f"{field}[{i}]: expected 3 numbers, got {len(row)}")
        try:
            out.append(pb.Control(dx=row[0], dz=row[1], dr=row[2]))
        except TypeError:
            raise errors.InvalidArgument(f"{field}[{i}]: expected 3 numbers, got {str(row)[:80]}") from None
    return out


def _poses(rows, field: str) -> list:
    out = []
    for i, row in enumerate(rows):
        try:
            out.append(pb.Pose(values=[math.nan if v is None else v for v in row]))  # NaN: missing (Reconstruct)
        except TypeError:
            raise errors.InvalidArgument(f"{field}[{i}]: expected numbers, got {str(row)[:80]}") from None
    return out


def _history(h: History, field: str = "history") -> pb.History:
    d = inputs.history(h)
    return pb.History(poses=_poses(d["poses"], f"{field}.poses"), controls=_controls(d["controls"], f"{field}.controls"))


def _frames(poses) -> np.ndarray:
    a = np.array([list(p.values) for p in poses], np.float32)
    return a if len(a) else a.reshape(0, 0)


def model_info(m, default: bool | None = None) -> ModelInfo:
    """A protobuf ``ModelInfo`` as the client's (``default``: when asked for the default model)."""
    return ModelInfo(
        name=m.name, version=m.version, default=bool(getattr(m, "default", False)) or bool(default),
        license=getattr(m, "license", "") or None, styles=tuple(getattr(m, "styles", ())),
        skeleton=Skeleton(joints=tuple(m.joints), parents=tuple(m.parents), heels=tuple(m.heels), toes=tuple(m.toes)),
        fps=float(m.fps), history_frames=m.history_frames, horizon_frames=m.horizon_frames, pose_dim=m.pose_dim,
        control_dim=m.control_dim, diffusion_steps=m.diffusion_steps,
        default_sampler=Sampler(m.default_sampler.name, m.default_sampler.steps), foot_lock=bool(m.foot_lock),
        raw=MessageToDict(m, preserving_proto_field_name=True),
    )


class GrpcClient:
    """The service's ``MotionService`` at ``target`` (``host:50051``).

    Args:
        target: the gRPC address.
        api_key: sent as metadata ``authorization: Bearer <key>`` when given.
        timeout_s: the deadline of each unary call, seconds (past it ``DeadlineExceeded``).
        tls: connect with TLS (the system's roots unless ``root_certificates``).
        root_certificates: PEM bytes, text or file path to trust; implies ``tls``.
        options: grpc channel options, e.g. ``[("grpc.max_receive_message_length", 64 << 20)]``.
    """

    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0, tls: bool = False,
                 root_certificates=None, options=()) -> None:
        self.target = target
        self.timeout_s = timeout_s
        roots = pem(root_certificates)
        if tls or roots is not None:
            self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(roots), options=list(options))
        else:
            self._channel = grpc.insecure_channel(target, options=list(options))
        self._stub = pb_grpc.MotionServiceStub(self._channel)
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        self._legacy: bool | None = None  # True: a server from before ListModels

    def _call(self, method, request):
        try:
            return method(request, metadata=self._metadata, timeout=self.timeout_s)
        except grpc.RpcError as e:
            raise error(e) from None

    def close(self) -> None:
        """Close the channel (open streams end)."""
        self._channel.close()

    def __enter__(self) -> "GrpcClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ health

    def ready(self) -> bool:
        """Whether ``MotionService`` is SERVING (the standard health service)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        try:
            reply = health_pb2_grpc.HealthStub(self._channel).Check(
                health_pb2.HealthCheckRequest(service=SERVICE), timeout=min(self.timeout_s, 5.0))
        except grpc.RpcError:
            return False
        return reply.status == health_pb2.HealthCheckResponse.SERVING

    def wait_ready(self, timeout_s: float = 60.0, interval_s: float = 0.25) -> None:
        """Poll the health service until the model is loaded; ``Unavailable`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                raise errors.Unavailable(f"{self.target} was not ready within {timeout_s:g} s")
            time.sleep(interval_s)

    # ------------------------------------------------------------------ models

    def models(self) -> list[ModelInfo]:
        """Every served model (``ListModels``); a server from before several models: its one model."""
        method = getattr(self._stub, "ListModels", None)
        try:
            if method is None:
                raise errors.Unimplemented("ListModels: not in this client's stubs")
            listed = self._call(method, pb.ListModelsRequest())
        except errors.Unimplemented:
            self._legacy = True
            return [self.model()]
        self._legacy = False
        return [model_info(m) for m in listed.models]

    def model(self, name: str | None = None) -> ModelInfo:
        """One model: the default, or ``name`` (``NotFound`` naming the served models when not served)."""
        request = pb.GetModelInfoRequest()
        _set(request, "model", name)
        info = model_info(self._call(self._stub.GetModelInfo, request), default=name is None)
        if name is not None and info.name != name:  # another name of it (its bundle's), or ignored by
            if self._legacy is None:                 # a server from before several models
                self.models()
            if self._legacy:
                return served(self.models(), name, status=None)
        return info

    # ------------------------------------------------------------------ work

    def generate(self, controls, history=None, *, session_id: str = DEFAULT_SESSION_ID, model: str | None = None,
                 style: str | None = None, seed: int | None = None, sampler=None,
                 foot_lock: bool | None = None) -> Generation:
        """Frames that follow ``history`` under ``controls`` (``Generate``); as ``RestClient.generate``."""
        h = inputs.required_history(history, "the server publishes no default pose for a generation")
        request = pb.GenerateRequest(session_id=session_id, history=_history(h),
                                     controls=_controls(_rows(controls), "controls"))
        _set(request, "seed", seed)
        _sampler(request, sampler)
        _set(request, "foot_lock", foot_lock)
        _set(request, "model", model)
        _set(request, "style", style)
        r = self._call(self._stub.Generate, request)
        return Generation(frames=_frames(r.frames),
                          trajectory=np.array([[t.x, t.z, t.heading] for t in r.trajectory], np.float32).reshape(-1, 3),
                          seed=int(r.seed), sampler=Sampler(r.sampler.name, r.sampler.steps),
                          model=ModelRef(r.model.name, r.model.version), session_id=r.session_id)

    def reconstruct(self, poses, controls, method: str = "paper", *, model: str | None = None, seed: int | None = None,
                    sampler=None, session_id: str = DEFAULT_SESSION_ID) -> Reconstruction:
        """Fill the missing values (NaN or None) of ``poses`` (``Reconstruct``); as ``RestClient.reconstruct``."""
        request = pb.ReconstructRequest(session_id=session_id, poses=_poses(inputs.rows(poses), "poses"),
                                        controls=_controls(_rows(controls), "controls"), method=method)
        _set(request, "seed", seed)
        _sampler(request, sampler)
        _set(request, "model", model)
        r = self._call(self._stub.Reconstruct, request)
        return Reconstruction(poses=_frames(r.poses), filled=np.array([list(m.joints) for m in r.filled], bool),
                              seed=int(r.seed), sampler=Sampler(r.sampler.name, r.sampler.steps),
                              model=ModelRef(r.model.name, r.model.version), session_id=r.session_id)

    def stream(self, history=None, *, model: str | None = None, style: str | None = None,
               session_id: str = DEFAULT_SESSION_ID, seed: int | None = None, sampler=None,
               lookahead: int | None = None, foot_lock: bool | None = None,
               timeout_s: float | None = None) -> "GrpcStream":
        """Open a ``StreamGenerate`` call (see ``modiff.client.stream.Stream``): admitted, or the
        server's refusal raised. ``history`` is required over gRPC; ``timeout_s`` is the deadline of
        the whole call (None: none)."""
        h = inputs.required_history(history, "a gRPC stream starts from a history (RestClient.stream, over the "
                                             "WebSocket, starts standing without one)")
        start = pb.StreamStart(session_id=session_id, history=_history(h, "start.history"))
        _set(start, "seed", seed)
        _sampler(start, sampler)
        _set(start, "lookahead", lookahead)
        _set(start, "foot_lock", foot_lock)
        _set(start, "model", model)
        _set(start, "style", style)
        return GrpcStream(self, start, timeout_s)


class GrpcStream(Stream):
    """One ``StreamGenerate`` call: the start message sent and the handshake read by the constructor."""

    def __init__(self, client: GrpcClient, start: pb.StreamStart, timeout_s: float | None) -> None:
        super().__init__()
        self.session_id = start.session_id
        self.seed = int(start.seed) if start.HasField("seed") else None
        self.sampler = Sampler(start.sampler.name, start.sampler.steps) if start.HasField("sampler") else None
        self.lookahead = int(start.lookahead) if start.HasField("lookahead") else None
        self.foot_lock = bool(start.foot_lock) if start.HasField("foot_lock") else None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._queue.put(pb.StreamRequest(start=start))
        self._call = client._stub.StreamGenerate(self._requests(), metadata=client._metadata, timeout=timeout_s)
        # the handshake (docs/API.md, "Streams"): no control before the server admitted the stream
        metadata = dict(self._call.initial_metadata() or ())
        if metadata.get(ADMISSION_KEY) != "admitted":
            self._queue.put(_END)  # the half-close: a refused call ends at once
            code = self._call.code()
            if code == grpc.StatusCode.OK:
                raise errors.ModiffError("the server ended the stream without admitting it")
            raise errors.from_grpc(code.name, self._call.details(), self._call.trailing_metadata())
        self.started = metadata
        if FRAMES_PER_STEP_KEY in metadata:
            self.frames_per_step = int(metadata[FRAMES_PER_STEP_KEY])

    def _requests(self) -> Iterator[pb.StreamRequest]:
        while (item := self._queue.get()) is not _END:
            yield item

    def _send(self, controls, style: str | None) -> None:
        chunk = pb.ControlChunk(controls=_controls(_rows(controls), "controls"))
        _set(chunk, "style", style)
        self._queue.put(pb.StreamRequest(controls=chunk))

    def _half_close(self) -> None:
        self._queue.put(_END)

    def _read(self) -> Iterator[Frame]:
        try:
            for r in self._call:
                yield Frame(int(r.index), np.array(r.pose.values, np.float32), Root(r.root.x, r.root.z, r.root.heading))
        except grpc.RpcError as e:
            if not (self._closed and e.code() == grpc.StatusCode.CANCELLED):
                raise error(e) from None
        finally:
            self._queue.put(_END)  # frees the thread that feeds the call

    def _cancel(self) -> None:
        self._call.cancel()
        self._queue.put(_END)
