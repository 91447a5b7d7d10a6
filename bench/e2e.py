"""Section 5: end to end against a live ``modiff serve`` on loopback (docs/BENCHMARKS.md, section 5).

The server is a subprocess (``bench.load.Server``, the stream and job caps raised above the load
so that the model, not a limit, decides); the load runs in a second subprocess
(``python -m bench.e2e client grpc|rest ...``) on the same cores, as a sidecar client would.

- **gRPC streams** (``grpc_streams``): N ``StreamGenerate`` calls sending controls in real time,
  one per 50 ms (``joystick``), the same with ``StreamStart.lookahead = 1``, or 4 per 200 ms
  (``chunk4``), phases spread over the period; frame latency = a frame's receive time minus its
  control's send time, the first second is warm-up. A load passes with no failed call, every
  frame, every stream >= 19.5 frames/s and p99 < 100 ms; ``stream_search`` climbs a ladder of N
  and bisects between the last pass and the first failure.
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


from bench.load import closed_loop, controls_pb, stream_start_pb
from bench.stats import median, percentile

log = logging.getLogger(__name__)

FPS = 20.0
LATENCY_BUDGET_S = 0.100
MIN_STREAM_FPS = 19.5


def Server(bundle_dir: Path, threads: int, max_streams: int = 256, row_split: int = 1, env_extra: dict | None = None):
    """A started ``bench.load.Server`` (use it as a context manager) sized for a benchmark: stream
    and job caps raised to ``max_streams`` so that the model, not a limit, decides; ``threads``
    onnxruntime threads and ``row_split``; no API key; ``env_extra``: more ``MODIFF_*`` values
    (they win)."""
    from bench.load import Server as Serve

    env = {"MODIFF_MAX_STREAMS": max_streams, "MODIFF_STREAM_CAPACITY": max_streams, "MODIFF_MAX_ACTIVE_JOBS": max_streams, "MODIFF_MAX_QUEUE": max_streams,
           "MODIFF_INTRA_OP_THREADS": threads, "MODIFF_INTER_OP_THREADS": 1, "MODIFF_ROW_SPLIT": row_split,
           "MODIFF_LOG_LEVEL": "WARNING", "MODIFF_API_KEY": "", **(env_extra or {})}
    server = Serve(Path(bundle_dir), env={k: str(v) for k, v in env.items()})
    server.start(timeout=180.0)
    log.info("modiff serve ready (HTTP %d, gRPC %d, pid %d)", server.http_port, server.grpc_port, server.proc.pid)
    return server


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


async def grpc_streams(target: str, bundle_dir: Path, n: int, seconds: float, chunk: int, warmup_s: float = 1.0,
                       lookahead: int = 0, sampler: str | None = None) -> dict:
    """N real-time StreamGenerate calls; latency per frame from its control's send time.
    ``sampler``: "NAME:STEPS" in every StreamStart (default: the model's)."""
    import grpc

    from modiff.v1 import modiff_pb2_grpc as pb_grpc

    total = int(round(seconds * FPS))
    body = _body(bundle_dir, total)
    if sampler:
        name, steps = sampler.split(":")
        body["sampler"] = {"name": name, "steps": int(steps)}
    chunks = [controls_pb(body["controls"][i:i + chunk]) for i in range(0, total, chunk)]
    period = chunk / FPS
    channel = grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 8 << 20)])
    stub = pb_grpc.MotionServiceStub(channel)
    await channel.channel_ready()
    t_start = time.perf_counter() + 0.5

    async def one(k: int) -> dict:
        sent = [0.0] * total
        recv = [0.0] * total
        got = 0
        phase = t_start + period * k / n
        start = stream_start_pb({**body, "controls": [], "session_id": f"bench-stream-{k}", "seed": k},
                                lookahead or None)  # 0: the server's default, as a client that does not ask
        call = stub.StreamGenerate()
        err = refused = None
        try:
            await call.write(start)
            # the handshake (docs/API.md, "Streams"): no control before the server admitted the stream
            if dict(await call.initial_metadata()).get("modiff-admission") != "admitted":
                code = await call.code()
                retry = dict(await call.trailing_metadata()).get("retry-after")
                refused = {"code": code.name, "retry_after": retry}
                return {"frames": 0, "expected": 0, "error": None, "refused": refused, "latencies": [], "fps": None}

            async def write() -> None:
                for i in range(0, total, chunk):
                    delay = phase + (i // chunk) * period - time.perf_counter()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    now = time.perf_counter()
                    for j in range(i, min(i + chunk, total)):
                        sent[j] = now
                    await call.write(chunks[i // chunk])
                await call.done_writing()

            writer = asyncio.create_task(write())
            async for resp in call:
                recv[resp.index] = time.perf_counter()
                got += 1
            await writer
        except grpc.aio.AioRpcError as e:
            err = f"{e.code().name}: {e.details()}"
        skip = int(warmup_s * FPS)
        lat = [recv[i] - sent[i] for i in range(skip, total) if recv[i] > 0]
        window = [i for i in range(skip, total) if recv[i] > 0]
        fps = (len(window) / (max(recv[i] for i in window) - sent[window[0]])) if len(window) > 1 else 0.0
        return {"frames": got, "expected": total, "error": err, "refused": None, "latencies": lat, "fps": fps}

    results = await asyncio.gather(*(one(k) for k in range(n)))
    await channel.close()
    refused = [r["refused"] for r in results if r["refused"]]
    results = [r for r in results if not r["refused"]]  # the admitted streams
    lat = [x for r in results for x in r["latencies"]]
    errors = [r["error"] for r in results if r["error"]]
    out = {
        "streams": n, "pattern": pattern_name(chunk, lookahead), "lookahead": lookahead, "seconds": seconds,
        "admitted": len(results), "refused": len(refused),
        "refused_codes": sorted({r["code"] for r in refused}),
        "refused_without_retry_after": sum(r["retry_after"] is None for r in refused),
        "frames": sum(r["frames"] for r in results), "expected": len(results) * total, "errors": len(errors),
        "first_error": errors[0] if errors else None,
        "p50_ms": percentile(lat, 50) * 1e3 if lat else None, "p90_ms": percentile(lat, 90) * 1e3 if lat else None,
        "p99_ms": percentile(lat, 99) * 1e3 if lat else None, "max_ms": max(lat) * 1e3 if lat else None,
        "worst_stream_p99_ms": max(percentile(r["latencies"], 99) for r in results if r["latencies"]) * 1e3 if lat else None,
        "min_stream_fps": min((r["fps"] for r in results), default=0.0),
        "median_stream_fps": median([r["fps"] for r in results]) if results else 0.0,
    }
    out["passed"] = bool(not errors and out["frames"] == out["expected"] and lat and out["p99_ms"] < LATENCY_BUDGET_S * 1e3
                         and out["min_stream_fps"] >= MIN_STREAM_FPS)
    return out


async def rest_load(url: str, bundle_dir: Path, concurrency: int, seconds: float, frames: int) -> dict:
    """C clients posting /generate back to back for ``seconds`` (``bench.load.closed_loop``), after one warm-up."""
    body = _body(bundle_dir, frames)
    r = await closed_loop(url, lambda k: {**body, "session_id": f"bench-rest-{k}", "seed": k}, concurrency, seconds,
                          frames, warmup=True)
    ms = {f"{q}_ms": r[f"{q}_s"] * 1e3 if r["requests"] else None for q in ("p50", "p90", "p99")}
    return {"concurrency": concurrency, "frames_per_request": frames, "seconds": r["seconds"], "requests": r["requests"],
            "errors": r["total"] - r["requests"], "first_error": next((k for k in r["outcomes"] if k != "200"), None),
            "requests_per_s": r["requests_per_s"], "frames_per_s": r["frames_per_s"], **ms}


def _client(args: list[str], timeout_s: float) -> dict:
    """Run one load in a client subprocess; returns its JSON result (with its CPU seconds)."""
    cmd = [sys.executable, "-m", "bench.e2e", "client", *args]
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run(cmd, cwd=str(root), capture_output=True, text=True, timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"load client failed: {p.stderr.strip().splitlines()[-3:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _server_cpu(server, args: list[str], timeout_s: float, lead_s: float = 0.0) -> dict:
    """One load in a client subprocess with the server's CPU use over it: ``server_cpu_cores`` (over
    the load's seconds plus ``lead_s``) and, for streams, ``server_cpu_ms_per_frame`` (None where unreadable)."""
    cpu0 = server.cpu_s()
    r = _client(args, timeout_s)
    cpu1 = server.cpu_s()
    used = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
    r["server_cpu_cores"] = None if used is None else used / (r["seconds"] + lead_s)
    if "frames" in r:
        r["server_cpu_ms_per_frame"] = used * 1e3 / r["frames"] if used is not None and r["frames"] else None
    return r


def grpc_trial(server, bundle_dir: Path, n: int, seconds: float, chunk: int, lookahead: int = 0,
               sampler: str | None = None) -> dict:
    """One load of ``n`` real-time streams (the ``client grpc`` subprocess) with the server's CPU use, logged."""
    r = _server_cpu(server, ["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams", str(n),
                             "--seconds", str(seconds), "--chunk", str(chunk), "--lookahead", str(lookahead),
                             *(["--sampler", sampler] if sampler else [])], seconds * 6 + 120, lead_s=0.5)
    log.info("gRPC %s x %d streams: admitted %d, refused %d, p99 %.1f ms, min stream %.2f fps, %d errors: %s",
             r["pattern"], n, r["admitted"], r["refused"], r["p99_ms"] or -1, r["min_stream_fps"], r["errors"],
             "pass" if r["passed"] else "FAIL")
    return r


def stream_search(server, bundle_dir: Path, chunk: int, seconds: float, ladder: tuple[int, ...],
                  bisect: int = 2, lookahead: int = 0) -> dict:
    """Climb ``ladder`` until a load fails, then bisect; the largest passing N and every trial."""
    trials: list[dict] = []

    def trial(n: int) -> dict:
        trials.append(grpc_trial(server, bundle_dir, n, seconds, chunk, lookahead))
        return trials[-1]

    best, fail = 0, None
    for n in ladder:
        if trial(n)["passed"]:
            best = n
        else:
            fail = n
            break
    for _ in range(bisect):
        if fail is None or fail - best <= 1:
            break
        mid = (best + fail) // 2
        if trial(mid)["passed"]:
            best = mid
        else:
            fail = mid
    return {"pattern": pattern_name(chunk, lookahead), "max_realtime_streams": best,
            "first_failure": fail, "ladder_top_passed": fail is None, "trials": trials}


def ladder_from(start: int | None, quick: bool) -> tuple[int, ...]:
    """The loads to climb: a fixed ladder, or (after another variant's result) from that result up."""
    if quick:
        return (8, 32)
    if start is None:
        return (4, 8, 16, 32, 48, 64, 96)
    base = max(start, 4)
    return tuple(sorted({base, int(base * 1.5), base * 2, base * 3}))


def stream_capacities(server, bundle_dir: Path, seconds: float, start: dict | None, quick: bool) -> list[dict]:
    """A warm-up, then the largest real-time load per client pattern (``PATTERNS``), each ladder
    starting from ``start[pattern]`` when given (another server's result)."""
    _client(["grpc", "--target", server.grpc_target, "--bundle", str(bundle_dir), "--streams", "2",
             "--seconds", "2", "--chunk", "1"], timeout_s=120)  # warm-up
    return [stream_search(server, bundle_dir, chunk, seconds,
                          ladder_from((start or {}).get(pattern_name(chunk, lookahead)), quick),
                          bisect=1 if quick else 3, lookahead=lookahead)
            for chunk, lookahead in PATTERNS]


def bench_e2e(bundle_dir: Path, threads: int, quick: bool = False, start: dict | None = None, row_split: int = 1) -> dict:
    """The live-server section: stream capacity per client pattern, then REST load.

    Args:
        start: {pattern: streams} to start each ladder from (e.g. the fp32 result for a faster variant).
    """
    seconds = 4.0 if quick else 8.0
    out: dict = {"bundle": Path(bundle_dir).name, "threads": threads, "row_split": row_split, "stream_seconds": seconds,
                 "latency_budget_ms": LATENCY_BUDGET_S * 1e3, "min_stream_fps": MIN_STREAM_FPS}
    with Server(bundle_dir, threads, row_split=row_split) as server:
        out["streams"] = stream_capacities(server, bundle_dir, seconds, start, quick)
        out["rest"] = []
        for c in ((1, 8) if quick else (1, 8, 32)):
            r = _server_cpu(server, ["rest", "--url", server.url, "--bundle", str(bundle_dir), "--concurrency", str(c),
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
