"""Sections 3-4 of ``bench.run``: ``service.engine.Engine`` in this process against the naive PyTorch
loop, interleaved (what each measures: docs/BENCHMARKS.md, "3-4. Sampling")."""

from __future__ import annotations

import asyncio
import cProfile
import logging
import pstats
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bench import flops as F
from bench.calls import call_inputs
from bench.live import request_inputs
from bench.models import ModelUnderTest
from bench.stats import interleave, median, per_call, spread, time_calls
from model.nn.reference_sampler import sample
from model.runtime.bundle import load_bundle
from model.runtime.rollout import GenerationJob, run_to_completion
from model.runtime.samplers import SamplerSpec
from service.engine import Engine
from model.runtime.samplers import SamplerSpec
from service.schemas.generate import GenerateSpec
from service.settings import Settings

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Setting:
    """A sampler setting on a model: the key of one sampling table."""

    key: str  # "paper-faithful", "default", ...
    title: str
    sampler: str  # ddpm / ddim
    steps: int  # decoder calls per autoregressive step
    frames_per_step: int
    frames: dict = field(default_factory=dict)  # sessions -> frames per session

    def label(self) -> str:
        return f"{self.sampler.upper()} {self.steps} steps, {self.frames_per_step} frame(s) kept per step"


def engine_config(mut: ModelUnderTest, threads: int, batch: int = 64, rounds: int = 3, seconds: float = 0.5) -> dict:
    """How the engine uses ``threads`` cores: the fastest of ``threads`` onnxruntime threads, one thread
    with the rows split across ``threads``, and one thread, for one autoregressive step's model calls
    (an encoder call and ten decoder calls at ``batch`` rows), alternating rounds."""
    x = call_inputs(mut, batch)
    bundles = {c: load_bundle(mut.bundle_dir, c[0], 1, row_split=c[1]) for c in sorted({(threads, 1), (1, threads), (1, 1)})}

    def step(b) -> None:
        ctx = b.encode(x["motion"], x["control"])
        for _ in range(10):
            b.denoise(x["y_s"], x["step"], ctx)

    for b in bundles.values():
        step(b)  # warm-up
    runs = interleave({c: lambda b=b: per_call(lambda: step(b), seconds) for c, b in bundles.items()}, rounds)
    probe = {f"{t} thread(s), rows split {k}": median(v) * 1e3 for (t, k), v in runs.items()}
    intra, split = min(runs, key=lambda c: median(runs[c]))
    log.info("engine: %d onnxruntime thread(s), rows split across %d (%s ms)", intra, split,
             {k: round(v, 1) for k, v in probe.items()})
    return {"intra_threads": intra, "row_split": split, "batch": batch, "probe_ms": probe}


def engine_run(bundle, setting: Setting, n: int, frames: int, threads: int) -> dict:
    """N concurrent requests of ``frames`` frames through a fresh engine, with the seconds, calls and
    rows of its encoder and decoder calls (its own metrics)."""
    big = max(64, n)
    engine = Engine(Settings(warmup=False, max_active_jobs=big, max_queue=big, max_batch_rows=big, max_streams=big,
                             stream_capacity=big, max_frames_per_request=max(600, frames), request_timeout_s=3600.0,
                             intra_op_threads=threads, inter_op_threads=1, metrics_enabled=False), bundle=bundle)
    hp, hc, ctrl = request_inputs(bundle.manifest, frames)
    specs = [GenerateSpec(f"bench-{i}", hp, hc, ctrl, i, SamplerSpec(setting.sampler, setting.steps)) for i in range(n)]

    async def one(spec):
        t, r = time.perf_counter(), await engine.generate(spec)
        return time.perf_counter() - t, len(r.frames), bool(np.all(np.isfinite(r.frames)))

    async def run():
        await engine.start()
        t0, results = time.perf_counter(), await asyncio.gather(*(one(s) for s in specs))
        wall = time.perf_counter() - t0
        await engine.stop()
        return wall, results

    wall, results = asyncio.run(run())
    if (total := sum(r[1] for r in results)) != n * frames:
        raise RuntimeError(f"engine returned {total} frames, expected {n * frames}")
    value = engine.metrics.registry.get_sample_value
    return {"wall_s": wall, "frames": total, "aggregate_fps": total / wall,
            "per_stream_fps": median([r[1] / r[0] for r in results]), "finite": all(r[2] for r in results),
            **{f"{part}_{k}": value(name, {"model": engine.model().name, "graph": part}) for part in ("encoder", "decoder")
               for k, name in (("s", "modiff_model_call_seconds_sum"), ("calls", "modiff_model_call_seconds_count"),
                               ("rows", "modiff_batch_size_sum"))}}


class _WholeNetwork:
    """MoDiff as Algorithm 2 writes it: eps_theta(y_s, s, x, c), encoder and decoder at every diffusion step."""

    def __init__(self, model) -> None:
        self.model, self.cfg = model, model.cfg

    def encode(self, motion, control):
        return motion, control

    def denoise(self, y_s, step, context):
        return self.model(*context, y_s, step)


class Naive:
    """The PyTorch reference sampler (``model.nn.reference_sampler``, paper Algorithm 2, batch 1, eager)
    serving requests one after another, with the engine's weights, sampler and inputs."""

    def __init__(self, mut: ModelUnderTest, setting: Setting, manifest) -> None:
        self.model, self.manifest, self.setting = mut.torch_model()[0], manifest, setting
        self.sampler, self.threads, self._inputs = SamplerSpec(setting.sampler, setting.steps), 1, {}

    def request(self, seed: int, frames: int, whole_network: bool = False) -> np.ndarray:
        """One request; ``whole_network``: plain Algorithm 2 (``_WholeNetwork``)."""
        if frames not in self._inputs:
            norm, (hp, hc, ctrl) = self.manifest.normalization, request_inputs(self.manifest, frames)
            self._inputs[frames] = (norm.normalize_pose(hp), norm.normalize_control(hc), norm.normalize_control(ctrl))
        return sample(_WholeNetwork(self.model) if whole_network else self.model, self.manifest.schedule,
                      *self._inputs[frames], np.random.default_rng(seed), self.sampler, self.setting.frames_per_step,
                      self.manifest.prediction)

    def probe_threads(self, candidates: tuple[int, ...], seconds: float = 1.0) -> dict[int, float]:
        """Seconds per decoder call at batch 1 for each torch thread count (interleaved); keeps the fastest."""
        m = self.manifest
        y, s = torch.randn(1, m.horizon_frames, m.pose_dim), torch.tensor([m.schedule.steps // 2])
        with torch.inference_mode():
            ctx = self.model.encode(torch.randn(1, m.history_frames, m.pose_dim),
                                    torch.randn(1, m.history_frames + m.horizon_frames, 3))

        def probe(t: int) -> float:
            torch.set_num_threads(t)
            with torch.inference_mode():
                return median(time_calls(lambda: self.model.denoise(y, s, ctx), 3, seconds / 3 / len(candidates)))

        per_call_s = {t: median(v) for t, v in interleave({t: lambda t=t: probe(t) for t in candidates}, 3).items()}
        self.threads = min(per_call_s, key=per_call_s.get)
        torch.set_num_threads(self.threads)
        return per_call_s

    def run(self, n: int, frames: int, budget_s: float | None = None) -> dict:
        """N requests one after another; per-stream frames/s = F / each request's completion time. With
        ``budget_s``, it stops after the request that crosses the budget: the completion times of the
        requests not served are extrapolated as i x the median request time (``requests_measured`` < N)."""
        torch.set_num_threads(self.threads)
        t0, done_at, durations, total = time.perf_counter(), [], [], 0
        for i in range(n):
            t1 = time.perf_counter()
            total += self.request(i, frames).shape[0]
            durations.append(time.perf_counter() - t1)
            done_at.append(time.perf_counter() - t0)
            if budget_s is not None and done_at[-1] >= budget_s:
                break
        wall, measured, per_req = time.perf_counter() - t0, len(done_at), median(durations)
        done_at += [done_at[-1] + per_req * (k + 1) for k in range(n - measured)]
        return {"wall_s": wall, "frames": total, "aggregate_fps": total / wall, "requests": n,
                "requests_measured": measured, "per_stream_fps": median([frames / t for t in done_at])}


def profile_tick_loop(bundle, setting: Setting, n: int, frames: int) -> dict:
    """cProfile of ``run_to_completion`` over N jobs (the engine's work without the service): the top 12
    functions by own time."""
    m, (hp, hc, ctrl) = bundle.manifest, request_inputs(bundle.manifest, frames)
    jobs = [GenerationJob(m, hp, hc, ctrl, seed=i, sampler=SamplerSpec(setting.sampler, setting.steps),
                          frames_per_step=setting.frames_per_step) for i in range(n)]
    prof, t0 = cProfile.Profile(), time.perf_counter()
    prof.runcall(run_to_completion, bundle, jobs)
    wall, st = time.perf_counter() - t0, pstats.Stats(prof).stats
    total = sum(v[2] for v in st.values())  # own time over all functions
    rows = [{"function": f"{Path(file).name}:{func}" if file != "~" else func, "calls": nc, "tottime_s": tt,
             "share": tt / total if total else float("nan")}
            for (file, _, func), (_, nc, tt, _, _) in sorted(st.items(), key=lambda kv: -kv[1][2])[:12]]
    return {"wall_s": wall, "profiled_s": total, "frames": n * frames, "fps": n * frames / wall, "top": rows}


def bench_setting(mut: ModelUnderTest, setting: Setting, sessions: tuple[int, ...], rounds: int, threads: int,
                  row_split: int = 1, naive: bool = True, plain_frames: int | None = None,
                  profile_at: tuple[int, ...] = (), naive_budget_s: float | None = None,
                  naive_max_threads: int | None = None) -> dict:
    """The engine (``threads`` onnxruntime threads, ``row_split``) at each concurrency, against the naive
    loop (``naive``: on the faster of 1 .. ``naive_max_threads`` torch threads), in alternating rounds."""
    bundle = load_bundle(mut.bundle_dir, threads, 1, row_split=row_split)
    out = {"model": mut.label, "setting": setting.key, "title": setting.title, "sampler": setting.label(),
           "flops_per_frame": F.flops_per_frame(mut.dims, setting.steps, setting.frames_per_step), "threads": threads,
           "row_split": row_split, "width": mut.dims.width, "naive_budget_s": naive_budget_s, "rows": [],
           "profiles": {}}
    nv = Naive(mut, setting, bundle.manifest) if naive else None
    if nv is not None:
        probe = nv.probe_threads(tuple(sorted({1, threads, naive_max_threads or threads})))
        out["naive_thread_probe_ms"], out["naive_threads"] = {str(k): v * 1e3 for k, v in probe.items()}, nv.threads
        nv.request(0, setting.frames_per_step)  # warm-up
    engine_run(bundle, setting, 1, setting.frames_per_step, threads)  # warm-up
    for n in sessions:
        frames, eng, nai = setting.frames[n], [], []
        for r in range(rounds):
            eng.append(engine_run(bundle, setting, n, frames, threads))
            nai += [nv.run(n, frames, naive_budget_s)] if nv is not None else []
            log.info("%s / %s, %d sessions x %d frames, round %d: engine %.2f fps%s", mut.label, setting.key, n,
                     frames, r + 1, eng[-1]["aggregate_fps"], f", naive {nai[-1]['aggregate_fps']:.2f} fps" if nai else "")
        best = max(eng, key=lambda e: e["aggregate_fps"])
        row = {"sessions": n, "frames_per_session": frames, "engine": eng, "naive": nai,
               "engine_per_stream_fps": median([e["per_stream_fps"] for e in eng]),
               "model_time_share": (best["encoder_s"] + best["decoder_s"]) / best["wall_s"],
               "encoder_time_share": best["encoder_s"] / best["wall_s"],
               "decoder_time_share": best["decoder_s"] / best["wall_s"],
               "mean_decoder_batch": best["decoder_rows"] / max(best["decoder_calls"], 1),
               "mean_encoder_batch": best["encoder_rows"] / max(best["encoder_calls"], 1),
               "finite": all(e["finite"] for e in eng)}
        spreads = {"engine_aggregate": [e["aggregate_fps"] for e in eng]}
        if nai:
            spreads.update(naive_aggregate=[x["aggregate_fps"] for x in nai],
                           ratio=[e["aggregate_fps"] / x["aggregate_fps"] for e, x in zip(eng, nai)])
            row["naive_per_stream_fps"] = median([x["per_stream_fps"] for x in nai])
            row["naive_requests_measured"] = min(x["requests_measured"] for x in nai)
        for key, values in spreads.items():  # "ratio", "ratio_min", "ratio_max"; "engine_aggregate_fps", ...
            row[key if key == "ratio" else key + "_fps"], row[key + "_min"], row[key + "_max"] = spread(values)
        out["rows"].append(row)
    if nv is not None and plain_frames:
        t0 = time.perf_counter()
        nv.request(0, plain_frames, whole_network=True)
        wall = time.perf_counter() - t0
        out["plain_algorithm2"] = {"frames": plain_frames, "wall_s": wall, "fps": plain_frames / wall, "flops_per_frame":
                                   F.flops_per_frame(mut.dims, setting.steps, setting.frames_per_step, cached=False)}
    out["profiles"] = {str(n): profile_tick_loop(bundle, setting, n, setting.frames[n]) for n in profile_at}
    return out
