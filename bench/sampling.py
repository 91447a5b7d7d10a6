"""Sections 3 and 4: sampling through the service engine against a naive PyTorch loop.

- **Engine**: ``service.engine.Engine`` in this process, fed by N concurrent ``Engine.generate``
  calls of F frames; aggregate frames/s = N F / wall time, per stream = F / a request's time.
- **Naive baseline** (``Naive``): per request, the PyTorch reference sampler
  (``model.nn.reference_sampler.sample``: paper Algorithm 2, encoder once per autoregressive step,
  batch 1, eager), the N requests one after another; same weights, sampler, frames per step and
  frames as the engine, on the faster of the torch thread counts probed.
- **Plain Algorithm 2**: the paper's loop taken literally (the whole network at every diffusion
  step), one request.

Engine and naive runs alternate at each concurrency: medians and min-max over the rounds, the
ratio is the median of per-round ratios. The engine's own metrics split the model time (encoder
and decoder calls); ``profile_tick_loop`` is a cProfile of the same work without the service.
"""

from __future__ import annotations

import asyncio
import cProfile
import logging
import pstats
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench import REPO
from bench import flops as F
from bench.models import ModelUnderTest
from bench.stats import interleave, median, spread, time_calls

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Setting:
    """A sampler setting on a model: what section 3 rows are keyed by."""

    key: str  # "paper-faithful", "default"
    title: str
    sampler: str  # ddpm / ddim
    steps: int  # network calls per autoregressive step
    frames_per_step: int
    frames: dict = field(default_factory=dict)  # sessions -> frames per session

    def flops_per_frame(self, dims: F.Dims) -> float:
        return F.flops_per_frame(dims, self.steps, self.frames_per_step)

    def label(self) -> str:
        return f"{self.sampler.upper()} {self.steps} steps, {self.frames_per_step} frame(s) kept per step"


def request_inputs(manifest, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw history poses (T_h, P), history controls (T_h, 3) and controls (frames, 3).

    From the first clip of the skeleton's prepared data when present (realistic values), else
    the manifest's mean pose walking forward.
    """
    T_h, P = manifest.history_frames, manifest.pose_dim
    path = REPO / "data" / "prepared" / f"{manifest.skeleton.name}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            clip = z["clips"][0]
        future = clip[T_h:, P:]
        reps = int(np.ceil(frames / len(future)))
        return clip[:T_h, :P].copy(), clip[:T_h, P:].copy(), np.tile(future, (reps, 1))[:frames].copy()
    pose = manifest.normalization.pose_mean
    control = manifest.normalization.control_mean
    return np.tile(pose, (T_h, 1)), np.tile(control, (T_h, 1)), np.tile(control, (frames, 1))


# ---------------------------------------------------------------------------------------------- engine

def engine_run(bundle, setting: Setting, n: int, frames: int, threads: int) -> dict:
    """One engine measurement: N concurrent requests of ``frames`` frames (a fresh engine, all N rows
    a call), with the seconds, calls and rows of its encoder and decoder calls (its own metrics)."""
    from service.engine import Engine
    from service.schemas import GenerateSpec, SamplerChoice
    from service.settings import Settings

    settings = Settings(
        warmup=False, max_active_jobs=max(64, n), max_queue=max(64, n), max_batch_rows=max(64, n),
        max_streams=max(32, n), stream_capacity=max(32, n), max_frames_per_request=max(600, frames), request_timeout_s=3600.0,
        intra_op_threads=threads, inter_op_threads=1, metrics_enabled=False,
    )
    hp, hc, ctrl = request_inputs(bundle.manifest, frames)
    specs = [GenerateSpec(f"bench-{i}", hp, hc, ctrl, i, SamplerChoice(setting.sampler, setting.steps)) for i in range(n)]

    engine = Engine(settings, bundle=bundle)

    async def run() -> tuple[float, list]:
        await engine.start()

        async def one(spec):
            t = time.perf_counter()
            r = await engine.generate(spec)
            return time.perf_counter() - t, len(r.frames), bool(np.all(np.isfinite(r.frames)))

        t0 = time.perf_counter()
        results = await asyncio.gather(*(one(s) for s in specs))
        wall = time.perf_counter() - t0
        await engine.stop()
        return wall, results

    wall, results = asyncio.run(run())
    total = sum(r[1] for r in results)
    if total != n * frames:
        raise RuntimeError(f"engine returned {total} frames, expected {n * frames}")
    return {
        "wall_s": wall, "frames": total, "aggregate_fps": total / wall,
        "per_stream_fps": median([r[1] / r[0] for r in results]),
        "finite": all(r[2] for r in results),
        **{f"{part}_{k}": engine.metrics.registry.get_sample_value(name, {"model": part}) for part in ("encoder", "decoder")
           for k, name in (("s", "modiff_model_call_seconds_sum"), ("calls", "modiff_model_call_seconds_count"),
                           ("rows", "modiff_batch_size_sum"))},
    }


# ---------------------------------------------------------------------------------------------- naive

class _WholeNetwork:
    """MoDiff as Algorithm 2 writes it: eps_theta(y_s, s, x, c), encoder and decoder at every diffusion step."""

    def __init__(self, model) -> None:
        self.model, self.cfg = model, model.cfg

    def encode(self, motion, control):
        return motion, control

    def denoise(self, y_s, step, context):
        return self.model(*context, y_s, step)


class Naive:
    """The per-request PyTorch eager loop (see the module docstring)."""

    def __init__(self, mut: ModelUnderTest, setting: Setting, manifest) -> None:
        import torch

        from model.runtime.samplers import SamplerSpec

        self.torch = torch
        self.model = mut.torch_model()[0]
        self.manifest = manifest
        self.sampler = SamplerSpec(setting.sampler, setting.steps)
        self.setting = setting
        self.threads = 1
        self._inputs: dict[int, tuple] = {}

    def request(self, seed: int, frames: int, whole_network: bool = False) -> np.ndarray:
        """One request through the reference sampler; ``whole_network``: plain Algorithm 2 (``_WholeNetwork``)."""
        from model.nn.reference_sampler import sample

        if frames not in self._inputs:
            norm = self.manifest.normalization
            hp, hc, ctrl = request_inputs(self.manifest, frames)
            self._inputs[frames] = (norm.normalize_pose(hp), norm.normalize_control(hc), norm.normalize_control(ctrl))
        model = _WholeNetwork(self.model) if whole_network else self.model
        return sample(model, self.manifest.schedule, *self._inputs[frames], np.random.default_rng(seed), self.sampler,
                      self.setting.frames_per_step, self.manifest.prediction)

    def probe_threads(self, candidates: tuple[int, ...], seconds: float = 1.0) -> dict[int, float]:
        """Seconds per decoder call at batch 1 for each torch thread count (interleaved); sets the fastest."""
        torch = self.torch
        m = self.manifest
        x = torch.randn(1, m.history_frames, m.pose_dim)
        c = torch.randn(1, m.history_frames + m.horizon_frames, 3)
        y = torch.randn(1, m.horizon_frames, m.pose_dim)
        s = torch.tensor([m.schedule.steps // 2])
        with torch.inference_mode():
            ctx = self.model.encode(x, c)

        def probe(t: int) -> float:
            torch.set_num_threads(t)
            with torch.inference_mode():
                return median(time_calls(lambda: self.model.denoise(y, s, ctx), 3, seconds / 3 / len(candidates)))

        per_call = {t: median(v) for t, v in interleave({t: lambda t=t: probe(t) for t in candidates}, 3).items()}
        self.threads = min(per_call, key=per_call.get)
        torch.set_num_threads(self.threads)
        return per_call

    def run(self, n: int, frames: int, budget_s: float | None = None) -> dict:
        """N requests one after another; per-stream fps = F / each request's completion time.

        With ``budget_s``, stops after the request that crosses the budget (at least one): the
        aggregate is then measured over the requests served, and the completion times of the
        requests not served are extrapolated as i x the median request time (a sequential
        server's queue), which the result says (``requests_measured`` < ``requests``).
        """
        self.torch.set_num_threads(self.threads)
        t0 = time.perf_counter()
        done_at, durations, total = [], [], 0
        for i in range(n):
            t1 = time.perf_counter()
            out = self.request(i, frames)
            total += out.shape[0]
            durations.append(time.perf_counter() - t1)
            done_at.append(time.perf_counter() - t0)
            if budget_s is not None and done_at[-1] >= budget_s:
                break
        wall = time.perf_counter() - t0
        measured = len(done_at)
        per_req = median(durations)
        done_at += [done_at[-1] + per_req * (k + 1) for k in range(n - measured)]
        return {"wall_s": wall, "frames": total, "aggregate_fps": total / wall, "requests": n,
                "requests_measured": measured, "per_stream_fps": median([frames / t for t in done_at])}


# ---------------------------------------------------------------------------------------------- profile

def profile_tick_loop(bundle, setting: Setting, n: int, frames: int) -> dict:
    """cProfile of ``run_to_completion`` over N jobs: where the time goes besides the model calls (the top 12)."""
    from model.runtime.rollout import GenerationJob, run_to_completion
    from model.runtime.samplers import SamplerSpec

    m = bundle.manifest
    hp, hc, ctrl = request_inputs(m, frames)
    jobs = [GenerationJob(m, hp, hc, ctrl, seed=i, sampler=SamplerSpec(setting.sampler, setting.steps),
                          frames_per_step=setting.frames_per_step) for i in range(n)]
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    run_to_completion(bundle, jobs)
    prof.disable()
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())  # tottime over all functions
    rows = []
    for (file, line, func), (cc, nc, tt, ct, callers) in sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:12]:
        where = Path(file).name if file != "~" else ""
        rows.append({"function": f"{where}:{func}" if where else func, "calls": nc, "tottime_s": tt,
                     "share": tt / total if total else float("nan")})
    return {"wall_s": wall, "profiled_s": total, "frames": n * frames, "fps": n * frames / wall, "top": rows}


# ---------------------------------------------------------------------------------------------- section

def bench_setting(mut: ModelUnderTest, setting: Setting, sessions: tuple[int, ...], rounds: int, threads: int,
                  naive: bool = True, plain_frames: int | None = None, profile_at: tuple[int, ...] = (),
                  naive_budget_s: float | None = None, row_split: int = 1, naive_max_threads: int | None = None) -> dict:
    """Engine and naive rows of one setting at each concurrency, interleaved.

    ``threads``, ``row_split``: the engine's onnxruntime threads and row split; the naive loop
    probes 1 .. ``naive_max_threads`` (default ``threads``) torch threads and keeps the fastest.
    """
    from model.runtime.bundle import load_bundle

    bundle = load_bundle(mut.bundle_dir, threads, 1, row_split=row_split)
    out = {"model": mut.label, "setting": setting.key, "title": setting.title, "sampler": setting.label(),
           "flops_per_frame": setting.flops_per_frame(mut.dims), "threads": threads, "row_split": row_split,
           "width": mut.dims.width,
           "naive_budget_s": naive_budget_s,
           "rows": []}
    nv = None
    if naive:
        nv = Naive(mut, setting, bundle.manifest)
        probe = nv.probe_threads(tuple(sorted({1, threads, naive_max_threads or threads})))
        out["naive_thread_probe_ms"] = {str(k): v * 1e3 for k, v in probe.items()}
        out["naive_threads"] = nv.threads
        log.info("%s / %s: naive torch threads %d (decoder batch 1: %s ms)", mut.label, setting.key, nv.threads,
                 {k: round(v * 1e3, 2) for k, v in probe.items()})
        nv.request(0, setting.frames_per_step)  # warm-up
    engine_run(bundle, setting, 1, setting.frames_per_step, threads)  # warm-up
    for n in sessions:
        frames = setting.frames[n]
        eng_runs, nai_runs = [], []
        for r in range(rounds):
            eng_runs.append(engine_run(bundle, setting, n, frames, threads))
            if nv is not None:
                nai_runs.append(nv.run(n, frames, naive_budget_s))
            log.info("%s / %s, %d sessions x %d frames, round %d: engine %.2f fps%s", mut.label, setting.key, n,
                     frames, r + 1, eng_runs[-1]["aggregate_fps"],
                     f", naive {nai_runs[-1]['aggregate_fps']:.2f} fps" if nai_runs else "")
        row = {"sessions": n, "frames_per_session": frames, "engine": eng_runs, "naive": nai_runs}
        row["engine_aggregate_fps"], row["engine_aggregate_min"], row["engine_aggregate_max"] = spread(
            [e["aggregate_fps"] for e in eng_runs])
        row["engine_per_stream_fps"] = median([e["per_stream_fps"] for e in eng_runs])
        best = max(eng_runs, key=lambda e: e["aggregate_fps"])
        row["model_time_share"] = (best["encoder_s"] + best["decoder_s"]) / best["wall_s"]
        row["encoder_time_share"] = best["encoder_s"] / best["wall_s"]
        row["decoder_time_share"] = best["decoder_s"] / best["wall_s"]
        row["mean_decoder_batch"] = best["decoder_rows"] / max(best["decoder_calls"], 1)
        row["mean_encoder_batch"] = best["encoder_rows"] / max(best["encoder_calls"], 1)
        row["finite"] = all(e["finite"] for e in eng_runs)
        if nai_runs:
            row["naive_aggregate_fps"], row["naive_aggregate_min"], row["naive_aggregate_max"] = spread(
                [x["aggregate_fps"] for x in nai_runs])
            row["naive_per_stream_fps"] = median([x["per_stream_fps"] for x in nai_runs])
            row["naive_requests_measured"] = min(x["requests_measured"] for x in nai_runs)
            row["ratio"], row["ratio_min"], row["ratio_max"] = spread(
                [e["aggregate_fps"] / x["aggregate_fps"] for e, x in zip(eng_runs, nai_runs)])
        out["rows"].append(row)
    if nv is not None and plain_frames:
        nv.torch.set_num_threads(nv.threads)
        t0 = time.perf_counter()
        nv.request(0, plain_frames, whole_network=True)
        wall = time.perf_counter() - t0
        out["plain_algorithm2"] = {"frames": plain_frames, "wall_s": wall, "fps": plain_frames / wall,
                                   "flops_per_frame": F.flops_per_frame(mut.dims, setting.steps, setting.frames_per_step,
                                                                        cached=False)}
        log.info("%s / %s: plain Algorithm 2 loop %.3f fps", mut.label, setting.key, plain_frames / wall)
    out["profiles"] = {}
    for n in profile_at:
        out["profiles"][str(n)] = profile_tick_loop(bundle, setting, n, setting.frames[n])
        log.info("%s / %s: tick loop without the service at %d sessions: %.2f fps", mut.label, setting.key, n,
                 out["profiles"][str(n)]["fps"])
    return out
