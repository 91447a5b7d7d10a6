"""The one engine both transports call: lifecycle, admission, and the requests it serves.

REST routes, the WebSocket and the gRPC servicer validate a request into a spec
(``service.schemas``) against their model's handle (``Engine.model()``, a ``ServedModel``) and
hand it here. Every request becomes a ticket of the ``Batcher`` (``service.tickets``): a generation or
a stream is one ``GenerationJob``, a reconstruction is rounds of them; the batcher's worker
thread is the only place that runs model calls, batching all of them together, and where a job
gives its frames out with their roots and, when asked, planted heels pinned (the foot lock).
Results come back to the event loop through the ticket's queue. Nothing here blocks the event
loop, and nothing imports torch.

Lifecycle (``service.lifecycle``): ``start()`` loads the bundle and warms it (in a thread), then
flips ``ready``; ``begin_drain()`` turns new work away (503 / UNAVAILABLE) while in-flight work
continues; ``wait_idle(grace)`` waits for it; ``stop()`` ends the worker, and whatever was still
running gets NotReady (503 / UNAVAILABLE) at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import AsyncIterator, Callable

import numpy as np

from model.runtime.bundle import Bundle, load_bundle
from model.runtime.reconstruction import ReconstructionTask
from model.runtime.rollout import GenerationJob, make_rng, seed_for, tick
from model.runtime.samplers import SamplerSpec
from service.batcher import Batcher
from service.capacity import StreamCapacity, measure_capacity
from service.errors import CapacityExceeded, NotFound, NotReady
from service.instrumented import InstrumentedBundle
from service.lifecycle import Lifecycle
from service.metrics import Metrics
from service.schemas.common import ModelLimits
from service.schemas.generate import GenerateRequest, GenerateSpec
from service.schemas.reconstruct import ReconstructSpec
from service.served_model import ServedModel
from service.settings import Settings
from service.streams import GenerationStream
from service.tickets import Done, Frames, GenerationTicket, ReconstructionTicket, StreamTicket, Ticket

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Generation:
    """A finished generation: raw frames (N, P), trajectory (N, 3) rows (x, z, heading)."""

    session_id: str
    frames: np.ndarray
    trajectory: np.ndarray
    seed: int
    sampler: SamplerSpec


@dataclass(frozen=True)
class Reconstruction:
    """A finished reconstruction: poses (F, P) with observed values unchanged, filled (F, J) bool."""

    session_id: str
    poses: np.ndarray
    filled: np.ndarray
    seed: int
    sampler: SamplerSpec


@dataclass(frozen=True)
class EngineStats:
    """What the engine holds now (tests and operators read this, never the internals)."""

    state: str
    active: int  # tickets in the batch: generations, streams, reconstructions
    waiting: int  # tickets waiting for a slot
    streams: int  # open streams
    reconstructions: int  # reconstructions running or waiting
    inflight: int  # requests being served (warm-up excluded)

    @property
    def batch(self) -> tuple[int, int]:
        """(active, waiting)."""
        return self.active, self.waiting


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
        self._model: ServedModel | None = None
        self._life = Lifecycle()
        self._life.on_serving_change(lambda ready: self.metrics.ready.set(1 if ready else 0))
        self._batcher: Batcher | None = None
        self._streams = 0
        self._reconstructions = 0
        self.capacity: StreamCapacity | None = None  # set by start()
        self._start_lock: asyncio.Lock | None = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def state(self) -> str:
        """created -> loading -> ready -> draining -> stopped."""
        return self._life.state

    @property
    def ready(self) -> bool:
        """True while the model is loaded and warm and the service is not draining."""
        return self._life.ready

    @property
    def inflight(self) -> int:
        """Requests (generations, streams, reconstructions) being served now."""
        return self._life.inflight

    @property
    def limits(self) -> ModelLimits | None:
        """What request validation checks against; None until the model is loaded."""
        return None if self._model is None else self._model.limits

    def on_serving_change(self, callback: Callable[[bool], None]) -> None:
        """Call ``callback(serving)`` now and whenever readiness flips (the gRPC health service uses it)."""
        self._life.on_serving_change(callback)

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
            self._life.set("loading")
            s = self.settings
            if self.bundle is None:
                self.bundle = await asyncio.to_thread(load_bundle, s.bundle_path(), s.intra_op_threads,
                                                      s.inter_op_threads, s.row_split, s.precision_fallback)
            self._model = ServedModel(self.bundle, s)
            self.metrics.set_model(self._model.name, self._model.version)
            self._batcher = Batcher(
                InstrumentedBundle(self.bundle, self.metrics), tick, max_active=s.max_active_jobs,
                max_queue=s.max_queue, max_rows=s.max_batch_rows, retry_after_s=s.retry_after_s,
                on_frames=self.metrics.frames.inc, on_gauges=self._gauges,
            )
            self._batcher.start()
            if s.warmup:
                t0 = time.perf_counter()
                await self._generate(self._warmup_spec(), timeout_s=None)
                log.info("warm-up generation took %.3f s", time.perf_counter() - t0)
            self.capacity = await self._stream_capacity()
            self.metrics.stream_capacity.set(self.capacity.streams)
            self._life.set("ready")
            m = self.bundle.manifest
            log.info("engine ready: %s %s (T_h=%d, T_p=%d, P=%d)", self._model.name, self._model.version,
                     m.history_frames, m.horizon_frames, m.pose_dim)

    async def _stream_capacity(self) -> StreamCapacity:
        """settings.stream_capacity, or (0) the self-benchmark of ``service.capacity`` on this machine."""
        s = self.settings
        if s.stream_capacity:
            return StreamCapacity(min(s.stream_capacity, s.max_streams), "settings", {})
        t0 = time.perf_counter()
        cap = await asyncio.to_thread(measure_capacity, self.bundle, self.bundle.manifest.default_sampler,
                                      self.stream_frames_per_step, s.stream_load_target, s.max_streams)
        log.info("stream capacity %d (self-benchmark in %.2f s: %s ms per step by batch rows; %d frames per step, "
                 "load target %.2f, max_streams %d)", cap.streams, time.perf_counter() - t0,
                 ", ".join(f"{b}: {ms:.1f}" for b, ms in cap.step_ms.items()), self.stream_frames_per_step,
                 s.stream_load_target, s.max_streams)
        return cap

    def begin_drain(self) -> None:
        """Stop taking new work (503 / UNAVAILABLE); work in flight goes on."""
        if not self._life.closing:
            self._life.set("draining")
            log.info("draining: %d requests in flight", self.inflight)

    async def wait_idle(self, timeout_s: float) -> bool:
        """Wait until nothing is in flight or ``timeout_s`` passes; True when idle."""
        return await self._life.wait_idle(timeout_s)

    async def stop(self) -> None:
        """End the worker thread; whatever is still running fails at once with NotReady."""
        self.begin_drain()
        self._life.set("stopped")
        if self._batcher is not None:
            await asyncio.to_thread(self._batcher.stop)

    def stats(self) -> EngineStats:
        """Tickets active and waiting, open streams, reconstructions, requests in flight."""
        b = self._batcher.stats() if self._batcher is not None else None
        return EngineStats(self.state, b.active if b else 0, b.waiting if b else 0, self._streams,
                           self._reconstructions, self.inflight)

    # ------------------------------------------------------------------ model description

    def model(self, name: str | None = None) -> ServedModel:
        """The handle of a served model: what transports read and ask of it (``service.served_model``).

        Args:
            name: the model's name; None (what every route passes today) is the one loaded model.
        Returns:
            Its ``ServedModel``.
        Raises:
            NotReady while the model is loading; NotFound for a name this server does not serve.
        """
        if self._model is None:
            raise NotReady("the model is loading", self.settings.retry_after_s)
        if name is not None and name != self._model.name:
            raise NotFound(f"model: expected {self._model.name!r} (the model served here), got {name[:40]!r}")
        return self._model

    def model_info(self) -> dict:
        """What ``GET /model`` and ``GetModelInfo`` return (API.md), plus the service's limits (with the
        stream capacity in force and the frames a stream's step commits)."""
        info = self.model().info()
        info["limits"].update(stream_frames_per_step=self.stream_frames_per_step,
                              stream_capacity=self.capacity.streams if self.capacity else None)
        return info

    def example_generate_request(self, frames: int = 4) -> dict:
        """A valid ``POST /generate`` body for the loaded model (its mean pose, walking forward)."""
        return self.model().example_generate_request(frames)

    def example_reconstruct_request(self, frames: int | None = None) -> dict:
        """A valid ``POST /reconstruct`` body: the mean pose with the second half of the joints missing."""
        return self.model().example_reconstruct_request(frames)

    # ------------------------------------------------------------------ admission

    def require_ready(self) -> None:
        """NotReady (503 / UNAVAILABLE) unless the engine takes work now."""
        if not self.ready:
            self.metrics.rejected.labels("not_ready").inc()
            why = "the service is draining" if self._life.closing else "the model is loading"
            raise NotReady(why, self.settings.retry_after_s)

    def _gauges(self, active: int, waiting: int) -> None:
        self.metrics.active_jobs.set(active)
        self.metrics.queue_depth.set(waiting)

    def seed_of(self, session_id: str, seed: int | None) -> int:
        """The request's seed: as given, else ``seed_for(session_id)``."""
        return int(seed) if seed is not None else int(seed_for(session_id))

    def _submit(self, ticket: Ticket) -> None:
        try:
            self._batcher.submit(ticket)
        except CapacityExceeded:
            self.metrics.rejected.labels("capacity").inc()
            raise

    def _deadline(self, timeout_s: float | None) -> float:
        t = self.settings.request_timeout_s if timeout_s is None else min(timeout_s, self.settings.request_timeout_s)
        return time.monotonic() + max(t, 0.0)

    async def _run(self, ticket: Ticket) -> tuple[list[Frames], Done]:
        """Submit a unary ticket and await its end: (the frames sent, the Done event). Raises its
        error; cancelling the awaiting task takes the ticket out of the batch at once."""
        self._submit(ticket)
        chunks: list[Frames] = []
        try:
            while True:
                event = await ticket.next_event()
                if isinstance(event, Frames):
                    chunks.append(event)
                elif isinstance(event, Done):
                    return chunks, event
                else:
                    raise event.error
        finally:
            self._batcher.cancel(ticket)  # no-op when finished; frees the slot when cancelled

    @property
    def stream_frames_per_step(self) -> int:
        """Frames a stream's step commits (settings.stream_frames_per_step, 0: the bundle's; at most T_p)."""
        m = self.bundle.manifest
        k = self.settings.stream_frames_per_step or m.frames_per_step
        return max(1, min(k, m.horizon_frames))

    def stream_lookahead(self, asked: int | None) -> int:
        """The look-ahead a stream runs with: the client's, else -1 (prefetch) or 0 by settings.stream_prefetch."""
        if asked is not None:
            return asked
        return -1 if self.settings.stream_prefetch else 0

    def _job(self, spec: GenerateSpec, seed: int, streaming: bool) -> GenerationJob:
        """The request's job: it gives its frames out with their roots and, when the spec (or the
        bundle) asks, with planted heels pinned, on the batcher's worker thread."""
        return GenerationJob(
            self.bundle.manifest, spec.history_poses, spec.history_controls, spec.controls, seed=seed,
            sampler=spec.sampler, streaming=streaming,
            frames_per_step=self.stream_frames_per_step if streaming else None,
            lookahead=self.stream_lookahead(spec.lookahead) if streaming else 0, keep_frames=False,
            foot_lock=spec.foot_lock,
        )

    # ------------------------------------------------------------------ generation

    async def generate(self, spec: GenerateSpec, timeout_s: float | None = None) -> Generation:
        """Generate ``len(spec.controls)`` frames; batched with every other job in flight.

        Args:
            spec: a validated request (``GenerateRequest.to_spec``).
            timeout_s: the caller's deadline in seconds (the settings' request_timeout_s caps it).
        Returns:
            Generation with frames (N, P) and trajectory (N, 3).
        Raises:
            NotReady, CapacityExceeded, DeadlineExceeded, InternalError. Cancelling the awaiting
            task (a client that went away) takes the job out of the batch at once.
        """
        self.require_ready()
        with self._life.in_flight():
            return await self._generate(spec, timeout_s)

    async def _generate(self, spec: GenerateSpec, timeout_s: float | None) -> Generation:
        seed = self.seed_of(spec.session_id, spec.seed)
        job = self._job(spec, seed, streaming=False)
        ticket = GenerationTicket(job, deadline=self._deadline(timeout_s), label=spec.session_id)
        chunks, _ = await self._run(ticket)
        if chunks:
            frames, trajectory = np.concatenate([c.frames for c in chunks]), np.concatenate([c.roots for c in chunks])
        else:
            frames, trajectory = np.zeros((0, self.bundle.manifest.pose_dim), np.float32), np.zeros((0, 3), np.float32)
        return Generation(spec.session_id, frames, trajectory, seed, spec.sampler)

    @contextlib.asynccontextmanager
    async def open_stream(self, spec: GenerateSpec, timeout_s: float | None = None) -> AsyncIterator[GenerationStream]:
        """A streaming generation that lives as long as the ``async with`` block.

        Raises NotReady or CapacityExceeded (the stream capacity open, or no slot in the queue).
        Leaving the block (half-close done, error or cancellation) frees the slot at once.
        """
        self.require_ready()
        s = self.settings
        if self._streams >= self.capacity.streams:
            self.metrics.rejected.labels("capacity").inc()
            raise CapacityExceeded(f"at capacity: {self._streams} streams open, this server's real-time capacity "
                                   f"({self.capacity.source}); retry after {s.retry_after_s} s", s.retry_after_s)
        seed = self.seed_of(spec.session_id, spec.seed)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        job = self._job(spec, seed, streaming=True)
        ticket = StreamTicket(job, deadline=deadline, idle_timeout=s.stream_idle_timeout_s, label=spec.session_id)
        self._submit(ticket)
        self._streams += 1
        self.metrics.active_streams.set(self._streams)
        try:
            with self._life.in_flight():
                yield GenerationStream(self._batcher, ticket, spec, seed, s.max_stream_pending, s.retry_after_s,
                                       foot_lock=job.foot_lock is not None)
        finally:
            self._batcher.cancel(ticket)
            self._streams -= 1
            self.metrics.active_streams.set(self._streams)

    # ------------------------------------------------------------------ reconstruction

    async def reconstruct(self, spec: ReconstructSpec, timeout_s: float | None = None) -> Reconstruction:
        """Fill the missing joints and frames: rounds of generation jobs, batched with all other work.

        Reconstructions share the batcher's slots (``max_active_jobs``, ``max_queue``) with
        generations and streams. Raises NotReady (also when the engine stops under it),
        CapacityExceeded, DeadlineExceeded, InternalError; cancelling the awaiting task takes it
        out of the batch at once.
        """
        self.require_ready()
        seed = self.seed_of(spec.session_id, spec.seed)
        task = ReconstructionTask(self.bundle, spec.poses.copy(), spec.controls, spec.method, make_rng(seed),
                                  spec.sampler, None)
        ticket = ReconstructionTicket(task, deadline=self._deadline(timeout_s), label=spec.session_id)
        self._reconstructions += 1
        self.metrics.reconstructions.set(self._reconstructions)
        try:
            with self._life.in_flight():
                _, done = await self._run(ticket)
        finally:
            self._reconstructions -= 1
            self.metrics.reconstructions.set(self._reconstructions)
        poses, filled = done.result
        return Reconstruction(spec.session_id, poses, filled, seed, spec.sampler)

    # ------------------------------------------------------------------ warm-up

    def _warmup_spec(self) -> GenerateSpec:
        body = {**self._model.example_generate_request(frames=2), "session_id": "warmup"}
        return GenerateRequest.model_validate(body).to_spec(self._model.limits)
