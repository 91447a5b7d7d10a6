"""One served model on the engine side: its bundle, handle, batcher, stream capacity and counts.

The engine keeps one ``ModelWorker`` per served model. Each has its own ``Batcher`` (model calls
of different networks cannot share a batch), and all batchers draw from one ``Slots`` pool; the
engine admits streams against the capacities of all workers together (``Engine.open_stream``).
"""

from __future__ import annotations

import threading
from typing import Callable

from model.runtime.bundle import Bundle
from model.runtime.rollout import GenerationJob, tick
from service.admission import AdmissionConfig, StreamAdmission, Hooks
from service.batcher import Batcher, Slots
from service.capacity import StreamCapacity, measure_capacity
from service.instrumented import InstrumentedBundle
from service.metrics import Metrics
from service.schemas.generate import GenerateSpec
from service.served_model import ServedModel
from service.settings import Settings


def stream_lookahead(settings: Settings, asked: int | None) -> int:
    """The look-ahead a stream runs with: the client's, else -1 (prefetch) or 0 by settings.stream_prefetch."""
    if asked is not None:
        return asked
    return -1 if settings.stream_prefetch else 0


class ModelWorker:
    """A loaded model and what serves it.

    Args:
        bundle: the loaded bundle.
        settings: the service settings (limits, frames per stream step, prefetch).
        metrics: the service's metrics; this model's series carry its name as the ``model`` label.
        slots: the request slots shared by every model's batcher.
        default: whether requests that name no model go to this one.
        on_limit: called after the live stream limit moved (the engine republishes the stream load).
        probe_lock: held while any model's idle self-benchmark runs (the engine's, one per machine):
            two models measuring at once would each time the other's load.
    """

    def __init__(self, bundle: Bundle, settings: Settings, metrics: Metrics, slots: Slots, default: bool,
                 on_limit: Callable[[], None] = lambda: None, probe_lock: threading.Lock | None = None) -> None:
        self.bundle = bundle
        self.settings = settings
        self.model = ServedModel(bundle, settings, default=default)
        self.name = self.model.name
        self.capacity: StreamCapacity | None = None  # the start-up self-benchmark (or the settings)
        self.streams = 0  # open streams
        self.reconstructions = 0  # reconstructions running or waiting
        s, name, m = settings, self.name, bundle.manifest
        self._probe_lock = probe_lock or threading.Lock()
        self.admission = StreamAdmission(
            name, AdmissionConfig.from_settings(s, float(m.fps)), self.stream_frames_per_step,
            min(s.stream_max_frames_per_step or m.horizon_frames, m.horizon_frames), hooks=Hooks(
                limit=lambda limit, reason: (metrics.stream_capacity.labels(name).set(limit),
                                             metrics.stream_limit_changes.labels(name, reason).inc(), on_limit()),
                ladder=lambda action: metrics.stream_ladder.labels(name, action).inc(),
                window=lambda busy, late, k: (metrics.stream_worker_busy.labels(name).set(busy),
                                              metrics.stream_late_ratio.labels(name).set(late),
                                              metrics.stream_frames_per_step.labels(name).set(k))))
        self._delay = metrics.stream_frame_delay.labels(name)
        self.batcher = Batcher(
            InstrumentedBundle(bundle, metrics, name), tick, max_active=s.max_active_jobs, max_queue=s.max_queue,
            max_rows=s.max_batch_rows, retry_after_s=s.retry_after_s, slots=slots,
            on_frames=metrics.frames.labels(name).inc,
            on_gauges=lambda active, waiting: (metrics.active_jobs.labels(name).set(active),
                                               metrics.queue_depth.labels(name).set(waiting)),
            finish_steps_first=s.finish_steps_first, admission=self.admission, probe=self._probe,
            on_ended=metrics.streams_ended.labels(name).inc,
        )

    def measure_capacity(self) -> StreamCapacity:
        """The self-benchmark (``service.capacity``) of this model alone, at its stream frames per step."""
        s = self.settings
        return measure_capacity(self.bundle, self.bundle.manifest.default_sampler, self.stream_frames_per_step,
                                s.stream_load_target, s.max_streams)

    def _probe(self) -> tuple[int, str] | None:
        """The idle self-benchmark, on the batcher's thread: (streams, what it measured); None when
        another model's is running (this one tries again at its next idle moment)."""
        if not self._probe_lock.acquire(blocking=False):
            return None
        try:
            cap = self.measure_capacity()
        finally:
            self._probe_lock.release()
        return cap.streams, "ms per step by batch rows " + cap.step_text()

    def note_stream_frames(self, delays: list[float]) -> None:
        """A stream's frames went out with these delays after their controls (worker thread)."""
        late_s = self.admission.config.late_s
        late = 0
        for d in delays:
            self._delay.observe(d)
            late += d > late_s
        self.admission.observe_frames(len(delays), late, max(delays, default=0.0))

    @property
    def stream_frames_per_step(self) -> int:
        """Frames a stream's step commits (settings.stream_frames_per_step, 0: the bundle's; at most T_p)."""
        m = self.bundle.manifest
        k = self.settings.stream_frames_per_step or m.frames_per_step
        return max(1, min(k, m.horizon_frames))

    @property
    def limit(self) -> int:
        """The streams of this model alone admitted now (the live limit, ``service.admission``)."""
        return self.admission.limit

    def step_phase(self, seed: int) -> int:
        """A stream's step phase (``GenerationJob(step_phase=)``): its seed modulo the frames per step,
        so streams with different seeds (the bench's, or ones derived from session ids) step in
        different frame periods even when they start together, and a seed repeats its frames."""
        return int(seed) % self.stream_frames_per_step if self.settings.stream_step_phases else 0

    def job(self, spec: GenerateSpec, seed: int, streaming: bool) -> GenerationJob:
        """The request's job: it gives its frames out with their roots and, when the spec (or the
        bundle) asks, with planted heels pinned, on the batcher's worker thread; a styled model's
        job starts in the spec's style and ramps at its changes."""
        job = GenerationJob(
            self.bundle.manifest, spec.history_poses, spec.history_controls, spec.controls, seed=seed,
            sampler=spec.sampler, streaming=streaming,
            frames_per_step=self.stream_frames_per_step if streaming else None,
            lookahead=stream_lookahead(self.settings, spec.lookahead) if streaming else 0, keep_frames=False,
            foot_lock=spec.foot_lock, style=spec.style, step_phase=self.step_phase(seed) if streaming else 0,
        )
        for frame, name in spec.style_changes:
            job.set_style(name, at_frame=frame)
        return job
