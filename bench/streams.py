"""``python -m bench.streams --out docs/bench``: the real-time stream capacity of ``modiff serve`` per
server setting, and its admission at the self-benchmarked capacity (bench/README.md; the results:
docs/BENCHMARKS.md, "Real-time streams"). Writes ``OUT/streams.json`` and ``OUT/streams.md``."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx

from bench import REPO
from bench.live import Server, Stream, bench_server, request_inputs, stream_start_pb, stub
from bench.machine import cpu_model
from bench.stats import markdown_table, median, percentile, write_outputs
from model.runtime.bundle import read_manifest, resolve_bundle
from model.runtime.samplers import SamplerSpec

log = logging.getLogger(__name__)

FPS, LATENCY_BUDGET_MS, MIN_STREAM_FPS = 20.0, 100.0, 19.5
STREAM_TARGETS = {"joystick": 48, "chunk4": 48}  # real-time streams at p99 < 100 ms (issues 14, 27)
CLIENT_LEAD_S = 0.5  # the load client starts its streams this long after it starts (connections first)


def _setting(bundle: str = "default", threads: int = 1, sampler: str | None = None, frames_per_step: int = 4, **env) -> dict:
    return {"bundle": bundle, "threads": threads, **({"sampler": sampler} if sampler else {}),
            "env": {"MODIFF_STREAM_FRAMES_PER_STEP": frames_per_step, **env}}


OLD_TICKS = {"MODIFF_FINISH_STEPS_FIRST": 0, "MODIFF_STREAM_STEP_PHASES": "false"}  # the engine before issue 27
CONFIGS = {"hold4-1thread": _setting(), "hold4-mixed-ticks": _setting(**OLD_TICKS),
           "hold4-no-phases": _setting(MODIFF_STREAM_STEP_PHASES="false"), "hold4-2threads": _setting(threads=2),
           "hold4-rowsplit2": _setting(MODIFF_ROW_SPLIT=2), "hold4-int8-1thread": _setting("default-int8"),
           "hold4-int8-2threads": _setting("default-int8", threads=2),
           "hold4-int8-rowsplit2": _setting("default-int8", MODIFF_ROW_SPLIT=2), "hold1-1thread": _setting(frames_per_step=1),
           "hold4-noprefetch": _setting(MODIFF_STREAM_PREFETCH="false"), "hold4-ddpm8": _setting(sampler="ddpm:8")}


def pattern_name(chunk: int) -> str:  # the client pattern of ``chunk`` controls per message
    return "joystick" if chunk == 1 else f"chunk{chunk}"


async def grpc_streams(target: str, bundle: str, n: int, seconds: float, chunk: int, sampler: str | None = None) -> dict:
    """``n`` real-time StreamGenerate calls (the load client, in its own process): stream k sends
    ``chunk`` controls every ``chunk / FPS`` s at phase k / n of that period; ``sampler``: "NAME:STEPS"
    in every StreamStart (default: the model's)."""
    total, period = int(round(seconds * FPS)), chunk / FPS
    hp, hc, ctrl = request_inputs(read_manifest(Path(bundle)), total)
    body = {"history": {"poses": hp.tolist(), "controls": hc.tolist()}, "controls": [],
            **({"sampler": SamplerSpec.parse(sampler).to_dict()} if sampler else {})}
    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 8 << 20)]) as channel:
        grpc_stub = stub(channel)
        await channel.channel_ready()
        t_start = time.perf_counter() + CLIENT_LEAD_S

        def paced(k: int):
            async def controls(_):
                for i in range(0, total, chunk):
                    await asyncio.sleep(max(0.0, t_start + period * (k / n + i // chunk) - time.perf_counter()))
                    yield ctrl[i:i + chunk].tolist()
            return controls

        # lookahead unset: the server's default (the prefetch), as a client that does not ask
        calls = [Stream(stream_start_pb({**body, "session_id": f"bench-stream-{k}", "seed": k}), paced(k))
                 for k in range(n)]
        await asyncio.gather(*(s.run(grpc_stub) for s in calls))
    admitted, refused = [s for s in calls if not s.refused], [s for s in calls if s.refused]
    latencies, fps = [], []  # per admitted stream
    for s in admitted:
        recv = dict(zip(s.frames, s.recv_at))
        window = [i for i in range(int(FPS), total) if i in recv]  # the first second is warm-up
        latencies.append([(recv[i] - s.sent_at[i]) * 1e3 for i in window])
        fps.append(len(window) / (max(recv[i] for i in window) - s.sent_at[window[0]]) if len(window) > 1 else 0.0)
    lat, errors = [x for per in latencies for x in per], [f"{s.code}: {s.details}" for s in admitted if s.code != "OK"]
    out = {"streams": n, "pattern": pattern_name(chunk), "seconds": seconds, "admitted": len(admitted),
           "refused": len(refused), "refused_codes": sorted({s.code for s in refused}),
           "refused_without_retry_after": sum(s.retry_after is None for s in refused),
           "frames": sum(len(s.frames) for s in admitted), "expected": len(admitted) * total, "errors": len(errors),
           "first_error": errors[0] if errors else None,
           **{f"p{q}_ms": percentile(lat, q) if lat else None for q in (50, 90, 99)}, "max_ms": max(lat, default=None),
           "worst_stream_p99_ms": max((percentile(x, 99) for x in latencies if x), default=None),
           "min_stream_fps": min(fps, default=0.0), "median_stream_fps": median(fps) if fps else 0.0}
    out["passed"] = bool(not errors and out["frames"] == out["expected"] and lat and out["p99_ms"] < LATENCY_BUDGET_MS
                         and out["min_stream_fps"] >= MIN_STREAM_FPS)
    return out


def grpc_trial(server: Server, n: int, seconds: float, chunk: int, sampler: str | None = None) -> dict:
    """One load of ``n`` streams from a second process (``python -m bench.streams client JSON``), with
    the server's CPU over it: ``server_cpu_cores``, ``server_cpu_ms_per_frame`` (None where unreadable)."""
    args, cpu0 = dict(target=server.grpc_target, bundle=str(server.bundle), n=n, seconds=seconds, chunk=chunk,
                      sampler=sampler), server.cpu_s()
    p = subprocess.run([sys.executable, "-m", "bench.streams", "client", json.dumps(args)], cwd=str(REPO),
                       capture_output=True, text=True, timeout=seconds * 6 + 120)
    if p.returncode != 0:
        raise RuntimeError(f"load client failed: {p.stderr.strip().splitlines()[-3:]}")
    r, cpu1 = json.loads(p.stdout.strip().splitlines()[-1]), server.cpu_s()
    used = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
    r["server_cpu_cores"] = None if used is None else used / (r["seconds"] + CLIENT_LEAD_S)
    r["server_cpu_ms_per_frame"] = used * 1e3 / r["frames"] if used is not None and r["frames"] else None
    log.info("gRPC %s x %d streams: admitted %d, refused %d, p99 %.1f ms, min stream %.2f fps, %d errors: %s",
             r["pattern"], n, r["admitted"], r["refused"], r["p99_ms"] or -1, r["min_stream_fps"], r["errors"],
             "pass" if r["passed"] else "FAIL")
    return r


def stream_search(server: Server, chunk: int, n: int, seconds: float, *, sampler: str | None = None,
                  walk_seconds: float | None = None, walk: int = 64) -> dict:
    """The largest real-time load of one client pattern: ``n`` streams for ``seconds``, then 1.25 times
    as many after a pass (0.7 times after a failure) until the verdict turns, 128 streams pass or 2
    fail, at most ``walk`` loads of ``walk_seconds``. The largest pass, the first failure above it,
    every trial in order."""
    trials = [grpc_trial(server, n, seconds, chunk, sampler)]
    up = trials[0]["passed"]
    for _ in range(walk):
        if not (n < 128 if up else n > 2):
            break
        n = int(n * 1.25) + 1 if up else max(1, int(n * 0.7))
        trials.append(grpc_trial(server, n, walk_seconds or seconds, chunk, sampler))
        if trials[-1]["passed"] != up:
            break
    best = max((t["streams"] for t in trials if t["passed"]), default=0)
    fail = min((t["streams"] for t in trials if not t["passed"] and t["streams"] > best), default=None)
    return {"pattern": pattern_name(chunk), "max_realtime_streams": best, "first_failure": fail,
            "ladder_top_passed": fail is None, "trials": trials}


def measure_setting(name: str, cfg: dict, seconds: float, ladder_seconds: float, quick: bool) -> dict:
    """Each client pattern at its target load, then ``stream_search``'s ladder (none with ``quick``)."""
    out: dict = {"setting": name, **cfg, "patterns": []}
    with bench_server(resolve_bundle(cfg["bundle"]), cfg["threads"], env=cfg["env"]) as server:
        grpc_trial(server, 2, 2.0, 1)  # warm-up
        for chunk in (1, 4):
            target = STREAM_TARGETS[pattern_name(chunk)]
            s = stream_search(server, chunk, target, seconds, sampler=cfg.get("sampler"),
                              walk_seconds=ladder_seconds, walk=0 if quick else 64)
            out["patterns"].append({"pattern": s["pattern"], "target": target, "at_target": s["trials"][0],
                                    "ladder": s["trials"][1:], "largest_passing": s["max_realtime_streams"]})
    return out


def measure_admission(cfg: dict, seconds: float) -> dict:
    """The capacity from the start-up self-benchmark (``GET /model``), then twice that many joystick streams."""
    with bench_server(resolve_bundle(cfg["bundle"]), cfg["threads"], env={**cfg["env"], "MODIFF_STREAM_CAPACITY": 0}) as server:
        limits = httpx.get(server.url + "/model", timeout=10).json()["limits"]
        capacity = int(limits["stream_capacity"])
        grpc_trial(server, 2, 2.0, 1)  # warm-up
        r = grpc_trial(server, 2 * capacity, seconds, 1)
    return {"capacity": capacity, "self_benchmark": limits, "offered": 2 * capacity, "trial": r, "checks": {
        "admitted_the_capacity": r["admitted"] == capacity, "refused_the_rest": r["refused"] == capacity,
        "refusals_are_resource_exhausted": r["refused_codes"] in ([], ["RESOURCE_EXHAUSTED"]),
        "every_refusal_has_retry_after": r["refused_without_retry_after"] == 0, "admitted_streams_pass": r["passed"]}}


TRIAL_COLUMNS = {"streams": "streams", "admitted": "admitted", "refused": "refused", "p50_ms": "p50 ms",
                 "p99_ms": "p99 ms", "worst_stream_p99_ms": "worst stream p99 ms",
                 "min_stream_fps": "slowest stream frames/s", "errors": "errors", "server_cpu_cores": "server CPU cores",
                 "server_cpu_ms_per_frame": "server CPU ms per frame", "passed": "verdict"}


def trial_table(trials: list[dict]) -> str:
    """One row per load: counts as they are, milliseconds to 0.1, other numbers to 0.01."""
    def cell(k: str, v) -> str:
        if k == "passed":
            return "pass" if v else "fail"
        if v is None or k in ("streams", "admitted", "refused", "errors"):
            return "-" if v is None else str(v)
        return format(v, ".1f" if k.endswith("_ms") else ".2f")

    return markdown_table(list(TRIAL_COLUMNS.values()), [[cell(k, t.get(k)) for k in TRIAL_COLUMNS] for t in trials],
                          align="r" * 10 + "l")


def markdown(res: dict) -> str:
    def p99(p):
        v = p["at_target"]["p99_ms"]
        return ("-" if v is None else f"{v:.1f}") + (" (pass)" if p["at_target"]["passed"] else " (fail)")

    rows = []
    for s in res["settings"]:
        j, c = s["patterns"]
        extra = ", ".join(f"{k}={v}" for k, v in s["env"].items() if k != "MODIFF_STREAM_FRAMES_PER_STEP")
        rows.append((s["setting"] + (f" ({extra})" if extra else ""), s["bundle"], s.get("sampler") or "default",
                     str(s["threads"]), str(s["env"].get("MODIFF_STREAM_FRAMES_PER_STEP", "-")), p99(j),
                     str(j["largest_passing"]), p99(c), str(c["largest_passing"])))
    lines = [f"# Real-time streams (`python -m bench.streams`), {res['date']}", "",
             f"Machine: {res['machine']}. Each load: {res['seconds']:g} s at the targets, "
             f"{res['ladder_seconds']:g} s on the ladder; pass = no errors, every frame, every stream >= "
             f"{MIN_STREAM_FPS} frames/s, p99 < {LATENCY_BUDGET_MS:.0f} ms.", "",
             markdown_table(["setting", "bundle", "sampler", "onnxruntime threads", "stream frames per step",
                             *(h for p in STREAM_TARGETS for h in (f"{p}: {STREAM_TARGETS[p]} streams p99 ms",
                                                                   f"largest passing {p} load"))],
                            rows, align="lll" + "r" * 6)]
    lines += [x for s in res["settings"] for p in s["patterns"]
              for x in ("", f"**{s['setting']}, {p['pattern']}**", "", trial_table([p["at_target"], *p["ladder"]]))]
    if a := res.get("admission"):
        lines += ["", f"**Admission** ({res['admission_setting']}, stream capacity from the start-up self-benchmark: "
                  f"{a['capacity']} streams; offered {a['offered']} joystick streams)", "", trial_table([a["trial"]]), "",
                  "Checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in a["checks"].items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["client"]:  # grpc_trial's load client: one JSON line on stdout
        t0 = time.process_time()
        print(json.dumps({**asyncio.run(grpc_streams(**json.loads(argv[1]))), "client_cpu_s": time.process_time() - t0}))
        return 0
    ap = argparse.ArgumentParser(prog="python -m bench.streams", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {', '.join(CONFIGS)}")
    ap.add_argument("--seconds", type=float, default=30.0, help="seconds of each load at the targets and admission")
    ap.add_argument("--ladder-seconds", type=float, default=10.0, help="seconds of each ladder load")
    ap.add_argument("--no-admission", action="store_true")
    ap.add_argument("--quick", action="store_true", help="the targets only, no ladder")
    ap.add_argument("--joystick", type=int, default=STREAM_TARGETS["joystick"], help="streams of the joystick target load")
    ap.add_argument("--chunk4", type=int, default=STREAM_TARGETS["chunk4"], help="streams of the chunk4 target load")
    args = ap.parse_args(argv)
    STREAM_TARGETS.update(joystick=args.joystick, chunk4=args.chunk4)
    names = [c for c in args.configs.split(",") if c]
    if unknown := [c for c in names if c not in CONFIGS]:
        ap.error(f"--configs: unknown {unknown}; expected some of {list(CONFIGS)}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    res: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                 "machine": f"{cpu_model()}, {os.cpu_count()} cores", "seconds": args.seconds,
                 "ladder_seconds": args.ladder_seconds,
                 "settings": [measure_setting(n, CONFIGS[n], args.seconds, args.ladder_seconds, args.quick) for n in names]}
    if not args.no_admission:
        res["admission_setting"], res["admission"] = names[0], measure_admission(CONFIGS[names[0]], args.seconds)
    write_outputs(args.out, "streams", res, text := markdown(res), indent=1)
    print(text)
    return 0 if all(res.get("admission", {}).get("checks", {}).values()) else 1


if __name__ == "__main__":
    sys.exit(main())
