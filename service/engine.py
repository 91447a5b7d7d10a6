"""The one engine both transports call: lifecycle, the served models, admission, the requests.

REST routes, the WebSocket and the gRPC servicer look up the model a request names
(``Engine.model(name)``, a ``ServedModel``; none: the default model), validate the request into a
spec against its limits (``service.schemas``; the spec records the model) and hand it here. Each
served model has a ``ModelWorker`` (``service.model_worker``) with its own ``Batcher``: every
request becomes a ticket of its model's batcher (``service.tickets``): a generation or a stream
is one ``GenerationJob``, a reconstruction is rounds of them; a batcher's worker thread is the
only place that runs that model's calls, batching all of them together, and where a job gives
its frames out with their roots and, when asked, planted heels pinned (the foot lock). Results
come back to the event loop through the ticket's queue. Nothing here blocks the event loop, and
nothing imports torch.

The models share the machine, so admission counts them together: the batchers draw their request
slots from one pool (``max_active_jobs + max_queue`` in all), and a stream is admitted while the
open streams of all models, each counted as the share of the machine its model's live limit
gives it (1 / limit alone), fit in one machine. Each limit starts from the model's start-up
self-benchmark and then follows what its worker achieves (``service.admission``: the busy share
of its thread and how late its stream frames go out), and the same controller runs the overload
ladder (stop admitting, raise frames per step, end the newest streams) on the worker's thread.

Lifecycle (``service.lifecycle``): ``start()`` loads the bundles and warms them (in a thread),
then flips ``ready``; ``begin_drain()`` turns new work away (503 / UNAVAILABLE) while in-flight
work continues; ``wait_idle(grace)`` waits for it; ``stop()`` ends the workers, and whatever was
still running gets NotReady (503 / UNAVAILABLE) at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import AsyncIterator, Callable, Sequence

import numpy as np

from model.runtime.bundle import Bundle, BundleError, load_bundle, resolve_bundle
from model.runtime.reconstruction import ReconstructionTask
from model.runtime.rollout import make_rng, seed_for
from model.runtime.samplers import SamplerSpec
from service.batcher import Slots
from service.capacity import StreamCapacity
from service.errors import CapacityExceeded, NotFound, NotReady
from service.lifecycle import Lifecycle
from service.metrics import NO_MODEL, Metrics, note_request_model
from service.model_info import model_name
from service.model_worker import ModelWorker, stream_lookahead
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
        settings: the service settings (limits, threads, the bundles to serve).
        metrics: where to record; a fresh registry by default.
        bundle: an already loaded bundle to serve alone (tests).
        bundles: already loaded bundles to serve together (tests); the default is settings.default_model's,
            else the one whose directory is called ``default``, else the first.
        By default ``start()`` loads settings.bundle_paths().
    """

    def __init__(self, settings: Settings, metrics: Metrics | None = None, bundle: Bundle | None = None,
                 bundles: Sequence[Bundle] | None = None) -> None:
        self.settings = settings
        self.metrics = metrics or Metrics()
        self._given: list[Bundle] | None = list(bundles) if bundles is not None else ([bundle] if bundle else None)
        self._workers: list[ModelWorker] = []
        self._default: ModelWorker | None = None
        self._slots = Slots(settings.max_active_jobs + settings.max_queue)
        self._probe_lock = threading.Lock()  # one idle self-benchmark at a time on this machine
        self._life = Lifecycle()
        self._life.on_serving_change(lambda ready: self.metrics.ready.set(1 if ready else 0))
        self._start_lock: asyncio.Lock | None = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def state(self) -> str:
        """created -> loading -> ready -> draining -> stopped."""
        return self._life.state

    @property
    def ready(self) -> bool:
        """True while the models are loaded and warm and the service is not draining."""
        return self._life.ready

    @property
    def inflight(self) -> int:
        """Requests (generations, streams, reconstructions) being served now."""
        return self._life.inflight

    @property
    def bundle(self) -> Bundle | None:
        """The default model's bundle (None until loaded)."""
        return None if self._default is None else self._default.bundle

    @property
    def capacity(self) -> StreamCapacity | None:
        """The default model's stream capacity, alone on the machine (None until measured)."""
        return None if self._default is None else self._default.capacity

    @property
    def limits(self) -> ModelLimits | None:
        """What request validation checks against for the default model; None until it is loaded."""
        return None if self._default is None else self._default.model.limits

    def on_serving_change(self, callback: Callable[[bool], None]) -> None:
        """Call ``callback(serving)`` now and whenever readiness flips (the gRPC health service uses it)."""
        self._life.on_serving_change(callback)

    async def start(self) -> None:
        """Load (unless given) and warm the bundles off the event loop, start the workers, flip ready.

        Idempotent: a second call (the HTTP lifespan beside ``modiff serve``) returns at once.
        Raises ``BundleError`` when a named bundle cannot be loaded, when two served models share a
        name, when ``default_model`` names none of them, or when no shipped bundle loads.
        """
        if self._start_lock is None:
            self._start_lock = asyncio.Lock()
        async with self._start_lock:
            if self.state != "created":
                return
            self._life.set("loading")
            s = self.settings
            bundles = self._given if self._given is not None else await asyncio.to_thread(self._load_bundles)
            default = self._default_bundle(bundles)
            for b in bundles:
                worker = ModelWorker(b, s, self.metrics, self._slots, default=b is default,
                                     on_limit=lambda: self.metrics.stream_load.set(self.stream_load),
                                     probe_lock=self._probe_lock)
                self._workers.append(worker)
                if b is default:
                    self._default = worker
                m = worker.model
                self.metrics.add_model(m.name, m.version, m.default, m.license)
            for worker in self._workers:
                worker.batcher.start()
                if s.warmup:
                    t0 = time.perf_counter()
                    await self._generate(worker, self._warmup_spec(worker), timeout_s=None)
                    log.info("warm-up generation of %s took %.3f s", worker.name, time.perf_counter() - t0)
                worker.capacity = await self._stream_capacity(worker)
                worker.admission.start(worker.capacity.streams, worker.capacity.source,
                                       f"start-up {worker.capacity.source}: {worker.capacity.streams}")
            self._life.set("ready")
            for worker in self._workers:
                m = worker.bundle.manifest
                log.info("engine ready: %s %s%s from %s (T_h=%d, T_p=%d, P=%d, styles: %s, license %s)",
                         worker.name, worker.model.version, " (default)" if worker is self._default else "",
                         worker.bundle.path, m.history_frames, m.horizon_frames, m.pose_dim,
                         ", ".join(worker.model.styles) or "none", worker.model.license)

    def _load_bundles(self) -> list[Bundle]:
        """settings.bundle_paths(), loaded: a named bundle must load (BundleError naming it); of the
        shipped ones, one that cannot load here (or repeats a served model's name) is left out with
        a warning."""
        s = self.settings
        named = s.bundles_named()
        loaded: list[Bundle] = []
        for path in s.bundle_paths():
            try:
                b = load_bundle(path, s.intra_op_threads, s.inter_op_threads, s.row_split, s.precision_fallback)
                self._check_unique(b, loaded)
            except BundleError as e:
                if named:
                    e.bundle_path = path  # the process names it (service.server)
                    raise
                log.warning("leaving the shipped bundle %s out: %s", path.name, e)
                continue
            loaded.append(b)
        if not loaded:
            raise BundleError("no shipped bundle could be loaded on this machine (see the warnings above)")
        return loaded

    @staticmethod
    def _check_unique(bundle: Bundle, loaded: list[Bundle]) -> None:
        """BundleError when the bundle's model name or directory name is a served model's already."""
        name = model_name(bundle.manifest)
        for other in loaded:
            taken = {model_name(other.manifest), other.path.name}
            if name in taken or bundle.path.name in taken:
                raise BundleError(f"its model {name!r} (directory {bundle.path.name!r}) has the name of the model "
                                  f"served from {other.path}; give one of them another name")

    def _default_bundle(self, bundles: list[Bundle]) -> Bundle:
        """settings.default_model's bundle, else the one whose directory is called default, else the first."""
        want = self.settings.default_model
        if want is None:
            return next((b for b in bundles if b.path.name == "default"), bundles[0])
        path = resolve_bundle(want)
        for b in bundles:
            if want in (model_name(b.manifest), b.path.name) or Path(b.path).resolve() == path.resolve():
                return b
        served = [model_name(b.manifest) for b in bundles]
        raise BundleError(f"default_model: {want!r} is not one of the served models {served}")

    async def _stream_capacity(self, worker: ModelWorker) -> StreamCapacity:
        """settings.stream_capacity, or (0) the self-benchmark of ``service.capacity``: the streams of
        this model alone the machine serves in real time."""
        s = self.settings
        if s.stream_capacity:
            return StreamCapacity(min(s.stream_capacity, s.max_streams), "settings", {})
        t0 = time.perf_counter()
        k = worker.stream_frames_per_step
        cap = await asyncio.to_thread(worker.measure_capacity)
        log.info("stream capacity of %s: %d (self-benchmark in %.2f s: %s ms per step by batch rows; %d frames per "
                 "step, load target %.2f, max_streams %d)", worker.name, cap.streams, time.perf_counter() - t0,
                 cap.step_text(), k, s.stream_load_target, s.max_streams)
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
        """End the worker threads; whatever is still running fails at once with NotReady."""
        self.begin_drain()
        self._life.set("stopped")
        for worker in self._workers:
            await asyncio.to_thread(worker.batcher.stop)

    def stats(self) -> EngineStats:
        """Tickets active and waiting, open streams, reconstructions, requests in flight (all models)."""
        active = waiting = 0
        for w in self._workers:
            b = w.batcher.stats()
            active, waiting = active + b.active, waiting + b.waiting
        return EngineStats(self.state, active, waiting, sum(w.streams for w in self._workers),
                           sum(w.reconstructions for w in self._workers), self.inflight)

    # ------------------------------------------------------------------ the served models

    def model(self, name: str | None = None) -> ServedModel:
        """The handle of a served model: what transports read and ask of it (``service.served_model``).

        Args:
            name: a model's name or its bundle's (``GET /v1/models``); None is the default model.
        Returns:
            Its ``ServedModel`` (also recorded as the current request's model, for the metrics).
        Raises:
            NotReady while the models are loading; NotFound naming the served models for any other name.
        """
        worker = self._worker(name)
        note_request_model(worker.name)
        return worker.model

    def models(self) -> list[ServedModel]:
        """Every served model's handle, in the order they were loaded (settings.bundle_paths())."""
        self._require_loaded()
        return [w.model for w in self._workers]

    def _require_loaded(self) -> None:
        if self._default is None:
            raise NotReady("the model is loading", self.settings.retry_after_s)

    def _worker(self, name: str | None) -> ModelWorker:
        self._require_loaded()
        if name is None or name == "":
            return self._default
        for w in self._workers:
            if w.model.answers_to(name):
                return w
        served = ", ".join(repr(w.name) + (f" (bundle {w.model.bundle_name!r})" if w.model.bundle_name != w.name else "")
                           for w in self._workers)
        if len(self._workers) == 1:
            raise NotFound(f"model: expected {self._default.name!r} (the model served here), got {name[:40]!r}")
        raise NotFound(f"model: expected one of the models served here: {served}; got {name[:40]!r}")

    def model_info(self, name: str | None = None) -> dict:
        """What ``GET /model`` / ``GET /v1/models/{name}`` and ``GetModelInfo`` return (API.md), plus the
        service's limits (with this model's stream capacity alone and the frames a stream's step commits)."""
        worker = self._worker(name)
        note_request_model(worker.name)
        info = worker.model.info()
        info["limits"].update(stream_frames_per_step=worker.stream_frames_per_step,
                              stream_capacity=worker.limit if worker.capacity else None)
        return info

    def models_info(self) -> list[dict]:
        """``GET /v1/models``: every served model's ``model_info``."""
        self._require_loaded()
        return [self.model_info(w.name) for w in self._workers]

    def example_generate_request(self, frames: int = 4) -> dict:
        """A valid ``POST /generate`` body for the default model (its mean pose, walking forward)."""
        return self.model().example_generate_request(frames)

    def example_reconstruct_request(self, frames: int | None = None) -> dict:
        """A valid ``POST /reconstruct`` body: the mean pose with the second half of the joints missing."""
        return self.model().example_reconstruct_request(frames)

    @property
    def stream_frames_per_step(self) -> int:
        """Frames a stream's step of the default model commits (``ModelWorker.stream_frames_per_step``)."""
        self._require_loaded()
        return self._default.stream_frames_per_step

    def stream_frames_per_step_of(self, name: str | None) -> int:
        """Frames a stream's step of model ``name`` commits."""
        return self._worker(name).stream_frames_per_step

    def stream_lookahead(self, asked: int | None) -> int:
        """The look-ahead a stream runs with (``model_worker.stream_lookahead``)."""
        return stream_lookahead(self.settings, asked)

    @property
    def stream_load(self) -> float:
        """The share of the machine's real-time stream capacity the open streams of all models take."""
        return float(self._load())

    def stream_health(self) -> list[dict]:
        """Each model's live stream limit, why it last moved, the ladder's level and the open streams
        (``GET /healthz``); empty until the models are loaded."""
        return [{"model": w.name, "open": w.streams, **w.admission.snapshot()} for w in self._workers
                if w.capacity is not None]

    def _load(self) -> Fraction:
        total = Fraction(0)
        for w in self._workers:
            if w.streams:
                cap = w.limit
                total += Fraction(w.streams, cap) if cap else Fraction(1)
        return total

    # ------------------------------------------------------------------ admission

    def require_ready(self) -> None:
        """NotReady (503 / UNAVAILABLE) unless the engine takes work now."""
        if not self.ready:
            self.metrics.rejected.labels("not_ready", NO_MODEL).inc()
            why = "the service is draining" if self._life.closing else "the model is loading"
            raise NotReady(why, self.settings.retry_after_s)

    def seed_of(self, session_id: str, seed: int | None) -> int:
        """The request's seed: as given, else ``seed_for(session_id)``."""
        return int(seed) if seed is not None else int(seed_for(session_id))

    def _submit(self, worker: ModelWorker, ticket: Ticket) -> None:
        try:
            worker.batcher.submit(ticket)
        except CapacityExceeded:
            self.metrics.rejected.labels("capacity", worker.name).inc()
            raise

    def _deadline(self, timeout_s: float | None) -> float:
        t = self.settings.request_timeout_s if timeout_s is None else min(timeout_s, self.settings.request_timeout_s)
        return time.monotonic() + max(t, 0.0)

    async def _run(self, worker: ModelWorker, ticket: Ticket) -> tuple[list[Frames], Done]:
        """Submit a unary ticket and await its end: (the frames sent, the Done event). Raises its
        error; cancelling the awaiting task takes the ticket out of the batch at once."""
        self._submit(worker, ticket)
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
            worker.batcher.cancel(ticket)  # no-op when finished; frees the slot when cancelled

    # ------------------------------------------------------------------ generation

    async def generate(self, spec: GenerateSpec, timeout_s: float | None = None) -> Generation:
        """Generate ``len(spec.controls)`` frames on the spec's model; batched with every other job of it.

        Args:
            spec: a validated request (``GenerateRequest.to_spec``, against its model's limits).
            timeout_s: the caller's deadline in seconds (the settings' request_timeout_s caps it).
        Returns:
            Generation with frames (N, P) and trajectory (N, 3).
        Raises:
            NotReady, CapacityExceeded, DeadlineExceeded, InternalError. Cancelling the awaiting
            task (a client that went away) takes the job out of the batch at once.
        """
        self.require_ready()
        worker = self._worker(spec.model)
        with self._life.in_flight():
            return await self._generate(worker, spec, timeout_s)

    async def _generate(self, worker: ModelWorker, spec: GenerateSpec, timeout_s: float | None) -> Generation:
        seed = self.seed_of(spec.session_id, spec.seed)
        job = worker.job(spec, seed, streaming=False)
        ticket = GenerationTicket(job, deadline=self._deadline(timeout_s), label=spec.session_id)
        chunks, _ = await self._run(worker, ticket)
        if chunks:
            frames, trajectory = np.concatenate([c.frames for c in chunks]), np.concatenate([c.roots for c in chunks])
        else:
            frames, trajectory = np.zeros((0, worker.bundle.manifest.pose_dim), np.float32), np.zeros((0, 3), np.float32)
        return Generation(spec.session_id, frames, trajectory, seed, spec.sampler)

    @contextlib.asynccontextmanager
    async def open_stream(self, spec: GenerateSpec, timeout_s: float | None = None) -> AsyncIterator[GenerationStream]:
        """A streaming generation on the spec's model that lives as long as the ``async with`` block.

        Raises NotReady or CapacityExceeded (the streams of all models fill the machine's real-time
        capacity, max_streams are open, or no slot in the queue). Leaving the block (half-close
        done, error or cancellation) frees the slot at once.
        """
        self.require_ready()
        s = self.settings
        worker = self._worker(spec.model)
        cap = worker.limit
        open_now = sum(w.streams for w in self._workers)
        if cap == 0 or open_now >= s.max_streams or self._load() + Fraction(1, cap) > 1:
            self.metrics.rejected.labels("capacity", worker.name).inc()
            raise CapacityExceeded(f"at capacity: {open_now} streams open, this server's real-time capacity "
                                   f"({cap} streams of {worker.name!r} alone now, {worker.admission.reason}; the "
                                   f"open streams take {self.stream_load:.0%} of it); retry after {s.retry_after_s} s",
                                   s.retry_after_s)
        seed = self.seed_of(spec.session_id, spec.seed)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        job = worker.job(spec, seed, streaming=True)
        ticket = StreamTicket(job, deadline=deadline, idle_timeout=s.stream_idle_timeout_s, label=spec.session_id,
                              on_frames=worker.note_stream_frames, max_frames_per_step=spec.max_frames_per_step,
                              warmup_frames=int(worker.bundle.manifest.fps))  # its first second
        self._submit(worker, ticket)
        self._set_streams(worker, +1)
        self.metrics.admitted_streams.labels(worker.name).inc()
        try:
            with self._life.in_flight():
                yield GenerationStream(worker.batcher, ticket, spec, seed, s.max_stream_pending, s.retry_after_s,
                                       foot_lock=job.foot_lock is not None)
        finally:
            worker.batcher.cancel(ticket)
            self._set_streams(worker, -1)

    def _set_streams(self, worker: ModelWorker, change: int) -> None:
        worker.streams += change
        self.metrics.active_streams.labels(worker.name).set(worker.streams)
        self.metrics.stream_load.set(self.stream_load)

    # ------------------------------------------------------------------ reconstruction

    async def reconstruct(self, spec: ReconstructSpec, timeout_s: float | None = None) -> Reconstruction:
        """Fill the missing joints and frames on the spec's model: rounds of generation jobs, batched
        with all other work of that model.

        Reconstructions share the slots (``max_active_jobs``, ``max_queue``) with generations and
        streams of every model. Raises NotReady (also when the engine stops under it),
        CapacityExceeded, DeadlineExceeded, InternalError; cancelling the awaiting task takes it
        out of the batch at once.
        """
        self.require_ready()
        worker = self._worker(spec.model)
        seed = self.seed_of(spec.session_id, spec.seed)
        task = ReconstructionTask(worker.bundle, spec.poses.copy(), spec.controls, spec.method, make_rng(seed),
                                  spec.sampler, None)
        ticket = ReconstructionTicket(task, deadline=self._deadline(timeout_s), label=spec.session_id)
        worker.reconstructions += 1
        self.metrics.reconstructions.labels(worker.name).set(worker.reconstructions)
        try:
            with self._life.in_flight():
                _, done = await self._run(worker, ticket)
        finally:
            worker.reconstructions -= 1
            self.metrics.reconstructions.labels(worker.name).set(worker.reconstructions)
        poses, filled = done.result
        return Reconstruction(spec.session_id, poses, filled, seed, spec.sampler)

    # ------------------------------------------------------------------ warm-up

    def _warmup_spec(self, worker: ModelWorker) -> GenerateSpec:
        model = worker.model
        body = {**model.example_generate_request(frames=2), "session_id": "warmup"}
        return GenerateRequest.model_validate(body).to_spec(model.limits)
