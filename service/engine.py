"""The one engine both transports call: model loading, admission, generation, streams, reconstruction.

REST routes and the gRPC servicer validate a request into a spec (``service.schemas``) and hand
it here. Generation runs as a ``model.runtime.rollout.GenerationJob`` inside the ``Batcher``'s
worker thread (continuous batching over diffusion steps); results come back to the event loop
through the ticket's asyncio queue. Reconstructions run ``model.runtime.reconstruction.reconstruct``
in a small thread pool. Nothing here blocks the event loop, and nothing imports torch.

Lifecycle: ``start()`` loads the bundle and warms it (in a thread), then flips ``ready``;
``begin_drain()`` turns new work away (503 / UNAVAILABLE) while in-flight work continues;
``wait_idle(grace)`` waits for it; ``stop()`` ends the worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import AsyncIterator, Callable

import numpy as np

from model.runtime.bundle import Bundle, load_bundle
from model.runtime.reconstruction import reconstruct as runtime_reconstruct
from model.runtime.rollout import GenerationJob, seed_for, tick
from model.runtime.samplers import SamplerSpec
from model.runtime.trajectory import generation_trajectory, integrate
from service.batcher import Batcher, Ticket
from service.errors import CapacityExceeded, Cancelled, DeadlineExceeded, InternalError, InvalidRequest, NotReady
from service.metrics import Metrics
from service.schemas import GenerateRequest, GenerateSpec, ModelLimits, ReconstructSpec, SamplerChoice, parse_request
from service.settings import Settings

log = logging.getLogger(__name__)

# The settings a client may want to know, published under "limits" by GET /model.
LIMITS = ("max_frames_per_request", "max_active_jobs", "max_streams", "max_queue", "max_batch_rows",
          "max_stream_pending", "max_body_bytes", "request_timeout_s", "stream_idle_timeout_s")


@dataclass(frozen=True)
class Generation:
    """A finished generation: raw frames (N, P), trajectory (N, 3) rows (x, z, heading)."""

    session_id: str
    frames: np.ndarray
    trajectory: np.ndarray
    seed: int
    sampler: SamplerChoice


@dataclass(frozen=True)
class StreamFrame:
    """One committed frame of a stream: its index (from 0), pose (P,) and root (x, z, heading)."""

    index: int
    pose: np.ndarray
    root: np.ndarray


@dataclass(frozen=True)
class Reconstruction:
    """A finished reconstruction: poses (F, P) with observed values unchanged, filled (F, J) bool."""

    session_id: str
    poses: np.ndarray
    filled: np.ndarray
    seed: int
    sampler: SamplerChoice


class _Stop(Exception):
    """Raised inside a reconstruction thread's model call when its request was abandoned."""


class InstrumentedBundle:
    """A ``Bundle`` whose encoder and decoder calls are timed and counted in the metrics.

    With ``stop`` (a threading.Event), a call raises once it is set: that is how an abandoned
    reconstruction leaves its thread at the next network call.
    """

    def __init__(self, bundle: Bundle, metrics: Metrics, stop: threading.Event | None = None) -> None:
        self._bundle = bundle
        self._metrics = metrics
        self._stop = stop

    def __getattr__(self, name):
        return getattr(self._bundle, name)

    def with_stop(self, stop: threading.Event) -> "InstrumentedBundle":
        """A view of the same bundle that stops when ``stop`` is set."""
        return InstrumentedBundle(self._bundle, self._metrics, stop)

    def encode(self, motion_n: np.ndarray, control_n: np.ndarray) -> dict[str, np.ndarray]:
        """``Bundle.encode``, timed: motion (B, T_h, P), control (B, T_h + T_p, 3)."""
        if self._stop is not None and self._stop.is_set():
            raise _Stop()
        t0 = time.perf_counter()
        out = self._bundle.encode(motion_n, control_n)
        self._metrics.observe_call("encoder", int(motion_n.shape[0]), time.perf_counter() - t0)
        return out

    def denoise(self, y_s: np.ndarray, step: np.ndarray, context: dict[str, np.ndarray]) -> np.ndarray:
        """``Bundle.denoise``, timed: y_s (B, T_p, P), step (B,)."""
        if self._stop is not None and self._stop.is_set():
            raise _Stop()
        t0 = time.perf_counter()
        out = self._bundle.denoise(y_s, step, context)
        self._metrics.observe_call("decoder", int(y_s.shape[0]), time.perf_counter() - t0)
        return out


class Engine:
    """The data plane: one per process, shared by the HTTP app and the gRPC server.

    Args:
        settings: the service settings (limits, threads, bundle path).
        metrics: where to record; a fresh registry by default.
        bundle: an already loaded bundle (tests); by default ``start()`` loads settings.bundle_path().
    """

    def __init__(self, settings: Settings, metrics: Metrics | None = None, bundle: Bundle | None = None) -> None:
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.bundle: Bundle | None = bundle
        self.state = "created"  # created -> loading -> ready -> draining -> stopped
        self.limits: ModelLimits | None = None
        self._ibundle: InstrumentedBundle | None = None
        self._batcher: Batcher | None = None
        self._recon_pool: ThreadPoolExecutor | None = None
        self._recon_sem: asyncio.Semaphore | None = None
        self._recon_count = 0
        self._streams = 0
        self._inflight = 0
        self._start_lock: asyncio.Lock | None = None
        self._state_listeners: list[Callable[[bool], None]] = []

    # ------------------------------------------------------------------ lifecycle

    @property
    def ready(self) -> bool:
        """True while the model is loaded and warm and the service is not draining."""
        return self.state == "ready"

    def on_serving_change(self, callback: Callable[[bool], None]) -> None:
        """Call ``callback(serving)`` whenever readiness flips (the gRPC health service uses it)."""
        self._state_listeners.append(callback)
        callback(self.ready)

    def _set_state(self, state: str) -> None:
        was = self.ready
        self.state = state
        self.metrics.ready.set(1 if self.ready else 0)
        if was != self.ready:
            for cb in self._state_listeners:
                cb(self.ready)

    async def start(self) -> None:
        """Load (unless given) and warm the bundle off the event loop, start the worker, flip ready.

        Idempotent: a second call (the HTTP lifespan beside ``modiff serve``) returns at once.
        Raises ``BundleError`` when the bundle cannot be loaded.
        """
        if self._start_lock is None:
            self._start_lock = asyncio.Lock()
        async with self._start_lock:
            if self.state != "created":
                return
            self._set_state("loading")
            s = self.settings
            if self.bundle is None:
                path = s.bundle_path()
                self.bundle = await asyncio.to_thread(load_bundle, path, s.intra_op_threads, s.inter_op_threads, s.row_split)
            m = self.bundle.manifest
            self.limits = ModelLimits(
                pose_dim=m.pose_dim, control_dim=m.control_dim, history_frames=m.history_frames,
                horizon_frames=m.horizon_frames,
                diffusion_steps=m.schedule.steps, default_sampler=(m.default_sampler.name, int(m.default_sampler.steps)),
                max_frames=s.max_frames_per_request, fps=float(m.fps), control_sign=m.control_sign,
            )
            self.metrics.set_model(self.model_name, self.model_version)
            self._ibundle = InstrumentedBundle(self.bundle, self.metrics)
            self._batcher = Batcher(
                self._ibundle, tick, max_active=s.max_active_jobs, max_queue=s.max_queue,
                max_rows=s.max_batch_rows, retry_after_s=s.retry_after_s,
                on_frames=self.metrics.frames.inc, on_gauges=self._gauges,
            )
            self._batcher.start()
            self._recon_pool = ThreadPoolExecutor(s.max_reconstructions, thread_name_prefix="modiff-reconstruct")
            self._recon_sem = asyncio.Semaphore(s.max_reconstructions)
            if s.warmup:
                t0 = time.perf_counter()
                await self._run_generation(self._warmup_spec(), timeout_s=None)
                log.info("warm-up generation took %.3f s", time.perf_counter() - t0)
            self._set_state("ready")
            log.info("engine ready: %s %s (T_h=%d, T_p=%d, P=%d)", self.model_name, self.model_version,
                     m.history_frames, m.horizon_frames, m.pose_dim)

    def begin_drain(self) -> None:
        """Stop taking new work (503 / UNAVAILABLE); work in flight goes on."""
        if self.state in ("ready", "loading", "created"):
            self._set_state("draining")
            log.info("draining: %d requests in flight", self._inflight)

    @property
    def inflight(self) -> int:
        """Requests (generations, streams, reconstructions) being served now."""
        return self._inflight

    async def wait_idle(self, timeout_s: float) -> bool:
        """Wait until nothing is in flight or ``timeout_s`` passes; True when idle."""
        deadline = time.monotonic() + timeout_s
        while self._inflight and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return self._inflight == 0

    async def stop(self) -> None:
        """End the worker thread and the reconstruction pool; what is still running fails."""
        self.begin_drain()
        self._set_state("stopped")
        if self._batcher is not None:
            await asyncio.to_thread(self._batcher.stop)
        if self._recon_pool is not None:
            self._recon_pool.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ model description

    @property
    def model_name(self) -> str:
        return str(self.bundle.manifest.model.get("name", "modiff")) if self.bundle else ""

    @property
    def model_version(self) -> str:
        return str(self.bundle.manifest.model.get("version", "0")) if self.bundle else ""

    def model_ref(self) -> dict:
        """{"name", "version"} of the loaded model."""
        return {"name": self.model_name, "version": self.model_version}

    def model_info(self) -> dict:
        """What ``GET /model`` and ``GetModelInfo`` return (API.md), plus the service's limits."""
        self._require_loaded()
        m, s = self.bundle.manifest, self.settings
        sk = m.skeleton
        return {
            **self.model_ref(),
            "skeleton": {"name": sk.name, "joints": list(sk.joints), "parents": list(sk.parents),
                         "heels": list(sk.heels), "toes": list(sk.toes)},
            "fps": float(m.fps),
            "history_frames": m.history_frames,
            "horizon_frames": m.horizon_frames,
            "pose_dim": m.pose_dim,
            "control_dim": m.control_dim,
            "diffusion_steps": m.schedule.steps,
            "default_sampler": {"name": m.default_sampler.name, "steps": int(m.default_sampler.steps)},
            "frames_per_step": m.frames_per_step,
            "control_sign": m.control_sign,
            "limits": {name: getattr(s, name) for name in LIMITS},
        }

    def example_generate_request(self, frames: int = 4) -> dict:
        """A valid ``POST /generate`` body for the loaded model (its mean pose, walking forward)."""
        self._require_loaded()
        m = self.bundle.manifest
        pose = [round(float(v), 4) for v in m.normalization.pose_mean]
        control = [round(float(v), 4) for v in m.normalization.control_mean]
        d = m.default_sampler
        return {
            "session_id": "player-7",
            "history": {"poses": [pose] * m.history_frames, "controls": [control] * m.history_frames},
            "controls": [control] * frames,
            "seed": 42,
            "sampler": {"name": d.name, "steps": int(d.steps)},
        }

    def example_reconstruct_request(self, frames: int | None = None) -> dict:
        """A valid ``POST /reconstruct`` body: the mean pose with the second half of the joints missing."""
        self._require_loaded()
        m = self.bundle.manifest
        F = frames or 2 * m.history_frames
        pose = [round(float(v), 4) for v in m.normalization.pose_mean]
        holed = pose[: m.pose_dim // 2 // 3 * 3] + [None] * (m.pose_dim - m.pose_dim // 2 // 3 * 3)
        control = [round(float(v), 4) for v in m.normalization.control_mean]
        return {
            "session_id": "clip-3",
            "poses": [pose if i % 2 == 0 else holed for i in range(F)],
            "controls": [control] * F,
            "method": "paper",
            "seed": 1,
            "sampler": {"name": m.default_sampler.name, "steps": int(m.default_sampler.steps)},
        }

    # ------------------------------------------------------------------ admission

    def _require_loaded(self) -> None:
        if self.bundle is None or self.limits is None:
            raise NotReady("the model is loading", self.settings.retry_after_s)

    def require_ready(self) -> None:
        """NotReady (503 / UNAVAILABLE) unless the engine takes work now."""
        if not self.ready:
            self.metrics.rejected.labels("not_ready").inc()
            why = "the service is draining" if self.state in ("draining", "stopped") else "the model is loading"
            raise NotReady(why, self.settings.retry_after_s)

    def _gauges(self, active: int, waiting: int) -> None:
        self.metrics.active_jobs.set(active)
        self.metrics.queue_depth.set(waiting)

    @contextlib.contextmanager
    def _in_flight(self):
        self._inflight += 1
        try:
            yield
        finally:
            self._inflight -= 1

    def seed_of(self, session_id: str, seed: int | None) -> int:
        """The request's seed: as given, else ``seed_for(session_id)``."""
        return int(seed) if seed is not None else int(seed_for(session_id))

    def _job(self, spec: GenerateSpec, seed: int, streaming: bool) -> GenerationJob:
        try:
            return GenerationJob(
                self.bundle.manifest, spec.history_poses, spec.history_controls, spec.controls,
                seed=seed, sampler=SamplerSpec(spec.sampler.name, spec.sampler.steps), streaming=streaming,
                lookahead=spec.lookahead if streaming else 0,
            )
        except ValueError as e:  # schemas check first; this is the runtime's own guard
            raise InvalidRequest(str(e)) from None

    def _submit(self, ticket: Ticket) -> None:
        try:
            self._batcher.submit(ticket)
        except CapacityExceeded:
            self.metrics.rejected.labels("capacity").inc()
            raise

    def _deadline(self, timeout_s: float | None) -> float:
        t = self.settings.request_timeout_s if timeout_s is None else min(timeout_s, self.settings.request_timeout_s)
        return time.monotonic() + max(t, 0.0)

    # ------------------------------------------------------------------ generation

    async def generate(self, spec: GenerateSpec, timeout_s: float | None = None) -> Generation:
        """Generate ``len(spec.controls)`` frames; batched with every other job in flight.

        Args:
            spec: a validated request (``GenerateRequest.spec``).
            timeout_s: the caller's deadline in seconds (the settings' request_timeout_s caps it).
        Returns:
            Generation with frames (N, P) and trajectory (N, 3).
        Raises:
            NotReady, CapacityExceeded, DeadlineExceeded, InternalError. Cancelling the awaiting
            task (a client that went away) takes the job out of the batch at once.
        """
        self.require_ready()
        with self._in_flight():
            return await self._run_generation(spec, timeout_s)

    async def _run_generation(self, spec: GenerateSpec, timeout_s: float | None) -> Generation:
        seed = self.seed_of(spec.session_id, spec.seed)
        ticket = Ticket(self._job(spec, seed, streaming=False), deadline=self._deadline(timeout_s), label=spec.session_id)
        self._submit(ticket)
        chunks: list[np.ndarray] = []
        try:
            while True:
                kind, value = await ticket.next_event()
                if kind == "frames":
                    chunks.append(value)
                elif kind == "done":
                    break
                else:
                    raise value
        finally:
            self._batcher.cancel(ticket)  # no-op when finished; frees the slot when cancelled
        frames = np.concatenate(chunks) if chunks else np.zeros((0, self.bundle.manifest.pose_dim), np.float32)
        trajectory = generation_trajectory(spec.history_controls[-1], spec.controls)
        return Generation(spec.session_id, frames, trajectory, seed, spec.sampler)

    @contextlib.asynccontextmanager
    async def open_stream(self, spec: GenerateSpec, timeout_s: float | None = None) -> AsyncIterator["GenerationStream"]:
        """A streaming generation that lives as long as the ``async with`` block.

        Raises NotReady or CapacityExceeded (``max_streams`` open, or no slot in the queue).
        Leaving the block (half-close done, error or cancellation) frees the slot at once.
        """
        self.require_ready()
        if self._streams >= self.settings.max_streams:
            self.metrics.rejected.labels("capacity").inc()
            raise CapacityExceeded(f"at capacity: {self._streams} streams open", self.settings.retry_after_s)
        seed = self.seed_of(spec.session_id, spec.seed)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        ticket = Ticket(self._job(spec, seed, streaming=True), stream=True, deadline=deadline,
                        idle_timeout=self.settings.stream_idle_timeout_s, label=spec.session_id)
        self._submit(ticket)
        self._streams += 1
        self.metrics.active_streams.set(self._streams)
        stream = GenerationStream(self, ticket, spec, seed)
        try:
            with self._in_flight():
                yield stream
        finally:
            self._batcher.cancel(ticket)
            self._streams -= 1
            self.metrics.active_streams.set(self._streams)

    # ------------------------------------------------------------------ reconstruction

    async def reconstruct(self, spec: ReconstructSpec, timeout_s: float | None = None) -> Reconstruction:
        """Fill the missing joints and frames with the runtime's ``reconstruct`` in a worker thread.

        At most ``max_reconstructions`` run at once and ``max_reconstruct_queue`` wait; beyond,
        CapacityExceeded. A deadline or a client that goes away stops the thread at its next
        network call.
        """
        self.require_ready()
        s = self.settings
        if self._recon_count >= s.max_reconstructions + s.max_reconstruct_queue:
            self.metrics.rejected.labels("capacity").inc()
            raise CapacityExceeded(f"at capacity: {self._recon_count} reconstructions running or waiting", s.retry_after_s)
        seed = self.seed_of(spec.session_id, spec.seed)
        deadline = self._deadline(timeout_s)
        stop = threading.Event()
        self._recon_count += 1
        self.metrics.reconstructions.set(self._recon_count)
        try:
            with self._in_flight():
                async with self._recon_sem:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise DeadlineExceeded("deadline exceeded before the reconstruction started")
                    loop = asyncio.get_running_loop()
                    fut = loop.run_in_executor(self._recon_pool, self._reconstruct_sync, spec, seed, stop)
                    try:
                        result = await asyncio.wait_for(asyncio.shield(fut), remaining)
                    except asyncio.TimeoutError:
                        stop.set()
                        raise DeadlineExceeded("deadline exceeded before the reconstruction was done") from None
                    except asyncio.CancelledError:
                        stop.set()
                        raise
        finally:
            self._recon_count -= 1
            self.metrics.reconstructions.set(self._recon_count)
        poses, filled = result
        return Reconstruction(spec.session_id, poses, filled, seed, spec.sampler)

    def _reconstruct_sync(self, spec: ReconstructSpec, seed: int, stop: threading.Event):
        try:
            r = runtime_reconstruct(
                self._ibundle.with_stop(stop), spec.poses, spec.controls, method=spec.method, seed=seed,
                sampler=SamplerSpec(spec.sampler.name, spec.sampler.steps),
            )
        except _Stop:
            return None
        except ValueError as e:
            raise InvalidRequest(str(e)) from None
        except Exception:
            log.exception("reconstruction failed (%s)", spec.session_id)
            raise InternalError("the model failed on this request") from None
        if not np.all(np.isfinite(r.poses)):
            raise InternalError("the model produced non-finite values")
        return r.poses, r.filled

    # ------------------------------------------------------------------ warm-up

    def _warmup_spec(self) -> GenerateSpec:
        return parse_request(GenerateRequest, {**self.example_generate_request(frames=2), "session_id": "warmup"},
                             self.limits).spec


class GenerationStream:
    """An open StreamGenerate: push controls, read frames in order, half-close with ``close_input``."""

    def __init__(self, engine: Engine, ticket: Ticket, spec: GenerateSpec, seed: int) -> None:
        self._engine = engine
        self._ticket = ticket
        self.session_id = spec.session_id
        self.seed = seed
        self.sampler = spec.sampler
        self._root = (0.0, 0.0, 0.0)
        self._last_control = np.asarray(spec.history_controls[-1], np.float32)  # moves the root into frame 0
        self._controls: list[np.ndarray] = []  # received, in order
        self._index = 0

    def push(self, controls: np.ndarray) -> None:
        """Append raw controls (k, 3), each answered by one frame in order.

        Raises CapacityExceeded when more than ``max_stream_pending`` would be waiting: to be
        generated, or generated and not yet taken by the client (one that never reads cannot make
        the server buffer its frames without bound).
        """
        controls = np.asarray(controls, np.float32).reshape(-1, 3)
        if len(controls) == 0:
            return
        limit, s = self._engine.settings.max_stream_pending, self._engine.settings
        if len(self._controls) - self._index + len(controls) > limit:
            raise CapacityExceeded(
                f"controls: more than {limit} control frames are waiting to be generated or read; "
                "read frames before sending more", s.retry_after_s)
        self._engine._batcher.push_controls(self._ticket, controls, limit)
        self._controls.extend(controls)

    def close_input(self) -> None:
        """No more controls: the frames already asked for still come, then the stream ends."""
        self._engine._batcher.close_input(self._ticket)

    def fail(self, error: Exception) -> None:
        """End the stream with ``error`` (e.g. an invalid message): out of the batch, frames() raises."""
        self._engine._batcher.cancel(self._ticket)
        self._ticket.events.put_nowait(("error", error))

    def _next_root(self) -> np.ndarray:
        step = self._last_control if self._index == 0 else self._controls[self._index - 1]
        self._root = tuple(integrate(np.asarray(step)[None], start=self._root)[-1])
        return np.asarray(self._root, np.float32)

    async def frames(self) -> AsyncIterator[StreamFrame]:
        """Yield each frame the moment the worker commits it; ends after the half-close is served.

        Raises DeadlineExceeded (deadline or idle timeout), InternalError, or Cancelled when the
        engine stops under it.
        """
        while True:
            kind, value = await self._ticket.next_event()
            if kind == "frames":
                for pose in value:
                    yield StreamFrame(self._index, pose, self._next_root())
                    self._index += 1
            elif kind == "done":
                return
            elif isinstance(value, Exception):
                raise value
            else:
                raise Cancelled("the stream was cancelled")
