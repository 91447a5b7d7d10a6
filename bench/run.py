"""``python -m bench.run --out docs/bench``: the whole benchmark suite, tables and report.

Sections (``--sections``, all by default): ``peak`` (fp32 matmul limit), ``calls`` (encoder and
decoder latency per variant and batch), ``sampling`` (engine against the naive PyTorch loop). Writes ``OUT/results.json``, ``OUT/tables.md`` (the tables; docs/BENCHMARKS.md is
written by hand from them).

The models: a randomly initialised ``paper`` preset exported through the real exporter, and the
``cpu`` model: ``--bundle DIR``, else the shipped ``modiff/bundles/default``, else a random
``cpu``-preset export. Exports are cached in ``--work`` (default ``runs/bench``, git-ignored).

    python -m bench.run --out docs/bench            # full run, ~10-15 minutes
    python -m bench.run --quick --out /tmp/bench    # ~2-minute smoke (CI)
"""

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


def _sections(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if set(names) - set(SECTIONS):
        raise argparse.ArgumentTypeError(f"unknown {sorted(set(names) - set(SECTIONS))} (expected {','.join(SECTIONS)})")
    return names


def _plan(quick: bool) -> dict:
    if quick:
        return {
            "peak_sizes": (512, 1024), "peak_seconds": 0.3,
            "call_batches": (1, 16), "call_rounds": 2, "call_seconds": 0.3,
            "sessions": (1, 8), "rounds": 1,
            "paper_frames": {1: 1, 8: 1}, "default_frames": {1: 8, 8: 8}, "paper_cpu_frames": {1: 1, 8: 1},
            "plain_frames": 1, "profile_paper": (), "profile_default": (8,), "naive_budget_s": 8.0,
        }
    return {
        "peak_sizes": (512, 1024, 2048), "peak_seconds": 1.0,
        "call_batches": (1, 4, 16, 64), "call_rounds": 3, "call_seconds": 0.6,
        "sessions": (1, 8, 32, 64), "rounds": 2,
        "paper_frames": {1: 3, 8: 2, 32: 2, 64: 2}, "default_frames": {1: 40, 8: 40, 32: 40, 64: 40},
        "paper_cpu_frames": {1: 3, 8: 2, 32: 2, 64: 2},
        "plain_frames": 2, "profile_paper": (64,), "profile_default": (32,), "naive_budget_s": 20.0,
    }


class Context:
    """What every section needs: the arguments, the plan, the models, the results and the timer."""

    def __init__(self, args: argparse.Namespace, plan: dict, threads: int, results: dict) -> None:
        from bench import models

        self.args, self.plan, self.threads, self.results = args, plan, threads, results
        self.nproc = os.cpu_count() or 1
        self.work = Path(args.work).resolve()
        self.paper = models.random_export("paper", self.work / "bundles")
        self.cpu = models.cpu_model(self.work / "bundles", args.bundle, args.torch_weights)
        self._int8 = None
        self.spans: dict[str, tuple[float, float]] = {}

    def cpu_int8(self):
        """The int8 variant of the cpu model, built when first needed."""
        from bench import models

        if self._int8 is None:
            self._int8 = models.int8_bundle(self.cpu, self.work)
        return self._int8

    def timed(self, name: str, fn):
        """Run one measurement, logging and recording its wall time and span (for contention)."""
        t0, m0 = time.perf_counter(), time.monotonic()
        log.info("=== %s", name)
        try:
            return fn()
        finally:
            self.spans[name] = (m0, time.monotonic())
            self.results.setdefault("section_seconds", {})[name] = round(time.perf_counter() - t0, 1)
            log.info("=== %s done in %.0f s", name, time.perf_counter() - t0)


def section_peak(ctx: Context) -> None:
    from bench import machine

    p = ctx.plan
    ctx.results["peak"] = ctx.timed("peak", lambda: machine.peak(ctx.threads, p["peak_sizes"], p["peak_seconds"]))


def section_calls(ctx: Context) -> None:
    from bench.calls import bench_model_calls, op_profile

    p = ctx.plan
    ctx.results["calls"] = ctx.timed("calls", lambda: [
        row for m in (ctx.cpu, ctx.paper)
        for row in bench_model_calls(m, ctx.work, p["call_batches"], p["call_rounds"], p["call_seconds"], ctx.threads)])
    b, runs = max(p["call_batches"]), 3 if ctx.args.quick else 10
    ctx.results["op_profiles"] = ctx.timed("op profiles", lambda: [
        op_profile(m, g, b, ctx.threads, runs=runs) for m in (ctx.paper, ctx.cpu) for g in ("decoder", "encoder")])


def section_sampling(ctx: Context) -> None:
    from bench import machine, models
    from bench.sampling import Setting, bench_setting

    p, cpu, paper, quick = ctx.plan, ctx.cpu, ctx.paper, ctx.args.quick
    S_paper, ds = paper.diffusion_steps, cpu.default_sampler
    name, steps, k = ds["name"], int(ds["steps"]), int(ds.get("frames_per_step", 1))
    settings = [  # (model or a function that builds it, setting, against the naive loop, sessions to profile at)
        (paper, Setting("paper-faithful", "Paper-faithful", "ddpm", S_paper, 1, p["paper_frames"]), True,
         p["profile_paper"]),
        (cpu, Setting("default", "Shipped default", name, steps, k, p["default_frames"]), True, p["profile_default"]),
        (lambda: models.with_frames_per_step(cpu, ctx.work / "bundles", 1),
         Setting("paper-sampler-cpu", "Paper sampler on the cpu model", "ddpm", cpu.diffusion_steps, 1,
                 p["paper_cpu_frames"]), False, ()),
        (ctx.cpu_int8, Setting("default-int8", "Shipped default, int8 graphs", name, steps, k, p["default_frames"]),
         False, ()),
        (lambda: models.int8_bundle(paper, ctx.work),
         Setting("paper-faithful-int8", "Paper-faithful, int8 graphs", "ddpm", S_paper, 1, p["paper_frames"]), False, ()),
    ]
    eng = ctx.results["engine_config"] = ctx.timed("engine config", lambda: machine.choose_engine_config(
        cpu.bundle_dir, ctx.nproc, rounds=2 if quick else 3, seconds=0.2 if quick else 0.5))
    log.info("engine: %d onnxruntime thread(s), rows split across %d (%s)", eng["intra_threads"], eng["row_split"],
             {key: round(v, 1) for key, v in eng["probe_ms"].items()})

    def sampling():
        return [bench_setting(m() if callable(m) else m, st, p["sessions"], p["rounds"], eng["intra_threads"],
                              naive=naive, plain_frames=p["plain_frames"] if naive else None, profile_at=prof,
                              naive_budget_s=p["naive_budget_s"], row_split=eng["row_split"],
                              naive_max_threads=ctx.nproc)
                for m, st, naive, prof in settings]

    ctx.results["sampling"] = ctx.timed("sampling", sampling)


def peak_again(ctx: Context) -> None:
    """The matmul peak once more at the end; the higher of the two is the limit (the machine drifts)."""
    from bench import machine

    p, res = ctx.plan, ctx.results
    end = ctx.timed("peak (again)", lambda: machine.peak(ctx.threads, p["peak_sizes"], p["peak_seconds"]))
    start = res["peak"]
    res["peak_start"], res["peak_end"] = start, end
    res["peak"] = end if end["peak_gflops"] > start["peak_gflops"] else start


SECTION_RUNNERS = {"peak": section_peak, "calls": section_calls, "sampling": section_sampling}


def run(args: argparse.Namespace) -> int:
    """Run the chosen sections in order and write results, tables, plot and report."""
    from bench import machine, report
    from bench.flops import decoder_graph, encoder_graph

    t_start = time.perf_counter()
    os.chdir(REPO)
    sections, plan = args.sections, _plan(args.quick)
    command = "python -m bench.run " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    cpu0 = machine.process_cpu_s()
    monitor = machine.ContentionMonitor(interval=2.0 if args.quick else 5.0).start()
    results: dict = {"command": command, "quick": args.quick, "sections": sections,
                     "machine": machine.describe(), "plan": {k: str(v) for k, v in plan.items()}}
    log.info("machine: %s", results["machine"])
    results["threads"] = args.threads
    ctx = Context(args, plan, args.threads, results)
    from bench import models

    results["models"] = [models.describe(ctx.paper), models.describe(ctx.cpu)]
    for m in (ctx.paper, ctx.cpu):
        log.info("model %s: %.0f / %.1f MFLOP", m.label, encoder_graph(m.dims) / 1e6, decoder_graph(m.dims) / 1e6)
    for name in SECTIONS:
        if name in sections:
            SECTION_RUNNERS[name](ctx)
    if "peak" in sections and ("sampling" in sections or "calls" in sections):
        peak_again(ctx)
    results["contention"] = monitor.stop()
    results["contention"]["per_section_other_cores"] = {k: monitor.between(*v) for k, v in ctx.spans.items()}
    results["contention"]["per_section_steal_cores"] = {k: monitor.between(*v, steal=True) for k, v in ctx.spans.items()}
    results["machine_end"] = machine.describe()
    results["seconds"] = time.perf_counter() - t_start
    results["cpu_cores_used"] = (machine.process_cpu_s() - cpu0) / results["seconds"]
    written = report.write_all(results, Path(args.out))
    log.info("wrote %s in %.0f s", ", ".join(str(p) for p in written), results["seconds"])
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/bench", help="directory for results.json and tables.md")
    ap.add_argument("--quick", action="store_true", help="short smoke run (~2 minutes)")
    ap.add_argument("--bundle", default=None, help="bundle to benchmark as the cpu model (default: the shipped one, "
                                                   "else a random cpu-preset export)")
    ap.add_argument("--torch-weights", default=None, metavar="RUN_DIR",
                    help="training run whose checkpoint matches --bundle (for the torch rows; searched in runs/ otherwise)")
    ap.add_argument("--work", default="runs/bench", help="work directory: exports and quantized graphs")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="threads of every measurement and of the matmul limit (default: nproc)")
    ap.add_argument("--sections", type=_sections, default=list(SECTIONS),
                    help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("httpx", "onnxscript", "onnx_ir", "torch.onnx", "torch.export", "service.engine", "model.runtime.bundle"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
