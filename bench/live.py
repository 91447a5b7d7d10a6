"""A live ``modiff serve`` on loopback (``Server``: the one launcher of bench.load, bench.streams and
tests/reliability) and the clients of every live measurement: request bodies, ``Tally``, ``post``
(REST), ``unary`` (gRPC ``Generate``), ``closed_loop`` and ``Stream`` (one ``StreamGenerate`` call)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import AsyncIterator, Callable

import grpc
import httpx
import numpy as np

from bench import REPO
from bench.machine import proc_cpu_s
from bench.stats import percentile
from model.data.dataset import load_prepared
from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

GAUGES = ("modiff_active_jobs", "modiff_queue_depth", "modiff_active_streams", "modiff_active_reconstructions")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {'name{labels}': value} (labels as written)."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            with contextlib.suppress(ValueError):
                out[key] = float(value)
    return out


@dataclass
class Server:
    """A ``modiff serve`` subprocess on free loopback ports, its log in a file (never a pipe). The
    parent's ``MODIFF_*`` variables are not passed on: ``env`` is the whole configuration (over one
    onnxruntime thread and INFO logging)."""

    bundle: Path
    env: dict = field(default_factory=dict)
    log_path: Path | None = None
    proc: subprocess.Popen | None = None
    http_port: int = 0
    grpc_port: int = 0

    @classmethod
    def bench(cls, bundle: Path, threads: int, env: dict | None = None) -> "Server":
        """A started server sized for a benchmark: stream and job caps of 256 (the model, not a limit,
        decides), ``threads`` onnxruntime threads; ``env``: more ``MODIFF_*`` values."""
        caps = {k: 256 for k in ("MODIFF_MAX_STREAMS", "MODIFF_STREAM_CAPACITY", "MODIFF_MAX_ACTIVE_JOBS", "MODIFF_MAX_QUEUE")}
        return cls(Path(bundle), env={**caps, "MODIFF_INTRA_OP_THREADS": threads, "MODIFF_INTER_OP_THREADS": 1,
                                      "MODIFF_LOG_LEVEL": "WARNING", **(env or {})}).start(timeout=180.0)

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
        env.update({"MODIFF_INTRA_OP_THREADS": "1", "MODIFF_LOG_LEVEL": "INFO", **{k: str(v) for k, v in self.env.items()}})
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
            log.info("modiff serve ready (HTTP %d, gRPC %d, pid %d)", self.http_port, self.grpc_port, self.proc.pid)
        return self

    def wait_ready(self, timeout: float = 90.0) -> None:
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
        """User + system CPU seconds of the server process so far."""
        return proc_cpu_s(self.proc.pid) if self.proc else None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    def rss_kb(self) -> int:
        """VmRSS of the server process in kB (0 once it has exited)."""
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        return 0

    def metrics(self) -> dict[str, float]:
        return parse_metrics(httpx.get(self.url + "/metrics", timeout=10).text)

    def gauges(self) -> dict[str, float]:
        m = self.metrics()
        return {g: m.get(g, float("nan")) for g in GAUGES}

    def wait_gauges_zero(self, timeout: float = 30.0) -> dict[str, float]:
        deadline = time.monotonic() + timeout
        while any((g := self.gauges()).values()) and time.monotonic() < deadline:
            time.sleep(0.1)
        return g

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


def generate_body(base: dict, frames: int, k: int = 0, sampler: dict | None = None) -> dict:
    """``base`` (a ``/generate`` body) as request ``k``: its own session and seed, ``frames`` controls
    varied a little with ``k``, ``sampler`` when given."""
    body = json.loads(json.dumps(base))
    c = body["controls"][0]
    body.update(session_id=f"load-{k}", seed=k, controls=[[c[0] + 0.001 * (k % 7), c[1], c[2] + 0.01 * (k % 5)]] * frames)
    if sampler is not None:
        body["sampler"] = sampler
    return body


def stub(channel):
    """A ``MotionServiceStub`` on ``channel``."""
    return pb_grpc.MotionServiceStub(channel)


def request_inputs(manifest, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw history poses (T_h, P), history controls (T_h, 3) and ``frames`` controls: the first clip of
    the skeleton's prepared data when present (realistic values), else the mean pose walking forward."""
    T_h, P = manifest.history_frames, manifest.pose_dim
    path = REPO / "data" / "prepared" / f"{manifest.skeleton.name}.npz"
    if path.is_file():
        clip = load_prepared(path).clips[0]
        future = clip[T_h:, P:]
        return clip[:T_h, :P].copy(), clip[:T_h, P:].copy(), np.tile(future, (-(-frames // len(future)), 1))[:frames]
    pose, control = manifest.normalization.pose_mean, manifest.normalization.control_mean
    return np.tile(pose, (T_h, 1)), np.tile(control, (T_h, 1)), np.tile(control, (frames, 1))


def _controls(rows) -> list:
    return [pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in rows]


def generate_pb(body: dict):
    h = body["history"]
    req = pb.GenerateRequest(session_id=body["session_id"], controls=_controls(body["controls"]), seed=body.get("seed", 0),
                             history=pb.History(poses=[pb.Pose(values=p) for p in h["poses"]],
                                                controls=_controls(h["controls"])))
    if body.get("sampler"):
        req.sampler.name, req.sampler.steps = body["sampler"]["name"], body["sampler"]["steps"]
    return req


def stream_start_pb(body: dict, lookahead: int | None = None):
    """The StreamStart of ``body``; ``lookahead`` None leaves the field unset, so the server's default
    (the prefetch) applies: setting 0 would turn the prefetch off."""
    g = generate_pb(body)
    start = pb.StreamStart(session_id=g.session_id, history=g.history, seed=g.seed)
    if lookahead is not None:
        start.lookahead = lookahead
    if g.HasField("sampler"):
        start.sampler.CopyFrom(g.sampler)
    return pb.StreamRequest(start=start)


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

    def summary(self) -> dict:
        lat = self.latencies_ok
        return {"outcomes": dict(sorted(self.outcomes.items())), "total": self.total,
                **{f"p{q}_s": round(percentile(lat, q), 6) for q in (50, 90, 99)},
                "max_s": round(max(lat), 6) if lat else None, "missing_retry_after": self.missing_retry_after,
                "problems": self.problems}


async def post(client, path: str, body: dict, tally: Tally, expect: dict[str, int], label: str = "") -> None:
    """POST ``body`` to ``path``; ``tally`` gets ``label`` + the status (with the latency of a 200),
    ``transport_error``, or ``incomplete`` (a 200 whose lists ``expect`` names are not that long),
    and counts a 429/503 without ``Retry-After`` and any answer that is not JSON."""
    t0 = time.perf_counter()
    try:
        r = await client.post(path, json=body)
    except httpx.HTTPError as e:
        tally.add(label + "transport_error")
        return tally.problem(f"{path}: transport error {type(e).__name__}")
    dt = time.perf_counter() - t0
    try:
        data = r.json()
    except ValueError:
        data = None
        tally.problem(f"{path}: {r.status_code} without a JSON body")
    if r.status_code == 200:
        got = {k: len(data[k]) if isinstance(data, dict) and k in data else None for k in expect}
        if got == expect:
            return tally.add(label + "200", dt)
        tally.problem(f"{path}: 200 with {got}, expected {expect}")
        return tally.add(label + "incomplete")
    tally.add(label + str(r.status_code))
    if r.status_code in (429, 503) and "retry-after" not in r.headers:
        tally.missing_retry_after += 1
    if data is not None and not (isinstance(data, dict) and "code" in data):
        tally.problem(f"{path}: {r.status_code} without a JSON error body")


async def unary(grpc_stub, body: dict, tally: Tally, frames: int) -> None:
    """One gRPC ``Generate``: ``OK`` (with its latency), ``incomplete`` or the status code in ``tally``."""
    t0 = time.perf_counter()
    try:
        resp = await grpc_stub.Generate(generate_pb(body), timeout=60)
    except grpc.aio.AioRpcError as e:
        tally.add(e.code().name)
        if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "retry-after" not in dict(e.trailing_metadata() or ()):
            tally.missing_retry_after += 1
        return
    if len(resp.frames) != frames:
        tally.problem(f"gRPC Generate gave {len(resp.frames)} frames, expected {frames}")
        return tally.add("incomplete")
    tally.add("OK", time.perf_counter() - t0)


async def closed_loop(url: str, body_for, clients: int, seconds: float, frames: int, max_requests: int = 10**9) -> dict:
    """``clients`` REST clients posting ``body_for(k)`` to ``/generate`` back to back for ``seconds``:
    requests/s and latency."""
    tally, sent = Tally(), 0
    limits = httpx.Limits(max_connections=clients + 4, max_keepalive_connections=clients + 4)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        t0 = time.perf_counter()

        async def worker() -> None:
            nonlocal sent
            while time.perf_counter() < t0 + seconds and sent < max_requests:
                sent += 1
                await post(client, "/generate", body_for(sent), tally, {"frames": frames, "trajectory": frames})

        await asyncio.gather(*(worker() for _ in range(clients)))
        elapsed = time.perf_counter() - t0
    ok = tally.count("200")
    return {"clients": clients, "seconds": round(elapsed, 2), "requests": ok, "requests_per_s": round(ok / elapsed, 2),
            "frames_per_s": round(ok * frames / elapsed, 1), **tally.summary()}


@dataclass
class Stream:
    """One ``StreamGenerate`` call: ``start``, the handshake, then each list of control rows that
    ``controls(self)`` yields (an async generator: it sets the pace and may wait for ``caught_up``),
    then the half-close; every frame is read as it comes, and the call cancelled after
    ``cancel_after`` frames. ``run`` fills in the status, whether the server refused the stream at
    the handshake (with its ``retry-after``), and the ``time.perf_counter`` send time of every
    control and receive time of every frame."""

    start: object
    controls: Callable[["Stream"], AsyncIterator[list]]
    cancel_after: int | None = None
    timeout: float | None = None
    code: str = ""
    details: str = ""
    refused: bool = False
    retry_after: str | None = None
    sent_at: list[float] = field(default_factory=list)
    frames: list[int] = field(default_factory=list)  # the frame indices, in the order received
    recv_at: list[float] = field(default_factory=list)
    _arrived: asyncio.Event = field(default_factory=asyncio.Event)

    async def caught_up(self) -> None:
        """Wait until every control sent has its frame (a closed-loop client)."""
        while len(self.frames) < len(self.sent_at):
            self._arrived.clear()
            await self._arrived.wait()

    async def _write(self, call) -> None:
        async for rows in self.controls(self):
            now = time.perf_counter()
            await call.write(pb.StreamRequest(controls=pb.ControlChunk(controls=_controls(rows))))
            self.sent_at += [now] * len(rows)
        await call.done_writing()

    async def run(self, grpc_stub) -> "Stream":
        call = grpc_stub.StreamGenerate(timeout=self.timeout)
        writer = None
        try:
            await call.write(self.start)
            # the handshake (docs/API.md, "Streams"): no control before the server admitted the stream
            if dict(await call.initial_metadata()).get("modiff-admission") != "admitted":
                self.refused = True
                self.retry_after = dict(await call.trailing_metadata()).get("retry-after")
            else:
                writer = asyncio.create_task(self._write(call))
                async for frame in call:
                    self.frames.append(frame.index)
                    self.recv_at.append(time.perf_counter())
                    self._arrived.set()
                    if len(self.frames) == self.cancel_after:
                        call.cancel()
                        break
            self.code = (await call.code()).name
        except grpc.aio.AioRpcError as e:
            self.code, self.details = e.code().name, e.details()
        finally:
            if writer is not None:
                writer.cancel()
                await asyncio.gather(writer, return_exceptions=True)
        return self
