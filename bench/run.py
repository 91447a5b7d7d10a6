"""``python -m bench.run --out docs/bench``: the sections ``peak``, ``calls`` and ``sampling``, written
to ``OUT/results.json`` and ``OUT/tables.md`` (bench/README.md; the tables explained:
docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
import time
from pathlib import Path

from bench import REPO

log = logging.getLogger("bench")

SECTIONS = ("peak", "calls", "sampling")
QUICK = dict(peak_sizes=(512, 1024), peak_seconds=0.3, call_batches=(1, 16), call_rounds=2, call_seconds=0.3,
             profile_runs=3, probe_rounds=2, probe_seconds=0.2, sessions=(1, 8), rounds=1,
             paper_frames={1: 1, 8: 1}, default_frames={1: 8, 8: 8}, plain_frames=1, profile_paper=(),
             profile_default=(8,), naive_budget_s=8.0)
FULL = dict(peak_sizes=(512, 1024, 2048), peak_seconds=1.0, call_batches=(1, 4, 16, 64), call_rounds=3,
            call_seconds=0.6, profile_runs=10, probe_rounds=3, probe_seconds=0.5, sessions=(1, 8, 32, 64), rounds=2,
            paper_frames={1: 3, 8: 2, 32: 2, 64: 2}, default_frames={1: 40, 8: 40, 32: 40, 64: 40}, plain_frames=2,
            profile_paper=(64,), profile_default=(32,), naive_budget_s=20.0)


class Run:
    """The arguments, the plan, the two models, the results of a run, and each section (a method)."""

    def __init__(self, args: argparse.Namespace, results: dict) -> None:
        from bench import models

        self.args, self.results, self.threads = args, results, args.threads
        self.plan, self.work = QUICK if args.quick else FULL, Path(args.work).resolve()
        self.paper = models.random_export("paper", self.work / "bundles")
        self.cpu = models.cpu_model(self.work / "bundles", args.bundle, args.torch_weights)
        self.spans: dict[str, tuple[float, float]] = {}  # measurement -> (start, end), for the contention monitor

    def timed(self, name: str, fn):
        """``fn()``, its wall time in ``section_seconds`` and its span in ``spans``."""
        t0, m0 = time.perf_counter(), time.monotonic()
        log.info("=== %s", name)
        try:
            return fn()
        finally:
            self.spans[name] = (m0, time.monotonic())
            self.results.setdefault("section_seconds", {})[name] = round(time.perf_counter() - t0, 1)
            log.info("=== %s done in %.0f s", name, time.perf_counter() - t0)

    def peak(self) -> dict:
        from bench import machine

        return machine.peak(self.threads, self.plan["peak_sizes"], self.plan["peak_seconds"])

    def calls(self) -> None:
        from bench.calls import bench_model_calls, op_profile

        p, models = self.plan, (self.cpu, self.paper)
        self.results["calls"] = self.timed("calls", lambda: [row for m in models for row in bench_model_calls(
            m, self.work, p["call_batches"], p["call_rounds"], p["call_seconds"], self.threads)])
        self.results["op_profiles"] = self.timed("op profiles", lambda: [
            op_profile(m, g, max(p["call_batches"]), self.threads, p["profile_runs"]) for m in models[::-1]
            for g in ("decoder", "encoder")])

    def sampling(self) -> None:
        from bench import models
        from bench.sampling import Setting, bench_setting, engine_config

        p, cpu, paper, work, ds = self.plan, self.cpu, self.paper, self.work, self.cpu.default_sampler
        default = (ds["name"], int(ds["steps"]), int(ds.get("frames_per_step", 1)), p["default_frames"])
        paper_ddpm = ("ddpm", paper.diffusion_steps, 1, p["paper_frames"])
        settings = [  # (what gives the model, the setting, against the naive loop, sessions to profile at)
            (lambda: paper, Setting("paper-faithful", "Paper-faithful", *paper_ddpm), True, p["profile_paper"]),
            (lambda: cpu, Setting("default", "Shipped default", *default), True, p["profile_default"]),
            (lambda: models.with_frames_per_step(cpu, work / "bundles", 1),
             Setting("paper-sampler-cpu", "Paper sampler on the cpu model", "ddpm", cpu.diffusion_steps, 1,
                     p["paper_frames"]), False, ()),
            (lambda: models.int8_bundle(cpu, work), Setting("default-int8", "Shipped default, int8 graphs", *default),
             False, ()),
            (lambda: models.int8_bundle(paper, work),
             Setting("paper-faithful-int8", "Paper-faithful, int8 graphs", *paper_ddpm), False, ()),
        ]
        eng = self.results["engine_config"] = self.timed("engine config", lambda: engine_config(
            cpu, self.threads, rounds=p["probe_rounds"], seconds=p["probe_seconds"]))
        self.results["sampling"] = self.timed("sampling", lambda: [
            bench_setting(model(), st, p["sessions"], p["rounds"], eng["intra_threads"], row_split=eng["row_split"],
                          naive=naive, plain_frames=p["plain_frames"] if naive else None, profile_at=prof,
                          naive_budget_s=p["naive_budget_s"], naive_max_threads=self.threads)
            for model, st, naive, prof in settings])


def run(args: argparse.Namespace) -> int:
    from bench import machine, models, report

    t_start, cpu0 = time.perf_counter(), machine.process_cpu_s()
    os.chdir(REPO)
    monitor = machine.ContentionMonitor(interval=2.0 if args.quick else 5.0).start()
    results: dict = {"command": "python -m bench.run " + shlex.join(sys.argv[1:]), "quick": args.quick,
                     "sections": args.sections, "threads": args.threads, "machine": machine.describe()}
    log.info("machine: %s", results["machine"])
    r = Run(args, results)
    results["plan"] = {k: str(v) for k, v in r.plan.items()}
    results["models"] = [models.describe(r.paper), models.describe(r.cpu)]
    if "peak" in args.sections:
        results["peak"] = r.timed("peak", r.peak)
    for section in (r.calls, r.sampling):  # in this order, whatever the order of --sections
        if section.__name__ in args.sections:
            section()
    if "peak" in args.sections and set(args.sections) - {"peak"}:  # once more at the end: the machine drifts
        start, end = results["peak"], r.timed("peak (again)", r.peak)
        results.update(peak_start=start, peak_end=end, peak=max(start, end, key=lambda x: x["peak_gflops"]))
    c = results["contention"] = monitor.stop()
    c["per_section_other_cores"] = {k: monitor.between(*v) for k, v in r.spans.items()}
    c["per_section_steal_cores"] = {k: monitor.between(*v, steal=True) for k, v in r.spans.items()}
    results["machine_end"], results["seconds"] = machine.describe(), time.perf_counter() - t_start
    results["cpu_cores_used"] = (machine.process_cpu_s() - cpu0) / results["seconds"]
    written = report.write_all(results, Path(args.out))
    log.info("wrote %s in %.0f s", ", ".join(str(p) for p in written), results["seconds"])
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/bench", help="directory for results.json and tables.md")
    ap.add_argument("--quick", action="store_true", help="short smoke run (~2 minutes)")
    ap.add_argument("--bundle", help="bundle to benchmark as the cpu model (default: the shipped one, else a random "
                                     "cpu-preset export)")
    ap.add_argument("--torch-weights", metavar="RUN_DIR",
                    help="training run whose checkpoint matches --bundle (for the torch rows; searched in runs/ otherwise)")
    ap.add_argument("--work", default="runs/bench", help="work directory: exports and quantized graphs")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="threads of every measurement and of the matmul limit (default: nproc)")
    ap.add_argument("--sections", type=lambda s: [x.strip() for x in s.split(",") if x.strip()],
                    default=list(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    if unknown := sorted(set(args.sections) - set(SECTIONS)):
        ap.error(f"--sections: unknown {unknown} (expected {','.join(SECTIONS)})")
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("httpx", "onnxscript", "onnx_ir", "torch.onnx", "torch.export", "service.engine", "model.runtime.bundle"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
