"""The machine: its description, the contention monitor, and the measured matmul peak (``peak``: the
fp32 limit of docs/BENCHMARKS.md, section 2). ``python -m bench.machine --threads 2`` prints a peak
measurement as JSON."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench import REPO

log = logging.getLogger(__name__)

ENGINES = ("numpy", "torch", "onnxruntime")  # the fp32 matmul engines a request can end up in
SIZES = (512, 1024, 2048)


def _cpuinfo(key: str) -> str | None:
    """The value of the first ``key`` line of /proc/cpuinfo."""
    try:
        return next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                     if ln.startswith(key)), None)
    except OSError:
        return None


def cpu_model() -> str:
    return _cpuinfo("model name") or platform.processor() or "unknown"


def describe() -> dict:
    """nproc, CPU model and the vector units that matter for matmul, memory, library versions, load and
    the date (UTC); the other work on the machine is the ``ContentionMonitor``'s."""
    import numpy
    import onnxruntime

    flags = (_cpuinfo("flags") or "").split()
    d = {"date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "nproc": os.cpu_count(),
         "cpu_model": cpu_model(),
         "cpu_flags": [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_bf16",
                                   "amx_int8") if f in flags],
         "python": platform.python_version(), "numpy": numpy.__version__, "onnxruntime": onnxruntime.__version__}
    probes = {"torch": lambda: __import__("torch").__version__,
              "mem_gib": lambda: round(int(Path("/proc/meminfo").read_text().split()[1]) / 2**20, 1),
              "load_avg_1m": lambda: round(os.getloadavg()[0], 2), "niceness": lambda: os.nice(0)}
    for key, probe in probes.items():
        try:
            d[key] = probe()
        except (ImportError, OSError, ValueError, IndexError):
            d[key] = None
    return d


def _proc_stat(pid) -> tuple[int, int, int, str] | None:
    """(cpu ticks, nice, ppid, name) of a process from /proc/PID/stat, None where it cannot be read."""
    try:
        rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)
        f = rest[1].split()
        return int(f[11]) + int(f[12]), int(f[16]), int(f[1]), rest[0].split("(", 1)[1]
    except (OSError, ValueError, IndexError):
        return None


def process_cpu_s() -> float:
    """CPU seconds used so far by this process and its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _proc_table() -> dict[int, tuple[int, int, int, str]]:
    return {int(p.name): st for p in Path("/proc").iterdir() if p.name.isdigit() and (st := _proc_stat(p.name))}


def _cpu_steal() -> tuple[int, int] | None:
    """(steal, total) jiffies over all CPUs from /proc/stat."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    return (f[7] if len(f) > 7 else 0), sum(f[:8])


class ContentionMonitor:
    """A thread sampling, every ``interval`` s, the cores used by processes other than this one and its
    descendants, and the cores the hypervisor gave to other guests (``steal`` in /proc/stat)."""

    def __init__(self, interval: float = 5.0) -> None:
        self.interval = interval
        self.samples: list[float] = []  # cores used by other processes, per interval
        self.steal: list[float] = []  # cores stolen by the hypervisor, per interval
        self.times: list[float] = []  # time.monotonic() at the end of each interval
        self.names: dict[str, float] = {}  # "name (nice N)" -> core-seconds
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-contention", daemon=True)

    def _run(self) -> None:
        prev, t_prev, st_prev, ncpu = _proc_table(), time.monotonic(), _cpu_steal(), os.cpu_count() or 1
        while not self._stop.wait(self.interval):
            cur, now, st = _proc_table(), time.monotonic(), _cpu_steal()
            if st and st_prev and st[1] > st_prev[1]:
                self.steal.append(ncpu * (st[0] - st_prev[0]) / (st[1] - st_prev[1]))
            ours = {os.getpid()}  # this process and its descendants
            while new := {pid for pid, (_, _, ppid, _) in cur.items() if ppid in ours} - ours:
                ours |= new
            dt, used = max(now - t_prev, 1e-6), 0.0
            for pid, (cpu, nice, _, name) in cur.items():
                if pid in prev and pid not in ours and cpu > prev[pid][0]:
                    used += (cores := (cpu - prev[pid][0]) / os.sysconf("SC_CLK_TCK") / dt)
                    self.names[f"{name} (nice {nice})"] = self.names.get(f"{name} (nice {nice})", 0.0) + cores * dt
            self.samples.append(used)
            self.times.append(now)
            prev, t_prev, st_prev = cur, now, st

    def start(self) -> "ContentionMonitor":
        self._thread.start()
        return self

    def between(self, t0: float, t1: float, steal: bool = False) -> float | None:
        """Mean cores used by other processes (``steal``: taken by the hypervisor) over the intervals that
        ended in [t0, t1] (monotonic)."""
        xs = [x for x, t in zip(self.steal if steal else self.samples, self.times) if t0 <= t <= t1 + self.interval]
        return sum(xs) / len(xs) if xs else None

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(timeout=self.interval + 2)
        s, st = self.samples, self.steal
        span = self.interval * max(len(s), 1)
        return {"interval_s": self.interval, "samples": len(s),
                "mean_other_cores": sum(s) / len(s) if s else None, "max_other_cores": max(s, default=None),
                "busy_fraction": sum(x >= 0.3 for x in s) / len(s) if s else None,
                "mean_steal_cores": sum(st) / len(st) if st else None, "max_steal_cores": max(st, default=None),
                "top": [{"name": k, "mean_cores": v / span} for k, v in sorted(self.names.items(), key=lambda kv: -kv[1])[:4]]}


def _matmul_fn(engine: str, n: int, threads: int):
    import numpy as np

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    if engine == "numpy":
        return lambda: a @ b
    if engine in ("torch", "torch-bf16"):
        import torch

        torch.set_num_threads(threads)
        dtype = torch.bfloat16 if engine == "torch-bf16" else torch.float32
        ta, tb = torch.from_numpy(a).to(dtype), torch.from_numpy(b).to(dtype)
        return lambda: torch.mm(ta, tb)
    import onnxruntime as ort
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "matmul",
                          [helper.make_tensor_value_info(x, TensorProto.FLOAT, [n, n]) for x in "AB"],
                          [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads, so.log_severity_level = threads, 1, 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    s = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    return lambda: s.run(None, {"A": a, "B": b})


def measure_engine(engine: str, sizes: tuple[int, ...], threads: int, seconds: float) -> dict:
    """GFLOP/s per size (median, min and max over timed calls) of one engine, in this process."""
    from bench.stats import spread, time_calls

    out = {}
    for n in sizes:
        ts = time_calls(_matmul_fn(engine, n, threads), repeats=5, min_seconds=seconds, warmup=2)
        med, lo, hi = spread([2.0 * n ** 3 / t / 1e9 for t in ts])
        out[str(n)] = {"median": med, "min": lo, "max": hi, "calls": len(ts)}
    return out


def peak(threads: int, sizes: tuple[int, ...] = SIZES, seconds: float = 1.0, engines: tuple[str, ...] = ENGINES) -> dict:
    """Square matmul GFLOP/s of each engine at ``threads`` threads, ``peak_gflops`` the best median: no
    code of that precision on these cores does better. Each engine runs in a fresh subprocess, so the
    thread count is set before the library loads (OpenBLAS reads it once) and no idle thread pool of
    one engine competes with the next."""
    results = {}
    env = {**os.environ, **{k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    for engine in engines:
        p = subprocess.run([sys.executable, "-m", "bench.machine", "--engine", engine, "--threads", str(threads),
                            "--seconds", str(seconds), "--sizes", ",".join(map(str, sizes))],
                           capture_output=True, text=True, env=env, cwd=str(REPO), timeout=600)
        if p.returncode != 0:
            log.warning("matmul peak with %s failed: %s", engine, p.stderr.strip().splitlines()[-1:])
            continue
        results[engine] = json.loads(p.stdout.strip().splitlines()[-1])
        log.info("matmul %s, %d thread(s): %s", engine, threads, {n: round(v["median"], 1) for n, v in results[engine].items()})
    best = max(((v["median"], e, n) for e, r in results.items() for n, v in r.items()), default=(float("nan"), None, None))
    return {"threads": threads, "engines": results, "peak_gflops": best[0], "peak_engine": best[1], "peak_size": best[2]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.machine", description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--engine", choices=(*ENGINES, "torch-bf16"), help="measure one engine in this process")
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)))
    args = ap.parse_args(argv)
    sizes = tuple(int(s) for s in args.sizes.split(","))
    if args.engine:
        print(json.dumps(measure_engine(args.engine, sizes, args.threads, args.seconds)))
    else:
        print(json.dumps(peak(args.threads, sizes, args.seconds), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
