"""Every way a request can be wrong gives 422 with a message naming the field and the expected shape."""

from __future__ import annotations

import copy
import json

import pytest
from hypothesis import HealthCheck, given, settings as hyp_settings, strategies as st

from service_support import generate_body

P = 45  # humanoid3d: 15 joints
T_H = 10


def _set(body, path, value):
    node = body
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


_DELETE = object()

GENERATE_CASES = [
    # (path, new value, expected message)
    (("history", "poses", 3), [0.0] * 42, f"history.poses[3]: expected {P} numbers, got 42"),
    (("history", "poses"), [[0.0] * P] * 4, f"history.poses: expected at least {T_H} frames (history_frames), got 4"),
    (("history", "controls"), [[0.0, 0.05, 0.0]] * 9, "history.controls: expected 10 controls (one per history pose), got 9"),
    (("history", "controls", 2), [0.0, 0.05], "history.controls[2]: expected 3 numbers, got 2"),
    (("history", "poses", 1, 7), 1e308, "history.poses[1][7]: expected a finite float32 number, got 1e+308"),
    (("controls", 2, 1), 3.5e38, "controls[2][1]: expected a finite float32 number, got 3.5e+38"),
    (("controls",), [], "controls: expected 1 to 600 frames, got 0"),
    (("controls",), [[0.0, 0.05, 0.0]] * 601, "controls: expected 1 to 600 frames, got 601"),
    (("controls", 0), [0.0, 0.05, 0.0, 1.0], "controls[0]: expected 3 numbers, got 4"),
    (("controls", 1, 0), "fast", "controls[1][0]: expected a number, got a string"),
    (("controls", 1, 0), True, "controls[1][0]: expected a number, got a boolean"),
    (("controls", 1), 5, "controls[1]: expected a list, got an integer"),
    (("session_id",), "has space", "session_id: expected 1-128 characters from [A-Za-z0-9._:-], got 'has space' (9 characters)"),
    (("session_id",), "", "session_id: expected 1-128 characters from [A-Za-z0-9._:-], got '' (0 characters)"),
    (("session_id",), "x" * 129, "session_id: expected 1-128 characters from [A-Za-z0-9._:-], got '" + "x" * 40 + "...' (129 characters)"),
    (("session_id",), 12, "session_id: expected a string, got an integer"),
    (("session_id",), _DELETE, "session_id: required field missing"),
    (("history",), _DELETE, "history: required field missing"),
    (("seed",), -1, "seed: expected an integer in [0, 2^53), got -1"),
    (("seed",), 2**53, f"seed: expected an integer in [0, 2^53), got {2**53}"),
    (("seed",), 1.5, "seed: expected an integer, got a number"),
    (("sampler",), {"name": "euler", "steps": 10}, "sampler.name: expected one of ['ddpm', 'ddim'], got 'euler'"),
    (("sampler",), {"name": "ddim", "steps": 0}, "sampler.steps: expected an integer in [1, 100], got 0"),
    (("sampler",), {"name": "ddpm", "steps": 101}, "sampler.steps: expected an integer in [1, 100], got 101"),
    (("sampler",), {"name": "ddim"}, "sampler.steps: required field missing"),
    (("sampler",), {"name": "ddim", "steps": 5, "eta": 1}, "sampler.eta: unknown field"),
    (("colour",), "red", "colour: unknown field"),
]


@pytest.mark.parametrize("path,value,message", GENERATE_CASES, ids=[m.split(":")[0] + f"-{i}" for i, (_, _, m) in enumerate(GENERATE_CASES)])
async def test_generate_422_names_the_field(http_app, path, value, message):
    async with http_app() as (app, client):
        body = generate_body(app.state.engine, frames=3)
        _set(body, path, value)
        r = await client.post("/generate", json=body)
        assert r.status_code == 422, r.text
        err = r.json()
        assert err["code"] == "invalid_argument"
        assert err["message"] == message
        assert message in err["errors"]


NAN_BODIES = [
    # JSON allows these literals through Python's parser; the service must still refuse them.
    (b'"controls": [[NaN, 0.05, 0.0]]', "controls[0][0]: expected a finite float32 number, got nan"),
    (b'"controls": [[Infinity, 0.05, 0.0]]', "controls[0][0]: expected a finite float32 number, got inf"),
    (b'"controls": [[1e999, 0.05, 0.0]]', "controls[0][0]: expected a finite float32 number, got inf"),
]


@pytest.mark.parametrize("fragment,message", NAN_BODIES)
async def test_non_finite_literals_are_422(http_app, fragment, message):
    async with http_app() as (app, client):
        body = generate_body(app.state.engine, frames=1)
        body["controls"] = "__CONTROLS__"
        raw = json.dumps(body).encode().replace(b'"controls": "__CONTROLS__"', fragment)
        r = await client.post("/generate", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["message"] == message


@pytest.mark.parametrize("raw,message", [
    (b"{nope", "body: expected a JSON object (the body is not valid JSON)"),
    (b"", "body: expected a JSON object (the body is not valid JSON)"),
    (b"[1, 2]", "body: expected an object, got a list"),
    (b"\xff\xfe", "body: expected a JSON object (the body is not valid JSON)"),
    (b"[" * 100000, "body: expected a JSON object (the body is not valid JSON)"),
])
async def test_malformed_bodies_are_422(http_app, raw, message):
    async with http_app() as (app, client):
        r = await client.post("/generate", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["message"] == message


def _reconstruct_body(engine, frames=20):
    return json.loads(json.dumps(engine.example_reconstruct_request(frames=frames)))


RECONSTRUCT_CASES = [
    (("poses",), [[None] * P] * 20, "poses: expected at least one observed joint (three numbers), got none"),
    (("poses", 4), [0.0] * 44, f"poses[4]: expected {P} numbers, got 44"),
    (("poses", 4, 2), float("inf"), "poses[4][2]: expected a finite float32 number, got inf"),
    (("controls",), [[0.0, 0.05, 0.0]] * 19, "controls: expected 20 controls (one per pose), got 19"),
    (("controls", 3, 2), None, "controls[3][2]: expected a number, got null"),
    (("method",), "magic", "method: expected one of ['paper', 'inpaint'], got 'magic'"),
    (("poses",), [], "poses: expected 1 to 600 frames, got 0"),
]


@pytest.mark.parametrize("path,value,message", RECONSTRUCT_CASES)
async def test_reconstruct_422_names_the_field(http_app, path, value, message):
    async with http_app() as (app, client):
        body = _reconstruct_body(app.state.engine)
        _set(body, path, value)
        r = await client.post("/reconstruct", content=json.dumps(body))  # json.dumps writes Infinity
        assert r.status_code == 422, r.text
        assert r.json()["message"] == message


async def test_error_bodies_carry_no_paths_or_traces(http_app, service_bundle_dir):
    async with http_app() as (app, client):
        body = generate_body(app.state.engine, frames=1)
        body["history"]["poses"][0] = [float("nan")] * P
        bodies = [
            (await client.post("/generate", content=json.dumps(body))).text,
            (await client.post("/generate", content=b"{")).text,
            (await client.post("/nowhere")).text,
            (await client.get("/generate")).text,
        ]
        for text in bodies:
            assert "Traceback" not in text and str(service_bundle_dir) not in text and ".py" not in text


@hyp_settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["session_id", "history", "poses", "controls", "seed", "sampler", "name", "steps", "x"]),
        children, max_size=5),
    max_leaves=30))
async def test_random_json_never_gives_500(http_app, data):
    async with http_app() as (app, client):
        for path in ("/generate", "/reconstruct"):
            r = await client.post(path, content=json.dumps(data))
            assert r.status_code in (200, 422), (path, data, r.status_code, r.text)


def test_schema_messages_without_a_server(loaded_bundle):
    """The validation layer works on its own (the gRPC servicer uses it the same way)."""
    from model.runtime.samplers import SamplerSpec
    from service.errors import InvalidRequest
    from service.schemas.common import ModelLimits
    from service.schemas.generate import GenerateRequest
    from service.schemas.stream import StreamStartIn
    from service.schemas.validation import parse_request

    m = loaded_bundle.manifest  # the model's facts come from its manifest
    limits = ModelLimits(pose_dim=m.pose_dim, control_dim=m.control_dim, history_frames=m.history_frames,
                         diffusion_steps=m.schedule.steps, default_sampler=SamplerSpec("ddim", 20), max_frames=50,
                         horizon_frames=m.horizon_frames, fps=m.fps, dr_positive=m.dr_positive)
    assert (m.pose_dim, m.history_frames) == (P, T_H)
    hist = {"poses": [[0.0] * P] * T_H, "controls": [[0.0, 0.05, 0.0]] * T_H}
    ok = parse_request(GenerateRequest, {"session_id": "a", "history": hist, "controls": [[0, 0.05, 0]]}, limits)
    assert ok.history_poses.shape == (T_H, P) and ok.sampler.to_dict() == {"name": "ddim", "steps": 20}
    long_hist = {"poses": [[float(i)] * P for i in range(15)], "controls": [[0.0, 0.05, 0.0]] * 15}
    spec = parse_request(GenerateRequest, {"session_id": "a", "history": long_hist, "controls": [[0, 0, 0]]}, limits)
    assert spec.history_poses[0, 0] == 5.0  # only the last history_frames are used
    with pytest.raises(InvalidRequest) as e:
        parse_request(StreamStartIn, {"session_id": "a", "history": {"poses": [], "controls": []}}, limits, prefix="start.")
    assert e.value.message == "start.history.poses: expected at least 10 frames (history_frames), got 0"
    with pytest.raises(InvalidRequest) as e:
        parse_request(StreamStartIn, {"session_id": "a", "history": copy.deepcopy(hist), "seed": "x"}, limits, prefix="start.")
    assert e.value.message == "start.seed: expected an integer, got a string"
