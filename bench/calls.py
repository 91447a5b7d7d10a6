"""Section 1: encoder and decoder latency per call, per batch size and execution variant.

Variants (each on the same weights and inputs, timed in interleaved rounds):

- ``torch eager``: ``MoDiff.encode`` / ``MoDiff.denoise`` under ``torch.inference_mode``.
- ``torch eager, no K/V cache`` (decoder only): the memory's cross-attention keys and values
  projected inside every decoder call, as a network written straight from the paper would do.
- ``onnxruntime fp32``: the served path, ``model.runtime.bundle.Bundle.encode/denoise``.
- ``onnxruntime fp32, 1 thread``: the same with one intra-op thread; ``rows split across N
  threads``: the rows of a call split across N such calls at once (``Bundle``'s ``row_split``).
- ``onnxruntime fp32, IO binding``: inputs and outputs bound to preallocated buffers.
- ``onnxruntime fp32, SkipLayerNorm fused``: onnxruntime's default optimisations, with the
  SkipLayerNormalization fusion the bundle sessions leave out
  (``model.runtime.bundle.DISABLED_OPTIMIZERS``).
- ``onnxruntime int8``: ``modiff quantize`` (``onnxruntime.quantization.quantize_dynamic``: int8
  weights, dynamic uint8 activations) of both graphs; its largest output difference from fp32
  is reported.

GFLOP/s = the analytic FLOPs of the call (``bench.flops``) over its median time.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from bench import flops as F
from bench.models import ModelUnderTest
from bench.stats import interleave, median, per_call

log = logging.getLogger(__name__)


def io_bound(sess, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]):
    """A call of ``sess`` with its inputs and outputs bound to fixed numpy buffers (no per-call allocation)."""
    import onnxruntime as ort

    binding = sess.io_binding()
    values = {n: ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(a)) for n, a in {**inputs, **outputs}.items()}
    for n, v in values.items():
        (binding.bind_ortvalue_input if n in inputs else binding.bind_ortvalue_output)(n, v)
    return lambda values=values: sess.run_with_iobinding(binding)  # the default keeps the buffers alive


def _inputs(mut: ModelUnderTest, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    d = mut.dims
    rng = np.random.default_rng(seed)
    return {
        "motion": rng.standard_normal((batch, d.history_frames, d.pose_dim), dtype=np.float32),
        "control": rng.standard_normal((batch, d.history_frames + d.horizon_frames, d.control_dim), dtype=np.float32),
        "y_s": rng.standard_normal((batch, d.horizon_frames, d.pose_dim), dtype=np.float32),
        "step": rng.integers(1, mut.diffusion_steps + 1, size=batch).astype(np.int64),
    }


def bench_model_calls(mut: ModelUnderTest, work: Path, batches=(1, 4, 16, 64), rounds: int = 3,
                      seconds_per_case: float = 0.6, threads: int = 2) -> list[dict]:
    """Latency rows for one model: {model, graph, variant, batch, ms, ms_min, ms_max, gflops, ...}."""
    import onnxruntime as ort
    import torch

    from bench.models import int8_bundle
    from model.runtime.bundle import load_bundle, session_options

    torch.set_num_threads(threads)
    bundle = load_bundle(mut.bundle_dir, threads, 1)
    variants = {"onnxruntime fp32": bundle}  # the served path, model.runtime.bundle.Bundle, of each graph
    if threads > 1:
        variants["onnxruntime fp32, 1 thread"] = load_bundle(mut.bundle_dir, 1, 1)
        # rows across threads, 1 onnxruntime thread each
        variants[f"onnxruntime fp32, rows split across {threads} threads"] = load_bundle(mut.bundle_dir, 1, 1,
                                                                                        row_split=threads)
    q = load_bundle(int8_bundle(mut, work).bundle_dir, threads, 1)
    fused_enc, fused_dec = (ort.InferenceSession(str(mut.bundle_dir / f"{g}.onnx"), session_options(threads, 1, ()),
                                                 providers=["CPUExecutionProvider"]) for g in ("encoder", "decoder"))
    model = mut.torch_model()[0]
    d = mut.dims
    flops = {"encoder": F.encoder_graph(d), "decoder": F.decoder_graph(d), "decoder_uncached": F.decoder_uncached(d)}
    rows: list[dict] = []
    with torch.inference_mode():  # for the torch rows: no autograd
        for B in batches:
            x = _inputs(mut, B, seed=B)
            ctx = bundle.encode(x["motion"], x["control"])
            eps_ref = bundle.denoise(x["y_s"], x["step"], ctx)
            enc_cases = {k: lambda b=b: b.encode(x["motion"], x["control"]) for k, b in variants.items()}
            dec_cases = {k: lambda b=b: b.denoise(x["y_s"], x["step"], ctx) for k, b in variants.items()}
            enc_cases["onnxruntime fp32, IO binding"] = io_bound(bundle._enc, {"motion": x["motion"], "control": x["control"]},
                                                                {n: np.empty_like(v) for n, v in ctx.items()})
            dec_cases["onnxruntime fp32, IO binding"] = io_bound(bundle._dec, {"y_s": x["y_s"], "step": x["step"], **ctx},
                                                                {bundle.manifest.decoder_output: np.empty_like(eps_ref)})
            fused = "onnxruntime fp32, SkipLayerNorm fused"
            enc_cases[fused] = lambda: fused_enc.run(None, {"motion": x["motion"], "control": x["control"]})
            dec_cases[fused] = lambda: fused_dec.run(None, {"y_s": x["y_s"], "step": x["step"], **ctx})
            errors = {}  # (graph, variant) -> largest output difference from onnxruntime fp32

            def compare(variant: str, context: dict, eps) -> None:
                errors["encoder", variant] = max(float(np.abs(np.asarray(context[n]) - ctx[n]).max()) for n in ctx)
                errors["decoder", variant] = float(np.abs(np.asarray(eps) - eps_ref).max())

            enc_cases["onnxruntime int8"] = lambda: q.encode(x["motion"], x["control"])
            dec_cases["onnxruntime int8"] = lambda: q.denoise(x["y_s"], x["step"], ctx)
            compare("onnxruntime int8", q.encode(x["motion"], x["control"]), q.denoise(x["y_s"], x["step"], ctx))
            tm, tc = torch.from_numpy(x["motion"]), torch.from_numpy(x["control"])
            ty, ts = torch.from_numpy(x["y_s"]), torch.from_numpy(x["step"])
            t_ctx, memory = model.encode(tm, tc), model.encoder(tm, tc)

            def t_enc():
                return model.encode(tm, tc)

            def t_dec():
                return model.denoise(ty, ts, t_ctx)

            def t_dec_nocache():
                k, v = model.denoiser.project_memory(memory)
                return model.denoiser(ty, ts, k, v)

            enc_cases = {"torch eager": t_enc, **enc_cases}
            dec_cases = {"torch eager": t_dec, "torch eager, no K/V cache": t_dec_nocache, **dec_cases}
            compare("torch eager", t_ctx, t_dec())
            for graph, cases in (("encoder", enc_cases), ("decoder", dec_cases)):
                for fn in cases.values():  # warm-up (first calls allocate)
                    fn()
                per_round = interleave({k: lambda fn=fn: per_call(fn, seconds_per_case / rounds) for k, fn in cases.items()},
                                       rounds)
                for name, ts_ in per_round.items():
                    key = "decoder_uncached" if "no K/V cache" in name else graph
                    med = median(ts_)
                    rows.append({
                        "model": mut.label, "graph": graph, "variant": name, "batch": B,
                        "ms": med * 1e3, "ms_min": min(ts_) * 1e3, "ms_max": max(ts_) * 1e3,
                        "flops_per_sample": flops[key], "gflops": F.gflops(flops[key] * B, med),
                        "max_abs_diff_vs_fp32": errors.get((graph, name)),
                    })
            log.info("%s batch %d: encoder %s | decoder %s", mut.label, B,
                     {r["variant"]: round(r["ms"], 2) for r in rows if r["batch"] == B and r["graph"] == "encoder"},
                     {r["variant"]: round(r["ms"], 2) for r in rows if r["batch"] == B and r["graph"] == "decoder"})
    return rows


def op_profile(mut: ModelUnderTest, graph: str, batch: int, threads: int, runs: int = 10) -> dict:
    """onnxruntime's own profiler over ``runs`` calls: time per operator type (share of kernel time)."""
    import onnxruntime as ort

    from model.runtime.bundle import load_bundle, session_options

    x = _inputs(mut, batch)
    feed = {"motion": x["motion"], "control": x["control"]}
    if graph == "decoder":
        feed = {"y_s": x["y_s"], "step": x["step"], **load_bundle(mut.bundle_dir, threads, 1).encode(*feed.values())}
    so = session_options(threads)
    so.enable_profiling = True
    with tempfile.TemporaryDirectory(prefix="bench-ortprof-") as tmp:
        so.profile_file_prefix = os.path.join(tmp, "prof")
        sess = ort.InferenceSession(str(mut.bundle_dir / f"{graph}.onnx"), so, providers=["CPUExecutionProvider"])
        for _ in range(runs + 2):
            sess.run(None, feed)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    model_runs = [e["dur"] for e in events if e.get("name") == "model_run"][2:]
    total = 0.0
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + e["dur"]
            total += e["dur"]
    ops = sorted(({"op": k, "share": v / total} for k, v in per_op.items()), key=lambda r: -r["share"])
    return {"model": mut.label, "graph": graph, "batch": batch, "threads": threads,
            "run_ms": median(model_runs) / 1e3 if model_runs else None, "ops": ops[:10]}
