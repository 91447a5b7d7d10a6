"""Helpers of the reliability tests: the live server's limits, bad-input mutations, counters, probes."""

from __future__ import annotations

import collections
import copy
import json
import math
import os
import sys
import time
from pathlib import Path

import httpx
from hypothesis import strategies as st

from tests.fixtures.live import GAUGES, examples, parse_metrics, series_total

P, T_H, STEPS = 45, 10, 100  # the analytic humanoid3d bundle: 15 joints, T_h = 10, 100 diffusion steps
MAX_FRAMES = 40
MAX_BODY = 256 * 1024
LIVE_ENV = {
    "MODIFF_MAX_FRAMES_PER_REQUEST": MAX_FRAMES, "MODIFF_MAX_BODY_BYTES": MAX_BODY, "MODIFF_MAX_ACTIVE_JOBS": 8,
    "MODIFF_MAX_QUEUE": 8, "MODIFF_MAX_STREAMS": 4, "MODIFF_MAX_STREAM_PENDING": 50, "MODIFF_REQUEST_TIMEOUT_S": 20,
    "MODIFF_STREAM_IDLE_TIMEOUT_S": 5, "MODIFF_SHUTDOWN_GRACE_S": 3,
}

TRIED: collections.Counter = collections.Counter()  # bad inputs tried, by "transport/request/kind"

NON_FINITE = [math.nan, math.inf, -math.inf, 1e39, -3.5e38, 1e308]
WRONG_TYPES = ["x", True, {"a": 1}, [], [1.0]]


def example_generate(url: str, frames: int = 3) -> dict:
    body = copy.deepcopy(examples(url)["generate"])
    body["controls"] = body["controls"][:1] * frames
    return body


def example_reconstruct(url: str, frames: int = 12) -> dict:
    body = copy.deepcopy(examples(url)["reconstruct"])
    body["poses"], body["controls"] = body["poses"][:frames], body["controls"][:frames]
    body["sampler"] = {"name": "ddim", "steps": 2}
    return body


def bad_session_ids():
    """Strings that are not 1-128 characters of [A-Za-z0-9._:-]."""
    ok = st.sampled_from(list("abcXYZ019._:-"))
    return st.one_of(
        st.just(""),
        st.text(ok, min_size=129, max_size=300),
        st.text(min_size=1, max_size=40).filter(lambda s: any(c not in "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._:-" for c in s)),
    )


def _numeric_paths(body: dict, request: str) -> list[tuple]:
    """Paths (tuples of keys) of every numeric row of a request body."""
    if request == "generate":
        return ([("history", "poses", i) for i in range(len(body["history"]["poses"]))]
                + [("history", "controls", i) for i in range(len(body["history"]["controls"]))]
                + [("controls", i) for i in range(len(body["controls"]))])
    return [("poses", i) for i in range(len(body["poses"]))] + [("controls", i) for i in range(len(body["controls"]))]


def field_name(path: tuple) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else ("." if out else "") + part
    return out


def get(body, path):
    for k in path:
        body = body[k]
    return body


def put(body, path, value):
    get(body, path[:-1])[path[-1]] = value


KINDS = ["wrong_length", "non_finite", "wrong_type", "empty_array", "enormous_array", "short_history",
         "unknown_sampler", "steps_out_of_range", "invalid_session_id", "nothing_observed"]
GENERATE_KINDS = [k for k in KINDS if k != "nothing_observed"]
RECONSTRUCT_KINDS = [k for k in KINDS if k != "short_history"]


def mutate(data, body: dict, request: str, kind: str, proto: bool = False) -> tuple[dict, str, int]:
    """One bad input of ``kind`` made from a valid body: (body, field its message must name, HTTP status).

    ``proto``: only what a protobuf message can carry (no wrong JSON types; controls always have
    three numbers)."""
    body = json.loads(json.dumps(body))  # no rows shared between frames
    paths = _numeric_paths(body, request)
    if kind == "wrong_length":
        if proto:
            paths = [p for p in paths if p[-2] == "poses"]
        path = data.draw(st.sampled_from(paths))
        width = len(get(body, path))
        n = data.draw(st.integers(0, 2 * width + 3).filter(lambda n: n != width))
        put(body, path, (get(body, path) * 3)[:n] if n else [])
        return body, field_name(path) + ":", 422
    if kind == "non_finite":
        path = data.draw(st.sampled_from(paths))
        j = data.draw(st.integers(0, len(get(body, path)) - 1))
        put(body, path + (j,), data.draw(st.sampled_from(NON_FINITE)))
        return body, field_name(path + (j,)) + ": expected a finite float32 number", 422
    if kind == "wrong_type":
        target = data.draw(st.sampled_from(["number", "row", "field"]))
        if target == "number":
            path = data.draw(st.sampled_from(paths))
            j = data.draw(st.integers(0, len(get(body, path)) - 1))
            value = data.draw(st.sampled_from(["x", True, {"a": 1}, [1.0]] + ([None] if request == "generate" else [])))
            put(body, path + (j,), value)
            return body, field_name(path + (j,)) + ": expected a number", 422
        if target == "row":
            path = data.draw(st.sampled_from(paths))
            value = data.draw(st.sampled_from(["x", 1.5, {"a": 1}, None]))
            put(body, path, value)
            if request == "generate" and path[:2] == ("controls", 0) and isinstance(value, dict):
                # an object first in `controls` makes it a list of command segments (docs/API.md)
                return body, field_name(path) + ".command: required field missing", 422
            return body, field_name(path) + ": expected a list", 422
        name = data.draw(st.sampled_from(["session_id", "seed", "sampler", "controls"]))
        value = {"session_id": data.draw(st.sampled_from([12, None, ["a"], {"a": "b"}])),
                 "seed": data.draw(st.sampled_from(["7", 1.5, [7], True])),
                 "sampler": data.draw(st.sampled_from(["ddim", 20, ["ddim", 20]])),
                 "controls": data.draw(st.sampled_from(["fast", 3, {"dx": 0}]))}[name]
        body[name] = value
        return body, name + ":", 422
    if kind == "empty_array":
        choices = [("controls",)] + ([("history", "poses"), ("history", "controls")] if request == "generate" else [("poses",)])
        path = data.draw(st.sampled_from(choices))
        put(body, path, [])
        return body, field_name(path) + ":", 422
    if kind == "enormous_array":
        over_body = data.draw(st.booleans()) and not proto
        key = "controls" if request == "generate" else "poses"
        if over_body:  # past the body limit: 413 before anything is parsed
            n = data.draw(st.integers(MAX_BODY // 10, MAX_BODY // 5))  # 25+ bytes a row
            body["controls"] = body["controls"][:1] * n
            if request == "reconstruct":
                body["poses"] = body["poses"][:1] * (n // 20)
            return body, "body: expected at most", 413
        n = data.draw(st.integers(MAX_FRAMES + 1, 4 * MAX_FRAMES))
        body[key] = get(body, (key,))[:1] * n
        if request == "reconstruct":
            body["controls"] = body["controls"][:1] * n
        return body, f"{key}: expected 1 to {MAX_FRAMES} frames", 422
    if kind == "short_history":
        n = data.draw(st.integers(0, T_H - 1))
        body["history"]["poses"] = body["history"]["poses"][:n]
        body["history"]["controls"] = body["history"]["controls"][:n]
        return body, f"history.poses: expected at least {T_H} frames", 422
    if kind == "unknown_sampler":
        name = data.draw(st.text(min_size=1, max_size=30).filter(lambda s: s not in ("ddpm", "ddim")))
        body["sampler"] = {"name": name, "steps": 5}
        return body, "sampler.name: expected one of", 422
    if kind == "steps_out_of_range":
        low = st.integers(-(2**40), 0) if not proto else st.just(0)
        steps = data.draw(st.one_of(low, st.integers(STEPS + 1, 2**32 - 1)))
        body["sampler"] = {"name": data.draw(st.sampled_from(["ddpm", "ddim"])), "steps": steps}
        return body, f"sampler.steps: expected an integer in [1, {STEPS}]", 422
    if kind == "invalid_session_id":
        body["session_id"] = data.draw(bad_session_ids())
        return body, "session_id: expected 1-128 characters", 422
    if kind == "nothing_observed":
        F = len(body["poses"])
        rows = []
        for _ in range(F):  # every joint has at least one missing value
            row = [0.1] * P
            for j in range(P // 3):
                holes = data.draw(st.sets(st.integers(0, 2), min_size=1, max_size=3)) if data.draw(st.booleans()) else {0, 1, 2}
                for h in holes:
                    row[3 * j + h] = None
            rows.append(row)
        body["poses"] = rows
        return body, "poses: expected at least one observed joint", 422
    raise ValueError(kind)


def dumps(body: dict) -> bytes:
    """JSON with NaN / Infinity literals as Python writes them (what a careless client sends)."""
    return json.dumps(body).encode()


def assert_healthy(url: str, timeout: float = 10.0) -> None:
    """Health and readiness 200 and every gauge back to zero (slots freed)."""
    deadline = time.monotonic() + timeout
    while True:
        assert httpx.get(url + "/healthz", timeout=5).status_code == 200
        assert httpx.get(url + "/readyz", timeout=5).status_code == 200
        metrics = parse_metrics(httpx.get(url + "/metrics", timeout=5).text)
        values = {g: series_total(metrics, g) for g in GAUGES}
        if all(values[g] == 0 for g in GAUGES):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"gauges not back to zero: {values}")
        time.sleep(0.05)


# The folder holding this checkout, and the interpreter's prefix, wherever they are: neither may
# show in an error.
MACHINE_PATHS = (os.path.join(Path(__file__).resolve().parents[2].parent, ""), sys.prefix)


def assert_clean_error(text: str) -> None:
    """No stack trace, no source file, no machine path in an error message."""
    for marker in ("Traceback", ".py", *MACHINE_PATHS, "/tmp/", "/home/", "File \""):
        assert marker not in text, (marker, text[:500])
