"""``python -m bench.neighbour --out docs/bench``: what the adaptive stream admission does when a
CPU-bound neighbour takes a core in the middle of real-time streams (docs/BENCHMARKS.md, "A noisy
neighbour"). Writes ``OUT/neighbour.json``, ``OUT/neighbour.md`` and ``OUT/neighbour.png``.

One ``modiff serve`` of the default bundle, its stream limit measured at start-up and then live
(``service.admission``). A load client in its own process opens ``--streams`` joystick streams
(one control a message, 20 fps) at t = 0, ``--late-streams`` more at t = ``--neighbour-start`` +
6 s (while the neighbour runs) and as many again 6 s after it stopped; a neighbour process that
spins on one core runs from ``--neighbour-start`` for ``--neighbour-seconds``. Every 0.25 s the
benchmark reads ``GET /healthz`` (the limit, the ladder's level, frames per step, the worker's busy
share). It reports each admitted stream's latency (control sent to frame received) before, during
and after the neighbour, which streams were refused or ended, and the limit over time.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx

from bench import REPO
from bench.live import Server, Stream, request_inputs, spinners, stream_start_pb, stub
from bench.machine import cpu_model
from bench.stats import markdown_table, percentile, write_outputs
from model.runtime.bundle import read_manifest, resolve_bundle

log = logging.getLogger(__name__)

FPS, BUDGET_MS = 20.0, 100.0
LEAD_S = 1.0  # the client's streams start this long after the client does (connections first)


async def client(target: str, bundle: str, plan: list[list[float]], seconds: float) -> dict:
    """Streams per ``plan`` rows ``[start_s, count]`` (from the client's t0), each running until
    ``seconds``; stream k's controls at phase k / n of the frame period. Times are ``time.time()``."""
    hp, hc, ctrl = request_inputs(read_manifest(Path(bundle)), int(seconds * FPS) + 1)
    body = {"history": {"poses": hp.tolist(), "controls": hc.tolist()}, "controls": []}
    n = int(sum(c for _, c in plan))
    t0 = time.time() + LEAD_S
    offset = time.perf_counter() - time.time()  # perf_counter = time.time() + offset

    def paced(k: int, start: float):
        async def controls(_):
            first = int(start * FPS)
            for i in range(first, int(seconds * FPS)):
                await asyncio.sleep(max(0.0, t0 + offset + (i + k / n) / FPS - time.perf_counter()))
                yield ctrl[i:i + 1].tolist()
        return controls

    async with grpc.aio.insecure_channel(target, options=[("grpc.max_receive_message_length", 8 << 20)]) as channel:
        grpc_stub = stub(channel)
        await channel.channel_ready()
        calls, k = [], 0
        for start, count in plan:
            for _ in range(int(count)):
                s = Stream(stream_start_pb({**body, "session_id": f"neighbour-{k}", "seed": k}), paced(k, start))
                calls.append((k, start, s))
                k += 1

        async def run(start: float, s: Stream):
            await asyncio.sleep(max(0.0, t0 + start - time.time()))
            return await s.run(grpc_stub)

        await asyncio.gather(*(run(start, s) for _, start, s in calls))
    out = []
    for k, start, s in calls:
        out.append({"stream": k, "start_s": start, "refused": s.refused, "code": s.code, "details": s.details[:200],
                    "retry_after": s.retry_after,
                    "sent": [t - offset - t0 for t in s.sent_at], "recv": [t - offset - t0 for t in s.recv_at],
                    "frames": s.frames})
    return {"t0": t0, "streams": out}


def _latencies(rec: dict) -> list[tuple[float, float]]:
    """(control sent at, ms to its frame) for each frame received (frame i, counted from the
    stream's start, answers the stream's control i)."""
    sent = rec["sent"]
    return [(sent[i], (t - sent[i]) * 1e3) for i, t in zip(rec["frames"], rec["recv"]) if 0 <= i < len(sent)]


def summarise(res: dict, phases: dict[str, tuple[float, float]]) -> list[dict]:
    rows = []
    for name, (a, b) in phases.items():
        per = {}
        for rec in res["streams"]:
            lat = [ms for t, ms in _latencies(rec) if a <= t < b and t >= rec["start_s"] + 1.0]  # its first second is warm-up
            if lat:
                per[rec["stream"]] = lat
        every = [x for v in per.values() for x in v]
        rows.append({"phase": name, "from_s": a, "to_s": b, "streams": len(per),
                     "p50_ms": percentile(every, 50) if every else None, "p99_ms": percentile(every, 99) if every else None,
                     "worst_stream_p99_ms": max((percentile(v, 99) for v in per.values()), default=None),
                     "frames": len(every), "frames_over_budget": sum(x > BUDGET_MS for x in every)})
    return rows


def run(args) -> dict:
    bundle = resolve_bundle(args.bundle)
    env = {"MODIFF_STREAM_CAPACITY": 0, "MODIFF_MAX_STREAMS": 64, "MODIFF_MAX_ACTIVE_JOBS": 256, "MODIFF_MAX_QUEUE": 256,
           "MODIFF_INTRA_OP_THREADS": 1, "MODIFF_LOG_LEVEL": "INFO"}
    ns, nd = args.neighbour_start, args.neighbour_seconds
    seconds = ns + nd + args.after
    plan = [[0.0, args.streams], [ns + 6.0, args.late_streams], [ns + nd + 6.0, args.late_streams]]
    with Server(bundle, env=env).start(timeout=180.0) as server:
        samples: list[dict] = []
        stop = threading.Event()

        def sample():
            while not stop.is_set():
                try:
                    h = httpx.get(server.url + "/healthz", timeout=2).json()["streams"][0]
                    samples.append({"t": time.time(), **h})
                except Exception as e:  # noqa: BLE001 - a missed sample is a gap in the plot, not a failure
                    log.warning("healthz: %s", e)
                time.sleep(0.25)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        start_limit = httpx.get(server.url + "/healthz", timeout=5).json()["streams"][0]
        p = subprocess.Popen([sys.executable, "-m", "bench.neighbour", "client", json.dumps(
            {"target": server.grpc_target, "bundle": str(bundle), "plan": plan, "seconds": seconds})],
            cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t_launch = time.time()
        time.sleep(max(0.0, t_launch + LEAD_S + ns - time.time()))
        hogs = spinners(args.neighbour_processes)
        neighbour_on = time.time()
        time.sleep(nd)
        for hog in hogs:
            hog.kill()
            hog.wait()
        neighbour_off = time.time()
        out, err = p.communicate(timeout=seconds * 4 + 120)
        stop.set()
        sampler.join(5)
        if p.returncode != 0:
            raise RuntimeError(f"load client failed: {err.strip().splitlines()[-3:]}")
        res = json.loads(out.strip().splitlines()[-1])
        log_text = server.log_text()
    t0 = res["t0"]
    on, off = neighbour_on - t0, neighbour_off - t0
    phases = {"before": (0.0, on), "during": (on, off), "after": (off, seconds)}
    ladder_lines = [ln.split(": ", 1)[-1] for ln in log_text.splitlines()
                    if "stream limit of" in ln or "streams of " in ln or "ending stream" in ln]
    return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": f"{cpu_model()}, {os.cpu_count()} cores",
            "bundle": bundle.name, "plan": plan, "seconds": seconds, "neighbour": [on, off],
            "neighbour_processes": args.neighbour_processes, "start": start_limit,
            "phases": summarise(res, phases),
            "refused": [{"stream": r["stream"], "start_s": r["start_s"], "code": r["code"], "retry_after": r["retry_after"]}
                        for r in res["streams"] if r["refused"]],
            "ended": [{"stream": r["stream"], "start_s": r["start_s"], "code": r["code"], "details": r["details"],
                       "frames": len(r["frames"])} for r in res["streams"] if not r["refused"] and r["code"] != "OK"],
            "limit": [{"t": s["t"] - t0, **{k: s[k] for k in ("limit", "open", "level", "frames_per_step", "busy", "late")}}
                      for s in samples],
            "latency_1s": _binned(res, seconds), "log": ladder_lines}


def _binned(res: dict, seconds: float) -> list[dict]:
    """p99 over all admitted streams' frames per one-second bin of the control's send time."""
    bins: dict[int, list[float]] = {}
    for rec in res["streams"]:
        for t, ms in _latencies(rec):
            bins.setdefault(int(t), []).append(ms)
    return [{"t": b, "p99_ms": percentile(v, 99), "frames": len(v)} for b, v in sorted(bins.items()) if 0 <= b < seconds]


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    on, off = res["neighbour"]
    for ax in (ax1, ax2):
        ax.axvspan(on, off, color="0.85", label="CPU-bound neighbour")
    t = [s["t"] for s in res["limit"]]
    ax1.step(t, [s["limit"] for s in res["limit"]], where="post", label="stream limit (live)")
    ax1.step(t, [s["open"] for s in res["limit"]], where="post", label="streams open")
    ax1.step(t, [s["frames_per_step"] * 4 for s in res["limit"]], where="post", ls=":", label="frames per step x 4")
    ax1.set_ylabel("streams")
    ax1.legend(loc="lower left", fontsize=8)
    ax1.set_title(f"{res['plan'][0][1]} joystick streams, a neighbour spinning on {res['neighbour_processes']} core(s) "
                  f"({res['machine']})", fontsize=9)
    b = res["latency_1s"]
    ax2.plot([x["t"] + 0.5 for x in b], [x["p99_ms"] for x in b], marker="o", ms=3, label="p99 latency, all streams")
    ax2.axhline(BUDGET_MS, color="r", ls="--", lw=1, label=f"{BUDGET_MS:.0f} ms")
    ax2.set_yscale("log")
    ax2.set_ylabel("ms (control sent to frame received)")
    ax2.set_xlabel("s")
    ax2.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(res: dict) -> str:
    cols = {"phase": "phase", "from_s": "from s", "to_s": "to s", "streams": "streams", "p50_ms": "p50 ms",
            "p99_ms": "p99 ms", "worst_stream_p99_ms": "worst stream p99 ms", "frames": "frames",
            "frames_over_budget": f"frames > {BUDGET_MS:.0f} ms"}

    def cell(k, v):
        return "-" if v is None else (format(v, ".1f") if isinstance(v, float) else str(v))

    lim = res["limit"]
    refused = ", ".join("#%d at %g s" % (r["stream"], r["start_s"]) for r in res["refused"])
    ended = ", ".join("#%d %s" % (r["stream"], r["code"]) for r in res["ended"])
    lines = [f"# A noisy neighbour (`python -m bench.neighbour`), {res['date']}", "",
             f"Machine: {res['machine']}. Bundle `{res['bundle']}`; start-up limit {res['start']['limit']} "
             f"({res['start']['reason']}). Streams: {res['plan']} ([start s, count]); neighbour "
             f"({res['neighbour_processes']} process(es) spinning) from "
             f"{res['neighbour'][0]:.1f} s to {res['neighbour'][1]:.1f} s.", "",
             markdown_table(list(cols.values()), [[cell(k, r[k]) for k in cols] for r in res["phases"]], align="lrrrrrrrr"),
             "", f"Limit: min {min((s['limit'] for s in lim), default='-')}, max {max((s['limit'] for s in lim), default='-')}; "
             f"frames per step up to {max((s['frames_per_step'] for s in lim), default='-')}; "
             f"refused {len(res['refused'])} ({refused or 'none'}); ended {len(res['ended'])} ({ended or 'none'}).",
             "", "Admission log:", "", *[f"    {ln}" for ln in res["log"]]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["client"]:
        print(json.dumps(asyncio.run(client(**json.loads(argv[1])))))
        return 0
    ap = argparse.ArgumentParser(prog="python -m bench.neighbour", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench")
    ap.add_argument("--bundle", default="default")
    ap.add_argument("--streams", type=int, default=24)
    ap.add_argument("--late-streams", type=int, default=4)
    ap.add_argument("--neighbour-start", type=float, default=10.0)
    ap.add_argument("--neighbour-seconds", type=float, default=15.0)
    ap.add_argument("--neighbour-processes", type=int, default=1, help="processes spinning, one core each (default 1)")
    ap.add_argument("--name", default="neighbour", help="output files' name (default neighbour)")
    ap.add_argument("--after", type=float, default=15.0, help="seconds of streams after the neighbour stops")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    res = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    write_outputs(args.out, args.name, res, text := markdown(res), indent=1)
    plot(res, args.out / f"{args.name}.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
