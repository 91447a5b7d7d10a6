"""Section 1 of ``bench.run``: encoder and decoder latency per call, per batch and execution variant
(the variants: docs/BENCHMARKS.md, "1. Model calls"), and onnxruntime's per-operator profile."""

from __future__ import annotations

import collections
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from bench import GRAPHS, sessions
from bench import flops as F
from bench.models import ModelUnderTest, int8_bundle
from bench.stats import interleave, median, per_call
from model.runtime.bundle import DISABLED_OPTIMIZERS, load_bundle, session_options

log = logging.getLogger(__name__)


def io_bound(sess, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]):
    """A call of ``sess`` with its inputs and outputs bound to fixed numpy buffers (no per-call allocation)."""
    binding = sess.io_binding()
    values = {n: ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(a)) for n, a in {**inputs, **outputs}.items()}
    for n, v in values.items():
        (binding.bind_ortvalue_input if n in inputs else binding.bind_ortvalue_output)(n, v)
    return lambda values=values: sess.run_with_iobinding(binding)  # the default keeps the buffers alive


def call_inputs(mut: ModelUnderTest, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random inputs of both graphs at ``batch`` rows."""
    d, rng = mut.dims, np.random.default_rng(seed)
    shapes = {"motion": (d.history_frames, d.pose_dim), "control": (d.history_frames + d.horizon_frames, d.control_dim),
              "y_s": (d.horizon_frames, d.pose_dim)}
    return {**{k: rng.standard_normal((batch, *v), dtype=np.float32) for k, v in shapes.items()},
            "step": rng.integers(1, mut.diffusion_steps + 1, size=batch).astype(np.int64)}


def bench_model_calls(mut: ModelUnderTest, work: Path, batches=(1, 4, 16, 64), rounds: int = 3,
                      seconds_per_case: float = 0.6, threads: int = 2) -> list[dict]:
    """One row per graph, variant and batch: ms (median, min, max over rounds), GFLOP/s, and the largest
    output difference from onnxruntime fp32 where the weights or arithmetic differ."""
    torch.set_num_threads(threads)
    bundle = load_bundle(mut.bundle_dir, threads, 1)
    bundles = {"onnxruntime fp32": bundle}  # the served path, model.runtime.bundle.Bundle
    if threads > 1:
        bundles["onnxruntime fp32, 1 thread"] = load_bundle(mut.bundle_dir, 1, 1)
        bundles[f"onnxruntime fp32, rows split across {threads} threads"] = load_bundle(mut.bundle_dir, 1, 1,
                                                                                       row_split=threads)
    int8 = load_bundle(int8_bundle(mut, work).bundle_dir, threads, 1)
    # sessions of the bundle's files of their own: as the bundle makes them (for IO binding), and with
    # onnxruntime's SkipLayerNorm fusion that bundle sessions leave out
    own, fused = (sessions(mut.bundle_dir, session_options(threads, 1, off)) for off in (DISABLED_OPTIMIZERS, ()))
    model, d, flops = mut.torch_model()[0], mut.dims, F.graph_flops(mut.dims)
    rows: list[dict] = []
    with torch.inference_mode():  # for the torch rows: no autograd
        for B in batches:
            x = call_inputs(mut, B, seed=B)
            t = {k: torch.from_numpy(v) for k, v in x.items()}
            ctx = bundle.encode(x["motion"], x["control"])
            feed = {"encoder": {k: x[k] for k in ("motion", "control")}, "decoder": {k: x[k] for k in ("y_s", "step")} | ctx}
            eps_ref, bound = bundle.denoise(x["y_s"], x["step"], ctx), {  # every output bound to a buffer
                g: io_bound(own[g], feed[g], {n: np.empty_like(v) for n, v in bundle.run_graph(g, feed[g]).items()})
                for g in GRAPHS}
            t_ctx, memory = model.encode(t["motion"], t["control"]), model.encoder(t["motion"], t["control"])
            enc = {"torch eager": lambda: model.encode(t["motion"], t["control"]),
                   **{k: lambda b=b: b.encode(x["motion"], x["control"]) for k, b in bundles.items()},
                   "onnxruntime fp32, IO binding": bound["encoder"],
                   "onnxruntime fp32, SkipLayerNorm fused": lambda: fused["encoder"].run(None, feed["encoder"]),
                   "onnxruntime int8": lambda: int8.encode(x["motion"], x["control"])}
            dec = {"torch eager": lambda: model.denoise(t["y_s"], t["step"], t_ctx),
                   # the memory's cross-attention K/V projected inside every call, as the paper's network does
                   "torch eager, no K/V cache": lambda: model.denoiser(t["y_s"], t["step"],
                                                                       *model.denoiser.project_memory(memory)),
                   **{k: lambda b=b: b.denoise(x["y_s"], x["step"], ctx) for k, b in bundles.items()},
                   "onnxruntime fp32, IO binding": bound["decoder"],
                   "onnxruntime fp32, SkipLayerNorm fused": lambda: fused["decoder"].run(None, feed["decoder"]),
                   "onnxruntime int8": lambda: int8.denoise(x["y_s"], x["step"], ctx)}
            errors = {}  # (graph, variant) -> largest output difference from onnxruntime fp32
            for variant in ("torch eager", "onnxruntime int8"):
                out = enc[variant]()
                errors["encoder", variant] = max(float(np.abs(np.asarray(out[n]) - ctx[n]).max()) for n in ctx)
                errors["decoder", variant] = float(np.abs(np.asarray(dec[variant]()) - eps_ref).max())
            for graph, cases in (("encoder", enc), ("decoder", dec)):
                for fn in cases.values():  # warm-up (first calls allocate)
                    fn()
                per_round = interleave({k: lambda fn=fn: per_call(fn, seconds_per_case / rounds)
                                        for k, fn in cases.items()}, rounds)
                for name, ts in per_round.items():
                    key, med = "decoder_uncached" if "no K/V cache" in name else graph, median(ts)
                    rows.append({"model": mut.label, "graph": graph, "variant": name, "batch": B, "ms": med * 1e3,
                                 "ms_min": min(ts) * 1e3, "ms_max": max(ts) * 1e3, "flops_per_sample": flops[key],
                                 "gflops": F.gflops(flops[key] * B, med), "max_abs_diff_vs_fp32": errors.get((graph, name))})
            log.info("%s batch %d: %s", mut.label, B, {(r["graph"], r["variant"]): round(r["ms"], 2) for r in rows
                                                       if r["batch"] == B})
    return rows


def op_profile(mut: ModelUnderTest, graph: str, batch: int, threads: int, runs: int = 10) -> dict:
    """onnxruntime's own profiler over ``runs`` calls: the share of kernel time per operator type."""
    x, so = call_inputs(mut, batch), session_options(threads)
    feed = {"motion": x["motion"], "control": x["control"]}
    if graph == "decoder":
        feed = {"y_s": x["y_s"], "step": x["step"], **load_bundle(mut.bundle_dir, threads, 1).encode(*feed.values())}
    so.enable_profiling = True
    with tempfile.TemporaryDirectory(prefix="bench-ortprof-") as tmp:
        so.profile_file_prefix = os.path.join(tmp, "prof")
        sess = ort.InferenceSession(str(mut.bundle_dir / f"{graph}.onnx"), so, providers=["CPUExecutionProvider"])
        for _ in range(runs + 2):
            sess.run(None, feed)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter = collections.Counter()
    for e in (e for e in events if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time")):
        per_op[e.get("args", {}).get("op_name", "?")] += e["dur"]
    total, model_runs = sum(per_op.values()), [e["dur"] for e in events if e.get("name") == "model_run"][2:]
    return {"model": mut.label, "graph": graph, "batch": batch, "threads": threads,
            "run_ms": median(model_runs) / 1e3 if model_runs else None,
            "ops": sorted(({"op": k, "share": v / total} for k, v in per_op.items()), key=lambda r: -r["share"])[:10]}
