"""Measured proposals for code owned by others (section ``proposals``; nothing here is installed).

Each proposal is a candidate implementation kept beside the benchmark, patched in only for the
measurement, so the report can show its gain with the same harness and the owner can adopt it or
not. (Adopted so far: the decoder's context batch kept across calls, now
``model.runtime.rollout._batch_context``, and the per-stream look-ahead, now
``StreamStart.lookahead``, measured in section 5 as the ``joystick-lookahead1`` client.)

- ``batchers``: the engine runs every model call on one worker thread, so with one onnxruntime
  thread the model never uses more than one core, and with two its parallel regions stall on the
  core that the event loop, gRPC and the clients also need. ``MultiBatcher`` runs K workers (each
  its own ``service.batcher.Batcher`` over the same onnxruntime sessions, which are safe to call
  concurrently and release the GIL), routing each new job to the least loaded one: inter-request
  parallelism instead of intra-op parallelism.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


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


def patched_serve(argv: list[str], batchers: int = 1) -> int:
    """``modiff serve ARGV`` with ``batchers`` batcher workers."""
    import service.engine as E

    if batchers > 1:
        MultiBatcher.workers = batchers
        E.Batcher = MultiBatcher
    from modiff.cli import main

    return main(["serve", *argv])


def batchers_capacity(bundle_dir, threads: int, workers: int, start: dict, seconds: float, quick: bool = False) -> dict:
    """Stream capacity (every client pattern of section 5) of a server with ``workers`` batcher threads."""
    from bench.e2e import Server, stream_capacities

    out = {"proposal": "batchers", "file": "service/engine.py, service/batcher.py", "function": "Engine.start / Batcher",
           "bundle": str(getattr(bundle_dir, "name", bundle_dir)), "threads": threads, "workers": workers}
    launcher = ["-m", "bench.proposals", "serve", "--batchers", str(workers)]
    with Server(bundle_dir, threads, launcher=launcher) as server:
        out["streams"] = stream_capacities(server, bundle_dir, seconds, start, quick)
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "serve":
        print("usage: python -m bench.proposals serve [--batchers K] [modiff serve options]",
              file=sys.stderr)
        return 2
    ap = argparse.ArgumentParser(prog="python -m bench.proposals serve")
    ap.add_argument("--batchers", type=int, default=1)
    args, rest = ap.parse_known_args(argv[1:])
    return patched_serve(rest, args.batchers)


if __name__ == "__main__":
    raise SystemExit(main())
