"""The benchmark harness's pure parts: FLOP counts, the limit formula, statistics, tables, report.

No wall-clock assertion anywhere: speed is measured by ``python -m bench.run``, never tested.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from bench import flops as F
from bench import report
from bench.stats import fmt, fmt_spread, interleave, markdown_table, median, percentile, spread

# The tiny preset (model.nn.config._tiny) at the humanoid3d pose size.
TINY = F.Dims(history_frames=10, horizon_frames=10, pose_dim=45, control_dim=3, width=16, heads=2, ff_width=32,
              motion_layers=1, control_layers=1, cross_layers=1, decoder_layers=1, step_embed_dim=8)


def test_encoder_flops_by_hand():
    # one encoder layer over L tokens at D=16, FF=32: qkv 2L*16*48 + scores and values 2*2L^2*16
    # + out 2L*16*16 + FF 2L*16*32 + 2L*32*16 = 4096 L + 64 L^2
    layer = {L: 4096 * L + 64 * L * L for L in (10, 20, 30)}
    motion_in, control_in = 2 * 10 * 45 * 16, 2 * 20 * 3 * 16
    kv = 2 * 30 * 16 * 32  # one decoder layer's K/V projection of the M = 30 memory tokens
    assert F.encoder_core(TINY) == motion_in + control_in + layer[10] + layer[20] + layer[30]
    assert F.kv_projection(TINY) == kv
    assert F.encoder_graph(TINY) == 382_400


def test_decoder_flops_by_hand():
    step_mlp = 2 * (2 * 8 * 8)
    y_in = 2 * 10 * (45 + 8) * 16
    self_attn = 2 * 10 * 16 * 48 + 4 * 10 * 10 * 16 + 2 * 10 * 16 * 16
    cross_attn = 2 * 10 * 16 * 16 + 4 * 10 * 30 * 16 + 2 * 10 * 16 * 16
    ff = 2 * 10 * 16 * 32 * 2
    head = 2 * 10 * 16 * 16 + 2 * 10 * 16 * 45
    assert F.decoder_graph(TINY) == step_mlp + y_in + self_attn + cross_attn + ff + head == 113_536
    assert F.decoder_uncached(TINY) == F.decoder_graph(TINY) + F.kv_projection(TINY)


def test_paper_preset_counts():
    from model.nn.config import get_preset

    d = F.Dims.from_config(dataclasses.replace(get_preset("paper").model, pose_dim=63))
    # By hand for PyTorch's standard layer (FF 2048): 2 D (3D + D + 2F) per token of a layer plus
    # 4 L^2 D of attention: motion 2 x (10 tokens), control 2 x (20), cross-modal 6 x (30), plus the
    # two input projections = 636,052,480 (PERF-NOTES' 384 MFLOP was for FF 1024).
    D, Ff = 256, 2048
    layer = lambda L: L * 2 * D * (3 * D + D + 2 * Ff) + 4 * L * L * D  # noqa: E731
    assert F.encoder_core(d) == 2 * layer(10) + 2 * layer(20) + 6 * layer(30) + 2 * 10 * 63 * D + 2 * 20 * 3 * D
    assert F.encoder_core(d) == 636_052_480
    assert round(F.flops_per_frame(d, 100, 1) / 1e9, 2) == 9.70


@pytest.mark.parametrize("preset", ["tiny", "cpu"])
def test_counts_match_torch_flop_counter(preset):
    torch = pytest.importorskip("torch")
    from torch.utils.flop_counter import FlopCounterMode

    from model.nn.config import get_preset
    from model.nn.network import MoDiff

    cfg = dataclasses.replace(get_preset(preset).model, pose_dim=45)
    model = MoDiff(cfg).eval()
    d = F.Dims.from_config(cfg)
    B = 2
    x = torch.randn(B, cfg.history_frames, 45)
    c = torch.randn(B, cfg.history_frames + cfg.horizon_frames, 3)
    y = torch.randn(B, cfg.horizon_frames, 45)
    s = torch.tensor([1, 7])
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            ctx = model.encode(x, c)
        assert fc.get_total_flops() == B * F.encoder_graph(d)
        with FlopCounterMode(display=False) as fc:
            model.denoise(y, s, ctx)
        assert fc.get_total_flops() == B * F.decoder_graph(d)


def test_flops_per_frame_and_limit():
    e, dd = F.encoder_graph(TINY), F.decoder_graph(TINY)
    assert F.flops_per_frame(TINY, 10, 4) == (e + 10 * dd) / 4
    assert F.flops_per_frame(TINY, 10, 1, cached=False) == 10 * (e + dd)
    # 100 GFLOP/s over 1 GFLOP per frame: 100 frames/s
    assert F.frame_limit_fps(1e9, 100.0) == pytest.approx(100.0)
    assert F.gflops(2e9, 0.5) == pytest.approx(4.0)
    with pytest.raises(ValueError):
        F.frame_limit_fps(0, 100.0)
    with pytest.raises(ValueError):
        F.flops_per_frame(TINY, 0, 1)


def test_lstm_encoder_count():
    d = dataclasses.replace(TINY, encoder="lstm", lstm_layers=2)
    n, D, d_in = 20, 16, 45 + 3 + 1
    assert F.encoder_core(d) == n * (2 * d_in * 4 * D + 2 * D * 4 * D) + n * (2 * D * 4 * D + 2 * D * 4 * D)
    assert d.memory_tokens == 20


def test_stats():
    assert median([3, 1, 2]) == 2
    assert median([4, 1, 2, 3]) == 2.5
    assert percentile(list(range(101)), 99) == pytest.approx(99.0)
    assert percentile([1.0, 2.0], 50) == pytest.approx(1.5)
    assert spread([2, 5, 1]) == (2, 1, 5)
    calls = []
    out = interleave({"a": lambda: calls.append("a") or 1.0, "b": lambda: calls.append("b") or 2.0}, rounds=2)
    assert calls == ["a", "b", "a", "b"] and out == {"a": [1.0, 1.0], "b": [2.0, 2.0]}


def test_formatting():
    assert fmt(None) == "-" and fmt(float("nan")) == "-"
    assert fmt(1234.5) == "1,234" or fmt(1234.5) == "1,235"
    assert fmt(0.012345) == "0.0123"
    assert fmt(12.345) == "12.3"
    assert fmt_spread(1.0, 0.5, 2.0) == "1.00 (0.500-2.00)"
    t = markdown_table(["a", "b"], [["x", 1.5], ["y", None]])
    assert t.splitlines() == ["| a | b |", "| --- | ---: |", "| x | 1.50 |", "| y | - |"]
    with pytest.raises(ValueError):
        markdown_table(["a", "b"], [["only one"]])


def _results() -> dict:
    """A synthetic results dict with every section (made-up numbers, for the writer only)."""
    row = lambda n, eng, nai: {  # noqa: E731
        "sessions": n, "frames_per_session": 2, "engine_aggregate_fps": eng, "engine_aggregate_min": eng * 0.9,
        "engine_aggregate_max": eng * 1.1, "engine_per_stream_fps": eng / n, "model_time_share": 0.9,
        "encoder_time_share": 0.1, "decoder_time_share": 0.8, "mean_decoder_batch": float(n), "finite": True,
        "naive_aggregate_fps": nai, "naive_aggregate_min": nai, "naive_aggregate_max": nai, "naive_per_stream_fps": nai / n,
        "ratio": eng / nai, "ratio_min": eng / nai, "ratio_max": eng / nai,
    }
    dims = dataclasses.asdict(TINY)
    fl = {"encoder": 1e8, "decoder": 1e7, "decoder_uncached": 2e7}
    return {
        "command": "python -m bench.run --out docs/bench", "quick": False, "threads": 2, "seconds": 1.0,
        "machine": {"date_utc": "2026-01-01 00:00 UTC", "nproc": 2, "cpu_model": "cpu", "cpu_flags": ["avx2"],
                    "python": "3.11", "numpy": "2", "onnxruntime": "1", "torch": "2", "mem_gib": 1, "load_avg_1m": 0.1},
        "models": [{"label": "paper (random weights)", "preset": "paper", "dims": dims, "flops": fl, "torch_source": "x"}],
        "peak": {"threads": 2, "engines": {"numpy": {"512": {"median": 100.0, "min": 90.0, "max": 110.0}}},
                 "peak_gflops": 100.0, "peak_engine": "numpy", "peak_size": "512"},
        "calls": [{"model": "paper (random weights)", "graph": "decoder", "variant": "onnxruntime fp32", "batch": 64,
                   "ms": 10.0, "ms_min": 9.0, "ms_max": 11.0, "gflops": 60.0, "max_abs_diff_vs_fp32": None}],
        "sampling": [
            {"model": "paper (random weights)", "setting": "paper-faithful", "title": "Paper-faithful", "sampler": "DDPM",
             "flops_per_frame": 1e9, "width": 16, "rows": [row(32, 50.0, 5.0), row(64, 80.0, 5.0)], "profiles": {}},
            {"model": "paper (random weights)", "setting": "default", "title": "Default", "sampler": "DDIM",
             "flops_per_frame": 1e8, "width": 16, "rows": [row(32, 300.0, 50.0)], "profiles": {}},
        ],
        "e2e": {"streams": [{"pattern": "joystick", "max_realtime_streams": 40, "first_failure": 48, "trials": [
            {"streams": 40, "p50_ms": 20.0, "p90_ms": 40.0, "p99_ms": 80.0, "worst_stream_p99_ms": 90.0, "min_stream_fps": 19.9,
             "errors": 0, "server_cpu_cores": 1.8, "passed": True}]}],
                "rest": [{"concurrency": 1, "frames_per_request": 20, "requests_per_s": 5.0, "frames_per_s": 100.0,
                          "p50_ms": 200.0, "p90_ms": 210.0, "p99_ms": 220.0, "errors": 0, "server_cpu_cores": 1.0}]},
        "quality_model": "cpu", "quality": [
            {"setting": "paper-faithful", "sampler": "ddpm:100", "frames_per_step": 1, "seconds": 1.0, "clips": 3,
             "data_file": "x.npz", "generated_frames": 70, "seeds": 1, "command": "modiff eval ...",
             "recorded": {m: 1.0 for m in ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate")},
             "model": {**{m: 1.0 for m in ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate")},
                       **{m + "_std": 0.1 for m in ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate")}}},
            {"setting": "default", "sampler": "ddim:10", "frames_per_step": 4, "seconds": 1.0, "clips": 3,
             "data_file": "x.npz", "generated_frames": 70, "seeds": 1, "command": "modiff eval ...",
             "model": {m: 2.0 for m in ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate")}},
        ],
        "notes": ["a note"],
    }


def test_verdicts():
    limit = [x for x in report.verdicts(_results()) if "fp32 limit" in x["target"]][0]
    assert limit["value"] == pytest.approx(80.0 / 100.0)  # 80 frames/s of a 100 frames/s limit
    assert limit["met"] is True
    ratios = [x for x in report.verdicts(_results()) if "naive" in x["target"]]
    assert [r["met"] for r in ratios] == [True, False]  # 50/5 = 10x, 300/50 = 6x
    assert "short by 1.33x" in ratios[1]["gap"]
    assert not [x for x in report.verdicts(_results()) if "streams" in x["target"]]  # bench.streams' targets


def test_report_writes_every_section_as_tables_only(tmp_path):
    res = _results()
    written = report.write_all(res, tmp_path / "bench")
    md = (tmp_path / "bench" / "tables.md").read_text()
    for heading in ("## Machine", "## Targets", "## 1. Model calls", "## 2. The machine's limit", "## 3-4."):
        assert heading in md
    for gone in ("End to end", "StreamGenerate", "Quality", "f_est"):  # an old run's "e2e" and "quality" keys
        assert gone not in md
    assert md.count("python -m bench.run --out docs/bench") == 1  # the command once, at the top
    # tables only: what they mean is docs/BENCHMARKS.md's (hand-written) prose
    for line in filter(None, md.splitlines()):
        assert line.startswith(("#", "|", "**", "    python -m bench.run", "Written by", "_")), line
    assert json.loads((tmp_path / "bench" / "results.json").read_text())["threads"] == 2
    assert str(tmp_path) not in md  # no machine paths
    assert {p.name for p in written} == {"tables.md", "results.json"}
    # the same tables again from the stored results.json
    (tmp_path / "bench" / "tables.md").unlink()
    assert report.main([str(tmp_path / "bench" / "results.json")]) == 0
    assert (tmp_path / "bench" / "tables.md").read_text() == md
    assert report.main([str(tmp_path / "bench" / "results.json"), "--out", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "tables.md").read_text() == md


def test_stream_start_leaves_lookahead_to_the_server_unless_asked():
    """The benchmark's clients leave StreamStart.lookahead unset, as a client that does not ask:
    an explicit 0 turns the server's prefetch off (docs/API.md, "Streams") and measured every
    joystick load without it (p50 1 ms -> 29 ms at 32 streams)."""
    from bench.live import stream_start_pb

    body = {"session_id": "s", "seed": 1, "history": {"poses": [[0.0] * 45], "controls": [[0.0, 0.0, 0.0]]},
            "controls": []}
    assert not stream_start_pb(body).start.HasField("lookahead")
    assert stream_start_pb(body, 0).start.HasField("lookahead")
    assert stream_start_pb(body, 1).start.lookahead == 1


@pytest.mark.parametrize("capacity, kwargs, loads, best, first_failure", [
    # from the target 1.25x up after a pass, 0.7x down after a failure, until the verdict turns
    (40, {}, [32, 41], 32, 41),
    (10, {}, [32, 22, 15, 10], 10, 15),
    (200, {}, [32, 41, 52, 66, 83, 104, 131], 131, None),  # 128 streams passed: the top of the ladder
    (10, {"walk": 0}, [32], 0, 32),  # --quick: the target only
])
def test_stream_search(monkeypatch, capacity, kwargs, loads, best, first_failure):
    """bench.streams' capacity search against a server that passes up to ``capacity`` streams; the
    first load ``seconds``, the rest ``walk_seconds``."""
    from bench import streams

    monkeypatch.setattr(streams, "grpc_trial", lambda server, n, seconds, *a: {
        "streams": n, "seconds": seconds, "passed": n <= capacity})
    s = streams.stream_search(None, 1, 32, 30.0, walk_seconds=10.0, **kwargs)
    assert [t["streams"] for t in s["trials"]] == loads
    assert [t["seconds"] for t in s["trials"]] == [30.0] + [10.0] * (len(loads) - 1)
    assert (s["max_realtime_streams"], s["first_failure"], s["ladder_top_passed"]) == (best, first_failure,
                                                                                       first_failure is None)


def test_trial_table():
    from bench.streams import trial_table

    t = {"streams": 4, "admitted": 4, "refused": 0, "p99_ms": 12.345, "min_stream_fps": 19.987, "errors": 0,
         "passed": False}
    lines = trial_table([t, {**t, "passed": True}]).splitlines()
    assert lines[0].startswith("| streams | admitted | refused | p50 ms | p99 ms |") and lines[0].endswith("| verdict |")
    assert lines[2] == "| 4 | 4 | 0 | - | 12.3 | - | 19.99 | 0 | - | - | fail |"
    assert lines[3].endswith("| pass |")
