"""Measured proposals for code owned by others (section ``proposals``; nothing here is installed).

Each proposal is a candidate implementation kept beside the benchmark, patched in only for the
measurement (and restored), so the report can show its gain with the same harness and the owner
can adopt it or not:

- ``reuse_context``: ``model.runtime.rollout._concat_context`` copies every job's encoder context
  (cross-attention K/V, 2 x (1, L, H, M, Dh) per job) into a fresh batch array at every decoder
  call. When the rows are the encoder's own batch output in order (requests that started
  together: the common case under load), the batch array already exists: return it instead
  of copying. The A/B alternates the original and the candidate tick by tick on the same jobs
  (identical outputs are checked), so a drift of the machine hits both alike.
- ``stream_lookahead``: ``service.engine.Engine._job`` opens every stream with the runtime's
  ``lookahead = 0``, so a client sending one control per frame gets one autoregressive step (an
  encoder call and a whole reverse diffusion) per frame, whatever ``frames_per_step`` says.
  With ``lookahead = 1`` a stream waits for the next control (50 ms at 20 Hz) and each step
  commits two frames: half the model work per frame, one frame period more latency for every
  other frame. Measured on a live ``modiff serve`` whose engine is patched at start-up
  (``python -m bench.proposals serve``), against the unpatched server, alternating.
- ``batchers``: the engine runs every model call on one worker thread, so with one onnxruntime
  thread the model never uses more than one core, and with two its parallel regions stall on the
  core that the event loop, gRPC and the clients also need. ``MultiBatcher`` runs K workers (each
  its own ``service.batcher.Batcher`` over the same onnxruntime sessions, which are safe to call
  concurrently and release the GIL), routing each new job to the least loaded one: inter-request
  parallelism instead of intra-op parallelism.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from bench.stats import median

log = logging.getLogger(__name__)


def concat_context_reuse(contexts: list[dict[str, np.ndarray]], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Candidate ``_concat_context``: no copy when the rows are consecutive rows of one batch array."""
    if len(contexts) == 1:
        return contexts[0]
    out = {}
    for n in names:
        parts = [c[n] for c in contexts]
        base = parts[0].base
        if (base is not None and base.ndim == parts[0].ndim and base.shape[0] == len(parts)
                and all(p.base is base and p.shape[0] == 1 for p in parts)
                and all(p.ctypes.data == base.ctypes.data + i * base.strides[0] for i, p in enumerate(parts))):
            out[n] = base
        else:
            out[n] = np.concatenate(parts, axis=0)
    return out


def ab_reuse_context(bundle_dir, sampler: str, steps: int, sessions: int, threads: int, ar_steps: int = 1) -> dict:
    """Decoder-tick time with the original ``_concat_context`` and with ``concat_context_reuse``."""
    import model.runtime.rollout as R
    from bench.sampling import request_inputs
    from model.runtime.bundle import load_bundle
    from model.runtime.samplers import SamplerSpec

    bundle = load_bundle(bundle_dir, threads, 1)
    m = bundle.manifest
    hp, hc, ctrl = request_inputs(m, ar_steps)
    jobs = [R.GenerationJob(m, hp, hc, ctrl, seed=i, sampler=SamplerSpec(sampler, steps), frames_per_step=1)
            for i in range(sessions)]
    orig = R._concat_context
    times = {"original": [], "candidate": []}
    k = 0
    same = None
    try:
        while any(j.phase in (R.Phase.ENCODE, R.Phase.DENOISE) for j in jobs):
            encoding = any(j.phase is R.Phase.ENCODE for j in jobs)
            cand = k % 2 == 1
            R._concat_context = concat_context_reuse if cand else orig
            t0 = time.perf_counter()
            R.tick(bundle, jobs)
            dt = time.perf_counter() - t0
            R._concat_context = orig
            den = [j for j in jobs if j.phase is R.Phase.DENOISE]
            if same is None and den:  # the candidate gives the very arrays the original builds
                ctxs, names = [j.context for j in den], bundle.context_inputs
                x, y = orig(ctxs, names), concat_context_reuse(ctxs, names)
                same = all(np.array_equal(x[n], y[n]) for n in names)
            if not encoding:
                times["candidate" if cand else "original"].append(dt)
            k += 1
    finally:
        R._concat_context = orig
    a, b = median(times["original"]), median(times["candidate"])
    return {"proposal": "reuse_context", "file": "model/runtime/rollout.py", "function": "_concat_context",
            "bundle": str(getattr(bundle_dir, "name", bundle_dir)), "sampler": f"{sampler}:{steps}", "sessions": sessions,
            "ticks": {k_: len(v) for k_, v in times.items()}, "original_ms": a * 1e3, "candidate_ms": b * 1e3,
            "speedup": a / b if b else float("nan"), "identical_context": bool(same)}


# ---------------------------------------------------------------------------------------------- streams

class MultiBatcher:
    """K ``service.batcher.Batcher`` workers behind the one Batcher interface the engine uses."""

    workers = 2  # set before the engine starts

    def __init__(self, bundle, tick, *, max_active: int, max_queue: int, max_rows: int, retry_after_s: int = 1,
                 on_frames=None, on_gauges=None) -> None:
        from service.batcher import Batcher

        k = max(1, int(self.workers))
        self._gauge_parts = [(0, 0)] * k
        self._on_gauges = on_gauges or (lambda a, w: None)

        def gauges_of(i):
            def cb(active, waiting):
                self._gauge_parts[i] = (active, waiting)
                self._on_gauges(sum(a for a, _ in self._gauge_parts), sum(w for _, w in self._gauge_parts))
            return cb

        self._batchers = [Batcher(bundle, tick, max_active=-(-max_active // k), max_queue=-(-max_queue // k),
                                  max_rows=max_rows, retry_after_s=retry_after_s, on_frames=on_frames,
                                  on_gauges=gauges_of(i)) for i in range(k)]

    def start(self) -> None:
        for b in self._batchers:
            b.start()

    def stop(self, timeout: float = 5.0) -> None:
        for b in self._batchers:
            b.stop(timeout)

    def _load(self, b) -> int:
        return len(b._active) + len(b._waiting)  # unlocked read: a routing hint only

    def submit(self, ticket) -> None:
        order = sorted(self._batchers, key=self._load)
        last = None
        for b in order:  # the least loaded first; a full one refuses, the next may take it
            try:
                b.submit(ticket)
                ticket._bench_batcher = b
                return
            except Exception as e:  # CapacityExceeded from this worker
                last = e
        raise last

    def _owner(self, ticket):
        return getattr(ticket, "_bench_batcher", self._batchers[0])

    def push_controls(self, ticket, controls, max_pending: int) -> None:
        self._owner(ticket).push_controls(ticket, controls, max_pending)

    def close_input(self, ticket) -> None:
        self._owner(ticket).close_input(ticket)

    def cancel(self, ticket) -> None:
        self._owner(ticket).cancel(ticket)

    def counts(self) -> tuple[int, int]:
        c = [b.counts() for b in self._batchers]
        return sum(a for a, _ in c), sum(w for _, w in c)


def patched_serve(argv: list[str], stream_lookahead: int, batchers: int = 1) -> int:
    """``modiff serve ARGV`` with streams opened at ``stream_lookahead`` and ``batchers`` workers."""
    import service.engine as E
    from model.runtime.rollout import GenerationJob
    from model.runtime.samplers import SamplerSpec
    from service.errors import InvalidRequest

    if batchers > 1:
        MultiBatcher.workers = batchers
        E.Batcher = MultiBatcher

    def _job(self, spec, seed, streaming):
        try:
            return GenerationJob(
                self.bundle.manifest, spec.history_poses, spec.history_controls, spec.controls,
                seed=seed, sampler=SamplerSpec(spec.sampler.name, spec.sampler.steps), streaming=streaming,
                lookahead=stream_lookahead if streaming else 0,
            )
        except ValueError as e:
            raise InvalidRequest(str(e)) from None

    E.Engine._job = _job
    from modiff.cli import main

    return main(["serve", *argv])


def ab_stream_lookahead(bundle_dir, threads: int, streams: int, seconds: float, rounds: int, lookahead: int = 1) -> dict:
    """Joystick streams (one control per 50 ms) against the original and the candidate server, alternating."""
    from bench.e2e import Server, _client

    trials = {"original": [], "candidate": []}
    for _ in range(rounds):
        for name, launcher in (("original", None), ("candidate", ["-m", "bench.proposals", "serve",
                                                                    "--stream-lookahead", str(lookahead)])):
            with Server(bundle_dir, threads, launcher=launcher) as server:
                _client(["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams", "2",
                         "--seconds", "2", "--chunk", "1"], timeout_s=120)  # warm-up
                cpu0 = server.cpu_s()
                r = _client(["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams",
                             str(streams), "--seconds", str(seconds), "--chunk", "1"], timeout_s=seconds * 6 + 120)
                cpu1 = server.cpu_s()
                r["server_cpu_ms_per_frame"] = ((cpu1 - cpu0) * 1e3 / r["frames"]
                                                if cpu0 is not None and cpu1 is not None and r["frames"] else None)
                trials[name].append(r)
                log.info("stream lookahead A/B, %s: %d streams, p50 %.0f ms, p99 %.0f ms, %.1f server CPU ms/frame",
                         name, streams, r["p50_ms"] or -1, r["p99_ms"] or -1, r["server_cpu_ms_per_frame"] or -1)

    def agg(rs, key):
        vals = [r[key] for r in rs if r.get(key) is not None]
        return median(vals) if vals else None

    out = {"proposal": "stream_lookahead", "file": "service/engine.py", "function": "Engine._job",
           "bundle": str(getattr(bundle_dir, "name", bundle_dir)), "streams": streams, "lookahead": lookahead,
           "trials": trials}
    for name, rs in trials.items():
        for key in ("p50_ms", "p99_ms", "server_cpu_ms_per_frame", "min_stream_fps"):
            out[f"{name}_{key}"] = agg(rs, key)
    a, b = out["original_server_cpu_ms_per_frame"], out["candidate_server_cpu_ms_per_frame"]
    out["cpu_per_frame_ratio"] = a / b if a and b else None
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "serve":
        print("usage: python -m bench.proposals serve [--stream-lookahead K] [--batchers K] [modiff serve options]",
              file=sys.stderr)
        return 2
    ap = argparse.ArgumentParser(prog="python -m bench.proposals serve")
    ap.add_argument("--stream-lookahead", type=int, default=0)
    ap.add_argument("--batchers", type=int, default=1)
    args, rest = ap.parse_known_args(argv[1:])
    return patched_serve(rest, args.stream_lookahead, args.batchers)


if __name__ == "__main__":
    raise SystemExit(main())


def batchers_capacity(bundle_dir, threads: int, workers: int, start: dict, seconds: float, quick: bool = False) -> dict:
    """Stream capacity (both client patterns) of a server with ``workers`` batcher threads."""
    from bench.e2e import Server, _client, ladder_from, stream_search

    out = {"proposal": "batchers", "file": "service/engine.py, service/batcher.py", "function": "Engine.start / Batcher",
           "bundle": str(getattr(bundle_dir, "name", bundle_dir)), "threads": threads, "workers": workers, "streams": []}
    launcher = ["-m", "bench.proposals", "serve", "--batchers", str(workers)]
    with Server(bundle_dir, threads, launcher=launcher) as server:
        _client(["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams", "2",
                 "--seconds", "2", "--chunk", "1"], timeout_s=120)  # warm-up
        for chunk in (1, 4):
            pattern = "joystick" if chunk == 1 else f"chunk{chunk}"
            ladder = ladder_from(start.get(pattern), quick)
            out["streams"].append(stream_search(server, bundle_dir, chunk, seconds, ladder, bisect=1 if quick else 3))
    return out
