"""``python -m bench.load --out DIR``: reliability runs against a live ``modiff serve`` on loopback
(overload, soak, long stream, shutdown), each bounded in count and time; what each run does and
checks, and the figures: docs/RELIABILITY.md. ``--quick`` is the size tests/reliability runs.
Writes ``DIR/load.json`` and ``DIR/load.md``; exit code 1 when a check fails."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import httpx

from bench import SHIPPED
from bench.live import (GAUGES, Server, Stream, Tally, closed_loop, generate_body, generate_pb, post,
                        stream_start_pb, stub, unary)
from bench.stats import markdown_table

log = logging.getLogger(__name__)

SECTIONS = ("overload", "soak", "long_stream", "shutdown")


@dataclass
class Sizes:
    """Bounds of one run (quick for CI, full for the docs)."""

    frames: int
    capacity_s: float
    overload_s: float
    soak_s: float
    soak_workers: dict
    max_requests: int
    service_env: dict
    stream_s: float = 20.0  # the long stream's duration
    stream_hz: float = 0.0  # its control rate; 0: closed loop (the next control once a frame is back)
    stream_window_s: float = 2.0  # RSS / CPU sampling window
    stream_sampler: dict | None = None  # the long stream's sampler (None: the model's default)
    shutdown_load: int = 16  # streams, and as many REST requests, in flight at SIGTERM
    overload_factor: float = 2.0  # open-loop arrivals at this many times the measured capacity


QUICK = Sizes(frames=4, capacity_s=4.0, overload_s=5.0, soak_s=15.0,
              soak_workers={"rest": 2, "grpc": 2, "stream": 2, "reconstruct": 1}, max_requests=4000,
              service_env={"MODIFF_MAX_ACTIVE_JOBS": 8, "MODIFF_MAX_QUEUE": 8, "MODIFF_MAX_STREAMS": 8,
                           "MODIFF_STREAM_CAPACITY": 8},  # not the self-benchmark: CI's machine is shared
              stream_sampler={"name": "ddim", "steps": 2},  # cheap frames: many of them in CI's 20 s
              shutdown_load=4)
FULL = Sizes(frames=8, capacity_s=20.0, overload_s=30.0, soak_s=180.0,
             soak_workers={"rest": 4, "grpc": 4, "stream": 4, "reconstruct": 1}, max_requests=200000,
             service_env={}, stream_s=1800.0, stream_hz=20.0, stream_window_s=60.0)


def bodies(url: str) -> dict:
    """Valid request bodies for the loaded model (the OpenAPI examples) and its description."""
    schemas = httpx.get(url + "/openapi.json", timeout=10).json()["components"]["schemas"]
    return {"generate": schemas["GenerateRequest"]["examples"][0],
            "reconstruct": schemas["ReconstructRequest"]["examples"][0],
            "model": httpx.get(url + "/model", timeout=10).json()}


def rss_growth(samples: list[dict], end_kb: int, floor_kb: int, fraction: float) -> dict:
    """RSS flat: the first sample after a warm-up tenth (allocators settle first) against the end;
    the growth allowed is ``floor_kb`` or ``fraction`` of the settled RSS, the larger."""
    settled = samples[max(1, len(samples) // 10)]["rss_kb"] if len(samples) > 2 else samples[0]["rss_kb"]
    return {"rss_settled_kb": settled, "rss_growth_kb": end_kb - settled,
            "rss_allowed_growth_kb": max(floor_kb, int(fraction * settled))}


async def open_loop(url: str, base: dict, rate: float, seconds: float, frames: int, max_requests: int) -> dict:
    """REST arrivals at ``rate`` per second (evenly spaced) for ``seconds``, whatever the answers."""
    tally, max_outstanding, tasks, n = Tally(), 2000, set(), 0
    limits = httpx.Limits(max_connections=max_outstanding, max_keepalive_connections=256)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        t0 = time.perf_counter()
        while n < max_requests and n / rate <= seconds:
            await asyncio.sleep(max(0.0, t0 + n / rate - time.perf_counter()))
            if len(tasks) >= max_outstanding:
                tally.add("client_backlog")  # the client itself could not keep up: counted, not sent
            else:
                task = asyncio.create_task(post(client, "/generate", generate_body(base, frames, n), tally,
                                                {"frames": frames, "trajectory": frames}))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
            n += 1
        offered_s = time.perf_counter() - t0
        await asyncio.gather(*tasks)
        elapsed = time.perf_counter() - t0
    return {"offered_per_s": round(n / offered_s, 2), "target_per_s": round(rate, 2), "seconds": round(elapsed, 2),
            "admitted_per_s": round(tally.count("200") / elapsed, 2), "shed": tally.count("429", "503"),
            **tally.summary()}


def run_overload(server: Server, base: dict, sizes: Sizes) -> dict:
    """Capacity (closed loop at max_active_jobs clients), then ``sizes.overload_factor`` x capacity
    open loop, then capacity again (recovery)."""
    factor = sizes.overload_factor
    clients, limit = int(base["model"]["limits"]["max_active_jobs"]), sizes.max_requests
    body_for = lambda k: generate_body(base["generate"], sizes.frames, k)  # noqa: E731
    cap = asyncio.run(closed_loop(server.url, body_for, clients, sizes.capacity_s, sizes.frames, limit))
    rate = max(cap["requests_per_s"] * factor, 1.0)
    over = asyncio.run(open_loop(server.url, base["generate"], rate, sizes.overload_s, sizes.frames, limit))
    gauges_after = server.wait_gauges_zero()
    again = asyncio.run(closed_loop(server.url, body_for, clients, sizes.capacity_s, sizes.frames, limit))
    # Bounded: no admitted request may run into the service's own deadline (it would be a 504).
    p99_bound = float(base["model"]["limits"]["request_timeout_s"])
    recovery = again["requests_per_s"] / cap["requests_per_s"] if cap["requests_per_s"] else 0.0
    checks = {
        # Only 200s, but a keep-alive connection the server closes just as the client reuses it
        # (a client-side ReadError, nothing sent back) is tolerated up to 1 %: counted and reported.
        "capacity_no_errors": set(cap["outcomes"]) <= {"200", "transport_error"}
        and cap["outcomes"].get("transport_error", 0) <= 0.01 * cap["total"],
        "overload_sheds": over["shed"] > 0,
        "overload_retry_after_on_every_shed": over["missing_retry_after"] == 0,
        "overload_no_5xx": not any(k.startswith("5") and k != "503" for k in over["outcomes"]),
        "overload_only_200_429_503": set(over["outcomes"]) <= {"200", "429", "503", "transport_error"},
        "overload_transport_errors_under_1pct": over["outcomes"].get("transport_error", 0) <= 0.01 * over["total"],
        "overload_p99_admitted_bounded": over["p99_s"] <= p99_bound,
        "gauges_zero_after_overload": all(v == 0 for v in gauges_after.values()),
        "recovers_full_throughput": recovery >= 0.7,
    }
    return {"capacity": cap, "overload": over, "p99_bound_s": round(p99_bound, 3), "gauges_after": gauges_after,
            "recovery": again, "recovery_ratio": round(recovery, 3), "factor": factor, "checks": checks}


async def soak_stream(grpc_stub, body: dict, tally: Tally, rng: random.Random, cancel: bool) -> None:
    """One stream: 6 control chunks 20 ms apart (the control changes half-way), then the half-close
    and every frame, or a cancel after the first frames."""
    c = body["controls"][0]

    async def controls(_):
        for i in range(6):
            yield [[c[0], c[1], c[2] + (0.05 if i >= 3 else 0.0)]] * rng.randint(1, 3)
            await asyncio.sleep(0.02)

    t0 = time.perf_counter()
    s = await Stream(stream_start_pb(body), controls, cancel_after=2 if cancel else None, timeout=60).run(grpc_stub)
    if cancel and s.code == "CANCELLED":
        tally.add("stream_cancelled_by_client")
    elif s.code != "OK":
        tally.add(f"stream_{s.code}")
    elif s.frames != list(range(len(s.sent_at))):
        tally.problem(f"stream frames {s.frames[:5]}... ({len(s.frames)}) for {len(s.sent_at)} controls")
        tally.add("stream_incomplete")
    else:
        tally.add("stream_OK", time.perf_counter() - t0)


async def mixed_load(server: Server, base: dict, sizes: Sizes) -> dict:
    """``sizes.soak_workers`` of each kind loop until ``soak_s`` pass or ``max_requests`` operations are
    done; RSS and the gauges are sampled every second."""
    frames, gen, recon = sizes.frames, base["generate"], base["reconstruct"]
    tally, rng, ops, samples = Tally(), random.Random(0), 0, []
    t0 = time.perf_counter()
    t_end, expect = t0 + sizes.soak_s, {"frames": frames, "trajectory": frames}
    async with httpx.AsyncClient(base_url=server.url, timeout=120) as client, \
            grpc.aio.insecure_channel(server.grpc_target) as channel:
        grpc_stub = stub(channel)
        kinds = {  # one operation of each kind of worker
            "rest": lambda: post(client, "/generate", generate_body(gen, frames, ops), tally, expect),
            "grpc": lambda: unary(grpc_stub, generate_body(gen, frames, ops), tally, frames),
            "stream": lambda: soak_stream(grpc_stub, generate_body(gen, 1, ops), tally, rng, cancel=rng.random() < 0.3),
            "reconstruct": lambda: post(client, "/reconstruct", recon, tally, {"poses": len(recon["poses"])},
                                        label="reconstruct_"),
        }

        async def worker(kind: str) -> None:
            nonlocal ops
            while (ops := ops + 1) <= sizes.max_requests and time.perf_counter() < t_end:
                await kinds[kind]()

        async def sampler():
            while time.perf_counter() < t_end and ops <= sizes.max_requests:
                m = await asyncio.to_thread(server.metrics)
                samples.append({"t_s": round(time.perf_counter() - t0, 2), "rss_kb": server.rss_kb(),
                                **{g: m.get(g) for g in GAUGES}})
                await asyncio.sleep(1.0)

        await asyncio.gather(sampler(), *(worker(k) for k, n in sizes.soak_workers.items() for _ in range(n)))
    return {"seconds": round(time.perf_counter() - t0, 1), "operations": tally.total, "workers": sizes.soak_workers,
            "samples": samples, **tally.summary()}


def run_soak(server: Server, base: dict, sizes: Sizes) -> dict:
    rss_start = server.rss_kb()
    soak = asyncio.run(mixed_load(server, base, sizes))
    gauges_after, rss_end = server.wait_gauges_zero(), server.rss_kb()
    rss = rss_growth(soak["samples"] or [{"rss_kb": rss_start}], rss_end, 32 * 1024, 0.15)
    errors = {k: v for k, v in soak["outcomes"].items()
              if k not in ("200", "OK", "stream_OK", "stream_cancelled_by_client", "reconstruct_200")}
    checks = {"no_errors": not errors and not soak["problems"],
              "gauges_zero_at_end": all(v == 0 for v in gauges_after.values()),
              "rss_flat": rss["rss_growth_kb"] <= rss["rss_allowed_growth_kb"]}
    return {"soak": soak, "rss_start_kb": rss_start, **rss, "rss_end_kb": rss_end, "errors": errors,
            "gauges_after": gauges_after, "checks": checks}


def run_long_stream(server: Server, base: dict, sizes: Sizes) -> dict:
    """One stream for ``sizes.stream_s`` (a control per frame at ``stream_hz``, or closed loop when 0),
    the server's RSS and CPU sampled every ``stream_window_s``: whether both stayed flat."""
    body = generate_body(base["generate"], 1, k=1, sampler=sizes.stream_sampler)
    c, samples, t0 = body["controls"][0], [], time.monotonic()

    async def controls(s: Stream):
        i = 0
        while time.monotonic() < t0 + sizes.stream_s:
            yield [[c[0], c[1], c[2] + 0.03 * math.sin(i / 200.0)]]
            i += 1
            if sizes.stream_hz > 0:
                await asyncio.sleep(max(0.0, t0 + i / sizes.stream_hz - time.monotonic()))
            else:
                await s.caught_up()

    s = Stream(stream_start_pb(body), controls)

    def sample() -> None:
        samples.append({"t": round(time.monotonic() - t0, 2), "rss_kb": server.rss_kb(), "cpu_s": server.cpu_s(),
                        "frames": len(s.frames)})

    async def main() -> None:
        async def sampler() -> None:
            while True:
                sample()
                await asyncio.sleep(sizes.stream_window_s)

        async with grpc.aio.insecure_channel(server.grpc_target) as channel:
            task = asyncio.create_task(sampler())
            try:
                await s.run(stub(channel))
            finally:
                task.cancel()

    asyncio.run(main())
    sample()
    r = {"seconds": round(time.monotonic() - t0, 1), "rate_hz": sizes.stream_hz, "window_s": sizes.stream_window_s,
         "code": s.code, "sent": len(s.sent_at), "got": len(s.frames),
         "out_of_order": sum(f != i for i, f in enumerate(s.frames)), "samples": samples}
    w = [x for x in samples if x["cpu_s"] is not None]
    per_frame = [(b["cpu_s"] - a["cpu_s"]) / (b["frames"] - a["frames"]) * 1e3
                 for a, b in zip(w, w[1:]) if b["frames"] > a["frames"]]  # ms of server CPU per frame, per window
    # Flat: server CPU per frame over the second half of the frames against the stretch from a
    # tenth (after warm-up) to the half; whole stretches, so that few frames per window do not
    # make the ratio noisy. Growth with the stream's length (a re-copied history) shows here.
    cpu_ratio = float("nan")
    if len(w) >= 3 and (b := w[-1])["frames"] >= 10:
        a, m = (next(x for x in w if x["frames"] >= f * b["frames"]) for f in (0.1, 0.5))
        if b["frames"] > m["frames"] > a["frames"] and m["cpu_s"] > a["cpu_s"]:
            cpu_ratio = ((b["cpu_s"] - m["cpu_s"]) / (b["frames"] - m["frames"])
                         / ((m["cpu_s"] - a["cpu_s"]) / (m["frames"] - a["frames"])))
    rss = rss_growth(w, w[-1]["rss_kb"], 8 * 1024, 0.03)
    checks = {"stream_ok": r["code"] == "OK" and r["got"] == r["sent"] and r["out_of_order"] == 0,
              "rss_flat": rss["rss_growth_kb"] <= rss["rss_allowed_growth_kb"],
              "cpu_per_frame_flat": cpu_ratio <= 1.3}  # NaN (too few frames to judge) fails
    return {"stream": r, "cpu_ms_per_frame": [round(v, 3) for v in per_frame],
            "cpu_ratio_late_to_early": round(cpu_ratio, 3), **rss, "checks": checks}


async def _shutdown_scenario(server: Server, base: dict, streams: int, requests: int, grace_s: float) -> dict:
    gen, tally = base["generate"], Tally()
    c = gen["controls"][0]
    async with httpx.AsyncClient(base_url=server.url, timeout=120) as client, \
            grpc.aio.insecure_channel(server.grpc_target) as channel:
        grpc_stub = stub(channel)

        async def joystick(_):
            while True:  # a joystick at 20 Hz that never half-closes
                yield [c]
                await asyncio.sleep(0.05)

        async def stream(i: int) -> dict:
            s = await Stream(stream_start_pb(generate_body(gen, 1, i)), joystick, timeout=grace_s + 30).run(grpc_stub)
            return {"code": s.code, "frames": len(s.frames), "in_order": s.frames == list(range(len(s.frames)))}

        def long_rest(i: int, frames: int):
            sampler = {"name": "ddpm", "steps": int(base["model"]["diffusion_steps"])}
            return post(client, "/generate", generate_body(gen, frames, 1000 + i, sampler), tally, {"frames": frames})

        stream_tasks = [asyncio.create_task(stream(i)) for i in range(streams)]
        # Half the unary requests finish within the grace period, half would not.
        rest_tasks = [asyncio.create_task(long_rest(i, 4 if i % 2 == 0 else 400)) for i in range(requests)]
        t_wait = time.monotonic() + 20
        while time.monotonic() < t_wait:
            g = await asyncio.to_thread(server.gauges)
            if g["modiff_active_streams"] >= streams and g["modiff_active_jobs"] >= streams + requests // 2:
                break
            await asyncio.sleep(0.1)
        t0, ready_flip_s = time.monotonic(), None
        server.proc.send_signal(signal.SIGTERM)
        while time.monotonic() - t0 < 5:
            with contextlib.suppress(httpx.HTTPError):
                if (await client.get("/readyz", timeout=2)).status_code == 503:
                    ready_flip_s = time.monotonic() - t0
                    break
            await asyncio.sleep(0.02)
        refused = await client.post("/generate", json=generate_body(gen, 2, 99))
        try:
            await grpc_stub.Generate(generate_pb(generate_body(gen, 2, 98)), timeout=5)
            grpc_refused = "OK"
        except grpc.aio.AioRpcError as e:
            grpc_refused = e.code().name
        stream_results = await asyncio.gather(*stream_tasks)
        await asyncio.gather(*rest_tasks)
    exit_code = await asyncio.to_thread(server.proc.wait, grace_s + 30)
    return {"streams": stream_results, "unary": tally.summary(), "ready_flip_s": ready_flip_s,
            "new_rest_status": refused.status_code, "new_rest_retry_after": refused.headers.get("retry-after"),
            "new_grpc_code": grpc_refused, "exit_code": exit_code, "exit_s": round(time.monotonic() - t0, 2)}


def run_shutdown(bundle: Path, sizes: Sizes, grace_s: float) -> dict:
    n = sizes.shutdown_load  # streams, and as many REST requests
    server = Server(bundle, env={**sizes.service_env, "MODIFF_SHUTDOWN_GRACE_S": grace_s, "MODIFF_MAX_STREAMS": max(n, 8),
                                 "MODIFF_STREAM_CAPACITY": max(n, 8), "MODIFF_MAX_ACTIVE_JOBS": max(2 * n, 8)}).start()
    try:
        result = asyncio.run(_shutdown_scenario(server, bodies(server.url), n, n, grace_s))
    finally:
        server.stop()
    u = result["unary"]
    checks = {
        "readiness_flips_first": result["ready_flip_s"] is not None and result["ready_flip_s"] < 1.0,
        "new_work_refused": result["new_rest_status"] == 503 and result["new_rest_retry_after"] is not None
        and result["new_grpc_code"] == "UNAVAILABLE",
        "streams_end_ok_or_unavailable": all(s["code"] in ("OK", "UNAVAILABLE") and s["in_order"] for s in result["streams"]),
        # whole: a 200 has every frame, a 503 a JSON error body
        "unary_whole_200_or_503": set(u["outcomes"]) <= {"200", "503"} and not u["problems"],
        "exit_zero_within_grace": result["exit_code"] == 0 and result["exit_s"] <= grace_s + 3.0,
        "no_traceback_in_log": "Traceback" not in server.log_text(),
    }
    return {**result, "grace_s": grace_s, "checks": checks}


def _numbers(d: dict, prefix: str = "") -> list[tuple[str, str]]:
    """The scalar fields of a part's result, nested keys joined with dots (the lists of samples left out)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, dict) and k != "checks":
            rows += _numbers(v, f"{prefix}{k}.")
        elif not isinstance(v, (dict, list)):
            rows.append((prefix + str(k), str(v)))
    return rows


def write_report(out: Path, result: dict) -> None:
    """``out/load.json`` (everything) and ``out/load.md``: each part's numbers and every check."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "load.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# modiff load run ({result['size']})", "", f"command: `{result['command']}`"]
    for part in (p for p in SECTIONS if p in result):
        lines += ["", f"## {part}", "", markdown_table(["", ""], _numbers(result[part]), align="ll")]
    lines += ["", "## Checks", ""] + [f"- {'PASS' if ok else 'FAIL'} {part}.{name}" for part in SECTIONS
                                       for name, ok in result.get(part, {}).get("checks", {}).items()]
    (out / "load.md").write_text("\n".join(lines) + "\n")


# the runs that share one server, in order (the shutdown run starts its own)
ONE_SERVER_RUNS = {"overload": run_overload, "soak": run_soak, "long_stream": run_long_stream}


def run(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("load-out"), help="where load.json and load.md go")
    p.add_argument("--bundle", type=Path, default=SHIPPED, help="bundle directory (default: the shipped one)")
    p.add_argument("--quick", action="store_true", help="the CI-sized run (small limits, seconds)")
    p.add_argument("--only", choices=SECTIONS, action="append", help="run only these parts")
    p.add_argument("--overload-factor", type=float, help="open-loop arrivals over capacity (default 2)")
    p.add_argument("--soak-s", type=float, help="soak duration (default: 15 quick, 180 full)")
    p.add_argument("--stream-s", type=float, help="long stream duration (default: 20 quick, 1800 full)")
    p.add_argument("--grace-s", type=float, default=3.0, help="MODIFF_SHUTDOWN_GRACE_S of the shutdown run")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request would be most of the output
    sizes = dataclasses.replace(QUICK if args.quick else FULL,
                                **{k: v for k, v in (("soak_s", args.soak_s), ("stream_s", args.stream_s),
                                                     ("overload_factor", args.overload_factor)) if v})
    parts = args.only or list(SECTIONS)
    result: dict = {"size": "quick" if args.quick else "full", "frames": sizes.frames,
                    "command": "python -m bench.load " + " ".join(argv if argv is not None else sys.argv[1:])}
    result["bundle"] = "shipped" if args.bundle == SHIPPED else args.bundle.name
    if on_one_server := [n for n in ONE_SERVER_RUNS if n in parts]:
        server = Server(args.bundle, env=sizes.service_env).start()
        try:
            base = bodies(server.url)
            result["model"] = {k: base["model"][k] for k in ("name", "version", "limits")}
            for name in on_one_server:
                log.info("%s run", name)
                result[name] = ONE_SERVER_RUNS[name](server, base, sizes)
        finally:
            result["exit_code"] = server.stop()
            result["server_log_has_traceback"] = "Traceback" in server.log_text()
    if "shutdown" in parts:
        log.info("shutdown run")
        result["shutdown"] = run_shutdown(args.bundle, sizes, args.grace_s)
    failed = result["failed"] = [f"{s}.{n}" for s in SECTIONS for n, ok in result.get(s, {}).get("checks", {}).items()
                                 if not ok]
    write_report(args.out, result)
    for name in failed:
        log.error("check failed: %s", name)
    log.info("wrote %s", args.out / "load.md")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(run())
