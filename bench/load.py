"""Reliability load runs against a live ``modiff serve`` on loopback: capacity, overload, soak, shutdown.

``python -m bench.load --out DIR`` starts ``modiff serve`` as a subprocess on free loopback ports
(the shipped ``modiff/bundles/default`` when present, else an analytic bundle written to a temp
dir), then runs, each bounded in count and time:

- **capacity**: C closed-loop REST clients (C = max_active_jobs) posting ``/generate`` back to
  back; requests/s is the capacity.
- **overload**: open-loop REST arrivals at ``--overload-factor`` (default 2) times that capacity,
  for a fixed time: the service must shed with 429/503 + ``Retry-After``, give no 5xx, keep the
  p99 latency of admitted requests bounded, and afterwards (gauges back to zero) reach its full
  throughput again (a second capacity run).
- **soak**: a sustained mixed load (REST generate and reconstruct, unary gRPC, streams that start,
  change their controls, half-close or cancel) for ``--soak-s`` seconds; RSS is sampled from
  ``/proc/PID/status`` and the gauges from ``/metrics``: RSS flat, gauges back to zero, no errors.
- **long_stream**: one gRPC stream that runs for ``--stream-s`` seconds (30 minutes in full, a
  joystick at 20 Hz; closed loop in quick), its control turning slowly: server RSS and CPU per
  frame are sampled per window and must stay flat (no state that grows with the stream's length).
- **shutdown**: SIGTERM while streams and long unary requests run: readiness flips first, new
  work is refused (503 / UNAVAILABLE), admitted work finishes or ends with 503 / UNAVAILABLE,
  every answer is whole, and the process exits 0 within the grace period.

Writes ``DIR/load.json`` and ``DIR/load.md``. ``--quick`` is the CI-sized variant that
``tests/reliability`` runs (seconds, small limits); the full size is what ``docs/RELIABILITY.md``
records. Exit code 1 when a check fails.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from bench.stats import percentile

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
GAUGES = ("modiff_active_jobs", "modiff_queue_depth", "modiff_active_streams", "modiff_active_reconstructions")
SECTIONS = ("overload", "soak", "long_stream", "shutdown")


# ----------------------------------------------------------------------------------- the server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_bundle(tmp: Path) -> Path:
    """The shipped bundle when present, else an analytic bundle written into ``tmp``."""
    shipped = REPO / "modiff" / "bundles" / "default"
    if (shipped / "manifest.json").is_file():
        return shipped
    sys.path.insert(0, str(REPO))
    from tests.fixtures.bundles import make_analytic_bundle

    return make_analytic_bundle(tmp / "analytic_bundle", imperfection=0.3)


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {'name{labels}': value} (labels as written)."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        try:
            out[key] = float(value)
        except ValueError:
            continue
    return out


@dataclass
class Server:
    """A ``modiff serve`` subprocess on free loopback ports; its log goes to a file (never a pipe)."""

    bundle: Path
    env: dict[str, str] = field(default_factory=dict)
    log_path: Path | None = None
    proc: subprocess.Popen | None = None
    http_port: int = 0
    grpc_port: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def start(self, wait_ready: bool = True, timeout: float = 90.0) -> "Server":
        self.http_port, self.grpc_port = free_port(), free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
        env.update({"MODIFF_INTRA_OP_THREADS": "1", "MODIFF_LOG_LEVEL": "INFO"})
        env.update({k: str(v) for k, v in self.env.items()})
        if self.log_path is None:
            fd, name = tempfile.mkstemp(prefix="modiff-serve-", suffix=".log")
            os.close(fd)
            self.log_path = Path(name)
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "modiff.cli", "serve", "--bundle", str(self.bundle), "--host", "127.0.0.1",
             "--port", str(self.http_port), "--grpc-port", str(self.grpc_port)],
            cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        if wait_ready:
            self.wait_ready(timeout)
        return self

    def wait_ready(self, timeout: float = 90.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"modiff serve exited with {self.proc.returncode}:\n{self.log_text()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            time.sleep(0.1)
        raise RuntimeError("modiff serve did not become ready in time")

    def cpu_s(self) -> float | None:
        """User + system CPU seconds of the server process so far (from /proc/PID/stat)."""
        from bench.machine import proc_cpu_s

        return proc_cpu_s(self.proc.pid) if self.proc else None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    def rss_kb(self) -> int:
        """VmRSS of the server process in kB (0 once it has exited)."""
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        except OSError:
            pass
        return 0

    def metrics(self) -> dict[str, float]:
        import httpx

        return parse_metrics(httpx.get(self.url + "/metrics", timeout=10).text)

    def gauges(self) -> dict[str, float]:
        m = self.metrics()
        return {g: m.get(g, float("nan")) for g in GAUGES}

    def wait_gauges_zero(self, timeout: float = 30.0) -> dict[str, float]:
        deadline = time.monotonic() + timeout
        while True:
            g = self.gauges()
            if all(v == 0 for v in g.values()) or time.monotonic() > deadline:
                return g
            time.sleep(0.1)

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM, wait; SIGKILL when it does not exit in ``timeout``. Returns the exit code."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# ----------------------------------------------------------------------------------- requests


def bodies(url: str) -> dict:
    """Valid request bodies for the loaded model (the OpenAPI examples) and its description."""
    import httpx

    doc = httpx.get(url + "/openapi.json", timeout=10).json()
    info = httpx.get(url + "/model", timeout=10, headers=_auth_headers()).json()
    schemas = doc["components"]["schemas"]
    return {"generate": schemas["GenerateRequest"]["examples"][0],
            "reconstruct": schemas["ReconstructRequest"]["examples"][0], "model": info}


def _auth_headers() -> dict:
    """The ``authorization`` header for ``MODIFF_LOAD_API_KEY`` (none without it); ``_grpc_metadata`` the same."""
    key = os.environ.get("MODIFF_LOAD_API_KEY")
    return {"authorization": f"Bearer {key}"} if key else {}


def _grpc_metadata():
    return tuple(_auth_headers().items()) or None


def generate_body(base: dict, frames: int, k: int = 0, sampler: dict | None = None) -> dict:
    body = json.loads(json.dumps(base))
    c = body["controls"][0]
    body["session_id"] = f"load-{k}"
    body["seed"] = k
    body["controls"] = [[c[0] + 0.001 * (k % 7), c[1], c[2] + 0.01 * (k % 5)]] * frames
    if sampler is not None:
        body["sampler"] = sampler
    return body


def _pb():
    from modiff.v1 import modiff_pb2 as pb
    from modiff.v1 import modiff_pb2_grpc as pb_grpc

    return pb, pb_grpc


def generate_pb(body: dict):
    pb, _ = _pb()
    h = body["history"]
    req = pb.GenerateRequest(
        session_id=body["session_id"],
        history=pb.History(poses=[pb.Pose(values=p) for p in h["poses"]],
                           controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in h["controls"]]),
        controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in body["controls"]], seed=body.get("seed", 0))
    if body.get("sampler"):
        req.sampler.name, req.sampler.steps = body["sampler"]["name"], body["sampler"]["steps"]
    return req


def stream_start_pb(body: dict, lookahead: int | None = None):
    """The StreamStart of ``body``; ``lookahead`` None leaves the field unset, so the server's
    default (the prefetch) applies: setting 0 would turn the prefetch off."""
    pb, _ = _pb()
    g = generate_pb(body)
    start = pb.StreamStart(session_id=g.session_id, history=g.history, seed=g.seed)
    if lookahead is not None:
        start.lookahead = lookahead
    if g.HasField("sampler"):
        start.sampler.CopyFrom(g.sampler)
    return pb.StreamRequest(start=start)


def controls_pb(rows):
    pb, _ = _pb()
    return pb.StreamRequest(controls=pb.ControlChunk(controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in rows]))


@dataclass
class Tally:
    """Outcomes and latencies of one phase."""

    outcomes: dict[str, int] = field(default_factory=dict)
    latencies_ok: list[float] = field(default_factory=list)
    missing_retry_after: int = 0
    problems: list[str] = field(default_factory=list)

    def add(self, outcome: str, latency: float | None = None) -> None:
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
        if latency is not None:
            self.latencies_ok.append(latency)

    def problem(self, text: str) -> None:
        if len(self.problems) < 20:
            self.problems.append(text)

    @property
    def total(self) -> int:
        return sum(self.outcomes.values())

    def count(self, *names: str) -> int:
        return sum(self.outcomes.get(n, 0) for n in names)

    def server_errors(self) -> int:
        return sum(v for k, v in self.outcomes.items() if k.startswith("5") and k not in ("503",)) + self.count(
            "INTERNAL", "UNKNOWN", "DATA_LOSS")

    def summary(self) -> dict:
        lat = self.latencies_ok
        return {"outcomes": dict(sorted(self.outcomes.items())), "total": self.total,
                **{f"p{q}_s": round(percentile(lat, q), 6) for q in (50, 90, 99)},
                "max_s": round(max(lat), 6) if lat else None, "missing_retry_after": self.missing_retry_after,
                "problems": self.problems}


async def rest_generate(client, body: dict, tally: Tally, frames: int) -> None:
    import httpx

    t0 = time.perf_counter()
    try:
        r = await client.post("/generate", json=body, headers=_auth_headers())
    except httpx.HTTPError as e:
        tally.add("transport_error")
        tally.problem(f"REST transport error: {type(e).__name__}")
        return
    dt = time.perf_counter() - t0
    status = str(r.status_code)
    if r.status_code == 200:
        data = r.json()
        if len(data["frames"]) != frames or len(data["trajectory"]) != frames:
            tally.problem(f"REST 200 with {len(data['frames'])} frames, expected {frames}")
            status = "incomplete"
        tally.add(status, dt)
        return
    tally.add(status)
    if r.status_code in (429, 503) and "retry-after" not in r.headers:
        tally.missing_retry_after += 1
    try:
        r.json()["code"]
    except Exception:
        tally.problem(f"REST {status} without a JSON error body")


# ----------------------------------------------------------------------------------- phases


async def closed_loop(url: str, body_for, clients: int, seconds: float, frames: int, max_requests: int = 10**9,
                      warmup: bool = False) -> dict:
    """``clients`` REST clients posting ``body_for(k)`` back to back for ``seconds`` (after one untimed
    request with ``warmup``): requests/s and latency."""
    import httpx

    tally, sent = Tally(), 0
    limits = httpx.Limits(max_connections=clients + 4, max_keepalive_connections=clients + 4)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        if warmup:
            await rest_generate(client, body_for(-1), Tally(), frames)
        t_end = time.perf_counter() + seconds

        async def worker(i: int) -> None:
            nonlocal sent
            while time.perf_counter() < t_end and sent < max_requests:
                sent += 1
                await rest_generate(client, body_for(sent), tally, frames)

        t0 = time.perf_counter()
        await asyncio.gather(*(worker(i) for i in range(clients)))
        elapsed = time.perf_counter() - t0
    ok = tally.count("200")
    return {"clients": clients, "seconds": round(elapsed, 2), "requests": ok, "requests_per_s": round(ok / elapsed, 2),
            "frames_per_s": round(ok * frames / elapsed, 1), **tally.summary()}


async def open_loop(url: str, base: dict, rate: float, seconds: float, frames: int, max_requests: int,
                    max_outstanding: int = 2000) -> dict:
    """REST arrivals at ``rate`` per second (evenly spaced) for ``seconds``, whatever the answers."""
    import httpx

    tally = Tally()
    limits = httpx.Limits(max_connections=max_outstanding, max_keepalive_connections=256)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        tasks: set[asyncio.Task] = set()
        t0 = time.perf_counter()
        n = 0
        while n < max_requests:
            due = t0 + n / rate
            if due - t0 > seconds:
                break
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            if len(tasks) >= max_outstanding:
                tally.add("client_backlog")  # the client itself could not keep up: counted, not sent
            else:
                task = asyncio.create_task(rest_generate(client, generate_body(base, frames, n), tally, frames))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
            n += 1
        offered_s = time.perf_counter() - t0
        await asyncio.gather(*tasks)
        elapsed = time.perf_counter() - t0
    ok = tally.count("200")
    return {"offered_per_s": round(n / offered_s, 2), "target_per_s": round(rate, 2), "seconds": round(elapsed, 2),
            "admitted_per_s": round(ok / elapsed, 2), "shed": tally.count("429", "503"), **tally.summary()}


async def grpc_unary(stub, body: dict, tally: Tally, frames: int) -> None:
    import grpc

    t0 = time.perf_counter()
    try:
        resp = await stub.Generate(generate_pb(body), timeout=60, metadata=_grpc_metadata())
    except grpc.aio.AioRpcError as e:
        tally.add(e.code().name)
        if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
            if not any(k == "retry-after" for k, _ in (e.trailing_metadata() or ())):
                tally.missing_retry_after += 1
        return
    if len(resp.frames) != frames:
        tally.problem(f"gRPC Generate gave {len(resp.frames)} frames, expected {frames}")
        tally.add("incomplete")
        return
    tally.add("OK", time.perf_counter() - t0)


async def stream_session(stub, body: dict, tally: Tally, rng: random.Random, cancel: bool, chunks: int = 6,
                         pace_s: float = 0.02) -> None:
    """One stream: start, send ``chunks`` control chunks (the control changes half-way), then
    half-close and read everything, or cancel after the first frames."""
    import grpc

    c = body["controls"][0]
    sent = 0
    got: list[int] = []

    async def requests():
        nonlocal sent
        yield stream_start_pb(body)
        for i in range(chunks):
            turn = 0.05 if i >= chunks // 2 else 0.0
            k = rng.randint(1, 3)
            sent += k
            yield controls_pb([[c[0], c[1], c[2] + turn]] * k)
            await asyncio.sleep(pace_s)

    t0 = time.perf_counter()
    call = stub.StreamGenerate(requests(), timeout=60, metadata=_grpc_metadata())
    try:
        async for frame in call:
            got.append(frame.index)
            if cancel and len(got) >= 2:
                call.cancel()
                break
        code = await call.code()
    except grpc.aio.AioRpcError as e:
        code = e.code()
    if cancel and code == grpc.StatusCode.CANCELLED:
        tally.add("stream_cancelled_by_client")
        return
    if code != grpc.StatusCode.OK:
        tally.add(f"stream_{code.name}")
        return
    if got != list(range(sent)):
        tally.problem(f"stream frames {got[:5]}... ({len(got)}) for {sent} controls")
        tally.add("stream_incomplete")
        return
    tally.add("stream_OK", time.perf_counter() - t0)


async def rest_reconstruct(client, body: dict, tally: Tally) -> None:
    import httpx

    t0 = time.perf_counter()
    try:
        r = await client.post("/reconstruct", json=body, headers=_auth_headers())
    except httpx.HTTPError:
        tally.add("transport_error")
        return
    if r.status_code == 200 and len(r.json()["poses"]) != len(body["poses"]):
        tally.add("incomplete")
        return
    tally.add(f"reconstruct_{r.status_code}", time.perf_counter() - t0 if r.status_code == 200 else None)


async def mixed_load(server: Server, base: dict, seconds: float, workers: dict, frames: int, max_ops: int,
                     sample_every_s: float = 1.0) -> dict:
    """Each kind of worker loops until ``seconds`` pass or ``max_ops`` operations are done."""
    import grpc
    import httpx

    _, pb_grpc = _pb()
    tally, rng, ops = Tally(), random.Random(0), 0
    samples: list[dict] = []
    t_end = time.perf_counter() + seconds
    recon = base["reconstruct"]
    async with httpx.AsyncClient(base_url=server.url, timeout=120) as client, \
            grpc.aio.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.MotionServiceStub(channel)

        kinds = {  # one operation of each kind of worker
            "rest": lambda: rest_generate(client, generate_body(base["generate"], frames, ops), tally, frames),
            "grpc": lambda: grpc_unary(stub, generate_body(base["generate"], frames, ops), tally, frames),
            "stream": lambda: stream_session(stub, generate_body(base["generate"], 1, ops), tally, rng,
                                             cancel=rng.random() < 0.3),
            "reconstruct": lambda: rest_reconstruct(client, recon, tally),
        }

        def more() -> bool:
            nonlocal ops
            ops += 1
            return time.perf_counter() < t_end and ops <= max_ops

        async def worker(kind: str) -> None:
            while more():
                await kinds[kind]()

        async def sampler():
            t0 = time.perf_counter()
            while time.perf_counter() < t_end and ops <= max_ops:
                m = await asyncio.to_thread(server.metrics)
                samples.append({"t_s": round(time.perf_counter() - t0, 2), "rss_kb": server.rss_kb(),
                                **{g: m.get(g) for g in GAUGES}})
                await asyncio.sleep(sample_every_s)

        t0 = time.perf_counter()
        await asyncio.gather(sampler(), *(worker(k) for k, n in workers.items() for _ in range(n)))
        elapsed = time.perf_counter() - t0
    return {"seconds": round(elapsed, 1), "operations": tally.total, "workers": workers, "samples": samples,
            **tally.summary()}


# ----------------------------------------------------------------------------------- runs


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


QUICK = Sizes(frames=4, capacity_s=4.0, overload_s=5.0, soak_s=15.0,
              soak_workers={"rest": 2, "grpc": 2, "stream": 2, "reconstruct": 1}, max_requests=4000,
              service_env={"MODIFF_MAX_ACTIVE_JOBS": 8, "MODIFF_MAX_QUEUE": 8, "MODIFF_MAX_STREAMS": 8,
                           "MODIFF_STREAM_CAPACITY": 8},  # not the self-benchmark: CI's machine is shared
              stream_sampler={"name": "ddim", "steps": 2})  # cheap frames: many of them in CI's 20 s
FULL = Sizes(frames=8, capacity_s=20.0, overload_s=30.0, soak_s=180.0,
             soak_workers={"rest": 4, "grpc": 4, "stream": 4, "reconstruct": 1}, max_requests=200000,
             service_env={}, stream_s=1800.0, stream_hz=20.0, stream_window_s=60.0)


def run_overload(server: Server, base: dict, sizes: Sizes, factor: float) -> dict:
    """Capacity, then ``factor`` x capacity open loop, then capacity again (recovery)."""
    clients = int(base["model"]["limits"]["max_active_jobs"])
    body_for = lambda k: generate_body(base["generate"], sizes.frames, k)  # noqa: E731
    cap = asyncio.run(closed_loop(server.url, body_for, clients, sizes.capacity_s, sizes.frames, sizes.max_requests))
    rate = max(cap["requests_per_s"] * factor, 1.0)
    over = asyncio.run(open_loop(server.url, base["generate"], rate, sizes.overload_s, sizes.frames, sizes.max_requests))
    gauges_after = server.wait_gauges_zero()
    again = asyncio.run(closed_loop(server.url, body_for, clients, sizes.capacity_s, sizes.frames, sizes.max_requests))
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
        "overload_no_5xx": Tally(outcomes=over["outcomes"]).server_errors() == 0,
        "overload_only_200_429_503": set(over["outcomes"]) <= {"200", "429", "503", "transport_error"},
        "overload_transport_errors_under_1pct": over["outcomes"].get("transport_error", 0) <= 0.01 * over["total"],
        "overload_p99_admitted_bounded": over["p99_s"] <= p99_bound,
        "gauges_zero_after_overload": all(v == 0 for v in gauges_after.values()),
        "recovers_full_throughput": recovery >= 0.7,
    }
    return {"capacity": cap, "overload": over, "p99_bound_s": round(p99_bound, 3), "gauges_after": gauges_after,
            "recovery": again, "recovery_ratio": round(recovery, 3), "factor": factor, "checks": checks}


def run_soak(server: Server, base: dict, sizes: Sizes) -> dict:
    rss_start = server.rss_kb()
    soak = asyncio.run(mixed_load(server, base, sizes.soak_s, sizes.soak_workers, sizes.frames, sizes.max_requests))
    gauges_after = server.wait_gauges_zero()
    rss_end = server.rss_kb()
    samples = soak["samples"]
    # Flat: compare the first sample after a warm-up tenth with the end (allocators settle first).
    settled = samples[max(1, len(samples) // 10)]["rss_kb"] if len(samples) > 2 else rss_start
    growth_kb = rss_end - settled
    allowed_kb = max(32 * 1024, int(0.15 * settled))
    errors = {k: v for k, v in soak["outcomes"].items()
              if k not in ("200", "OK", "stream_OK", "stream_cancelled_by_client", "reconstruct_200")}
    checks = {
        "no_errors": not errors and not soak["problems"],
        "gauges_zero_at_end": all(v == 0 for v in gauges_after.values()),
        "rss_flat": growth_kb <= allowed_kb,
    }
    return {"soak": soak, "rss_start_kb": rss_start, "rss_settled_kb": settled, "rss_end_kb": rss_end,
            "rss_growth_kb": growth_kb, "rss_allowed_growth_kb": allowed_kb, "errors": errors,
            "gauges_after": gauges_after, "checks": checks}


async def long_stream(server: Server, base: dict, seconds: float, rate_hz: float, window_s: float,
                      sampler: dict | None = None) -> dict:
    """One stream for ``seconds``: a control per frame (at ``rate_hz``, or closed loop when 0),
    frames read as they come; samples (t, RSS kB, server CPU s, frames) every ``window_s``.
    ``sampler``: the stream's (default: the model's)."""
    import grpc

    _, pb_grpc = _pb()
    body = generate_body(base["generate"], 1, k=1, sampler=sampler)
    c = body["controls"][0]
    state = {"sent": 0, "got": 0, "out_of_order": 0}
    caught_up = asyncio.Event()
    t0 = time.monotonic()
    end = t0 + seconds

    async def requests():
        yield stream_start_pb(body)
        while time.monotonic() < end:
            i = state["sent"]
            yield controls_pb([[c[0], c[1], c[2] + 0.03 * math.sin(i / 200.0)]])
            state["sent"] += 1
            if rate_hz > 0:
                await asyncio.sleep(max(0.0, t0 + state["sent"] / rate_hz - time.monotonic()))
            else:
                caught_up.clear()
                if state["got"] < state["sent"]:
                    await caught_up.wait()

    samples: list[dict] = []

    def sample() -> None:
        samples.append({"t": round(time.monotonic() - t0, 2), "rss_kb": server.rss_kb(), "cpu_s": server.cpu_s(),
                        "frames": state["got"]})

    async def sampler() -> None:
        while True:
            sample()
            await asyncio.sleep(window_s)

    code = "OK"
    async with grpc.aio.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.MotionServiceStub(channel)
        sampling = asyncio.create_task(sampler())
        try:
            call = stub.StreamGenerate(requests(), metadata=_grpc_metadata())
            async for frame in call:
                state["out_of_order"] += frame.index != state["got"]
                state["got"] += 1
                if state["got"] >= state["sent"]:
                    caught_up.set()
            code = (await call.code()).name
        except grpc.aio.AioRpcError as e:
            code = e.code().name
        finally:
            sampling.cancel()
    sample()
    return {"seconds": round(time.monotonic() - t0, 1), "rate_hz": rate_hz, "window_s": window_s, "code": code,
            **state, "samples": samples}


def run_long_stream(server: Server, base: dict, sizes: Sizes) -> dict:
    """The long stream, and whether RSS and CPU per frame stayed flat over it."""
    r = asyncio.run(long_stream(server, base, sizes.stream_s, sizes.stream_hz, sizes.stream_window_s, sizes.stream_sampler))
    s = [x for x in r["samples"] if x["cpu_s"] is not None]
    per_frame = [(b["cpu_s"] - a["cpu_s"]) / (b["frames"] - a["frames"]) * 1e3
                 for a, b in zip(s, s[1:]) if b["frames"] - a["frames"] > 0]  # ms of server CPU per frame

    def at(fraction: float) -> dict:  # the first sample with at least this fraction of the frames
        return next(x for x in s if x["frames"] >= fraction * s[-1]["frames"])

    # Flat: server CPU per frame over the second half of the frames against the stretch from a
    # tenth (after warm-up) to the half; whole stretches, so that few frames per window do not
    # make the ratio noisy. Growth with the stream's length (a re-copied history) shows here.
    cpu_ratio = float("nan")
    if len(s) >= 3 and s[-1]["frames"] >= 10:
        a, m, b = at(0.1), at(0.5), s[-1]
        if m["frames"] > a["frames"] and b["frames"] > m["frames"]:
            early = (m["cpu_s"] - a["cpu_s"]) / (m["frames"] - a["frames"])
            late = (b["cpu_s"] - m["cpu_s"]) / (b["frames"] - m["frames"])
            cpu_ratio = late / early if early > 0 else float("nan")
    settled = s[max(1, len(s) // 10)]["rss_kb"] if len(s) > 2 else (s[0]["rss_kb"] if s else 0)
    growth_kb = (s[-1]["rss_kb"] - settled) if s else 0
    allowed_kb = max(8 * 1024, int(0.03 * settled))
    checks = {
        "stream_ok": r["code"] == "OK" and r["got"] == r["sent"] and r["out_of_order"] == 0,
        "rss_flat": growth_kb <= allowed_kb,
        "cpu_per_frame_flat": cpu_ratio <= 1.3,  # NaN (too few frames to judge) fails
    }
    return {"stream": r, "cpu_ms_per_frame": [round(v, 3) for v in per_frame], "cpu_ratio_late_to_early": round(cpu_ratio, 3),
            "rss_settled_kb": settled, "rss_growth_kb": growth_kb, "rss_allowed_growth_kb": allowed_kb, "checks": checks}


async def _shutdown_scenario(server: Server, base: dict, streams: int, unary: int, grace_s: float) -> dict:
    import grpc
    import httpx

    pb, pb_grpc = _pb()
    gen = base["generate"]
    c = gen["controls"][0]
    stream_results: list[dict] = []
    unary_results: list[dict] = []
    async with httpx.AsyncClient(base_url=server.url, timeout=120) as client, \
            grpc.aio.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.MotionServiceStub(channel)

        async def joystick(i: int) -> None:
            sent, got = 0, []

            async def requests():
                nonlocal sent
                yield stream_start_pb(generate_body(gen, 1, i))
                while True:  # a joystick at 20 Hz that never half-closes
                    sent += 1
                    yield controls_pb([c])
                    await asyncio.sleep(0.05)

            call = stub.StreamGenerate(requests(), timeout=grace_s + 30)
            try:
                async for frame in call:
                    got.append(frame.index)
                code = (await call.code()).name
            except grpc.aio.AioRpcError as e:
                code = e.code().name
            stream_results.append({"code": code, "frames": len(got), "in_order": got == list(range(len(got)))})

        async def long_rest(i: int, frames: int) -> None:
            body = generate_body(gen, frames, 1000 + i, sampler={"name": "ddpm", "steps": int(base["model"]["diffusion_steps"])})
            try:
                r = await client.post("/generate", json=body)
                data = r.json()
                unary_results.append({"status": r.status_code, "whole": r.status_code != 200 or len(data["frames"]) == frames,
                                      "json": True})
            except httpx.HTTPError as e:
                unary_results.append({"status": type(e).__name__, "whole": False, "json": False})
            except ValueError:  # not JSON
                unary_results.append({"status": r.status_code, "whole": False, "json": False})

        tasks = [asyncio.create_task(joystick(i)) for i in range(streams)]
        # Half the unary requests finish within the grace period, half would not.
        tasks += [asyncio.create_task(long_rest(i, 4 if i % 2 == 0 else 400)) for i in range(unary)]
        t_wait = time.monotonic() + 20
        while time.monotonic() < t_wait:
            g = await asyncio.to_thread(server.gauges)
            if g["modiff_active_streams"] >= streams and g["modiff_active_jobs"] >= streams + unary // 2:
                break
            await asyncio.sleep(0.1)
        t0 = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        ready_flip_s = None
        while time.monotonic() - t0 < 5:
            with contextlib.suppress(httpx.HTTPError):
                if (await client.get("/readyz", timeout=2)).status_code == 503:
                    ready_flip_s = time.monotonic() - t0
                    break
            await asyncio.sleep(0.02)
        refused = await client.post("/generate", json=generate_body(gen, 2, 99))
        try:
            await stub.Generate(generate_pb(generate_body(gen, 2, 98)), timeout=5)
            grpc_refused = "OK"
        except grpc.aio.AioRpcError as e:
            grpc_refused = e.code().name
        await asyncio.gather(*tasks)
    exit_code = await asyncio.to_thread(server.proc.wait, grace_s + 30)
    exit_s = time.monotonic() - t0
    return {"streams": stream_results, "unary": unary_results, "ready_flip_s": ready_flip_s,
            "new_rest_status": refused.status_code, "new_rest_retry_after": refused.headers.get("retry-after"),
            "new_grpc_code": grpc_refused, "exit_code": exit_code, "exit_s": round(exit_s, 2)}


def run_shutdown(bundle: Path, sizes: Sizes, streams: int, unary: int, grace_s: float) -> dict:
    server = Server(bundle, env={**sizes.service_env, "MODIFF_SHUTDOWN_GRACE_S": grace_s,
                                 "MODIFF_MAX_STREAMS": max(streams, 8), "MODIFF_STREAM_CAPACITY": max(streams, 8),
                                 "MODIFF_MAX_ACTIVE_JOBS": max(streams + unary, 8)})
    server.start()
    try:
        base = bodies(server.url)
        result = asyncio.run(_shutdown_scenario(server, base, streams, unary, grace_s))
    finally:
        server.stop()
    text = server.log_text()
    ok_codes = {"OK", "UNAVAILABLE"}
    checks = {
        "readiness_flips_first": result["ready_flip_s"] is not None and result["ready_flip_s"] < 1.0,
        "new_work_refused": result["new_rest_status"] == 503 and result["new_rest_retry_after"] is not None
        and result["new_grpc_code"] == "UNAVAILABLE",
        "streams_end_ok_or_unavailable": all(s["code"] in ok_codes and s["in_order"] for s in result["streams"]),
        "unary_whole_200_or_503": all(u["status"] in (200, 503) and u["whole"] and u["json"] for u in result["unary"]),
        "exit_zero_within_grace": result["exit_code"] == 0 and result["exit_s"] <= grace_s + 3.0,
        "no_traceback_in_log": "Traceback" not in text,
    }
    return {**result, "grace_s": grace_s, "checks": checks}


def write_report(out: Path, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "load.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# modiff load run ({result['size']})", "", f"command: `{result['command']}`", ""]
    if "overload" in result:
        o = result["overload"]
        lines += ["## Overload", "",
                  f"- capacity: {o['capacity']['requests_per_s']} req/s with {o['capacity']['clients']} closed-loop clients "
                  f"({result['frames']} frames each), p99 {o['capacity']['p99_s']} s",
                  f"- offered {o['overload']['offered_per_s']} req/s ({o['factor']}x) for {o['overload']['seconds']} s: "
                  f"{o['overload']['outcomes']}, admitted p99 {o['overload']['p99_s']} s (bound {o['p99_bound_s']} s), "
                  f"Retry-After missing on {o['overload']['missing_retry_after']}",
                  f"- after the load: gauges {o['gauges_after']}, throughput {o['recovery']['requests_per_s']} req/s "
                  f"({o['recovery_ratio']} of capacity)", ""]
    if "soak" in result:
        s = result["soak"]
        lines += ["## Soak", "",
                  f"- {s['soak']['seconds']} s, workers {s['soak']['workers']}, {s['soak']['operations']} operations: "
                  f"{s['soak']['outcomes']}",
                  f"- RSS start {s['rss_start_kb']} kB, settled {s['rss_settled_kb']} kB, end {s['rss_end_kb']} kB "
                  f"(growth {s['rss_growth_kb']} kB, allowed {s['rss_allowed_growth_kb']} kB)",
                  f"- gauges at the end: {s['gauges_after']}", ""]
    if "long_stream" in result:
        ls = result["long_stream"]
        st = ls["stream"]
        lines += ["## Long stream", "",
                  f"- {st['seconds']} s, {st['got']} frames for {st['sent']} controls "
                  f"({'closed loop' if not st['rate_hz'] else str(st['rate_hz']) + ' Hz'}), ended {st['code']}",
                  f"- server CPU per frame by {st['window_s']} s window (ms): first {ls['cpu_ms_per_frame'][:3]}, "
                  f"last {ls['cpu_ms_per_frame'][-3:]}; second half of the frames / a tenth to half: "
                  f"{ls['cpu_ratio_late_to_early']}",
                  f"- RSS settled {ls['rss_settled_kb']} kB, growth {ls['rss_growth_kb']} kB "
                  f"(allowed {ls['rss_allowed_growth_kb']} kB)", ""]
    if "shutdown" in result:
        d = result["shutdown"]
        codes, statuses = Counter(st["code"] for st in d["streams"]), Counter(str(u["status"]) for u in d["unary"])
        lines += ["## Shutdown under load", "",
                  f"- SIGTERM with {len(d['streams'])} streams and {len(d['unary'])} REST requests in flight, grace {d['grace_s']} s",
                  f"- readiness 503 after {d['ready_flip_s']} s; new REST {d['new_rest_status']} (Retry-After "
                  f"{d['new_rest_retry_after']}), new gRPC {d['new_grpc_code']}",
                  f"- streams ended {dict(codes)}; REST answers {dict(statuses)}; exit {d['exit_code']} after {d['exit_s']} s", ""]
    lines += ["## Checks", ""]
    for section in SECTIONS:
        for name, ok in result.get(section, {}).get("checks", {}).items():
            lines.append(f"- {'PASS' if ok else 'FAIL'} {section}.{name}")
    (out / "load.md").write_text("\n".join(lines) + "\n")


def run(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("load-out"), help="where load.json and load.md go")
    p.add_argument("--bundle", type=Path, help="bundle directory (default: the shipped bundle, else an analytic one)")
    p.add_argument("--quick", action="store_true", help="the CI-sized run (small limits, seconds)")
    p.add_argument("--only", choices=SECTIONS, action="append", help="run only these parts")
    p.add_argument("--overload-factor", type=float, default=2.0)
    p.add_argument("--soak-s", type=float, help="soak duration (default: 15 quick, 180 full)")
    p.add_argument("--stream-s", type=float, help="long stream duration (default: 20 quick, 1800 full)")
    p.add_argument("--grace-s", type=float, default=3.0, help="MODIFF_SHUTDOWN_GRACE_S of the shutdown run")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request would be most of the output
    sizes = dataclasses.replace(QUICK if args.quick else FULL,
                                **{k: v for k, v in (("soak_s", args.soak_s), ("stream_s", args.stream_s)) if v})
    parts = args.only or list(SECTIONS)
    command = "python -m bench.load " + " ".join(argv if argv is not None else sys.argv[1:])
    result: dict = {"size": "quick" if args.quick else "full", "command": command, "frames": sizes.frames}
    with tempfile.TemporaryDirectory(prefix="modiff-load-") as tmp:
        bundle = args.bundle or default_bundle(Path(tmp))
        result["bundle"] = "shipped" if bundle == REPO / "modiff" / "bundles" / "default" else "analytic" if args.bundle is None else "given"
        if {"overload", "soak", "long_stream"} & set(parts):
            server = Server(bundle, env=sizes.service_env).start()
            try:
                base = bodies(server.url)
                result["model"] = {k: base["model"][k] for k in ("name", "version", "limits")}
                on_one_server = {"overload": lambda: run_overload(server, base, sizes, args.overload_factor),
                                 "soak": lambda: run_soak(server, base, sizes),
                                 "long_stream": lambda: run_long_stream(server, base, sizes)}
                for name in (n for n in on_one_server if n in parts):
                    log.info("%s run", name)
                    result[name] = on_one_server[name]()
            finally:
                result["exit_code"] = server.stop()
                result["server_log_has_traceback"] = "Traceback" in server.log_text()
        if "shutdown" in parts:
            log.info("shutdown run")
            result["shutdown"] = run_shutdown(bundle, sizes, streams=4 if args.quick else 16,
                                              unary=4 if args.quick else 16, grace_s=args.grace_s)
    write_report(args.out, result)
    failed = [f"{s}.{n}" for s in SECTIONS for n, ok in result.get(s, {}).get("checks", {}).items() if not ok]
    result["failed"] = failed
    (args.out / "load.json").write_text(json.dumps(result, indent=2) + "\n")
    for name in failed:
        log.error("check failed: %s", name)
    log.info("wrote %s", args.out / "load.md")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(run())
