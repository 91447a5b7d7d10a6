"""Property-based bad input on every request model, on both transports, against a live server.

Each example takes a valid request (the OpenAPI example for the loaded model) and breaks it in
one way of a kind: wrong lengths, non-finite numbers, wrong JSON types, empty and enormous arrays,
too-short histories, unknown sampler names, steps out of range, invalid session ids, nothing
observed in a reconstruction. Every one must get a 4xx (gRPC: INVALID_ARGUMENT or, for messages
over the size limit, RESOURCE_EXHAUSTED) whose message names the field, never a 5xx, with no
stack trace or path in it; afterwards the service is healthy and every slot is free.
``MODIFF_RELIABILITY_COUNTS=FILE`` writes how many inputs of each kind were tried.
"""

from __future__ import annotations

import json
import math

import grpc
import httpx
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from reliability_support import (
    GENERATE_KINDS, RECONSTRUCT_KINDS, TRIED, assert_clean_error, assert_healthy, dumps, example_generate,
    example_reconstruct, mutate,
)

EXAMPLES = 12  # per kind and transport: ~400 bad inputs in all, in well under a minute
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, derandomize=False, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def http(live):
    with httpx.Client(base_url=live.url, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def stub(live):
    with grpc.insecure_channel(live.grpc_target, options=[("grpc.max_send_message_length", 64 << 20)]) as channel:
        yield pb_grpc.MotionServiceStub(channel)


@pytest.fixture(scope="module")
def valid(live):
    return {"generate": example_generate(live.url), "reconstruct": example_reconstruct(live.url)}


def _check_http(r: httpx.Response, field: str, status: int) -> None:
    assert r.status_code == status, (r.status_code, r.text[:300])
    err = r.json()
    assert err["code"] in ("invalid_argument", "payload_too_large")
    assert err["message"].startswith(field), (field, err["message"])
    assert_clean_error(r.text)


REST_CASES = [("generate", k) for k in GENERATE_KINDS] + [("reconstruct", k) for k in RECONSTRUCT_KINDS]


@pytest.mark.parametrize("endpoint,kind", REST_CASES)
@SETTINGS
@given(data=st.data())
def test_rest(live, http, valid, endpoint, kind, data):
    body, field, status = mutate(data, valid[endpoint], endpoint, kind)
    TRIED[f"rest/{endpoint}/{kind}"] += 1
    _check_http(http.post(f"/{endpoint}", content=dumps(body), headers={"content-type": "application/json"}), field, status)


# ---------------------------------------------------------------------------- gRPC


def _f(v):
    return math.nan if v is None else v


def _history(h):
    return pb.History(poses=[pb.Pose(values=[_f(v) for v in p]) for p in h["poses"]],
                      controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in h["controls"]])


def _controls(rows):
    return [pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in rows]


def _sampler(msg, body):
    if body.get("sampler"):
        msg.sampler.name, msg.sampler.steps = body["sampler"]["name"], body["sampler"]["steps"]


def generate_msg(body):
    m = pb.GenerateRequest(session_id=body["session_id"], history=_history(body["history"]), controls=_controls(body["controls"]))
    _sampler(m, body)
    return m


def reconstruct_msg(body):
    m = pb.ReconstructRequest(session_id=body["session_id"], poses=[pb.Pose(values=[_f(v) for v in p]) for p in body["poses"]],
                              controls=_controls(body["controls"]), method=body.get("method", "paper"))
    _sampler(m, body)
    return m


def _check_grpc(call, field: str) -> None:
    with pytest.raises(grpc.RpcError) as e:
        call()
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (e.value.code(), e.value.details())
    assert e.value.details().startswith(field), (field, e.value.details())
    assert_clean_error(e.value.details())


PROTO_GENERATE = [k for k in GENERATE_KINDS if k != "wrong_type"]
PROTO_RECONSTRUCT = [k for k in RECONSTRUCT_KINDS if k != "wrong_type"]


@pytest.mark.parametrize("kind", PROTO_GENERATE)
@SETTINGS
@given(data=st.data())
def test_generate_grpc(live, stub, valid, kind, data):
    body, field, _ = mutate(data, valid["generate"], "generate", kind, proto=True)
    TRIED[f"grpc/Generate/{kind}"] += 1
    _check_grpc(lambda: stub.Generate(generate_msg(body), timeout=30), field)


@pytest.mark.parametrize("kind", PROTO_RECONSTRUCT)
@SETTINGS
@given(data=st.data())
def test_reconstruct_grpc(live, stub, valid, kind, data):
    body, field, _ = mutate(data, valid["reconstruct"], "reconstruct", kind, proto=True)
    if kind == "non_finite" and field.startswith("poses") and math.isnan(_value_at(body, field)):
        return  # NaN marks a missing value in gRPC Reconstruct poses: a valid request
    TRIED[f"grpc/Reconstruct/{kind}"] += 1
    _check_grpc(lambda: stub.Reconstruct(reconstruct_msg(body), timeout=30), field)


def _value_at(body, field):
    import re

    i, j = (int(x) for x in re.findall(r"\[(\d+)\]", field)[:2])
    return body["poses"][i][j]


STREAM_KINDS = ["wrong_length", "non_finite", "empty_array", "short_history", "unknown_sampler",
                "steps_out_of_range", "invalid_session_id"]


@pytest.mark.parametrize("kind", STREAM_KINDS)
@SETTINGS
@given(data=st.data())
def test_stream_start_grpc(live, stub, valid, kind, data):
    body, field, _ = mutate(data, valid["generate"], "generate", kind, proto=True)
    if field.startswith("controls"):  # a stream's start has no controls: they come in chunks
        first = body["controls"][0] if body["controls"] and len(body["controls"][0]) == 3 else [0.0, 0.0, 0.0]
        start = pb.StreamStart(session_id=valid["generate"]["session_id"], history=_history(valid["generate"]["history"]))
        requests = [pb.StreamRequest(start=start), pb.StreamRequest(controls=pb.ControlChunk(controls=_controls(body["controls"] or [first])))]
        if kind == "empty_array":
            requests[1] = pb.StreamRequest(controls=pb.ControlChunk())
            field = "message 1: controls.controls: expected at least one control"
        elif kind == "non_finite":
            field = "controls." + field
        else:
            return
    else:
        start = pb.StreamStart(session_id=body["session_id"], history=_history(body["history"]))
        _sampler(start, body)
        requests = [pb.StreamRequest(start=start)]
        field = "start." + field
    TRIED[f"grpc/StreamGenerate/{kind}"] += 1
    _check_grpc(lambda: list(stub.StreamGenerate(iter(requests), timeout=30)), field)


def test_nan_literal_in_reconstruct_poses_is_422(live, http, valid):
    """Regression: a JSON NaN in /reconstruct poses was taken for a missing value and answered 200;
    JSON marks missing values with null, and a NaN or infinity given as a number is 422."""
    for value in (math.nan, math.inf, -math.inf):
        body = json.loads(json.dumps(valid["reconstruct"]))
        body["poses"][0][0] = value  # json.dumps writes NaN / Infinity / -Infinity
        r = http.post("/reconstruct", content=dumps(body), headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["message"].startswith("poses[0][0]: expected a finite float32 number"), r.text[:300]


def test_service_stays_healthy_after_bad_input(live):
    """Runs after the properties (file order): health, readiness, gauges at zero, no 5xx counted."""
    assert_healthy(live.url)
    text = httpx.get(live.url + "/metrics").text
    fivexx = [line for line in text.splitlines() if line.startswith("modiff_requests_total")
              and 'endpoint="readyz"' not in line  # 503 while the model loaded, by design
              and ('outcome="5' in line or 'outcome="INTERNAL"' in line or 'outcome="UNKNOWN"' in line)]
    assert not fivexx, fivexx
