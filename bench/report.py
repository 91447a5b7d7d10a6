"""The files of a ``bench.run``: ``OUT/results.json`` and ``OUT/tables.md``, tables only, every cell from
the results of the same run (what they mean: docs/BENCHMARKS.md). ``python -m bench.report
RESULTS.json [--out DIR]`` renders a stored run's tables again; the keys of removed sections are ignored."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench import REPO
from bench import flops as F
from bench.stats import fmt, fmt_spread, markdown_table, write_outputs

TARGET_LIMIT_FRACTION = 0.75
TARGET_NAIVE_RATIO = 8.0


def limit_fps(results: dict, setting: dict) -> float | None:
    peak = results.get("peak", {}).get("peak_gflops")
    return F.frame_limit_fps(setting["flops_per_frame"], peak) if peak and setting.get("flops_per_frame") else None


def verdicts(results: dict) -> list[dict]:
    """One entry per target: what, measured, met (bool), by how much."""
    out, sampling = [], {s["setting"]: s for s in results.get("sampling", [])}

    def target(target: str, measured: str, met: bool, gap: str, value) -> None:
        out.append({"target": target, "measured": measured, "met": met, "gap": None if met else gap, "value": value})

    for key, what in (("paper-faithful", "paper-faithful"), ("paper-faithful-int8", "paper-faithful, int8 graphs")):
        pf = sampling.get(key)
        if lim := limit_fps(results, pf) if pf and pf["rows"] else None:
            r = max(pf["rows"], key=lambda x: x["sessions"])
            fps, frac = r["engine_aggregate_fps"], r["engine_aggregate_fps"] / lim
            target(f"{what}: aggregate at {r['sessions']} sessions >= {TARGET_LIMIT_FRACTION:.0%} of the fp32 limit",
                   f"{fmt(fps)} frames/s = {frac:.0%} of {fmt(lim)} frames/s", frac >= TARGET_LIMIT_FRACTION,
                   f"short by {TARGET_LIMIT_FRACTION - frac:.0%} of the limit "
                   f"({fmt(TARGET_LIMIT_FRACTION * lim - fps)} frames/s)", frac)
    for key in ("paper-faithful", "default"):
        r = next((x for x in sampling.get(key, {}).get("rows", []) if x["sessions"] == 32), None)
        if r and r.get("ratio") is not None:
            target(f"{key}: >= {TARGET_NAIVE_RATIO:g}x the naive baseline at 32 sessions",
                   f"{r['ratio']:.1f}x ({fmt(r['engine_aggregate_fps'])} vs {fmt(r['naive_aggregate_fps'])} frames/s)",
                   r["ratio"] >= TARGET_NAIVE_RATIO, f"short by {TARGET_NAIVE_RATIO / r['ratio']:.2f}x", r["ratio"])
    return out


def _kv(rows) -> str:
    return markdown_table(["", ""], [(k, str(v)) for k, v in rows], align="ll")


def _machine(results: dict) -> str:
    m, end, c = results["machine"], results.get("machine_end", {}), results.get("contention") or {}
    rows = [("date", m["date_utc"]), ("nproc", m["nproc"]), ("CPU model (/proc/cpuinfo)", m["cpu_model"]),
            ("vector units", ", ".join(m.get("cpu_flags") or []) or "-"), ("memory", f"{m.get('mem_gib')} GiB"),
            ("Python", m["python"]), ("numpy", m["numpy"]), ("onnxruntime", m["onnxruntime"]),
            ("torch", m.get("torch") or "-"), ("onnxruntime threads (sections 1-2)", str(results["threads"]))]
    if e := results.get("engine_config"):
        t, k = e["intra_threads"], e["row_split"]
        rows.append(("engine configuration (sections 3-4)", f"{t} onnxruntime thread{'s' * (t != 1)}"
                     + (f", rows split across {k} threads" if k > 1 else "") + f" (one autoregressive step at batch "
                     f"{e['batch']}: " + ", ".join(f"{k}: {fmt(v)} ms" for k, v in e["probe_ms"].items()) + ")"))
    rows.append(("1-minute load average at start / end", f"{m.get('load_avg_1m')} / {end.get('load_avg_1m')}"))
    if c:
        top = ", ".join(f"{x['name']} {fmt(x['mean_cores'], 2)}" for x in c.get("top", [])) or "-"
        rows += [(f"cores used by other processes (every {fmt(c.get('interval_s'))} s): mean / max / share of the run "
                  ">= 0.3; by mean cores", f"{fmt(c.get('mean_other_cores'), 2)} / {fmt(c.get('max_other_cores'), 2)} / "
                  f"{fmt(c.get('busy_fraction'), 2)}; {top}"),
                 ("cores taken by the hypervisor (`steal` in /proc/stat): mean / max",
                  f"{fmt(c.get('mean_steal_cores'), 2)} / {fmt(c.get('max_steal_cores'), 2)}")]
    rows += [("niceness of the benchmark at end", end.get("niceness", "-")),
             ("CPU cores the benchmark (and its children) used on average", fmt(results.get("cpu_cores_used"))),
             ("total run time, s", fmt(results.get("seconds")))]
    return _kv(rows)


def _sections(results: dict) -> str:
    c, seconds = results.get("contention") or {}, results.get("section_seconds") or {}
    other, steal = c.get("per_section_other_cores") or {}, c.get("per_section_steal_cores") or {}
    rows = [(n, fmt(seconds.get(n)), fmt(other.get(n), 2), fmt(steal.get(n), 2)) for n in dict.fromkeys([*seconds, *other])]
    return markdown_table(["section", "seconds", "other processes' cores (mean)", "hypervisor steal, cores (mean)"],
                          rows) if rows else ""


def _models(results: dict) -> str:
    rows = [(mdl["label"], mdl["preset"], f"D={d['width']}, H={d['heads']}, FF={d['ff_width']}, layers "
             f"{d['motion_layers']}+{d['control_layers']}+{d['cross_layers']}+{d['decoder_layers']}, T_h={d['history_frames']}, "
             f"T_p={d['horizon_frames']}, P={d['pose_dim']}",
             *(fmt(mdl["flops"][k] / 1e6) for k in ("encoder", "decoder", "decoder_uncached")), mdl["torch_source"])
            for mdl in results["models"] for d in [mdl["dims"]]]
    return markdown_table(["model", "preset", "dimensions", "encoder MFLOP/sample", "decoder MFLOP/sample",
                           "decoder without K/V cache", "torch weights"], rows, align="lllrrrl")


def _calls(results: dict) -> str:
    parts, calls = [], results.get("calls", [])
    for model in dict.fromkeys(r["model"] for r in calls):
        rows_m = [r for r in calls if r["model"] == model]
        batches, table = sorted({r["batch"] for r in rows_m}), []
        for graph, variant in dict.fromkeys((r["graph"], r["variant"]) for r in rows_m):
            by_b = {r["batch"]: r for r in rows_m if r["graph"] == graph and r["variant"] == variant}
            diffs = [r["max_abs_diff_vs_fp32"] for r in by_b.values() if r.get("max_abs_diff_vs_fp32") is not None]
            table.append([graph, variant]
                         + [fmt_spread(r["ms"], r["ms_min"], r["ms_max"]) if (r := by_b.get(b)) else "-" for b in batches]
                         + [fmt(r["gflops"]) if (r := by_b.get(b)) else "-" for b in batches]
                         + [f"{max(diffs):.2g}" if diffs else "-"])
        header = (["graph", "variant"] + [f"ms at batch {b}" for b in batches] + [f"GFLOP/s at {b}" for b in batches]
                  + ["max abs diff vs onnxruntime fp32"])
        parts.append(f"**{model}**\n\n" + markdown_table(header, table, align="ll" + "r" * (2 * len(batches) + 1)))
    if profs := results.get("op_profiles") or []:
        ops = list(dict.fromkeys(o["op"] for p in profs for o in p["ops"][:6]))
        rows = [[f"{p['model']}, {p['graph']}", fmt(p["run_ms"])] + [f"{share[o]:.0%}" if o in share else "-" for o in ops]
                for p in profs for share in [{o["op"]: o["share"] for o in p["ops"]}]]
        parts.append(f"**onnxruntime profile, share of kernel time per operator type, batch {profs[0]['batch']}**\n\n"
                     + markdown_table(["graph", "ms per call"] + ops, rows))
    return "\n\n".join(parts)


def _peak(results: dict) -> str:
    p = results["peak"]
    sizes = list(next(iter(p["engines"].values())).keys()) if p["engines"] else []
    rows = [[engine] + [fmt_spread(v["median"], v["min"], v["max"]) for v in by.values()] for engine, by in p["engines"].items()]
    peaks = [("peak", f"{fmt(p['peak_gflops'])} GFLOP/s ({p['peak_engine']}, {p['peak_size']}x{p['peak_size']}, "
                      f"{p['threads']} threads)")]
    if results.get("peak_start") and results.get("peak_end"):
        peaks += [("peak at the start / end of the run", f"{fmt(results['peak_start']['peak_gflops'])} / "
                                                          f"{fmt(results['peak_end']['peak_gflops'])} GFLOP/s")]
    return markdown_table(["engine"] + [f"{n}x{n} GFLOP/s" for n in sizes], rows) + "\n\n" + _kv(peaks)


def _limits(results: dict) -> str:
    rows = []
    for s in results.get("sampling", []):
        lim, best = limit_fps(results, s), max(s["rows"], key=lambda r: r["engine_aggregate_fps"]) if s["rows"] else None
        rows.append((s["title"], s["model"], s["sampler"], fmt(s["flops_per_frame"] / 1e6), fmt(lim),
                     fmt(best["engine_aggregate_fps"]) if best else "-",
                     f"{best['engine_aggregate_fps'] / lim:.0%}" if best and lim else "-",
                     str(best["sessions"]) if best else "-"))
    return markdown_table(["setting", "model", "sampler", "MFLOP per frame", "limit frames/s (peak / FLOPs)",
                           "best engine frames/s", "fraction of limit", "at sessions"], rows, align="lllrrrrr")


def _sampling(results: dict, s: dict) -> str:
    lim, naive = limit_fps(results, s), any(r.get("naive_aggregate_fps") is not None for r in s["rows"])
    header = ["sessions", "frames each", "engine aggregate frames/s", "engine per stream", "of fp32 limit",
              "time in model calls (enc + dec)", "mean decoder batch"]
    header += ["naive aggregate frames/s", "naive per stream", "engine / naive"] if naive else []
    rows = []
    for r in s["rows"]:
        rows.append([str(r["sessions"]), str(r["frames_per_session"]),
                     fmt_spread(r["engine_aggregate_fps"], r["engine_aggregate_min"], r["engine_aggregate_max"])
                     + ("" if r.get("finite", True) else " (not finite)"),
                     fmt(r["engine_per_stream_fps"]), f"{r['engine_aggregate_fps'] / lim:.0%}" if lim else "-",
                     f"{r['model_time_share']:.0%} ({r['encoder_time_share']:.0%} + {r['decoder_time_share']:.0%})",
                     fmt(r["mean_decoder_batch"])])
        if naive:  # † the naive loop's time budget ran out before the N-th request (docs/BENCHMARKS.md)
            star = " †" if r.get("naive_requests_measured", r["sessions"]) < r["sessions"] else ""
            rows[-1] += [fmt_spread(r["naive_aggregate_fps"], r["naive_aggregate_min"], r["naive_aggregate_max"]) + star,
                         fmt(r["naive_per_stream_fps"]) + star, fmt_spread(r["ratio"], r["ratio_min"], r["ratio_max"], 2) + "x"]
    return markdown_table(header, rows)


def _naive(results: dict) -> str:
    rows = [(s["title"], fmt(s.get("naive_budget_s")), str(s.get("naive_threads", "-")),
             ", ".join(f"{k}: {v:.2f}" for k, v in (s.get("naive_thread_probe_ms") or {}).items()) or "-",
             fmt(p.get("flops_per_frame", 0) / 1e9) if p else "-", fmt(p.get("fps")), str(p.get("frames", "-")))
            for s in results.get("sampling", []) if s.get("naive_threads") is not None or s.get("plain_algorithm2")
            for p in [s.get("plain_algorithm2") or {}]]
    return markdown_table(["setting", "naive time budget per round, s", "naive torch threads",
                           "decoder ms at batch 1 by torch threads", "plain Algorithm 2 GFLOP per frame",
                           "plain Algorithm 2 frames/s", "frames"], rows, align="lrrlrrr") if rows else ""


def _profile(results: dict) -> str:
    return "\n\n".join(
        f"**{s['title']}, {n} sessions** (tick loop without the service: {fmt(p['fps'])} frames/s, {fmt(p['wall_s'])} s)"
        "\n\n" + markdown_table(["function (own time)", "calls", "seconds", "share"], [
            (r["function"], str(r["calls"]), fmt(r["tottime_s"]), f"{r['share']:.1%}") for r in p["top"]], align="lrrr")
        for s in results.get("sampling", []) for n, p in (s.get("profiles") or {}).items())


def markdown(results: dict) -> str:
    """Every table of a run, under the headings of docs/BENCHMARKS.md; the command once, at the top."""
    quick = " (`--quick` smoke run: short measurements, not the reference numbers)" if results.get("quick") else ""
    targets = [(x["target"], x["measured"], "met" if x["met"] else "missed", x["gap"] or "-") for x in verdicts(results)]
    out = ["# Benchmark tables", "", f"Written by{quick}:", "", f"    {results['command']}", "",
           "## Machine", "", _machine(results), "", _sections(results), "",
           "## Models under test", "", _models(results), "",
           "## Targets", "", markdown_table(["target", "measured", "verdict", "gap"], targets, align="llll")
           if targets else "_no target measured_", "",
           "## 1. Model calls", "", _calls(results) or "_not run_", "",
           "## 2. The machine's limit", "", _peak(results) if results.get("peak") else "_not run_", "",
           _limits(results) if results.get("sampling") and results.get("peak") else "", "",
           "## 3-4. Sampling through the engine, against the naive baseline", ""]
    for s in results.get("sampling", []):
        out += [f"### {s['title']}: {s['model']}, {s['sampler']}", "", _sampling(results, s), ""]
    if results.get("sampling"):
        out += ["### The naive loop and plain Algorithm 2", "", _naive(results), "",
                "### Where the time goes", "", _profile(results), ""]
    return "\n".join(x for i, x in enumerate(out) if x or (i and out[i - 1])) + "\n"


def write_all(results: dict, out_dir: Path) -> list[Path]:
    """``results.json`` and ``tables.md`` in ``out_dir``."""
    path = (Path(out_dir) / "results.json").resolve()  # relative to the repository when inside it: no machine paths
    results["results_file"] = str(path.relative_to(REPO)) if path.is_relative_to(REPO) else path.name
    return write_outputs(out_dir, "results", results, markdown(results), indent=1, md_name="tables")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.report", description="tables.md again from a stored results.json "
                                 "(after a change of this file)")
    ap.add_argument("results", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="directory for tables.md (default: beside results.json)")
    args = ap.parse_args(argv)
    out = args.out or args.results.parent
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(markdown(json.loads(args.results.read_text())), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
