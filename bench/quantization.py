"""``python -m bench.quantization --out docs/bench``: the int8 choice, error and speed side by side.

Each variant quantizes the shipped default's graphs with onnxruntime's dynamic quantization. For
each: the relative L2 error of every output against fp32 on recorded windows, twice, as this
CPU's onnxruntime computes it and as exact integer arithmetic computes it (onnx's reference
evaluator; what VNNI and AMX kernels compute, since they never saturate), and the time per call
at several batches, the variants interleaved round after round on one thread (ratios to fp32 are
medians of per-round ratios). Writes ``OUT/quantization.json`` and ``OUT/quantization.md``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from bench import GRAPHS, REPO, SHIPPED, machine, sessions
from bench.stats import fmt, interleave, markdown_table, median, per_call, write_outputs
from model.runtime.quantize import QUANTIZATION, quantize_graph

log = logging.getLogger("bench")

DATA = REPO / "data" / "prepared" / "humanoid3d.npz"
# name -> quantize_dynamic options; the shipped row is modiff quantize's own options
VARIANTS = {"int8, 8-bit weights": {"weight_type": "QInt8", "per_channel": True, "reduce_range": False},
            "int8, 7-bit weights (shipped)": QUANTIZATION,
            "uint8 weights": {"weight_type": "QUInt8", "per_channel": True, "reduce_range": False}}


def quantize_variants(src: Path, work: Path) -> dict[str, Path]:
    """Each variant's graphs under ``work`` (made once; the quantizer is deterministic)."""
    out = {}
    for name, opts in VARIANTS.items():
        d = out[name] = work / name.split(" (")[0].replace(", ", "-").replace(" ", "-")
        d.mkdir(parents=True, exist_ok=True)
        for g in GRAPHS:
            if not (d / f"{g}.onnx").is_file():
                quantize_graph(src / f"{g}.onnx", d / f"{g}.onnx", **opts)
    return out


def feeds(bundle, rows: int, seed: int) -> dict[str, dict[str, np.ndarray]]:
    """Encoder and decoder feeds of ``rows`` recorded windows (the decoder's context from fp32)."""
    from model.runtime.precision import reference_inputs, reference_outputs
    from model.runtime.quantize import reference_windows

    m = bundle.manifest
    inputs = reference_inputs(bundle, rows, seed, reference_windows(DATA, m.history_frames, m.horizon_frames))
    ctx = reference_outputs(bundle, inputs)
    return {"encoder": inputs["encoder"],
            "decoder": {**inputs["decoder"], **{k: ctx[f"encoder.{k}"] for k in bundle.context_inputs}}}


def errors(graphs: dict, names: dict, feed: dict, want: dict) -> dict[str, float]:
    """Relative L2 error against fp32 (``want``) of each output of each graph (``graphs[g].run``,
    whose outputs are ``names[g]``) on ``feed``."""
    return {f"{g}.{n}": float(np.linalg.norm(got - want[g][n]) / np.linalg.norm(want[g][n]))
            for g in GRAPHS for n, got in zip(names[g], graphs[g].run(None, feed[g]))}


def run(out: Path, work: Path, batches: tuple[int, ...], rounds: int, seconds: float) -> dict:
    from onnx.reference import ReferenceEvaluator

    from model.runtime.bundle import load_bundle, session_options

    dirs = {"fp32": SHIPPED, **quantize_variants(SHIPPED, work)}
    sess = {v: sessions(d, session_options(1)) for v, d in dirs.items()}
    names = {v: {g: [o.name for o in s[g].get_outputs()] for g in GRAPHS} for v, s in sess.items()}
    feed = feeds(load_bundle(SHIPPED), 16, seed=1)
    want = {g: dict(zip(names["fp32"][g], sess["fp32"][g].run(None, feed[g]))) for g in GRAPHS}
    cut = lambda d: {g: {k: v[:4] for k, v in d[g].items()} for g in GRAPHS}  # noqa: E731  (the evaluator is slow)
    result = {"machine": machine.describe(), "rows": 16, "exact_rows": 4, "variants": {}}
    for v in VARIANTS:
        exact = {g: ReferenceEvaluator(str(dirs[v] / f"{g}.onnx")) for g in GRAPHS}
        e, x = errors(sess[v], names[v], feed, want), errors(exact, names[v], cut(feed), cut(want))
        result["variants"][v] = {"error_here": e, "error_exact": x}
        log.info("%s: here %s, exact %s", v, fmt(max(e.values())), fmt(max(x.values())))
    result["times"] = {}
    for g in GRAPHS:
        for b in batches:
            fb = {k: np.ascontiguousarray(np.resize(a, (b,) + a.shape[1:])) for k, a in feed[g].items()}
            per_round = interleave({v: lambda s=s[g]: (s.run(None, fb), per_call(lambda: s.run(None, fb), seconds))[1]
                                    for v, s in sess.items()}, rounds)  # a warm-up call, then the timed ones
            result["times"][f"{g}/{b}"] = {v: {"ms": median(t) * 1e3, "speedup": median(
                [a / c for a, c in zip(per_round["fp32"], t)])} for v, t in per_round.items()}
    write_outputs(out, "quantization", result, tables(result))
    return result


def tables(r: dict) -> str:
    """The error table and the speed table of a result."""
    m = r["machine"]
    head = f"{m['date_utc']}, {m['cpu_model']}, {', '.join(m['cpu_flags'])}, onnxruntime {m['onnxruntime']}\n\n"
    outs = list(next(iter(r["variants"].values()))["error_here"])
    err = markdown_table(["variant", *(f"{o}: here / exact" for o in outs)],
                         [[v, *(f"{fmt(d['error_here'][o] * 100, 2)}% / {fmt(d['error_exact'][o] * 100, 2)}%" for o in outs)]
                          for v, d in r["variants"].items()])
    keys = list(r["times"])
    speed = markdown_table(["variant", *(f"{k.replace('/', ', batch ')}" for k in keys)],
                           [[v, *(f"{fmt(r['times'][k][v]['ms'])} ms ({fmt(r['times'][k][v]['speedup'], 2)}x)" for k in keys)]
                            for v in next(iter(r["times"].values()))])
    return (f"# int8 variants of the shipped default\n\n{head}Relative L2 error against fp32 ({r['rows']} recorded "
            f"windows here, {r['exact_rows']} exact):\n\n{err}\n\nTime per call, one thread (speed-up over fp32, median "
            f"of per-round ratios):\n\n{speed}\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.quantization", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO / "docs" / "bench")
    p.add_argument("--work", type=Path, default=REPO / "runs" / "bench" / "quantization")
    p.add_argument("--batches", default="1,8,32")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--seconds", type=float, default=0.3, help="timed seconds per call measurement")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger().setLevel(logging.INFO)
    run(a.out, a.work, tuple(int(b) for b in a.batches.split(",")), a.rounds, a.seconds)
    log.info("wrote %s and %s", a.out / "quantization.json", a.out / "quantization.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
