"""Real-time stream capacity: how many joystick streams the service admits at once.

A stream at ``fps`` frames/s whose steps commit ``K`` frames (the hold policy, ``stream_frames_per_step``)
needs ``fps / K`` autoregressive steps a second. With N streams whose controls arrive at spread
phases (independent clients), about ``N / K`` of them start a step in each frame period, and the
batcher runs those together: one step of a batch of ``ceil(N / K)`` rows, ``T(ceil(N / K))``
seconds of model work (an encoder call, the sampler's decoder calls and the job machinery), every
frame period. The worker may spend the fraction ``stream_load_target`` of each period on it:

    capacity = the largest N with  fps * T(ceil(N / K)) <= stream_load_target

The rest of each period is for the queueing that keeps p99 below one period and for the work the
model time does not see (gRPC, the event loop, building messages); ``stream_load_target`` is
calibrated by ``python -m bench.streams`` on the machine (docs/BENCHMARKS.md, "Real-time streams").

``measure_step_times`` times T(b) with the bundle itself (streaming jobs on the bundle's mean
pose, the minimum of a few repeats per batch size), in well under a second for the shipped
models; ``stream_capacity`` turns the times into N. ``modiff serve`` does both at start-up when
``stream_capacity`` is 0 (``Engine.start``); any other value is taken as it is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from model.runtime.bundle import Bundle
from model.runtime.rollout import GenerationJob, run_to_completion
from model.runtime.samplers import SamplerSpec

REPEATS = 3  # timings per batch size; the minimum is kept (the least disturbed by other work)


@dataclass(frozen=True)
class StreamCapacity:
    """The admitted streams and where the number comes from."""

    streams: int
    source: str  # "settings" or "self-benchmark"
    step_ms: dict[int, float]  # batch rows -> ms of one autoregressive step (self-benchmark only)

    def step_text(self) -> str:
        """The measured step times for a log line: "1: 4.6, 2: 7.5, ..." (ms by batch rows)."""
        return ", ".join(f"{b}: {ms:.1f}" for b, ms in self.step_ms.items())

    def to_dict(self) -> dict:
        return {"streams": self.streams, "source": self.source,
                "step_ms": {str(b): round(ms, 3) for b, ms in self.step_ms.items()}}


def _jobs(bundle: Bundle, rows: int, sampler: SamplerSpec, frames_per_step: int) -> list[GenerationJob]:
    m = bundle.manifest
    norm = m.normalization
    pose = np.asarray(norm.pose_mean, np.float32)[None].repeat(m.history_frames, 0)
    control = np.asarray(norm.control_mean, np.float32)[None].repeat(m.history_frames, 0)
    jobs = [GenerationJob(m, pose, control, seed=i, sampler=sampler, streaming=True, frames_per_step=frames_per_step,
                          keep_frames=False) for i in range(rows)]
    for job in jobs:
        job.push_controls(control[:1])
    return jobs


def measure_step_times(bundle: Bundle, sampler: SamplerSpec, frames_per_step: int, batches: list[int]) -> dict[int, float]:
    """Seconds of one autoregressive step (all its network calls) for each batch size in ``batches``."""
    out: dict[int, float] = {}
    for rows in batches:
        best = math.inf
        for _ in range(REPEATS):
            jobs = _jobs(bundle, rows, sampler, frames_per_step)
            t0 = time.perf_counter()
            run_to_completion(bundle, jobs)
            best = min(best, time.perf_counter() - t0)
        out[rows] = best
    return out


def capacity_from_step_times(step_s: dict[int, float], fps: float, frames_per_step: int, load_target: float,
                             limit: int) -> int:
    """The largest N <= ``limit`` with fps * T(ceil(N / K)) <= load_target (T interpolated linearly
    between measured batch sizes, extrapolated from the last two); 0 when not even one stream fits."""
    sizes = sorted(step_s)
    if not sizes:
        raise ValueError("capacity_from_step_times: no step times")

    def T(b: int) -> float:
        if b in step_s:
            return step_s[b]
        lo = max((s for s in sizes if s < b), default=None)
        hi = min((s for s in sizes if s > b), default=None)
        if lo is None:
            return step_s[hi]
        if hi is None:  # beyond the largest batch measured: the last slope
            hi, lo = lo, max((s for s in sizes if s < lo), default=lo)
            if hi == lo:
                return step_s[hi] * b / hi
        return step_s[lo] + (step_s[hi] - step_s[lo]) * (b - lo) / (hi - lo)

    best = 0
    for n in range(1, limit + 1):
        if fps * T(math.ceil(n / frames_per_step)) <= load_target:
            best = n
        else:
            break
    return best


def measure_capacity(bundle: Bundle, sampler: SamplerSpec, frames_per_step: int, load_target: float,
                     limit: int) -> StreamCapacity:
    """The self-benchmark: step times at batch sizes 1, 2, 4, ... up to ceil(limit / K), then N."""
    fps = float(bundle.manifest.fps)
    top = max(1, math.ceil(limit / frames_per_step))
    batches, b = [], 1
    while b < top:
        batches.append(b)
        b *= 2
    batches.append(top)
    step_s: dict[int, float] = {}
    for rows in batches:  # stop timing once a batch no longer fits: larger ones cannot either
        step_s.update(measure_step_times(bundle, sampler, frames_per_step, [rows]))
        if fps * step_s[rows] > load_target and len(step_s) >= 2:
            break
    step_ms = {b: s * 1e3 for b, s in step_s.items()}
    n = capacity_from_step_times({b: ms / 1e3 for b, ms in step_ms.items()}, fps, frames_per_step, load_target, limit)
    # At least one stream, as long as max_streams allows any: a server too slow (or too busy) for one
    # real-time stream still serves one, late, rather than refusing every client.
    return StreamCapacity(max(n, min(1, limit)), "self-benchmark", step_ms)
