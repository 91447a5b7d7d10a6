"""Real-time streams: the stream capacity of one ``modiff serve`` and its admission, side by side.

``python -m bench.streams --out docs/bench`` runs, on this machine, one server after another
(``bench.live.Server.bench``: a ``modiff serve`` subprocess; the load clients of ``bench.e2e`` in a
second process):

- **settings** (``--configs``): each a set of ``MODIFF_*`` values (``stream_frames_per_step``,
  threads, the bundle); for each, the client patterns of ``bench.e2e`` (``joystick``: one control
  per message every 50 ms; ``chunk4``: 4 controls every 200 ms) at the issue's loads (32 joystick
  and 48 chunk4 streams, ``--seconds`` each, 30 by default), then a ladder of larger loads
  (``--ladder-seconds``) until one fails. The stream capacity is raised out of the way
  (``MODIFF_STREAM_CAPACITY=256``): the model, not a limit, decides. A load passes with no errors,
  every frame delivered, every stream >= 19.5 frames/s and p99 control-to-frame latency < 100 ms.
- **admission**: the first setting again with ``MODIFF_STREAM_CAPACITY=0`` (the start-up
  self-benchmark of ``service.capacity`` decides, read back from ``GET /model``), offered twice
  that capacity of joystick streams: the admitted streams must pass, every other one must be
  refused at ``StreamStart`` (the handshake's ``modiff-admission: refused``) with
  RESOURCE_EXHAUSTED and a ``retry-after``.

Writes ``OUT/streams.json`` and ``OUT/streams.md``. The machine is shared: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import httpx

from bench import REPO
from bench.e2e import LATENCY_BUDGET_S, MIN_STREAM_FPS, grpc_trial, pattern_name, stream_search, stream_target
from bench.live import Server
from bench.tables import TRIAL_COLUMNS, markdown_table, trial_table
from model.runtime.bundle import resolve_bundle

log = logging.getLogger(__name__)

CONFIGS = {
    "hold4-1thread": {"bundle": "default", "threads": 1, "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4}},
    "hold4-2threads": {"bundle": "default", "threads": 2, "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4}},
    "hold4-rowsplit2": {"bundle": "default", "threads": 1,
                        "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4, "MODIFF_ROW_SPLIT": 2}},
    "hold4-int8-1thread": {"bundle": "default-int8", "threads": 1, "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4}},
    "hold4-int8-2threads": {"bundle": "default-int8", "threads": 2, "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4}},
    "hold1-1thread": {"bundle": "default", "threads": 1, "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 1}},
    "hold4-noprefetch": {"bundle": "default", "threads": 1,
                         "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4, "MODIFF_STREAM_PREFETCH": "false"}},
    "hold4-ddpm8": {"bundle": "default", "threads": 1, "sampler": "ddpm:8", "env": {"MODIFF_STREAM_FRAMES_PER_STEP": 4}},
}


def measure_setting(name: str, cfg: dict, seconds: float, ladder_seconds: float, quick: bool) -> dict:
    """Each pattern at its target load, then ``bench.e2e.stream_search``'s ladder (1.25x up after a
    pass, 0.7x down after a failure) until it turns."""
    bundle = resolve_bundle(cfg["bundle"])
    out: dict = {"setting": name, **{k: v for k, v in cfg.items() if k != "env"}, "env": cfg["env"], "patterns": []}
    with Server.bench(bundle, cfg["threads"], env=cfg["env"]) as server:
        grpc_trial(server, bundle, 2, 2.0, 1)  # warm-up
        for chunk in (1, 4):
            target = stream_target(pattern_name(chunk))
            s = stream_search(server, bundle, chunk, target, seconds, sampler=cfg.get("sampler"),
                              walk_seconds=ladder_seconds, walk=0 if quick else 64)
            out["patterns"].append({"pattern": s["pattern"], "target": target, "at_target": s["trials"][0],
                                    "ladder": s["trials"][1:], "largest_passing": s["max_realtime_streams"]})
    return out


def measure_admission(cfg: dict, seconds: float) -> dict:
    """Capacity from the self-benchmark, then twice that many joystick streams."""
    bundle = resolve_bundle(cfg["bundle"])
    with Server.bench(bundle, cfg["threads"], env={**cfg["env"], "MODIFF_STREAM_CAPACITY": 0}) as server:
        limits = httpx.get(server.url + "/model", timeout=10).json()["limits"]
        capacity = int(limits["stream_capacity"])
        grpc_trial(server, bundle, 2, 2.0, 1)  # warm-up
        offered = 2 * capacity
        r = grpc_trial(server, bundle, offered, seconds, 1)
    checks = {
        "admitted_the_capacity": r["admitted"] == capacity,
        "refused_the_rest": r["refused"] == offered - capacity,
        "refusals_are_resource_exhausted": r["refused_codes"] in ([], ["RESOURCE_EXHAUSTED"]),
        "every_refusal_has_retry_after": r["refused_without_retry_after"] == 0,
        "admitted_streams_pass": r["passed"],
    }
    return {"capacity": capacity, "self_benchmark": limits, "offered": offered, "trial": r, "checks": checks}


def _trials(trials: list[dict]) -> str:
    return trial_table(trials, [k for k in TRIAL_COLUMNS if k != "p90_ms"], align="r" * 10 + "l",
                       number=lambda k, v: "-" if v is None else format(v, ".1f" if k.endswith("_ms") else ".2f"))


def markdown(res: dict) -> str:
    def p99(p):
        v = p["at_target"]["p99_ms"]
        return ("-" if v is None else f"{v:.1f}") + (" (pass)" if p["at_target"]["passed"] else " (fail)")

    rows = []
    for s in res["settings"]:
        j, c = s["patterns"]
        extra = ", ".join(f"{k}={v}" for k, v in s["env"].items() if k != "MODIFF_STREAM_FRAMES_PER_STEP")
        rows.append((s["setting"] + (f" ({extra})" if extra else ""), s["bundle"], s.get("sampler") or "default",
                     str(s["threads"]), str(s["env"].get("MODIFF_STREAM_FRAMES_PER_STEP", "-")), p99(j),
                     str(j["largest_passing"]), p99(c), str(c["largest_passing"])))
    lines = [f"# Real-time streams (`python -m bench.streams`), {res['date']}", "",
             f"Machine: {res['machine']}. Each load: {res['seconds']:g} s at the targets, "
             f"{res['ladder_seconds']:g} s on the ladder; pass = no errors, every frame, every stream >= "
             f"{MIN_STREAM_FPS} frames/s, p99 < {LATENCY_BUDGET_S * 1e3:.0f} ms.", "",
             markdown_table(["setting", "bundle", "sampler", "onnxruntime threads", "stream frames per step",
                             f"joystick: {stream_target('joystick')} streams p99 ms", "largest passing joystick load",
                             f"chunk4: {stream_target('chunk4')} streams p99 ms", "largest passing chunk4 load"], rows, align="lll" + "r" * 6)]
    for s in res["settings"]:
        for p in s["patterns"]:
            lines += ["", f"**{s['setting']}, {p['pattern']}**", "", _trials([p["at_target"], *p["ladder"]])]
    a = res.get("admission")
    if a:
        lines += ["", f"**Admission** ({res['admission_setting']}, stream capacity from the start-up self-benchmark: "
                  f"{a['capacity']} streams; offered {a['offered']} joystick streams)", "", _trials([a["trial"]]), "",
                  "Checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in a["checks"].items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {', '.join(CONFIGS)}")
    ap.add_argument("--seconds", type=float, default=30.0, help="seconds of each load at the targets and admission")
    ap.add_argument("--ladder-seconds", type=float, default=10.0, help="seconds of each ladder load")
    ap.add_argument("--no-admission", action="store_true")
    ap.add_argument("--quick", action="store_true", help="the targets only, no ladder")
    args = ap.parse_args(argv)
    from bench.machine import cpu_model

    names = [c for c in args.configs.split(",") if c]
    unknown = [c for c in names if c not in CONFIGS]
    if unknown:
        ap.error(f"--configs: unknown {unknown}; expected some of {list(CONFIGS)}")
    res: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": f"{cpu_model()}, {os.cpu_count()} cores",
                 "seconds": args.seconds, "ladder_seconds": args.ladder_seconds, "settings": []}
    for name in names:
        res["settings"].append(measure_setting(name, CONFIGS[name], args.seconds, args.ladder_seconds, args.quick))
    if not args.no_admission:
        res["admission_setting"] = names[0]
        res["admission"] = measure_admission(CONFIGS[names[0]], args.seconds)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "streams.json").write_text(json.dumps(res, indent=1) + "\n")
    text = markdown(res)
    (args.out / "streams.md").write_text(text)
    print(text)
    ok = all(res.get("admission", {}).get("checks", {"none": True}).values())
    return 0 if ok else 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main())
