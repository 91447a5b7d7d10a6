"""Prometheus metrics of the service, all prefixed ``modiff_``.

Each app gets its own ``CollectorRegistry`` (``Metrics()``), so tests and several apps in one
process never share series. Labels are few and bounded: endpoint (a fixed set of names),
outcome (a fixed set of codes), model (encoder / decoder); never a session id.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# Rows per model call: powers of two up to the largest sensible batch.
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
# Request latency: from a few ms (cached model info) to minutes (long paper-sampler rollouts).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)
# One encoder or decoder call: 50 us (analytic test graphs) to 1 s (batch 64 on two cores).
CALL_BUCKETS = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """The service's series, registered in a registry of their own."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "modiff_requests", "Requests by endpoint (generate, reconstruct, stream, model) and outcome (a status code name)",
            ["transport", "endpoint", "outcome"], registry=r,
        )
        self.request_latency = Histogram(
            "modiff_request_latency_seconds", "Time from a request's arrival to its last byte of answer",
            ["transport", "endpoint"], buckets=LATENCY_BUCKETS, registry=r,
        )
        self.frames = Counter("modiff_frames_generated", "Frames committed by generation jobs (streams included)", registry=r)
        self.diffusion_steps = Counter(
            "modiff_diffusion_steps", "Denoising updates executed (one per decoder row)", registry=r,
        )
        self.batch_size = Histogram(
            "modiff_batch_size", "Rows per model call", ["model"], buckets=BATCH_BUCKETS, registry=r,
        )
        self.model_latency = Histogram(
            "modiff_model_call_seconds", "Duration of one onnxruntime call", ["model"],
            buckets=CALL_BUCKETS, registry=r,
        )
        self.queue_depth = Gauge("modiff_queue_depth", "Generation jobs waiting for a slot", registry=r)
        self.active_jobs = Gauge("modiff_active_jobs", "Generation jobs in the batch (streams included)", registry=r)
        self.active_streams = Gauge("modiff_active_streams", "Open StreamGenerate calls", registry=r)
        self.stream_capacity = Gauge("modiff_stream_capacity", "Streams admitted at once (settings or the "
                                     "start-up self-benchmark)", registry=r)
        self.reconstructions = Gauge("modiff_active_reconstructions", "Reconstructions running or waiting", registry=r)
        self.rejected = Counter(
            "modiff_rejected", "Requests turned away before any work: capacity or not ready", ["reason"], registry=r,
        )
        self.model_info = Gauge("modiff_model_info", "The loaded model (value 1)", ["name", "version"], registry=r)
        self.ready = Gauge("modiff_ready", "1 while the service accepts work", registry=r)
        for part in ("encoder", "decoder"):  # present from the start, so dashboards see zeros
            self.batch_size.labels(part)
            self.model_latency.labels(part)

    def observe_call(self, part: str, rows: int, seconds: float) -> None:
        """Record one model call of ``rows`` rows (part: 'encoder' or 'decoder')."""
        self.batch_size.labels(part).observe(rows)
        self.model_latency.labels(part).observe(seconds)
        if part == "decoder":
            self.diffusion_steps.inc(rows)

    def set_model(self, name: str, version: str) -> None:
        """Publish the loaded model's name and version as the labels of modiff_model_info."""
        self.model_info.clear()
        self.model_info.labels(name, version).set(1)

    def exposition(self) -> bytes:
        """The Prometheus text exposition of this registry."""
        return generate_latest(self.registry)
