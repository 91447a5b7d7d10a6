"""Section 5: end to end against a live ``modiff serve`` on loopback (docs/BENCHMARKS.md, section 5).

The server is a subprocess (``bench.live.Server.bench``: the stream and job caps raised above the
load so that the model, not a limit, decides); the load runs in a second subprocess
(``python -m bench.e2e client grpc|rest ...``) on the same cores, as a sidecar client would.

- **gRPC streams** (``grpc_streams``): N ``StreamGenerate`` calls sending controls in real time,
  one per 50 ms (``joystick``), the same with ``StreamStart.lookahead = 1``, or 4 per 200 ms
  (``chunk4``), phases spread over the period; frame latency = a frame's receive time minus its
  control's send time, the first second is warm-up. A load passes with no failed call, every
  frame, every stream >= 19.5 frames/s and p99 < 100 ms; ``stream_search`` (``bench.streams``'
  too) steps N up after a pass, down after a failure, until the verdict turns, then bisects.
- **REST** (``rest_load``): C clients posting ``/generate`` (20 frames) back to back.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from bench import REPO
from bench.live import Server, Stream, closed_loop, stream_start_pb, stub
from bench.stats import median, percentile

log = logging.getLogger(__name__)

FPS = 20.0
LATENCY_BUDGET_S = 0.100
MIN_STREAM_FPS = 19.5
STREAM_TARGETS = {"joystick": 32, "chunk4": 48}  # real-time streams at p99 <= 100 ms (issue 14)


def stream_target(pattern: str) -> int:
    """The real-time streams a client pattern must reach (the joystick's for a pattern without its own)."""
    return STREAM_TARGETS.get(pattern, STREAM_TARGETS["joystick"])


def _body(bundle_dir: Path, frames: int) -> dict:
    """A ``/generate`` body of ``frames`` realistic controls (``bench.sampling.request_inputs``)."""
    from bench.sampling import request_inputs
    from model.runtime.bundle import read_manifest

    hp, hc, ctrl = request_inputs(read_manifest(bundle_dir), frames)
    return {"history": {"poses": hp.tolist(), "controls": hc.tolist()}, "controls": ctrl.tolist()}


PATTERNS = ((1, 0), (1, 1), (4, 0))  # (controls per message, StreamStart.lookahead) of each client pattern


def pattern_name(chunk: int, lookahead: int = 0) -> str:
    name = "joystick" if chunk == 1 else f"chunk{chunk}"
    return f"{name}-lookahead{lookahead}" if lookahead else name


async def grpc_streams(target: str, bundle_dir: Path, n: int, seconds: float, chunk: int, lookahead: int = 0,
                       sampler: str | None = None) -> dict:
    """N real-time StreamGenerate calls; latency per frame from its control's send time.
    ``sampler``: "NAME:STEPS" in every StreamStart (default: the model's)."""
    import grpc

    total = int(round(seconds * FPS))
    body = _body(bundle_dir, total)
    if sampler:
        from model.eval.sources import parse_sampler

        name, steps = parse_sampler(sampler)
        body["sampler"] = {"name": name, "steps": steps}
    period = chunk / FPS
    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 8 << 20)]) as channel:
        grpc_stub = stub(channel)
        await channel.channel_ready()
        t_start = time.perf_counter() + 0.5

        def paced(k: int):  # stream k's chunks, one per period, its phase k / n of a period
            async def controls(_):
                for i in range(0, total, chunk):
                    await asyncio.sleep(max(0.0, t_start + period * (k / n + i // chunk) - time.perf_counter()))
                    yield body["controls"][i:i + chunk]
            return controls

        calls = [Stream(stream_start_pb({**body, "controls": [], "session_id": f"bench-stream-{k}", "seed": k},
                                        lookahead or None), paced(k))  # 0: the server's default, as a client that does not ask
                 for k in range(n)]
        await asyncio.gather(*(s.run(grpc_stub) for s in calls))
    skip = int(FPS)  # the first second is warm-up
    results = [s for s in calls if not s.refused]  # the admitted streams
    refused = [s for s in calls if s.refused]
    latencies, fps = [], []  # per admitted stream
    for s in results:
        recv = dict(zip(s.frames, s.recv_at))
        window = [i for i in range(skip, total) if i in recv]
        latencies.append([recv[i] - s.sent_at[i] for i in window])
        fps.append(len(window) / (max(recv[i] for i in window) - s.sent_at[window[0]]) if len(window) > 1 else 0.0)
    lat = [x for per in latencies for x in per]
    errors = [f"{s.code}: {s.details}" for s in results if s.code != "OK"]
    out = {
        "streams": n, "pattern": pattern_name(chunk, lookahead), "lookahead": lookahead, "seconds": seconds,
        "admitted": len(results), "refused": len(refused),
        "refused_codes": sorted({s.code for s in refused}),
        "refused_without_retry_after": sum(s.retry_after is None for s in refused),
        "frames": sum(len(s.frames) for s in results), "expected": len(results) * total, "errors": len(errors),
        "first_error": errors[0] if errors else None,
        "p50_ms": percentile(lat, 50) * 1e3 if lat else None, "p90_ms": percentile(lat, 90) * 1e3 if lat else None,
        "p99_ms": percentile(lat, 99) * 1e3 if lat else None, "max_ms": max(lat) * 1e3 if lat else None,
        "worst_stream_p99_ms": max(percentile(x, 99) for x in latencies if x) * 1e3 if lat else None,
        "min_stream_fps": min(fps, default=0.0),
        "median_stream_fps": median(fps) if results else 0.0,
    }
    out["passed"] = bool(not errors and out["frames"] == out["expected"] and lat and out["p99_ms"] < LATENCY_BUDGET_S * 1e3
                         and out["min_stream_fps"] >= MIN_STREAM_FPS)
    return out


async def rest_load(url: str, bundle_dir: Path, concurrency: int, seconds: float, frames: int) -> dict:
    """C clients posting /generate back to back for ``seconds`` (``bench.live.closed_loop``), after one warm-up."""
    body = _body(bundle_dir, frames)
    r = await closed_loop(url, lambda k: {**body, "session_id": f"bench-rest-{k}", "seed": k}, concurrency, seconds,
                          frames, warmup=True)
    ms = {f"{q}_ms": r[f"{q}_s"] * 1e3 if r["requests"] else None for q in ("p50", "p90", "p99")}
    return {"concurrency": concurrency, "frames_per_request": frames, "seconds": r["seconds"], "requests": r["requests"],
            "errors": r["total"] - r["requests"], "first_error": next((k for k in r["outcomes"] if k != "200"), None),
            "requests_per_s": r["requests_per_s"], "frames_per_s": r["frames_per_s"], **ms}


def _client(server: Server, args: list[str], timeout_s: float, lead_s: float = 0.0) -> dict:
    """One load in a client subprocess (``python -m bench.e2e client ARGS``): its JSON result with
    the server's CPU use over it, ``server_cpu_cores`` (over the load's seconds plus ``lead_s``) and,
    for streams, ``server_cpu_ms_per_frame`` (None where unreadable)."""
    cpu0 = server.cpu_s()
    p = subprocess.run([sys.executable, "-m", "bench.e2e", "client", *args], cwd=str(REPO), capture_output=True,
                       text=True, timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"load client failed: {p.stderr.strip().splitlines()[-3:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    cpu1 = server.cpu_s()
    used = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
    r["server_cpu_cores"] = None if used is None else used / (r["seconds"] + lead_s)
    if "frames" in r:
        r["server_cpu_ms_per_frame"] = used * 1e3 / r["frames"] if used is not None and r["frames"] else None
    return r


def grpc_trial(server: Server, bundle_dir: Path, n: int, seconds: float, chunk: int, lookahead: int = 0,
               sampler: str | None = None) -> dict:
    """One load of ``n`` real-time streams (the ``client grpc`` subprocess) with the server's CPU use, logged."""
    r = _client(server, ["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams", str(n),
                         "--seconds", str(seconds), "--chunk", str(chunk), "--lookahead", str(lookahead),
                         *(["--sampler", sampler] if sampler else [])], seconds * 6 + 120, lead_s=0.5)
    log.info("gRPC %s x %d streams: admitted %d, refused %d, p99 %.1f ms, min stream %.2f fps, %d errors: %s",
             r["pattern"], n, r["admitted"], r["refused"], r["p99_ms"] or -1, r["min_stream_fps"], r["errors"],
             "pass" if r["passed"] else "FAIL")
    return r


def stream_search(server: Server, bundle_dir: Path, chunk: int, n: int, seconds: float, *, lookahead: int = 0,
                  sampler: str | None = None, walk_seconds: float | None = None, grow: float = 1.25,
                  shrink: float = 0.7, walk: int = 64, bisect: int = 0) -> dict:
    """The largest real-time load of one client pattern: ``n`` streams, then ``grow`` times as many
    after a pass (``shrink`` times after a failure) until the verdict turns, 128 streams pass or 2
    fail (at most ``walk`` steps, each ``walk_seconds``), then ``bisect`` halvings between the
    largest pass and the first failure above it. The largest passing N and every trial, in order."""
    trials: list[dict] = []

    def trial(n: int) -> bool:
        length = walk_seconds if trials and walk_seconds else seconds
        trials.append(grpc_trial(server, bundle_dir, n, length, chunk, lookahead, sampler))
        return trials[-1]["passed"]

    def bounds() -> tuple[int, int | None]:
        best = max((t["streams"] for t in trials if t["passed"]), default=0)
        return best, min((t["streams"] for t in trials if not t["passed"] and t["streams"] > best), default=None)

    up = trial(n)
    for _ in range(walk):
        if not (n < 128 if up else n > 2):
            break
        n = int(n * grow) + 1 if up else max(1, int(n * shrink))
        if trial(n) != up:
            break
    for _ in range(bisect):
        best, fail = bounds()
        if fail is None or fail - best <= 1:
            break
        trial((best + fail) // 2)
    best, fail = bounds()
    return {"pattern": pattern_name(chunk, lookahead), "max_realtime_streams": best, "first_failure": fail,
            "ladder_top_passed": fail is None, "trials": trials}


def bench_e2e(bundle_dir: Path, threads: int, quick: bool = False, start: dict | None = None, row_split: int = 1) -> dict:
    """The live-server section: after a warm-up, the largest real-time load per client pattern
    (``PATTERNS``; ``stream_search`` doubling from 4 streams, or from ``start``'s {pattern: streams},
    e.g. the fp32 result for a faster variant; ``quick``: the joystick target, then one step), then
    REST load."""
    start = start or {}
    seconds = 4.0 if quick else 8.0
    out: dict = {"bundle": Path(bundle_dir).name, "threads": threads, "row_split": row_split, "stream_seconds": seconds,
                 "latency_budget_ms": LATENCY_BUDGET_S * 1e3, "min_stream_fps": MIN_STREAM_FPS}
    with Server.bench(bundle_dir, threads, row_split=row_split) as server:
        grpc_trial(server, bundle_dir, 2, 2.0, 1)  # warm-up
        out["streams"] = []
        for chunk, lookahead in PATTERNS:
            pattern = pattern_name(chunk, lookahead)
            # quick: the pattern's target itself, then twice it (or a quarter of it after a failure)
            n = stream_target(pattern) if quick else max(4, start.get(pattern, 0))
            out["streams"].append(stream_search(server, bundle_dir, chunk, n, seconds, lookahead=lookahead, grow=2.0,
                                                shrink=0.25 if quick else 0.5, walk=1 if quick else 64,
                                                bisect=0 if quick else 3))
        out["rest"] = []
        for c in ((1, 8) if quick else (1, 8, 32)):
            r = _client(server, ["rest", "--url", server.url, "--bundle", str(bundle_dir), "--concurrency", str(c),
                                 "--seconds", str(3.0 if quick else 6.0), "--frames", "20"], 300)
            out["rest"].append(r)
            log.info("REST /generate x %d clients: %.1f req/s, p50 %.0f ms, p99 %.0f ms, %d errors", c,
                     r["requests_per_s"], r["p50_ms"] or -1, r["p99_ms"] or -1, r["errors"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="load clients of the end-to-end benchmark (one JSON line on stdout)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    cl = sub.add_parser("client")
    kind = cl.add_subparsers(dest="kind", required=True)
    g = kind.add_parser("grpc")
    g.add_argument("--target", required=True)
    g.add_argument("--bundle", required=True, type=Path)
    g.add_argument("--streams", type=int, required=True)
    g.add_argument("--seconds", type=float, default=8.0)
    g.add_argument("--chunk", type=int, default=1)
    g.add_argument("--lookahead", type=int, default=0, help="StreamStart.lookahead of every stream")
    g.add_argument("--sampler", default=None, help="NAME:STEPS in every StreamStart (default: the model's)")
    r = kind.add_parser("rest")
    r.add_argument("--url", required=True)
    r.add_argument("--bundle", required=True, type=Path)
    r.add_argument("--concurrency", type=int, required=True)
    r.add_argument("--seconds", type=float, default=6.0)
    r.add_argument("--frames", type=int, default=20)
    args = ap.parse_args(argv)
    t0 = time.process_time()
    if args.kind == "grpc":
        res = asyncio.run(grpc_streams(args.target, args.bundle, args.streams, args.seconds, args.chunk,
                                       lookahead=args.lookahead, sampler=args.sampler))
    else:
        res = asyncio.run(rest_load(args.url, args.bundle, args.concurrency, args.seconds, args.frames))
    res["client_cpu_s"] = time.process_time() - t0
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main())
