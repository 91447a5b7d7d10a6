"""``modiff.v1.MotionService`` on grpcio asyncio: a thin adapter over the engine.

Each RPC turns its protobuf request into the same dict the REST API takes, validates it with
the same request models (so messages read the same on both transports), awaits the engine and
builds the protobuf answer. Errors are ``ServiceError``s, mapped to status codes by
``service.grpc_interceptors.ErrorInterceptor``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import AsyncIterator

import numpy as np

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from service.engine import Engine, GenerationStream, ServedModel
from service.errors import InvalidRequest, ServiceError
from service.schemas.common import check_style, rows_to_array
from service.schemas.generate import GenerateRequest
from service.schemas.reconstruct import ReconstructRequest
from service.schemas.stream import StreamStartIn
from service.schemas.validation import parse_model

log = logging.getLogger(__name__)

# StreamGenerate's handshake (docs/API.md, "Streams"): the server answers a start message with
# initial metadata ADMISSION_KEY = "admitted" or "refused" before anything else; a client waits for
# it before it writes controls. A refused call then reads (and drops) what the client writes until
# it half-closes, pauses REFUSAL_IDLE_S, or REFUSAL_DRAIN_S pass, and only then ends with its
# status: a client that wrote at once would otherwise have a write in flight when the call ends,
# and grpc would report that write's failure (INTERNAL "Failed execute_batch") instead of the
# server's RESOURCE_EXHAUSTED.
ADMISSION_KEY = "modiff-admission"
FRAMES_PER_STEP_KEY = "modiff-frames-per-step"
REFUSAL_IDLE_S = 0.25
REFUSAL_DRAIN_S = 2.0


async def _drain(messages, idle_s: float = REFUSAL_IDLE_S, limit_s: float = REFUSAL_DRAIN_S) -> None:
    """Read and drop request messages until a half-close, a pause of ``idle_s`` or ``limit_s`` in all."""
    end = time.monotonic() + limit_s
    while (left := end - time.monotonic()) > 0:
        try:
            await asyncio.wait_for(messages.__anext__(), timeout=min(idle_s, left))
        except (StopAsyncIteration, asyncio.TimeoutError):
            return
        except Exception:  # the client went away, or the call broke: nothing left to protect
            return


def _controls(controls) -> list[list[float]]:
    return [[c.dx, c.dz, c.dr] for c in controls]


def _history(h: pb.History) -> dict:
    return {"poses": [list(p.values) for p in h.poses], "controls": _controls(h.controls)}


def _sampler(message, field: str = "sampler") -> dict | None:
    """A proto Sampler as the REST dict; absent or with an empty name: None (the model's default)."""
    if not message.HasField(field):
        return None
    s = getattr(message, field)
    return {"name": s.name, "steps": int(s.steps)} if s.name else None


def _seed(message) -> int | None:
    return int(message.seed) if message.HasField("seed") else None


def _name(value: str) -> str | None:
    """A proto string field as the REST value: empty is absent."""
    return value or None


def _foot_lock(message) -> bool | None:
    return bool(message.foot_lock) if message.HasField("foot_lock") else None


def _timeout(context) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None else max(float(remaining), 0.0)


def _poses(frames: np.ndarray) -> list[pb.Pose]:
    return [pb.Pose(values=row) for row in np.asarray(frames, np.float32).tolist()]


def _sampler_pb(choice) -> pb.Sampler:
    return pb.Sampler(name=choice.name, steps=choice.steps)


def _model_pb(model: ServedModel) -> pb.ModelRef:
    return pb.ModelRef(**model.ref())


def _model_info_pb(info: dict) -> pb.ModelInfo:
    """``GET /model``'s dict as a ``ModelInfo``."""
    sk = info["skeleton"]
    return pb.ModelInfo(
        name=info["name"], version=info["version"], joints=sk["joints"], parents=sk["parents"],
        heels=sk["heels"], toes=sk["toes"], fps=info["fps"], history_frames=info["history_frames"],
        horizon_frames=info["horizon_frames"], pose_dim=info["pose_dim"], control_dim=info["control_dim"],
        diffusion_steps=info["diffusion_steps"], default_sampler=pb.Sampler(**info["default_sampler"]),
        foot_lock=info["foot_lock"] is not None, precision=info["precision"]["serving"],
        license=info["license"], styles=info["styles"], default=info["default"],
    )


class MotionServicer(pb_grpc.MotionServiceServicer):
    """The gRPC data plane; every method delegates to ``engine``."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    async def Generate(self, request: pb.GenerateRequest, context) -> pb.GenerateResponse:
        """Unary generation: one frame per control."""
        engine = self.engine
        engine.require_ready()
        model = engine.model(_name(request.model))
        data = {
            "session_id": request.session_id, "history": _history(request.history),
            "controls": _controls(request.controls), "seed": _seed(request), "sampler": _sampler(request),
            "format": request.format or "json", "foot_lock": _foot_lock(request),
            "model": _name(request.model), "style": _name(request.style),
        }
        req = parse_model(GenerateRequest, data)
        spec = req.to_spec(model.limits)
        result = await engine.generate(spec, _timeout(context))
        bvh = ""
        if req.format == "bvh":
            bvh = await asyncio.to_thread(model.generation_bvh, spec.history_poses, spec.history_controls,
                                          result.frames, result.trajectory)
        return pb.GenerateResponse(
            session_id=result.session_id, frames=_poses(result.frames),
            trajectory=[pb.RootState(x=x, z=z, heading=h) for x, z, h in result.trajectory.tolist()],
            seed=result.seed, sampler=_sampler_pb(result.sampler), model=_model_pb(model), bvh=bvh,
        )

    async def Reconstruct(self, request: pb.ReconstructRequest, context) -> pb.ReconstructResponse:
        """Fill missing joints (NaN in any of a joint's three values) and frames."""
        engine = self.engine
        engine.require_ready()
        model = engine.model(_name(request.model))
        data = {
            "session_id": request.session_id,
            "poses": [[None if v != v else v for v in p.values] for p in request.poses],  # NaN -> missing
            "controls": _controls(request.controls), "method": request.method or "paper",
            "seed": _seed(request), "sampler": _sampler(request), "format": request.format or "json",
            "model": _name(request.model),
        }
        req = parse_model(ReconstructRequest, data)
        spec = req.to_spec(model.limits)
        result = await engine.reconstruct(spec, _timeout(context))
        bvh = ""
        if req.format == "bvh":
            bvh = await asyncio.to_thread(model.reconstruction_bvh, result.poses, spec.controls, result.filled)
        return pb.ReconstructResponse(
            session_id=result.session_id, poses=_poses(result.poses),
            filled=[pb.JointMask(joints=row) for row in result.filled.tolist()],
            seed=result.seed, sampler=_sampler_pb(result.sampler), model=_model_pb(model), bvh=bvh,
        )

    async def GetModelInfo(self, request: pb.GetModelInfoRequest, context) -> pb.ModelInfo:
        """A served model's description (same content as ``GET /model``; ``model`` empty: the default)."""
        return _model_info_pb(self.engine.model_info(_name(request.model)))

    async def ListModels(self, request: pb.ListModelsRequest, context) -> pb.ModelList:
        """Every served model (same content as ``GET /v1/models``)."""
        return pb.ModelList(models=[_model_info_pb(info) for info in self.engine.models_info()])

    async def StreamGenerate(self, request_iterator, context) -> AsyncIterator[pb.StreamResponse]:
        """Bidirectional stream: a start message, then control chunks; one frame per control, in order.

        Frames are written as soon as the worker commits them, while controls keep arriving. After
        the client half-closes, the remaining frames follow and the call ends with OK.
        """
        engine = self.engine
        messages = request_iterator.__aiter__()
        async with contextlib.AsyncExitStack() as stack:
            try:
                stream, model, style = await stack.enter_async_context(self._admit(messages, context))
            except ServiceError:
                await context.send_initial_metadata(((ADMISSION_KEY, "refused"),))
                await _drain(messages)
                raise
            await context.send_initial_metadata(((ADMISSION_KEY, "admitted"),
                                                 (FRAMES_PER_STEP_KEY, str(engine.stream_frames_per_step_of(model.name)))))
            reader = asyncio.create_task(self._read_controls(messages, stream, model, style))
            try:
                async for frame in stream.frames():
                    x, z, h = frame.root.tolist()
                    yield pb.StreamResponse(index=frame.index, pose=pb.Pose(values=frame.pose.tolist()),
                                            root=pb.RootState(x=x, z=z, heading=h))
                await reader  # re-raises a reading error
            finally:
                reader.cancel()
                if reader.done() and not reader.cancelled():
                    reader.exception()  # retrieved: the same error already ended frames()

    @contextlib.asynccontextmanager
    async def _admit(self, messages, context) -> AsyncIterator[tuple[GenerationStream, ServedModel, str | None]]:
        """Read and validate the start message and open the stream: (it, its model, its style);
        NotReady, NotFound, InvalidRequest or CapacityExceeded when it cannot be."""
        engine = self.engine
        engine.require_ready()
        try:
            first = await messages.__anext__()
        except StopAsyncIteration:
            raise InvalidRequest("start: expected a start message first, got none") from None
        if first.WhichOneof("kind") != "start":
            raise InvalidRequest(f"start: expected the first message to be start, got {first.WhichOneof('kind') or 'an empty message'}")
        st = first.start
        model = engine.model(_name(st.model))
        data = {"session_id": st.session_id, "history": _history(st.history), "seed": _seed(st), "sampler": _sampler(st),
                "lookahead": int(st.lookahead) if st.HasField("lookahead") else None, "foot_lock": _foot_lock(st),
                "model": _name(st.model), "style": _name(st.style),
                "max_frames_per_step": int(st.max_frames_per_step) if st.HasField("max_frames_per_step") else None}
        spec = parse_model(StreamStartIn, data, prefix="start.").to_spec(model.limits)
        async with engine.open_stream(spec, _timeout(context)) as stream:
            yield stream, model, spec.style or model.limits.default_style

    async def _read_controls(self, messages, stream: GenerationStream, model: ServedModel, style: str | None) -> None:
        """Feed control chunks to the stream as they arrive (a chunk's style from its first control
        on); half-close ends its input."""
        n = 0
        limits = model.limits
        try:
            async for message in messages:
                n += 1
                kind = message.WhichOneof("kind")
                if kind != "controls":
                    raise InvalidRequest(f"message {n}: expected controls after start, got {kind or 'an empty message'}")
                rows = _controls(message.controls.controls)
                if not rows:
                    raise InvalidRequest(f"message {n}: controls.controls: expected at least one control, got 0")
                changes = ()
                if message.controls.style:
                    changes = ((0, check_style(message.controls.style, limits, f"message {n}: controls.style")),)
                stream.push(rows_to_array(rows, limits.control_dim, "controls.controls"), changes)
            stream.close_input()
        except ServiceError as e:
            stream.fail(e)
            raise
