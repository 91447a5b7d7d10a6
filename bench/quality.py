"""Section 6: motion quality beside speed, from ``modiff eval`` (the project's own evaluation).

For each sampler setting of section 3, ``modiff eval --bundle ... --sampler NAME:STEPS
--frames-per-step K --no-incomplete`` runs on the held-back test clips; the footstep numbers
(f_est, v_tol^95, mean and std of step durations, f_max), the bone-length RMSE and foot skating
are read from its ``report.json``, with the recorded data's row for reference.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from bench import REPO

log = logging.getLogger(__name__)

METRICS = ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate")


def eval_command(bundle_dir: Path, data: Path, out: Path, sampler: str, steps: int, frames_per_step: int,
                 seeds: int, max_clips: int | None, threads: int, horizon: int | None = None) -> list[str]:
    cmd = ["modiff", "eval", "--bundle", f"model={bundle_dir}", "--data", str(data), "--out", str(out),
           "--sampler", f"{sampler}:{steps}", "--frames-per-step", str(frames_per_step), "--seeds", str(seeds),
           "--no-incomplete", "--no-progress", "--threads", str(threads)]
    if max_clips:
        cmd += ["--max-clips", str(max_clips)]
    if horizon:
        cmd += ["--horizon", str(horizon)]
    return cmd


def read_rows(report_json: Path) -> dict:
    """{"recorded": {metric: mean}, "model": {metric: mean, metric_std: std}} of the first setting."""
    rep = json.loads(Path(report_json).read_text())
    setting = rep["settings"][0]
    data = rep.get("data", {})
    out = {"label": setting.get("label"), "clips": data.get("clips"), "generated_frames": data.get("generated_frames"),
           "data_file": data.get("file"), "seeds": rep.get("protocol", {}).get("seeds")}
    for row in setting["complete"]["rows"]:
        key = "recorded" if row.get("recorded") else "model"
        vals = {}
        for m in METRICS:
            entry = row["metrics"].get(m) or {}
            vals[m] = entry.get("mean")
            vals[m + "_std"] = entry.get("std")
        out[key] = vals
    return out


def bench_quality(data: Path, work: Path, settings: list[tuple[str, Path, str, int, int]],
                  seeds: int, max_clips: int | None, threads: int, horizon: int | None = None) -> list[dict]:
    """Run ``modiff eval`` once per (key, bundle_dir, sampler, steps, frames_per_step); rows with the metrics."""
    rows = []
    for key, bundle_dir, sampler, steps, k in settings:
        out = Path(work) / f"eval-{key}"
        cmd = eval_command(bundle_dir, data, out, sampler, steps, k, seeds, max_clips, threads, horizon)
        run = [sys.executable, "-m", "modiff.cli", *cmd[1:]]  # the same command, through this interpreter
        t0 = time.perf_counter()
        p = subprocess.run(run, cwd=str(REPO), capture_output=True, text=True, timeout=1800)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            log.warning("modiff eval (%s) failed: %s", key, p.stderr.strip().splitlines()[-3:])
            rows.append({"setting": key, "error": (p.stderr.strip().splitlines() or ["?"])[-1], "seconds": wall})
            continue
        r = read_rows(out / "report.json")
        shown = eval_command(Path("BUNDLE"), data, Path("EVAL_DIR"), sampler, steps, k, seeds, max_clips, threads, horizon)
        r.update({"setting": key, "bundle": Path(bundle_dir).name, "sampler": f"{sampler}:{steps}", "frames_per_step": k,
                  "seconds": wall,
                  "command": " ".join(shown)})
        rows.append(r)
        log.info("modiff eval %s (%s, k=%d): f_est %s, v_tol95 %s, bone RMSE %s cm (%.0f s)", key, r["sampler"], k,
                 r.get("model", {}).get("f_est"), r.get("model", {}).get("v_tol95"), r.get("model", {}).get("rmse"), wall)
    return rows
