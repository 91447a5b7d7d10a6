"""``/v1/stream``: the WebSocket twin of gRPC StreamGenerate (same engine, limits, errors, auth, metrics)."""

from __future__ import annotations

import asyncio
import contextlib
import json

import numpy as np
import pytest
from starlette.testclient import TestClient

from model.runtime.commands import Command, command_controls
from model.runtime.trajectory import dr_positive_from_words, integrate
from service_support import build_settings, generate_body, sample_value

WALK = [0.0, 0.05, 0.0]


@pytest.fixture
def client_for(service_bundle_dir):
    """``with client_for(**settings) as (client, engine)``: the app (its own engine) under TestClient."""
    from service.app import create_app

    @contextlib.contextmanager
    def open_client(**overrides):
        app = create_app(build_settings(service_bundle_dir, **overrides))
        with TestClient(app) as client:
            yield client, app.state.engine

    return open_client


def start_message(engine, **extra) -> dict:
    body = generate_body(engine, frames=1, session_id="ws-1", seed=11)
    return {"start": {"session_id": body["session_id"], "history": body["history"], "seed": 11, **extra}}


def drain(ws) -> tuple[list[dict], int]:
    """Every message until the server closes, and the close code."""
    out = []
    while True:
        message = ws.receive()
        if message["type"] == "websocket.close":
            return out, message["code"]
        out.append(json.loads(message["text"]))


def frames_of(messages) -> list[dict]:
    return [m for m in messages if m["type"] == "frame"]


async def reference_stream(engine, start: dict, rows: np.ndarray) -> np.ndarray:
    """The same stream through the engine's own API, as gRPC's StreamGenerate drives it."""
    from service.schemas.stream import StreamStartIn
    from service.schemas.validation import parse_request

    spec = parse_request(StreamStartIn, start, engine.limits, prefix="start.")
    async with engine.open_stream(spec) as stream:
        stream.push(rows)
        stream.close_input()
        return np.array([f.pose for f in [f async for f in stream.frames()]])


def test_a_stream_answers_each_control_with_one_frame_in_order(client_for, service_bundle_dir, loaded_bundle):
    rows = np.array([WALK] * 5 + [[0.0, 0.05, 0.1]] * 4, np.float32)
    with client_for() as (client, engine):
        start = start_message(engine)
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json(start)
            started = ws.receive_json()
            ws.send_json({"controls": rows.tolist()})  # at once: the frames do not depend on timing
            ws.send_json({"end": True})
            messages, code = drain(ws)
        assert code == 1000
        assert started["type"] == "started" and started["seed"] == 11 and started["session_id"] == "ws-1"
        assert started["sampler"] == engine.model_info()["default_sampler"] and "walk" in started["commands"]["names"]
        assert started["frames_per_step"] == 4 and started["lookahead"] == 0  # the settings' (tests: no prefetch)
        frames = frames_of(messages)
        assert [f["index"] for f in frames] == list(range(9)) and messages[-1] == {"type": "end", "frames": 9}
        hist_last = np.array(start["start"]["history"]["controls"][-1])
        roots = integrate(np.concatenate([hist_last[None], rows[:-1]]))  # control i moves frame i to i + 1
        got = np.array([[f["root"]["x"], f["root"]["z"], f["root"]["heading"]] for f in frames])
        np.testing.assert_allclose(got, roots, atol=1e-5)
    # the same poses as the engine's stream API gives (what gRPC's StreamGenerate calls)
    from service.engine import Engine
    from service.metrics import Metrics

    async def ref():
        other = Engine(build_settings(service_bundle_dir), Metrics(), bundle=loaded_bundle)
        await other.start()
        try:
            return await reference_stream(other, start["start"], rows)
        finally:
            await other.stop()

    expected = asyncio.run(ref())
    np.testing.assert_allclose(np.array([f["pose"] for f in frames]), expected, atol=1e-5)


def test_command_segments_ramp_across_messages(client_for):
    with client_for() as (client, engine):
        start = start_message(engine)
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json(start)
            ws.receive_json()
            for _ in range(6):  # a game sends one frame at a time
                ws.send_json({"controls": [{"command": "turn-left", "frames": 1, "turn_rate": 1.0}]})
            ws.send_json({"controls": [{"command": "run", "frames": 4}]})
            ws.send_json({"end": True})
            messages, code = drain(ws)
    assert code == 1000
    hist_last = np.array(start["start"]["history"]["controls"][-1], np.float32)
    info = engine.model_info()
    rows = command_controls([Command("turn-left", 6, turn_rate=1.0), Command("run", 4)], info["fps"],
                            dr_positive_from_words(info["control_sign"]), start=hist_last)
    roots = integrate(np.concatenate([hist_last[None], rows[:-1]]))
    got = np.array([[f["root"]["x"], f["root"]["z"], f["root"]["heading"]] for f in frames_of(messages)])
    np.testing.assert_allclose(got, roots, atol=1e-5)
    assert got[6, 2] > got[1, 2]  # turn-left: dr > 0 for this model's control_sign


def test_start_without_history_stands_in_the_mean_pose(client_for):
    with client_for() as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "no-history", "seed": 1}})
            assert ws.receive_json()["type"] == "started"
            ws.send_json({"controls": [{"command": "walk", "frames": 3}]})
            ws.send_json({"end": True})
            messages, code = drain(ws)
    assert code == 1000 and len(frames_of(messages)) == 3


@pytest.mark.parametrize("messages,close,text", [
    ([{"controls": [WALK]}], 4422, "start: expected the first message to be start, got controls"),
    (["not json"], 4422, "message 1: expected a JSON object"),
    ([{"start": {"session_id": "bad id!", "seed": 1}}], 4422, "start.session_id: expected 1-128 characters"),
    ([{"start": {"session_id": "s", "seed": 1, "lookahead": 99}}], 4422, "start.lookahead: expected an integer in"),
    ([{"start": {"session_id": "s"}}, {"controls": [[0.0, 1.0]]}], 4422, "message 2: controls[0]: expected 3 numbers, got 2"),
    ([{"start": {"session_id": "s"}}, {"controls": [[0.0, 1.0, float("inf")]]}], 4422, "message 2: controls[0][2]: expected a finite"),
    ([{"start": {"session_id": "s"}}, {"controls": [{"command": "jog", "frames": 2}]}], 4422,
     "message 2: controls[0].command: expected one of"),
    ([{"start": {"session_id": "s"}}, {"controls": [{"command": "walk", "frames": 2, "turn_rate": 1.0}]}], 4422,
     "message 2: controls[0].turn_rate: walk takes speed"),
    ([{"start": {"session_id": "s"}}, {"controls": []}], 4422, "message 2: controls: expected at least one control"),
    ([{"start": {"session_id": "s"}}, {"start": {"session_id": "s"}}], 4422, "message 2: expected controls or end after start"),
    ([{"start": {"session_id": "s"}}, {"controls": [WALK], "extra": 1}], 4422, "message 2: expected an object with one key"),
])
def test_bad_messages_end_the_stream_with_an_error_naming_the_field(client_for, messages, close, text):
    with client_for() as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            for m in messages:
                ws.send_text(m if isinstance(m, str) else json.dumps(m))
            got, code = drain(ws)
        assert code == close
        error = got[-1]
        assert error["type"] == "error" and error["code"] == "invalid_argument" and error["status"] == 422
        assert text in error["message"], error
        assert sample_value(engine.metrics, "modiff_active_streams") == 0
        assert sample_value(engine.metrics, "modiff_requests_total",
                            {"transport": "ws", "endpoint": "stream", "outcome": "INVALID_ARGUMENT"}) == 1


def test_a_message_over_the_body_limit_is_refused(client_for):
    with client_for(max_body_bytes=2048) as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "s"}})
            ws.receive_json()
            ws.send_json({"controls": [WALK] * 200})
            got, code = drain(ws)
    assert code == 4413 and "message 2: expected at most 2048 bytes" in got[-1]["message"]


def test_api_key_header_or_subprotocol(client_for):
    with client_for(api_key="s3cret") as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            got, code = drain(ws)
        assert code == 4401 and got[0]["code"] == "unauthenticated" and "authorization" in got[0]["message"]
        with client.websocket_connect("/v1/stream", headers={"authorization": "Bearer wrong"}) as ws:
            assert drain(ws)[1] == 4401
        with client.websocket_connect("/v1/stream", headers={"authorization": "Bearer s3cret"}) as ws:
            ws.send_json({"start": {"session_id": "s"}})
            assert ws.receive_json()["type"] == "started"
        with client.websocket_connect("/v1/stream", subprotocols=["modiff.v1", "bearer.s3cret"]) as ws:
            assert ws.accepted_subprotocol == "modiff.v1"
            ws.send_json({"start": {"session_id": "s"}})
            assert ws.receive_json()["type"] == "started"
        assert sample_value(engine.metrics, "modiff_requests_total",
                            {"transport": "ws", "endpoint": "stream", "outcome": "UNAUTHENTICATED"}) == 2


def test_streams_over_capacity_are_refused_with_retry_after(client_for):
    with client_for(max_streams=1) as (client, engine):
        with client.websocket_connect("/v1/stream") as first:
            first.send_json({"start": {"session_id": "a"}})
            assert first.receive_json()["type"] == "started"
            assert sample_value(engine.metrics, "modiff_active_streams") == 1
            with client.websocket_connect("/v1/stream") as second:
                second.send_json({"start": {"session_id": "b"}})
                got, code = drain(second)
            assert code == 4429 and got[0]["code"] == "resource_exhausted" and got[0]["retry_after_s"] >= 0


def test_a_client_that_never_reads_is_bounded_by_max_stream_pending(client_for):
    with client_for(max_stream_pending=8) as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "s", "seed": 1}})
            ws.receive_json()
            ws.send_json({"controls": [{"command": "walk", "frames": 20}]})
            got, code = drain(ws)
    assert code == 4429 and "controls: more than 8 control frames are waiting" in got[-1]["message"]


def test_leaving_mid_stream_frees_the_slot(client_for):
    with client_for() as (client, engine):
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "s", "seed": 1}})
            ws.receive_json()
            ws.send_json({"controls": [WALK] * 3})
            assert [ws.receive_json()["index"] for _ in range(3)] == [0, 1, 2]
            assert sample_value(engine.metrics, "modiff_active_streams") == 1
        # the context manager closed the socket without "end": the stream is cancelled
        deadline = 200
        while sample_value(engine.metrics, "modiff_active_streams") != 0 and deadline:
            client.get("/healthz")  # lets the server's loop run
            deadline -= 1
        assert sample_value(engine.metrics, "modiff_active_streams") == 0
        assert sample_value(engine.metrics, "modiff_requests_total",
                            {"transport": "ws", "endpoint": "stream", "outcome": "CANCELLED"}) == 1


def test_not_ready_is_refused_with_503(client_for):
    with client_for() as (client, engine):
        engine.begin_drain()
        with client.websocket_connect("/v1/stream") as ws:
            got, code = drain(ws)
    assert code == 4503 and got[0]["code"] == "unavailable" and "draining" in got[0]["message"]
