"""Writing the results: ``results.json``, ``throughput.png`` and ``docs/BENCHMARKS.md``.

Every number in the markdown is formatted from the results dict of the same run; the verdict
sentences are computed from it too, so the document never holds a number the command did not
measure.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from bench import flops as F
from bench.tables import fmt, fmt_spread, markdown_table

log = logging.getLogger(__name__)

TARGET_LIMIT_FRACTION = 0.75
TARGET_NAIVE_RATIO = 8.0
TARGET_STREAMS = 32
QUALITY_TOLERANCE = 0.20  # "close": f_est, v_tol^95 and bone RMSE each within 20% of the reference setting's


def quality_close(a: dict, b: dict, tol: float = QUALITY_TOLERANCE) -> tuple[bool, dict]:
    """Whether setting ``b``'s footstep and bone-length numbers are within ``tol`` of ``a``'s (relative)."""
    diffs = {}
    for k in ("f_est", "v_tol95", "rmse"):
        x, y = a.get(k), b.get(k)
        diffs[k] = None if x is None or y is None or x == 0 else (y - x) / abs(x)
    ok = all(d is not None and abs(d) <= tol for d in diffs.values())
    return ok, diffs


# ---------------------------------------------------------------------------------------------- targets

def _row(setting: dict, n: int) -> dict | None:
    for r in setting.get("rows", []):
        if r["sessions"] == n:
            return r
    return None


def limit_fps(results: dict, setting: dict) -> float | None:
    peak = results.get("peak", {}).get("peak_gflops")
    if not peak or not setting.get("flops_per_frame"):
        return None
    return F.frame_limit_fps(setting["flops_per_frame"], peak)


def verdicts(results: dict) -> list[dict]:
    """One entry per target: what, measured, met (bool or None), by how much."""
    out = []
    sampling = {s["setting"]: s for s in results.get("sampling", [])}
    for key, what in (("paper-faithful", "paper-faithful"), ("paper-faithful-int8", "paper-faithful, int8 graphs")):
        pf = sampling.get(key)
        if not pf:
            continue
        r64 = _row(pf, max(r["sessions"] for r in pf["rows"]))
        lim = limit_fps(results, pf)
        if r64 and lim:
            frac = r64["engine_aggregate_fps"] / lim
            out.append({
                "target": f"{what}: aggregate at {r64['sessions']} sessions >= {TARGET_LIMIT_FRACTION:.0%} of the fp32 limit",
                "measured": f"{fmt(r64['engine_aggregate_fps'])} frames/s = {frac:.0%} of {fmt(lim)} frames/s",
                "met": frac >= TARGET_LIMIT_FRACTION,
                "gap": None if frac >= TARGET_LIMIT_FRACTION else f"short by {TARGET_LIMIT_FRACTION - frac:.0%} of the limit "
                       f"({fmt(TARGET_LIMIT_FRACTION * lim - r64['engine_aggregate_fps'])} frames/s)",
                "value": frac,
            })
    for key in ("paper-faithful", "default"):
        s = sampling.get(key)
        r32 = _row(s, 32) if s else None
        if r32 and r32.get("ratio") is not None:
            ok = r32["ratio"] >= TARGET_NAIVE_RATIO
            out.append({
                "target": f"{key}: >= {TARGET_NAIVE_RATIO:g}x the naive baseline at 32 sessions",
                "measured": f"{r32['ratio']:.1f}x ({fmt(r32['engine_aggregate_fps'])} vs {fmt(r32['naive_aggregate_fps'])} frames/s)",
                "met": ok,
                "gap": None if ok else f"short by {TARGET_NAIVE_RATIO / r32['ratio']:.2f}x",
                "value": r32["ratio"],
            })
    for key in E2E_RUNS:
        e2e = results.get(key)
        if not (e2e and e2e.get("streams")):
            continue
        what = f"{'default, int8 graphs' if key == 'e2e_int8' else 'default'} ({cores_label(e2e)})"
        for s in e2e["streams"]:
            n = s["max_realtime_streams"]
            ok = n >= TARGET_STREAMS
            note = "" if s["first_failure"] is not None else " (the top of the ladder passed: the true limit is higher)"
            out.append({
                "target": f"{what}: >= {TARGET_STREAMS} real-time gRPC streams, p99 < 100 ms ({s['pattern']} client)",
                "measured": f"{n} streams{note}",
                "met": ok,
                "gap": None if ok else f"{TARGET_STREAMS - n} streams short ({n / TARGET_STREAMS:.0%} of the target)",
                "value": n,
            })
    q = {r["setting"]: r for r in results.get("quality", []) if "model" in r}
    for key, ref in (("default", "paper-faithful"), ("default-int8", "default")):
        if key in q and ref in q:
            a, b = q[ref]["model"], q[key]["model"]
            ok, d = quality_close(a, b)
            pct = ", ".join(f"{n} {v:+.0%}" if v is not None else f"{n} -" for n, v in
                            (("f_est", d["f_est"]), ("v_tol95", d["v_tol95"]), ("bone RMSE", d["rmse"])))
            out.append({
                "target": f"{key}: footstep and bone-length metrics close to the {ref} setting "
                          f"(each within {QUALITY_TOLERANCE:.0%})",
                "measured": (f"f_est {fmt(b['f_est'])} vs {fmt(a['f_est'])}, v_tol95 {fmt(b['v_tol95'])} vs "
                             f"{fmt(a['v_tol95'])} cm/s, bone RMSE {fmt(b['rmse'])} vs {fmt(a['rmse'])} cm ({pct})"),
                "met": ok,
                "gap": None if ok else f"outside {QUALITY_TOLERANCE:.0%}: {pct}",
                "value": None,
            })
    return out


# ---------------------------------------------------------------------------------------------- plot

def plot_throughput(results: dict, path: Path) -> Path | None:
    """Aggregate frames/s against concurrent sessions, engine and naive, per setting (PNG, Agg)."""
    settings = [s for s in results.get("sampling", []) if s.get("rows")]
    if not settings:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(settings), figsize=(5.2 * len(settings), 4.2), squeeze=False)
    for ax, s in zip(axes[0], settings):
        ns = [r["sessions"] for r in s["rows"]]
        eng = [r["engine_aggregate_fps"] for r in s["rows"]]
        lo = [r["engine_aggregate_fps"] - r["engine_aggregate_min"] for r in s["rows"]]
        hi = [r["engine_aggregate_max"] - r["engine_aggregate_fps"] for r in s["rows"]]
        ax.errorbar(ns, eng, yerr=[lo, hi], marker="o", capsize=3, label="engine (onnxruntime, batched)")
        if all(r.get("naive_aggregate_fps") for r in s["rows"]):
            ax.plot(ns, [r["naive_aggregate_fps"] for r in s["rows"]], marker="s", label="naive torch loop")
        lim = limit_fps(results, s)
        if lim:
            ax.axhline(lim, color="k", ls="--", lw=1, label=f"fp32 limit {fmt(lim)} frames/s")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(ns)
        ax.set_xticklabels([str(n) for n in ns])
        ax.set_xlabel("concurrent sessions")
        ax.set_ylabel("aggregate frames/s")
        ax.set_title(f"{s['title']}\n{s['model']}, {s['sampler']}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------- markdown

def _machine(results: dict) -> str:
    m = results["machine"]
    rows = [
        ("date", m["date_utc"]), ("nproc", str(m["nproc"])), ("CPU model (/proc/cpuinfo)", m["cpu_model"]),
        ("vector units", ", ".join(m.get("cpu_flags") or []) or "-"), ("memory", f"{m.get('mem_gib')} GiB"),
        ("Python", m["python"]), ("numpy", m["numpy"]), ("onnxruntime", m["onnxruntime"]), ("torch", m.get("torch") or "-"),
        ("threads (onnxruntime intra-op, sections 1-2; the naive loop probes its own)", _threads_text(results)),
        ("engine configuration (sections 3-4)", _engine_text(results)),
        ("1-minute load average at start / end", f"{m.get('load_avg_1m')} / {results.get('machine_end', {}).get('load_avg_1m')}"),
        ("other busy processes at start / end", f"{_busy(m)} / {_busy(results.get('machine_end', {}))}"),
        ("cores used by other processes during each section (mean)", _per_section(results)),
        ("cores taken by the hypervisor (`steal` in /proc/stat) during each section (mean)",
         _per_section(results, "per_section_steal_cores")),
        ("niceness of the benchmark at end", str(results.get("machine_end", {}).get("niceness", "-"))),
        ("CPU cores the benchmark (and its children) used on average",
         fmt(results.get("cpu_cores_used")) if results.get("cpu_cores_used") is not None else "-"),
    ]
    return markdown_table(["", ""], rows, align="ll")


def contention_banner(results: dict) -> str:
    """A warning when other processes used the cores during the run (from the run's contention monitor)."""
    c = results.get("contention") or {}
    m, e = results.get("machine", {}), results.get("machine_end", {})
    nproc = m.get("nproc") or 1
    mean, peak_, frac = c.get("mean_other_cores"), c.get("max_other_cores"), c.get("busy_fraction")
    if mean is None:  # older results: the start/end probes only
        mean = max(sum(p["cores"] for p in (m.get("busy_processes") or [])),
                   sum(p["cores"] for p in (e.get("busy_processes") or [])))
    steal = c.get("mean_steal_cores")
    stolen = ("" if steal is None else
              f" The hypervisor, though, took {fmt(steal, 2)} of the {nproc} cores on average (at most "
              f"{fmt(c.get('max_steal_cores'), 2)}; `steal` in /proc/stat, time given to other guests of this virtual "
              "machine): no process shows it, and every figure below was measured on what was left.")
    if (mean or 0) < 0.1 and (peak_ or 0) < 0.5:
        return (f"Other work on the machine during the run (sampled every {fmt(c.get('interval_s'))} s): "
                f"other processes used {fmt(mean, 2)} cores on average, at most {fmt(peak_, 2)}: no other work." + stolen) if c else ""
    names = ", ".join(f"{t['name']} {fmt(t['mean_cores'], 2)}" for t in c.get("top", [])) or "see the machine table"
    return (f"> **This run shared the machine.** Other processes used {fmt(mean, 2)} of the {nproc} cores on average "
            f"(at most {fmt(peak_, 2)}; at least 0.3 cores during {frac:.0%} of the run; by mean cores: {names}). "
            f"`--threads auto` chose {results.get('threads')} onnxruntime thread(s). Absolute figures (latency, frames/s, "
            "stream capacity) are lower than on a quiet machine, and sections measured while the others ran are hit "
            "hardest; the ratios measured side by side (engine against naive, variants of one call) are the robust "
            "numbers." + stolen if frac is not None else
            f"> **This run shared the machine** (other processes: {names}).")


def _per_section(results: dict, key: str = "per_section_other_cores") -> str:
    per = (results.get("contention") or {}).get(key) or {}
    return ", ".join(f"{k} {fmt(v, 2)}" for k, v in per.items() if v is not None) or "-"


def _busy(m: dict) -> str:
    b = m.get("busy_processes")
    if b is None:
        return "-"
    return ", ".join(f"{p['name']} (nice {p['nice']}, {fmt(p['cores'], 2)} cores)" for p in b) or "none"


def _threads_text(results: dict) -> str:
    t = str(results["threads"])
    c = results.get("thread_choice")
    if c:
        probe = ", ".join(f"{k}: {fmt(v)}" for k, v in c["probe_gflops"].items())
        t += (f" (`--threads auto`: onnxruntime 512x512 matmul GFLOP/s by thread count {probe}, medians of "
              f"{c.get('rounds', 1)} alternating rounds; the fewest threads within 15% of the best)")
    return t


def _engine_text(results: dict) -> str:
    e = results.get("engine_config")
    if not e:
        return "-"
    probe = ", ".join(f"{k}: {fmt(v)} ms" for k, v in e["probe_ms"].items())
    return (f"{cores_label({'threads': e['intra_threads'], 'row_split': e['row_split']})}: the fastest for one "
            f"autoregressive step of the cpu model at batch {e['batch']} (an encoder call and 10 decoder calls; {probe})")


def _models(results: dict) -> str:
    rows = []
    for mdl in results["models"]:
        d = mdl["dims"]
        rows.append((mdl["label"], mdl["preset"],
                     f"D={d['width']}, H={d['heads']}, FF={d['ff_width']}, layers {d['motion_layers']}+{d['control_layers']}"
                     f"+{d['cross_layers']}+{d['decoder_layers']}, T_h={d['history_frames']}, T_p={d['horizon_frames']}, P={d['pose_dim']}",
                     fmt(mdl["flops"]["encoder"] / 1e6), fmt(mdl["flops"]["decoder"] / 1e6),
                     fmt(mdl["flops"]["decoder_uncached"] / 1e6), mdl["torch_source"]))
    return markdown_table(["model", "preset", "dimensions", "encoder MFLOP/sample", "decoder MFLOP/sample",
                           "decoder without K/V cache", "torch weights"], rows, align="lllrrrl")


def _calls(results: dict) -> str:
    parts = []
    calls = results.get("calls", [])
    models = list(dict.fromkeys(r["model"] for r in calls))
    for model in models:
        rows_m = [r for r in calls if r["model"] == model]
        batches = sorted({r["batch"] for r in rows_m})
        keys = list(dict.fromkeys((r["graph"], r["variant"]) for r in rows_m))
        table = []
        for graph, variant in keys:
            cells = [graph, variant]
            by_b = {r["batch"]: r for r in rows_m if r["graph"] == graph and r["variant"] == variant}
            for b in batches:
                r = by_b.get(b)
                cells.append(fmt_spread(r["ms"], r["ms_min"], r["ms_max"]) if r else "-")
            for b in batches:
                r = by_b.get(b)
                cells.append(fmt(r["gflops"]) if r else "-")
            diffs = [r["max_abs_diff_vs_fp32"] for r in by_b.values() if r.get("max_abs_diff_vs_fp32") is not None]
            cells.append(f"{max(diffs):.2g}" if diffs else "-")
            table.append(cells)
        header = (["graph", "variant"] + [f"ms at batch {b}" for b in batches] + [f"GFLOP/s at {b}" for b in batches]
                  + ["max abs diff vs onnxruntime fp32"])
        parts.append(f"**{model}**\n\n" + markdown_table(header, table, align="ll" + "r" * (2 * len(batches) + 1)))
    return "\n\n".join(parts)


def _op_profiles(results: dict) -> str:
    profs = results.get("op_profiles") or []
    if not profs:
        return ""
    ops = list(dict.fromkeys(o["op"] for p in profs for o in p["ops"][:6]))
    rows = []
    for p in profs:
        share = {o["op"]: o["share"] for o in p["ops"]}
        rows.append([f"{p['model']}, {p['graph']}", fmt(p["run_ms"])] + [f"{share[o]:.0%}" if o in share else "-" for o in ops])
    return ("Where onnxruntime spends a call (its own profiler, share of kernel time per operator type, batch "
            f"{profs[0]['batch']}; MatMul/FusedMatMul/Gemm are the counted FLOPs, the rest is layout, normalisation and "
            "activation work):\n\n" + markdown_table(["graph", "ms per call"] + ops, rows))


def _peak(results: dict) -> str:
    p = results["peak"]
    rows = []
    for engine, sizes in p["engines"].items():
        rows.append([engine] + [fmt_spread(v["median"], v["min"], v["max"]) for v in sizes.values()])
    sizes = list(next(iter(p["engines"].values())).keys()) if p["engines"] else []
    t = markdown_table(["engine"] + [f"{n}x{n} GFLOP/s" for n in sizes], rows)
    extra = ""
    if results.get("peak_end") and results.get("peak_start"):
        used = "start" if p is results["peak_start"] or p == results["peak_start"] else "end"
        extra = (f" Measured at the start of the run: {fmt(results['peak_start']['peak_gflops'])} GFLOP/s, at the end: "
                 f"{fmt(results['peak_end']['peak_gflops'])} GFLOP/s; the table shows the {used} and the limits use the "
                 "larger peak (the conservative choice for the fractions).")
    return t + (f"\n\nPeak: **{fmt(p['peak_gflops'])} GFLOP/s** ({p['peak_engine']}, {p['peak_size']}x{p['peak_size']}, "
                f"{p['threads']} threads).{extra}")


def _limits(results: dict) -> str:
    rows = []
    for s in results.get("sampling", []):
        lim = limit_fps(results, s)
        best = max(s["rows"], key=lambda r: r["engine_aggregate_fps"]) if s["rows"] else None
        rows.append((s["title"], s["model"], s["sampler"], fmt(s["flops_per_frame"] / 1e6), fmt(lim),
                     fmt(best["engine_aggregate_fps"]) if best else "-",
                     f"{best['engine_aggregate_fps'] / lim:.0%}" if best and lim else "-",
                     str(best["sessions"]) if best else "-"))
    return markdown_table(["setting", "model", "sampler", "MFLOP per frame", "limit frames/s (peak / FLOPs)",
                           "best engine frames/s", "fraction of limit", "at sessions"], rows, align="lllrrrrr")


def _sampling(results: dict, s: dict) -> str:
    lim = limit_fps(results, s)
    rows = []
    naive = any(r.get("naive_aggregate_fps") is not None for r in s["rows"])
    for r in s["rows"]:
        cells = [str(r["sessions"]), str(r["frames_per_session"]),
                 fmt_spread(r["engine_aggregate_fps"], r["engine_aggregate_min"], r["engine_aggregate_max"]),
                 fmt(r["engine_per_stream_fps"]), f"{r['engine_aggregate_fps'] / lim:.0%}" if lim else "-",
                 f"{r['model_time_share']:.0%} ({r['encoder_time_share']:.0%} + {r['decoder_time_share']:.0%})",
                 fmt(r["mean_decoder_batch"])]
        if naive:
            star = " †" if r.get("naive_requests_measured", r["sessions"]) < r["sessions"] else ""
            cells += [fmt_spread(r["naive_aggregate_fps"], r["naive_aggregate_min"], r["naive_aggregate_max"]) + star,
                      fmt(r["naive_per_stream_fps"]) + star, fmt_spread(r["ratio"], r["ratio_min"], r["ratio_max"], 2) + "x"]
        rows.append(cells)
    header = ["sessions", "frames each", "engine aggregate frames/s", "engine per stream", "of fp32 limit",
              "time in model calls (enc + dec)", "mean decoder batch"]
    if naive:
        header += ["naive aggregate frames/s", "naive per stream", "engine / naive"]
    text = markdown_table(header, rows)
    notes = []
    if any(r.get("naive_requests_measured", r["sessions"]) < r["sessions"] for r in s["rows"]):
        notes.append("† The naive loop served requests one after another until its time budget "
                     f"({fmt(s.get('naive_budget_s'))} s per round) ran out: the aggregate is measured over the requests "
                     "served (it does not depend on N for a sequential server), the per-stream figure extrapolates the "
                     "queue from the median request time.")
    if s.get("naive_threads") is not None:
        probe = ", ".join(f"{k} thread(s): {v:.2f} ms" for k, v in s["naive_thread_probe_ms"].items())
        notes.append(f"Naive loop: torch eager with {s['naive_threads']} thread(s), the faster in a probe "
                     f"(decoder call at batch 1: {probe}).")
    if s.get("plain_algorithm2"):
        p = s["plain_algorithm2"]
        notes.append(f"Algorithm 2 taken literally (the whole network, encoder included, at every diffusion step; "
                     f"{fmt(p['flops_per_frame'] / 1e9)} GFLOP per frame): {fmt(p['fps'])} frames/s for one request "
                     f"({p['frames']} frames).")
    if not all(r.get("finite", True) for r in s["rows"]):
        notes.append("**Some engine outputs were not finite** (random weights under this sampler).")
    return text + ("\n\n" + " ".join(notes) if notes else "")


def _profile(results: dict) -> str:
    parts = []
    for s in results.get("sampling", []):
        for n, p in (s.get("profiles") or {}).items():
            rows = [(r["function"], str(r["calls"]), fmt(r["tottime_s"]), f"{r['share']:.1%}") for r in p["top"]]
            parts.append(f"**{s['title']}, {n} sessions** (tick loop without the service: {fmt(p['fps'])} frames/s, "
                         f"{fmt(p['wall_s'])} s):\n\n" + markdown_table(["function (own time)", "calls", "seconds", "share"],
                                                                          rows, align="lrrr"))
    return "\n\n".join(parts)


E2E_RUNS = ("e2e", "e2e_1thread", "e2e_split", "e2e_int8")


def cores_label(e: dict) -> str:
    """How a server used the cores: its onnxruntime threads and row split."""
    t, k = e.get("threads"), e.get("row_split") or 1
    txt = f"{t} onnxruntime thread{'s' if t != 1 else ''}"
    return txt + (f", rows split across {k} threads" if k > 1 else "")


def _e2e(results: dict, key: str = "e2e") -> str:
    e = results.get(key)
    if not e:
        return "_not run_"
    if e.get("error"):
        return f"_failed: {e['error']}_"
    parts = []
    for s in e["streams"]:
        rows = [(str(t["streams"]), fmt(t["p50_ms"]), fmt(t["p90_ms"]), fmt(t["p99_ms"]), fmt(t["worst_stream_p99_ms"]),
                 fmt(t["min_stream_fps"]), str(t["errors"]), fmt(t.get("server_cpu_cores")),
                 fmt(t.get("server_cpu_ms_per_frame")), "pass" if t["passed"] else "fail")
                for t in s["trials"]]
        parts.append(f"**gRPC `StreamGenerate`, {s['pattern']} client** — largest passing load: "
                     f"**{s['max_realtime_streams']} streams**" + ("" if s["first_failure"] is not None else
                                                                    " (every load of the ladder passed)") + "\n\n"
                     + markdown_table(["streams", "p50 ms", "p90 ms", "p99 ms", "worst stream p99 ms", "slowest stream frames/s",
                                       "errors", "server CPU cores", "server CPU ms per frame", "verdict"], rows))
    rows = [(str(r["concurrency"]), str(r["frames_per_request"]), fmt(r["requests_per_s"]), fmt(r["frames_per_s"]),
             fmt(r["p50_ms"]), fmt(r["p90_ms"]), fmt(r["p99_ms"]), str(r["errors"]), fmt(r.get("server_cpu_cores"))) for r in e["rest"]]
    parts.append("**REST `POST /generate`** (the model's default sampler)\n\n" + markdown_table(
        ["clients", "frames per request", "requests/s", "frames/s", "p50 ms", "p90 ms", "p99 ms", "errors", "server CPU cores"], rows))
    return "\n\n".join(parts)


def _quality(results: dict) -> str:
    q = results.get("quality") or []
    if not q:
        return "_not run_"
    rows = []
    rec = next((r["recorded"] for r in q if "recorded" in r), None)
    if rec:
        rows.append(("recorded data", "-", fmt(rec["f_est"]), fmt(rec["v_tol95"]), fmt(rec["mu"]), fmt(rec["sigma"]),
                     fmt(rec["f_max"]), fmt(rec["rmse"]), fmt(rec["skate"]), "-"))
    for r in q:
        if "model" not in r:
            rows.append((r["setting"], "-", *(["-"] * 7), f"failed: {r.get('error')}"))
            continue
        m = r["model"]

        def pm(k):
            return f"{fmt(m[k])} ± {fmt(m[k + '_std'], 2)}" if m.get(k) is not None and m.get(k + "_std") else fmt(m.get(k))

        rows.append((r["setting"], f"{r.get('bundle', '-')}, {r['sampler']}, k={r['frames_per_step']}", pm("f_est"), pm("v_tol95"), pm("mu"),
                     pm("sigma"), pm("f_max"), pm("rmse"), pm("skate"), fmt(r["seconds"])))
    first = next((r for r in q if "model" in r), None)
    head = ""
    if first:
        head = (f"Model: {results['quality_model']}. Test clips: {first.get('clips')} of `{first.get('data_file')}`, "
                f"{first.get('generated_frames')} frames generated per clip, {first.get('seeds')} seed(s) per clip "
                f"(mean ± std over seeds). Command per row: `{first['command']}` (sampler and K per row).\n\n")
    return head + markdown_table(["setting", "bundle, sampler", "f_est", "v_tol^95 cm/s", "μ s", "σ s", "f_max", "bone RMSE cm",
                                  "skate cm/s", "eval seconds"], rows)


def _analysis(results: dict) -> str:
    """Computed sentences: what limits each setting, from the measured shares and ratios."""
    lines = []
    calls = {(r["model"], r["graph"], r["variant"], r["batch"]): r for r in results.get("calls", [])}
    peak = results.get("peak", {}).get("peak_gflops")
    c = results.get("contention") or {}
    steal = (c.get("per_section_steal_cores") or {}).get("sampling")
    nproc = results.get("machine", {}).get("nproc") or 1
    if steal is not None and peak:
        lines.append(f"During this section the hypervisor took {fmt(steal, 2)} of the {nproc} cores on average "
                     "(machine table), while the limit divides by the matmul peak measured in a burst: the fractions "
                     f"below are of a machine the engine only partly had (about {fmt(nproc - steal, 2)} cores).")
    for s in results.get("sampling", []):
        if not s["rows"]:
            continue
        top = s["rows"][-1]
        lim = limit_fps(results, s)
        share = top["model_time_share"]
        model, variant = s["model"], "onnxruntime fp32"
        if model.endswith(", int8"):
            model, variant = model[: -len(", int8")], "onnxruntime int8"
        elif (s.get("row_split") or 1) > 1:
            variant = f"onnxruntime fp32, rows split across {s['row_split']} threads"
        elif s.get("threads") == 1 and nproc > 1:
            variant = "onnxruntime fp32, 1 thread"
        dec = calls.get((model, "decoder", variant, 64))
        enc = calls.get((model, "encoder", variant, 64))
        txt = (f"- **{s['title']}** ({s['model']}, {s['sampler']}) at {top['sessions']} sessions: "
               f"{fmt(top['engine_aggregate_fps'])} frames/s"
               + (f" = {top['engine_aggregate_fps'] / lim:.0%} of the {fmt(lim)} frames/s fp32 limit" if lim else "")
               + f"; {share:.0%} of the wall time is inside onnxruntime ({top['encoder_time_share']:.0%} encoder, "
               f"{top['decoder_time_share']:.0%} decoder), the remaining {1 - share:.0%} is the engine's Python "
               f"(batcher, tick, sampler updates, asyncio)")
        if dec and peak:
            txt += (f". The decoder call itself (`{variant}`) runs at {fmt(dec['gflops'])} GFLOP/s at batch 64 "
                    f"({dec['gflops'] / peak:.0%} of the {fmt(peak)} GFLOP/s matmul peak)")
        if enc and peak:
            txt += f", the encoder at {fmt(enc['gflops'])} GFLOP/s ({enc['gflops'] / peak:.0%})"
        txt += (": the ceiling is onnxruntime's efficiency on these small matrices (T_p = 10 tokens per row, width "
                f"{s.get('width', '?')}), not the engine."
                if share >= 0.85 else ": the engine's own overhead is a visible part of the time.")
        lines.append(txt)
    return "\n".join(lines)


def _analysis_e2e(results: dict) -> str:
    """What bounds the stream capacity: server CPU per frame at the largest passing load."""
    lines = []
    nproc = results.get("machine", {}).get("nproc") or 1
    for key in E2E_RUNS:
        e = results.get(key)
        if not e or not e.get("streams"):
            continue
        for s in e["streams"]:
            passed = [t for t in s["trials"] if t["passed"] and t.get("server_cpu_ms_per_frame")]
            failed = [t for t in s["trials"] if not t["passed"] and t.get("server_cpu_cores") is not None]
            if not passed:
                continue
            t = max(passed, key=lambda x: x["streams"])
            bound = nproc * 1e3 / (t["server_cpu_ms_per_frame"] * 20.0)
            txt = (f"- {'int8' if key == 'e2e_int8' else 'fp32'} ({cores_label(e)}), {s['pattern']}: at {t['streams']} streams the "
                   f"server spends {fmt(t['server_cpu_ms_per_frame'])} ms of CPU per delivered frame "
                   f"({fmt(t['server_cpu_cores'])} cores); at that cost all {nproc} cores would carry about "
                   f"{fmt(bound)} streams at 20 frames/s")
            if failed:
                f = min(failed, key=lambda x: x["streams"])
                txt += (f". The first failing load ({f['streams']} streams) used {fmt(f['server_cpu_cores'])} cores with "
                        f"p99 {fmt(f['p99_ms'])} ms")
            lines.append(txt + ".")
    if lines:
        lines.insert(0, "Stream capacity: a joystick client sends one control per frame, so each frame is one "
                        "autoregressive step (an encoder call and every diffusion step) whatever `frames_per_step` says; "
                        "`joystick-lookahead1` (`StreamStart.lookahead = 1`) lets a step keep 2 frames, and `chunk4` 4 frames. "
                        "The load client shares the cores.")
    return "\n".join(lines)


def markdown(results: dict, command: str, plot_name: str | None) -> str:
    v = verdicts(results)
    target_rows = [(x["target"], x["measured"], "met" if x["met"] else ("missed" if x["met"] is False else "see table"),
                    x["gap"] or "-") for x in v]
    quick = " (**--quick smoke run: short measurements, not the reference numbers**)" if results.get("quick") else ""
    banner = contention_banner(results)
    cpu_note = results.get("cpu_model_note", "")
    out = [
        "# Benchmarks",
        "",
        f"Every number on this page was written by one command{quick}:",
        "",
        f"    {command}",
        "",
        "(`bench/run.py`; `--quick` gives a ~2-minute smoke run; `--bundle DIR` benchmarks another bundle as the cpu model). "
        "The machine is shared with other work, so read every figure as ±25% and compare only within one run: the engine and "
        "the naive baseline are measured alternately, round after round, and ratios are medians of per-round ratios; cells "
        "read `median (min-max)` over rounds.",
        "",
        banner,
        "",
        "## Machine",
        "",
        _machine(results),
        "",
        "## Models under test",
        "",
        "FLOPs: 2 per multiply-accumulate of every matrix product, attention products included; elementwise work is not "
        "counted (`bench/flops.py`, checked against `torch.utils.flop_counter` in tests/bench). The served encoder graph "
        "includes the decoder's cross-attention K/V projection, computed once per autoregressive step.",
        "",
        _models(results),
        "",
        cpu_note,
        "",
        "## Targets",
        "",
        markdown_table(["target", "measured", "verdict", "gap"], target_rows, align="llll") if target_rows else "_no target measured_",
        "",
        "## 1. Model calls",
        "",
        f"Command: `{command}` (section `calls`). Milliseconds per call, `median (min-max)` over rounds; GFLOP/s from the "
        "analytic count at the median.",
        "",
        _calls(results) or "_not run_",
        "",
        _op_profiles(results),
        "",
        "## 2. The machine's limit",
        "",
        f"Command: `{command}` (section `peak`). fp32 square matmul on {results['threads']} threads, each engine in its own "
        "process (`bench/machine.py`).",
        "",
        _peak(results) if results.get("peak") else "_not run_",
        "",
        "Limit in frames/s of each sampler setting = peak GFLOP/s / GFLOP per generated frame (encoder once per "
        "autoregressive step plus one decoder call per diffusion step, divided by the frames kept per step):",
        "",
        _limits(results) if results.get("sampling") and results.get("peak") else "_not run_",
        "",
        "## 3-4. Sampling through the engine, against the naive baseline",
        "",
        f"Command: `{command}` (section `sampling`). The engine is `service.engine.Engine` in-process (continuous batching "
        "over diffusion steps), N concurrent requests of F frames each; the naive baseline is the PyTorch reference sampler "
        "(paper Algorithm 2, batch 1, eager) serving the same N requests one after another with the same weights, sampler "
        "and seeds. Per-stream frames/s = F / the request's completion time.",
        "",
    ]
    for s in results.get("sampling", []):
        out += [f"### {s['title']}: {s['model']}, {s['sampler']}", "", _sampling(results, s), ""]
    if plot_name:
        out += [f"![aggregate throughput against concurrent sessions]({plot_name})", ""]
    out += ["### Where the time goes", "", _analysis(results), "", _profile(results), "",
            "## 5. End to end (live `modiff serve` on loopback)", "",
            f"Command: `{command}` (section `e2e`). Load clients in a separate process on the same cores "
            "(`bench/e2e.py`); frame latency = receive time of a frame minus the send time of its control; a load passes "
            "with no errors, every frame delivered, every stream >= 19.5 frames/s and p99 < 100 ms. `joystick` sends one "
            "control per 50 ms, `joystick-lookahead1` the same with `StreamStart.lookahead = 1`, `chunk4` four controls "
            "per 200 ms.", "",
            f"### fp32, {cores_label(results.get('e2e', {}))} (`MODIFF_INTRA_OP_THREADS`)", "",
            _e2e(results), ""]
    if results.get("e2e_1thread"):
        out += ["### fp32, 1 onnxruntime thread (the other core left to the event loop, gRPC and the client)", "",
                _e2e(results, "e2e_1thread"), ""]
    if results.get("e2e_split"):
        out += [f"### fp32, {cores_label(results['e2e_split'])} (`MODIFF_INTRA_OP_THREADS=1 MODIFF_ROW_SPLIT="
                f"{results['e2e_split'].get('row_split')}`)", "", _e2e(results, "e2e_split"), ""]
    if results.get("e2e_int8"):
        out += [f"### int8 graphs, {cores_label(results['e2e_int8'])} (the best fp32 configuration above)", "",
                _e2e(results, "e2e_int8"), ""]
    ana = _analysis_e2e(results)
    if ana:
        out += ["### What bounds the streams", "", ana, ""]
    out += [
            "## 6. Quality beside speed (`modiff eval`)", "",
            f"Command: `{command}` (section `quality`), which runs the `modiff eval` command shown below per setting.", "",
            _quality(results), ""]
    if results.get("notes"):
        out += ["## Notes", ""] + [f"- {n}" for n in results["notes"]] + [""]
    out += [f"Raw results: `{results.get('results_file', 'results.json')}`. Total run time: {fmt(results.get('seconds'))} s.", ""]
    return "\n".join(out)


def _rel(p: Path) -> str:
    """A path relative to the repository root when inside it (no machine paths in the docs)."""
    root = Path(__file__).resolve().parent.parent
    try:
        return str(Path(p).resolve().relative_to(root))
    except ValueError:
        return Path(p).name


def write_all(results: dict, out_dir: Path, doc: Path | None, command: str) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    png = plot_throughput(results, out_dir / "throughput.png")
    if png:
        written.append(png)
    results["results_file"] = _rel(out_dir / "results.json")
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=float, allow_nan=True) + "\n")
    written.append(out_dir / "results.json")
    plot_rel = None
    if png:
        plot_rel = os.path.relpath(Path(png).resolve(), Path(doc).resolve().parent) if doc else png.name
    md = markdown(results, command, plot_rel)
    (out_dir / "tables.md").write_text(md)
    written.append(out_dir / "tables.md")
    if doc:
        Path(doc).write_text(md)
        written.append(Path(doc))
    return written
