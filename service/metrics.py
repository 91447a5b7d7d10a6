"""Prometheus metrics of the service, all prefixed ``modiff_``.

Each app gets its own ``CollectorRegistry`` (``Metrics()``), so tests and several apps in one
process never share series. Labels are few and bounded: endpoint (a fixed set of names),
outcome (a fixed set of codes), model (the served models' names; ``none`` for a request turned
away before it named one), graph (encoder / decoder); never a session id.

A request's model reaches the transport's counters through ``request_model``: the transport opens
a box for each request (``request_model_box``), and ``Engine.model()`` writes into it the model
the request resolved to.
"""

from __future__ import annotations

import contextlib
from contextvars import ContextVar

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# Rows per model call: powers of two up to the largest sensible batch.
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
# Request latency: from a few ms (cached model info) to minutes (long paper-sampler rollouts).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)
# One encoder or decoder call: 50 us (analytic test graphs) to 1 s (batch 64 on two cores).
CALL_BUCKETS = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)

# A stream frame's delay after its control: on time (0) to seconds behind.
DELAY_BUCKETS = (0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)

CONTENT_TYPE = CONTENT_TYPE_LATEST
NO_MODEL = "none"  # the model label of a request that was turned away before it named a model

_REQUEST_MODEL: ContextVar[dict | None] = ContextVar("modiff_request_model", default=None)


@contextlib.contextmanager
def request_model_box():
    """Open a box for one request's model (a transport, around the request); yields it."""
    box: dict = {}
    token = _REQUEST_MODEL.set(box)
    try:
        yield box
    finally:
        try:
            _REQUEST_MODEL.reset(token)
        except ValueError:  # a streaming call's generator resumed in another context: its box just stays
            pass


def note_request_model(name: str) -> None:
    """Record the model the current request resolved to (no-op outside a request)."""
    box = _REQUEST_MODEL.get()
    if box is not None:
        box["model"] = name


def boxed_model(box: dict) -> str:
    """The model label of a finished request."""
    return box.get("model", NO_MODEL)


class Metrics:
    """The service's series, registered in a registry of their own."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "modiff_requests", "Requests by endpoint (generate, reconstruct, stream, model) and outcome (a status code name)",
            ["transport", "endpoint", "outcome", "model"], registry=r,
        )
        self.request_latency = Histogram(
            "modiff_request_latency_seconds", "Time from a request's arrival to its last byte of answer",
            ["transport", "endpoint", "model"], buckets=LATENCY_BUCKETS, registry=r,
        )
        self.frames = Counter("modiff_frames_generated", "Frames committed by generation jobs (streams included)",
                              ["model"], registry=r)
        self.diffusion_steps = Counter(
            "modiff_diffusion_steps", "Denoising updates executed (one per decoder row)", ["model"], registry=r,
        )
        self.batch_size = Histogram(
            "modiff_batch_size", "Rows per model call", ["model", "graph"], buckets=BATCH_BUCKETS, registry=r,
        )
        self.model_latency = Histogram(
            "modiff_model_call_seconds", "Duration of one onnxruntime call", ["model", "graph"],
            buckets=CALL_BUCKETS, registry=r,
        )
        self.queue_depth = Gauge("modiff_queue_depth", "Generation jobs waiting for a slot", ["model"], registry=r)
        self.active_jobs = Gauge("modiff_active_jobs", "Generation jobs in the batch (streams included)", ["model"],
                                 registry=r)
        self.active_streams = Gauge("modiff_active_streams", "Open StreamGenerate calls", ["model"], registry=r)
        self.stream_capacity = Gauge("modiff_stream_capacity", "Streams of this model alone admitted at once now: the "
                                     "live limit (service.admission; settings.stream_capacity fixes it); the models "
                                     "share the machine", ["model"], registry=r)
        self.stream_limit_changes = Counter("modiff_stream_limit_changes", "Moves of the live stream limit, by why: "
                                            "overloaded, headroom, idle self-benchmark", ["model", "reason"], registry=r)
        self.stream_ladder = Counter("modiff_stream_ladder", "Steps of the overload ladder: not_admitting, "
                                     "raised_frames_per_step, ended_streams and back (admitting, "
                                     "restored_frames_per_step, stopped_ending_streams)", ["model", "action"],
                                     registry=r)
        self.streams_ended = Counter("modiff_streams_ended_overload", "Streams the ladder ended with "
                                     "RESOURCE_EXHAUSTED (the newest first)", ["model"], registry=r)
        self.stream_worker_busy = Gauge("modiff_stream_worker_busy_ratio", "Share of the last admission window the "
                                        "model's worker thread spent working", ["model"], registry=r)
        self.stream_late_ratio = Gauge("modiff_stream_late_frames_ratio", "Share of the last window's stream frames "
                                       "given out later than stream_late_ms after their control", ["model"], registry=r)
        self.stream_frames_per_step = Gauge("modiff_stream_frames_per_step", "Frames a stream's step commits now "
                                            "(raised by the ladder under overload)", ["model"], registry=r)
        self.stream_frame_delay = Histogram("modiff_stream_frame_delay_seconds", "From a stream control's arrival "
                                            "to its frame given out by the worker (0: the frame was ready first)",
                                            ["model"], buckets=DELAY_BUCKETS, registry=r)
        self.stream_load = Gauge("modiff_stream_load", "Share of the machine's real-time stream capacity the open "
                                 "streams of all models take (admission refuses a stream that would pass 1)", registry=r)
        self.reconstructions = Gauge("modiff_active_reconstructions", "Reconstructions running or waiting", ["model"],
                                     registry=r)
        self.rejected = Counter(
            "modiff_rejected", "Requests turned away before any work: capacity or not ready", ["reason", "model"],
            registry=r,
        )
        self.admitted_streams = Counter("modiff_streams_admitted", "Streams admitted", ["model"], registry=r)
        self.model_info = Gauge("modiff_model_info", "A served model (value 1; default=\"true\" for the one requests "
                                "naming none get)", ["name", "version", "default", "license"], registry=r)
        self.ready = Gauge("modiff_ready", "1 while the service accepts work", registry=r)

    def add_model(self, name: str, version: str, default: bool, license: str) -> None:
        """Publish a served model (modiff_model_info) and create its series, so dashboards see zeros."""
        self.model_info.labels(name, version, "true" if default else "false", license).set(1)
        for graph in ("encoder", "decoder"):
            self.batch_size.labels(name, graph)
            self.model_latency.labels(name, graph)
        for series in (self.frames, self.diffusion_steps, self.queue_depth, self.active_jobs, self.active_streams,
                       self.reconstructions, self.admitted_streams, self.streams_ended, self.stream_worker_busy,
                       self.stream_late_ratio, self.stream_frames_per_step, self.stream_frame_delay):
            series.labels(name)

    def observe_call(self, model: str, graph: str, rows: int, seconds: float) -> None:
        """Record one call of ``model``'s ``graph`` ('encoder' or 'decoder') on ``rows`` rows."""
        self.batch_size.labels(model, graph).observe(rows)
        self.model_latency.labels(model, graph).observe(seconds)
        if graph == "decoder":
            self.diffusion_steps.labels(model).inc(rows)

    def exposition(self) -> bytes:
        """The Prometheus text exposition of this registry."""
        return generate_latest(self.registry)
