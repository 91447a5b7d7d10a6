"""One served model on the engine side: its bundle, handle, batcher, stream capacity and counts.

The engine keeps one ``ModelWorker`` per served model. Each has its own ``Batcher`` (model calls
of different networks cannot share a batch), and all batchers draw from one ``Slots`` pool; the
engine admits streams against the capacities of all workers together (``Engine.open_stream``).
"""

from __future__ import annotations

from model.runtime.bundle import Bundle
from model.runtime.rollout import GenerationJob, tick
from service.batcher import Batcher, Slots
from service.capacity import StreamCapacity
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
    """

    def __init__(self, bundle: Bundle, settings: Settings, metrics: Metrics, slots: Slots, default: bool) -> None:
        self.bundle = bundle
        self.settings = settings
        self.model = ServedModel(bundle, settings, default=default)
        self.name = self.model.name
        self.capacity: StreamCapacity | None = None  # set by the engine's start-up
        self.streams = 0  # open streams
        self.reconstructions = 0  # reconstructions running or waiting
        s, name = settings, self.name
        self.batcher = Batcher(
            InstrumentedBundle(bundle, metrics, name), tick, max_active=s.max_active_jobs, max_queue=s.max_queue,
            max_rows=s.max_batch_rows, retry_after_s=s.retry_after_s, slots=slots,
            on_frames=metrics.frames.labels(name).inc,
            on_gauges=lambda active, waiting: (metrics.active_jobs.labels(name).set(active),
                                               metrics.queue_depth.labels(name).set(waiting)),
        )

    @property
    def stream_frames_per_step(self) -> int:
        """Frames a stream's step commits (settings.stream_frames_per_step, 0: the bundle's; at most T_p)."""
        m = self.bundle.manifest
        k = self.settings.stream_frames_per_step or m.frames_per_step
        return max(1, min(k, m.horizon_frames))

    @property
    def load(self) -> float:
        """The share of the machine this model's open streams take (streams / its capacity alone)."""
        cap = self.capacity.streams if self.capacity is not None else 0
        return self.streams / cap if cap else (1.0 if self.streams else 0.0)

    def job(self, spec: GenerateSpec, seed: int, streaming: bool) -> GenerationJob:
        """The request's job: it gives its frames out with their roots and, when the spec (or the
        bundle) asks, with planted heels pinned, on the batcher's worker thread; a styled model's
        job starts in the spec's style and ramps at its changes."""
        job = GenerationJob(
            self.bundle.manifest, spec.history_poses, spec.history_controls, spec.controls, seed=seed,
            sampler=spec.sampler, streaming=streaming,
            frames_per_step=self.stream_frames_per_step if streaming else None,
            lookahead=stream_lookahead(self.settings, spec.lookahead) if streaming else 0, keep_frames=False,
            foot_lock=spec.foot_lock, style=spec.style,
        )
        for frame, name in spec.style_changes:
            job.set_style(name, at_frame=frame)
        return job
