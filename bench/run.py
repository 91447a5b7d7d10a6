"""``python -m bench.run --out docs/bench``: the whole benchmark suite, tables and report.

Sections (``--sections``, all by default): ``peak`` (fp32 matmul limit), ``calls`` (encoder and
decoder latency per variant and batch), ``sampling`` (engine against the naive PyTorch loop),
``e2e`` (live ``modiff serve``: gRPC streams and REST), ``quality`` (``modiff eval`` per sampler
setting). Writes ``OUT/results.json``, ``OUT/tables.md``, ``OUT/throughput.png`` and the report
``--doc`` (default: ``docs/BENCHMARKS.md`` when OUT is ``docs/bench``).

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

log = logging.getLogger("bench")

SECTIONS = ("peak", "calls", "sampling", "e2e", "quality", "proposals")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--out", default="docs/bench", help="directory for results.json, tables.md, throughput.png")
    ap.add_argument("--doc", default=None, help="markdown report to write (default: docs/BENCHMARKS.md when --out is "
                                                "docs/bench, else OUT/BENCHMARKS.md)")
    ap.add_argument("--quick", action="store_true", help="short smoke run (~2 minutes)")
    ap.add_argument("--bundle", default=None, help="bundle to benchmark as the cpu model (default: the shipped one, "
                                                   "else a random cpu-preset export)")
    ap.add_argument("--torch-weights", default=None, metavar="RUN_DIR",
                    help="training run whose checkpoint matches --bundle (for the torch rows; searched in runs/ otherwise)")
    ap.add_argument("--work", default="runs/bench", help="work directory: exports, quantized graphs, eval reports")
    ap.add_argument("--threads", default="auto",
                    help="onnxruntime intra-op threads of every measurement, and of the matmul limit: a number, or "
                         "'auto' (default): the fewest threads in 1..nproc whose onnxruntime matmul rate right now is "
                         "within 15%% of the best (nproc on a quiet machine)")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--eval-data", default="data/prepared/humanoid3d.npz", help="prepared clips for modiff eval")
    ap.add_argument("--log-level", default="INFO")


def _plan(quick: bool) -> dict:
    if quick:
        return {
            "peak_sizes": (512, 1024), "peak_seconds": 0.3,
            "call_batches": (1, 16), "call_rounds": 2, "call_seconds": 0.3,
            "sessions": (1, 8), "rounds": 1,
            "paper_frames": {1: 1, 8: 1}, "default_frames": {1: 8, 8: 8}, "paper_cpu_frames": {1: 1, 8: 1},
            "plain_frames": 1, "profile_paper": (), "profile_default": (8,), "naive_budget_s": 8.0,
            "eval_seeds": 1, "eval_clips": 2, "eval_horizon": 20,
        }
    return {
        "peak_sizes": (512, 1024, 2048), "peak_seconds": 1.0,
        "call_batches": (1, 4, 16, 64), "call_rounds": 3, "call_seconds": 0.6,
        "sessions": (1, 8, 32, 64), "rounds": 2,
        "paper_frames": {1: 3, 8: 2, 32: 2, 64: 2}, "default_frames": {1: 40, 8: 40, 32: 40, 64: 40},
        "paper_cpu_frames": {1: 3, 8: 2, 32: 2, 64: 2},
        "plain_frames": 2, "profile_paper": (64,), "profile_default": (32,), "naive_budget_s": 20.0,
        "eval_seeds": 3, "eval_clips": None, "eval_horizon": None,
    }


def run(args: argparse.Namespace) -> int:
    from bench import machine, models, report
    from bench.flops import decoder_graph, encoder_graph

    t_start = time.perf_counter()
    root = Path(__file__).resolve().parent.parent
    os.chdir(root)
    nproc = os.cpu_count() or 1
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        log.error("--sections: unknown %s (expected %s)", unknown, ",".join(SECTIONS))
        return 2
    plan = _plan(args.quick)
    work = Path(args.work).resolve()
    out_dir = Path(args.out)
    doc = Path(args.doc) if args.doc else (Path("docs/BENCHMARKS.md") if out_dir.resolve() == (root / "docs/bench").resolve()
                                           else out_dir / "BENCHMARKS.md")
    command = "python -m bench.run " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    cpu0 = machine.process_cpu_s()
    monitor = machine.ContentionMonitor(interval=2.0 if args.quick else 5.0).start()
    results: dict = {"command": command, "quick": args.quick, "sections": sections,
                     "machine": machine.describe(), "plan": {k: str(v) for k, v in plan.items()}, "notes": []}
    log.info("machine: %s", results["machine"])
    if str(args.threads) == "auto":
        results["thread_choice"] = machine.choose_threads(nproc, seconds=0.3 if args.quick else 0.6)
        threads = results["thread_choice"]["threads"]
        log.info("threads: %d (onnxruntime matmul GFLOP/s by thread count: %s)", threads,
                 {k: round(v) for k, v in results["thread_choice"]["probe_gflops"].items()})
    else:
        threads = int(args.threads)
    results["threads"] = threads

    paper = models.random_export("paper", work / "bundles")
    cpu = models.cpu_model(work / "bundles", args.bundle, args.torch_weights)
    results["models"] = [models.describe(paper), models.describe(cpu)]
    _int8 = {}

    def cpu_int8():  # built when first needed (from the bundle as it is then)
        if "m" not in _int8:
            _int8["m"] = models.int8_bundle(cpu, work)
        return _int8["m"]
    if not cpu.shipped and args.bundle is None:
        results["cpu_model_note"] = ("**The cpu model is a randomly initialised cpu-preset export**: the shipped bundle "
                                     "(`modiff/bundles/default`) did not exist when this ran. Its speed is the shipped "
                                     "model's (same graphs, same sizes); its quality numbers (section 6) are those of an "
                                     "untrained network and say nothing about the trained model. Rerun the command once "
                                     "the bundle is there: the harness picks it up.")
    elif cpu.shipped:
        results["cpu_model_note"] = "The cpu model is the shipped bundle (`modiff/bundles/default`)."
    else:
        results["cpu_model_note"] = f"The cpu model is the bundle given with `--bundle` ({Path(args.bundle).name})."
    log.info("models: %s (%.0f / %.1f MFLOP), %s (%.0f / %.1f MFLOP)", paper.label, encoder_graph(paper.dims) / 1e6,
             decoder_graph(paper.dims) / 1e6, cpu.label, encoder_graph(cpu.dims) / 1e6, decoder_graph(cpu.dims) / 1e6)

    spans: dict[str, tuple[float, float]] = {}

    def timed(name, fn):
        t0, m0 = time.perf_counter(), time.monotonic()
        log.info("=== %s", name)
        try:
            return fn()
        finally:
            spans[name] = (m0, time.monotonic())
            results.setdefault("section_seconds", {})[name] = round(time.perf_counter() - t0, 1)
            log.info("=== %s done in %.0f s", name, time.perf_counter() - t0)

    if "peak" in sections:
        results["peak"] = timed("peak", lambda: machine.peak(threads, plan["peak_sizes"], plan["peak_seconds"]))

    if "calls" in sections:
        from bench.calls import bench_model_calls

        from bench.calls import op_profile

        def calls():
            rows = []
            for m in (cpu, paper):
                rows += bench_model_calls(m, work, plan["call_batches"], plan["call_rounds"], plan["call_seconds"], threads)
            return rows

        results["calls"] = timed("calls", calls)
        b = max(plan["call_batches"])
        results["op_profiles"] = timed("op profiles", lambda: [op_profile(m, g, b, threads, runs=3 if args.quick else 10)
                                                              for m in (paper, cpu) for g in ("decoder", "encoder")])

    if "sampling" in sections:
        from bench.sampling import Setting, bench_setting

        S_paper = paper.diffusion_steps
        ds = cpu.default_sampler
        settings = [
            (paper, Setting("paper-faithful", "Paper-faithful", "ddpm", S_paper, 1, plan["paper_frames"]), True,
             plan["profile_paper"]),
            (cpu, Setting("default", "Shipped default", ds["name"], int(ds["steps"]), int(ds.get("frames_per_step", 1)),
                          plan["default_frames"]), True, plan["profile_default"]),
            (lambda: models.with_frames_per_step(cpu, work / "bundles", 1),
             Setting("paper-sampler-cpu", "Paper sampler on the cpu model", "ddpm", cpu.diffusion_steps, 1,
                     plan["paper_cpu_frames"]), False, ()),
            (cpu_int8, Setting("default-int8", "Shipped default, int8 graphs", ds["name"], int(ds["steps"]),
                               int(ds.get("frames_per_step", 1)), plan["default_frames"]), False, ()),
            (lambda: models.int8_bundle(paper, work), Setting("paper-faithful-int8", "Paper-faithful, int8 graphs",
                                                              "ddpm", S_paper, 1, plan["paper_frames"]), False, ()),
        ]

        eng = results["engine_config"] = timed("engine config", lambda: machine.choose_engine_config(
            cpu.bundle_dir, nproc, rounds=2 if args.quick else 3, seconds=0.2 if args.quick else 0.5))
        log.info("engine: %d onnxruntime thread(s), rows split across %d (%s)", eng["intra_threads"], eng["row_split"],
                 {k: round(v, 1) for k, v in eng["probe_ms"].items()})

        def sampling():
            out = []
            for m, st, naive, prof in settings:
                m = m() if callable(m) else m
                out.append(bench_setting(m, st, plan["sessions"], plan["rounds"], eng["intra_threads"], naive=naive,
                                         plain_frames=plan["plain_frames"] if naive else None, profile_at=prof,
                                         naive_budget_s=plan["naive_budget_s"], row_split=eng["row_split"],
                                         naive_max_threads=nproc))
            return out

        results["sampling"] = timed("sampling", sampling)

    if "e2e" in sections:
        from bench.e2e import bench_e2e

        def e2e(m, t, start=None, split=1):
            try:
                return bench_e2e(m.bundle_dir, t, quick=args.quick, start=start, row_split=split)
            except Exception as e:  # a server that does not start is a result to report, not a crash
                log.exception("end-to-end section failed")
                return {"error": str(e).splitlines()[0][:300], "threads": t, "row_split": split}

        def capacity(r):
            return tuple(sorted((s["max_realtime_streams"] for s in r.get("streams", [])), reverse=True))

        # every way of using the cores, whatever --threads says: on a small machine the server's event loop,
        # gRPC and the load client need a core too, so one model thread fewer can serve more streams
        results["e2e"] = timed("e2e", lambda: e2e(cpu, nproc))
        best_cfg, best = (nproc, 1), results["e2e"]
        if not args.quick and nproc != 1 and "streams" in results["e2e"]:
            start = {s["pattern"]: s["max_realtime_streams"] for s in results["e2e"]["streams"]}
            for key, cfg in (("e2e_1thread", (1, 1)), ("e2e_split", (1, nproc))):
                results[key] = timed(f"e2e ({cfg[0]} thread, rows split {cfg[1]})", lambda: e2e(cpu, cfg[0], start, cfg[1]))
                if capacity(results[key]) > capacity(best):
                    best_cfg, best = cfg, results[key]
        results["e2e_best_threads"], results["e2e_best_row_split"] = best_cfg
        if not args.quick and "streams" in best:
            start = {s["pattern"]: s["max_realtime_streams"] for s in best["streams"]}
            results["e2e_int8"] = timed("e2e (int8)", lambda: e2e(cpu_int8(), best_cfg[0], start, best_cfg[1]))

    if "quality" in sections:
        from bench.quality import bench_quality

        ds = cpu.default_sampler
        k = int(ds.get("frames_per_step", 1))
        qsettings = [("paper-faithful", cpu.bundle_dir, "ddpm", cpu.diffusion_steps, 1),
                     ("default", cpu.bundle_dir, ds["name"], int(ds["steps"]), k),
                     ("default-int8", cpu_int8().bundle_dir, ds["name"], int(ds["steps"]), k)]
        if k != 1:  # which half of the default's shortcut (fewer steps, more frames kept) costs the quality
            qsettings.append(("default-sampler-k1", cpu.bundle_dir, ds["name"], int(ds["steps"]), 1))
        results["quality_model"] = cpu.label
        results["quality"] = timed("quality", lambda: bench_quality(
            Path(args.eval_data), work, qsettings, plan["eval_seeds"], plan["eval_clips"], 1, plan["eval_horizon"]))
        results["notes"].append(
            "Quality (section 6) is measured on the cpu model for both sampler settings: the paper-preset model is "
            "benchmarked with random weights (speed needs no training), so its motion says nothing.")

    if "proposals" in sections:
        from bench.proposals import batchers_capacity

        base = results.get("e2e_1thread") or results.get("e2e") or {}
        start = {st["pattern"]: st["max_realtime_streams"] for st in base.get("streams", [])}

        def batchers():
            try:
                return batchers_capacity(cpu.bundle_dir, 1, 2, start, 4.0 if args.quick else 8.0, quick=args.quick)
            except Exception as e:
                log.exception("batchers proposal failed")
                return {"proposal": "batchers", "error": str(e).splitlines()[0][:300]}

        results["proposal_batchers"] = timed("proposals (batchers)", batchers)

    if "peak" in sections and ("sampling" in sections or "calls" in sections):
        end = timed("peak (again)", lambda: machine.peak(threads, plan["peak_sizes"], plan["peak_seconds"]))
        start = results["peak"]
        results["peak_start"], results["peak_end"] = start, end
        results["peak"] = end if end["peak_gflops"] > start["peak_gflops"] else start
    results["contention"] = monitor.stop()
    results["contention"]["per_section_other_cores"] = {k: monitor.between(*v) for k, v in spans.items()}
    results["contention"]["per_section_steal_cores"] = {k: monitor.between(*v, steal=True) for k, v in spans.items()}
    results["machine_end"] = machine.describe()
    results["seconds"] = time.perf_counter() - t_start
    results["cpu_cores_used"] = (machine.process_cpu_s() - cpu0) / results["seconds"]
    written = report.write_all(results, out_dir, doc, command)
    log.info("wrote %s in %.0f s", ", ".join(str(p) for p in written), results["seconds"])
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("httpx", "onnxscript", "onnx_ir", "torch.onnx", "torch.export", "service.engine", "model.runtime.bundle"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
