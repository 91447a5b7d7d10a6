"""``modiff.client`` against a live ``modiff serve`` (a subprocess on free loopback ports serving two
analytic bundles, one with styles, behind an API key): the answers are the server's own, REST and
gRPC agree, streams keep order and end, and every failure is the typed error the server meant."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

import modiff.client as mc
from modiff.client import errors
from tests.fixtures.live import Server, free_port
from tests.fixtures.service import service_bundle_dir  # noqa: F401  (the default model's bundle)

REPO = Path(__file__).resolve().parents[2]
KEY = "client-test-key"
STYLED = "client-styled"  # the second model's name
SAMPLER = "ddim:4"
BODY = json.loads((REPO / "examples" / "generate_request.json").read_text())  # a real clip: 20 history frames
HISTORY = BODY["history"]
CONTROLS = BODY["controls"][:8]
MAX_BODY = 100_000  # bytes (the server's MODIFF_MAX_BODY_BYTES)


@pytest.fixture(scope="module")
def server(service_bundle_dir, tmp_path_factory):  # noqa: F811
    from tests.fixtures.bundles import make_analytic_bundle

    styled = make_analytic_bundle(tmp_path_factory.mktemp("client_styled"), imperfection=0.3, seed=1,
                                  styles=("neutral", "elderly"), license="CC-BY-NC-4.0", name=STYLED)
    env = {"MODIFF_API_KEY": KEY, "MODIFF_STREAM_CAPACITY": 2, "MODIFF_MAX_STREAMS": 2, "MODIFF_STREAM_PREFETCH": 0,
           "MODIFF_MAX_BODY_BYTES": MAX_BODY, "MODIFF_WARMUP": 0}
    s = Server(service_bundle_dir, env=env, more_bundles=(styled,),
               log_path=tmp_path_factory.mktemp("client_live") / "serve.log").start(timeout=180)
    yield s
    assert s.stop() == 0, s.log_text()[-3000:]


@pytest.fixture(params=["rest", "grpc"])
def client(request, server):
    """Each test once over REST and once over gRPC."""
    c = mc.RestClient(server.url, api_key=KEY) if request.param == "rest" else mc.GrpcClient(server.grpc_target, api_key=KEY)
    with c:
        yield c


@pytest.fixture
def both(server):
    with mc.RestClient(server.url, api_key=KEY) as rest, mc.GrpcClient(server.grpc_target, api_key=KEY) as grpc_:
        yield rest, grpc_


def raw_post(server, path: str, body: dict, key: str | None = KEY) -> httpx.Response:
    return httpx.post(server.url + path, json=body, headers={"Authorization": f"Bearer {key}"} if key else {}, timeout=30)


# --------------------------------------------------------------------------- no server needed


def test_import_loads_neither_torch_nor_the_service_and_does_nothing():
    code = ("import sys, threading; import modiff.client as c; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'model', 'service', 'onnxruntime', "
            "'fastapi', 'pydantic')); print(bad, threading.active_count())")
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["[]", "1"]


def test_connect_chooses_the_transport_by_scheme():
    assert isinstance(mc.connect("http://127.0.0.1:1"), mc.RestClient)
    assert isinstance(mc.connect("https://example.test/modiff"), mc.RestClient)
    for url in ("grpc://127.0.0.1:1", "127.0.0.1:1"):
        with mc.connect(url) as c:
            assert isinstance(c, mc.GrpcClient) and c.target == "127.0.0.1:1"
    with pytest.raises(ValueError, match="expected http://"):
        mc.connect("ftp://x")


def test_errors_map_statuses_and_codes_to_the_same_classes():
    assert type(errors.from_http(422, {"code": "invalid_argument", "message": "m", "errors": ["m", "n"]})) is mc.InvalidArgument
    e = errors.from_http(429, {"code": "resource_exhausted", "message": "at capacity"}, {"Retry-After": "2"})
    assert isinstance(e, mc.ResourceExhausted) and e.retry_after_s == 2.0 and e.status == 429 and str(e) == "at capacity"
    g = errors.from_grpc("RESOURCE_EXHAUSTED", "at capacity", (("retry-after", "3"),))
    assert isinstance(g, mc.ResourceExhausted) and g.retry_after_s == 3.0 and g.grpc_code == "RESOURCE_EXHAUSTED"
    assert isinstance(errors.from_grpc("RESOURCE_EXHAUSTED", "Received message larger than max (5 vs. 4)"),
                      mc.PayloadTooLarge)
    for status, code, cls in ((401, "UNAUTHENTICATED", mc.Unauthenticated), (404, "NOT_FOUND", mc.NotFound),
                              (503, "UNAVAILABLE", mc.Unavailable), (504, "DEADLINE_EXCEEDED", mc.DeadlineExceeded),
                              (413, None, mc.PayloadTooLarge), (415, None, mc.UnsupportedMediaType)):
        assert type(errors.from_http(status, "text")) is cls
        assert code is None or type(errors.from_grpc(code, "x")) is cls
    assert isinstance(errors.from_ws_close(4429, "busy"), mc.ResourceExhausted)
    assert isinstance(mc.InvalidArgument("x"), ValueError)


def test_nothing_listening_is_unavailable_on_both_transports():
    port = free_port()
    for c in (mc.RestClient(f"http://127.0.0.1:{port}", timeout_s=5), mc.GrpcClient(f"127.0.0.1:{port}", timeout_s=5)):
        with c:
            for call in (c.model, lambda: c.generate(CONTROLS, HISTORY), lambda: c.stream(HISTORY)):
                with pytest.raises(mc.Unavailable):
                    call()
            assert not c.ready()


def test_grpc_refuses_command_segments_and_a_stream_without_history():
    with mc.GrpcClient("127.0.0.1:1") as c:  # refused before anything is sent
        with pytest.raises(mc.InvalidArgument, match="command segments .* RestClient"):
            c.generate([{"command": "walk", "frames": 4}], HISTORY)
        with pytest.raises(mc.InvalidArgument, match="history: expected a history"):
            c.stream()
        with pytest.raises(mc.InvalidArgument, match=r"controls\[1\]: expected 3 numbers, got 2"):
            c.generate([[0, 0.04, 0], [0, 0.04]], HISTORY)


# --------------------------------------------------------------------------- models


def test_models_lists_both_with_one_default(client):
    models = client.models()
    assert [m.name for m in models].count(STYLED) == 1 and len(models) == 2
    assert sum(m.default for m in models) == 1
    default = client.model()
    assert default.default and default == next(m for m in models if m.default)
    styled = client.model(STYLED)
    assert styled == next(m for m in models if m.name == STYLED)
    assert (styled.license, styled.styles, styled.default) == ("CC-BY-NC-4.0", ("neutral", "elderly"), False)
    assert default.styles == () and isinstance(default.license, str)
    for m in models:
        assert len(m.skeleton.joints) == len(m.skeleton.parents) == m.pose_dim // 3
        assert (m.control_dim, m.fps, m.history_frames) == (3, 20.0, 10) and m.horizon_frames > 0


def test_an_unknown_model_is_not_found_naming_the_served_ones(client):
    served = [m.name for m in client.models()]
    for call in (lambda: client.model("no-such-model"),
                 lambda: client.generate(CONTROLS, HISTORY, model="no-such-model"),
                 lambda: client.stream(HISTORY, model="no-such-model")):
        with pytest.raises(mc.NotFound) as e:
            call()
        assert all(name in e.value.message for name in served) and "no-such-model" in e.value.message
        assert e.value.status == 404 if isinstance(client, mc.RestClient) else e.value.grpc_code == "NOT_FOUND"


# --------------------------------------------------------------------------- generate, reconstruct


def test_rest_generate_is_the_servers_answer_to_the_same_body(server):
    body = {"session_id": "same-body", "history": HISTORY, "controls": CONTROLS, "seed": 11,
            "sampler": {"name": "ddim", "steps": 4}}
    raw = raw_post(server, "/generate", body)
    assert raw.status_code == 200, raw.text
    with mc.RestClient(server.url, api_key=KEY) as c:
        out = c.generate(np.array(CONTROLS, np.float32), mc.History(**HISTORY), session_id="same-body", seed=11,
                         sampler=mc.Sampler("ddim", 4))
    want = raw.json()
    assert out.frames.dtype == np.float32 and out.frames.shape == (8, 45)
    np.testing.assert_array_equal(out.frames, np.array(want["frames"], np.float32))
    np.testing.assert_array_equal(out.trajectory, np.array(want["trajectory"], np.float32))
    assert (out.seed, out.sampler.to_dict(), out.model, out.session_id) == (
        11, want["sampler"], mc.ModelRef(**want["model"]), "same-body")


def test_rest_and_grpc_give_the_same_frames(both):
    rest, grpc_ = both
    for kw in ({"seed": 5, "sampler": SAMPLER}, {"session_id": "derived-seed"},  # the seed from the session id
               {"seed": 6, "sampler": SAMPLER, "model": STYLED, "style": "elderly", "foot_lock": True}):
        a, b = rest.generate(CONTROLS, HISTORY, **kw), grpc_.generate(CONTROLS, HISTORY, **kw)
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
        assert (a.seed, a.sampler, a.model) == (b.seed, b.sampler, b.model)
    first, again = (rest.generate(CONTROLS, HISTORY, session_id="derived-seed") for _ in range(2))
    np.testing.assert_array_equal(first.frames, again.frames)  # the same request, the same frames
    other = rest.generate(CONTROLS, HISTORY, session_id="another-session")
    assert other.seed != first.seed and not np.array_equal(other.frames, first.frames)


def test_command_segments_over_rest(server):
    with mc.RestClient(server.url, api_key=KEY) as c:
        out = c.generate([mc.Command("walk", 4), {"command": "turn-left", "frames": 4, "turn_rate": 0.9}], HISTORY,
                         seed=1, sampler=SAMPLER)
    raw = raw_post(server, "/generate", {"session_id": mc.DEFAULT_SESSION_ID, "history": HISTORY, "seed": 1,
                                         "sampler": {"name": "ddim", "steps": 4},
                                         "controls": [{"command": "walk", "frames": 4},
                                                      {"command": "turn-left", "frames": 4, "turn_rate": 0.9}]})
    np.testing.assert_array_equal(out.frames, np.array(raw.json()["frames"], np.float32))
    assert out.trajectory[-1, 2] > out.trajectory[3, 2]  # turning left: dr > 0


def test_reconstruct_fills_what_is_missing_and_keeps_the_rest(both):
    poses = np.array(HISTORY["poses"][:12], np.float64)
    poses[2:5, 9:18] = np.nan  # joints 3-5 missing in frames 2-4
    poses[7] = np.nan  # a whole frame
    controls = HISTORY["controls"][:12]
    outs = [c.reconstruct(poses, controls, seed=2, sampler=SAMPLER) for c in both]
    for out in outs:
        missing = np.isnan(poses).reshape(12, -1, 3).any(axis=2)
        np.testing.assert_array_equal(out.filled, missing)
        assert np.isfinite(out.poses).all() and out.poses.shape == (12, 45)
        np.testing.assert_array_equal(out.poses[~np.isnan(poses)], poses[~np.isnan(poses)].astype(np.float32))
    np.testing.assert_array_equal(outs[0].poses, outs[1].poses)
    with_none = [[None if np.isnan(v) else v for v in row] for row in poses.tolist()]
    np.testing.assert_array_equal(both[0].reconstruct(with_none, controls, seed=2, sampler=SAMPLER).poses, outs[0].poses)


# --------------------------------------------------------------------------- streams


def test_a_stream_yields_one_frame_per_control_in_order_and_ends(client):
    with client.stream(HISTORY, seed=3, sampler=SAMPLER) as stream:
        assert stream.frames_per_step == 4

        def joystick():  # another thread sends while this one reads
            for n in (1, 3, 2):
                stream.send(np.array(CONTROLS[:n], np.float32))
                time.sleep(0.02)
            stream.end()

        sender = threading.Thread(target=joystick)
        sender.start()
        frames = list(stream)
        sender.join()
    assert [f.index for f in frames] == list(range(6)) and stream.received == 6
    assert all(f.pose.shape == (45,) and f.pose.dtype == np.float32 for f in frames)
    assert frames[0].root.z > 0  # walking forward from the origin
    with pytest.raises(RuntimeError, match="after end"):
        stream.send(CONTROLS[:1])


def test_rest_and_grpc_streams_agree_and_change_style(both):
    outs = []
    for c in both:  # closed loop: a step sees only the controls sent before it, so timing does not matter
        with c.stream(HISTORY, model=STYLED, style="neutral", seed=4, sampler=SAMPLER) as stream:
            frames = stream.frames()
            stream.send(CONTROLS[:4])  # one step (frames_per_step 4)
            got = [next(frames) for _ in range(4)]
            stream.send(CONTROLS[4:], style="elderly")
            stream.end()
            outs.append(got + list(frames))
    rest, grpc_ = outs
    assert [f.index for f in rest] == [f.index for f in grpc_] == list(range(8))
    for a, b in zip(rest, grpc_):
        np.testing.assert_array_equal(a.pose, b.pose)
        assert a.root == pytest.approx(b.root, abs=1e-6)


def test_a_websocket_stream_starts_standing_and_takes_commands(server):
    with mc.RestClient(server.url, api_key=KEY) as c, c.stream(seed=1, sampler=SAMPLER) as stream:
        assert stream.seed == 1 and stream.sampler == mc.Sampler("ddim", 4) and stream.model.name
        stream.send([mc.Command("walk", 3), mc.Command("turn-left", 2)])
        stream.end()
        assert [f.index for f in stream] == list(range(5))


def open_when_free(client, **kw):
    """A stream, once the server has freed the slots of the streams earlier tests closed."""
    deadline = time.monotonic() + 10
    while True:
        try:
            return client.stream(HISTORY, **kw)
        except mc.ResourceExhausted:
            assert time.monotonic() < deadline, "closed streams still hold the server's capacity"
            time.sleep(0.05)


def test_a_stream_past_its_deadline_is_deadline_exceeded(client):
    with open_when_free(client, timeout_s=1.0) as stream:
        stream.send(CONTROLS[:1])
        frames = stream.frames()
        assert next(frames).index == 0
        t0 = time.monotonic()
        with pytest.raises(mc.DeadlineExceeded):
            next(frames)  # no more controls: nothing comes until the deadline
        assert time.monotonic() - t0 < 5


def test_a_full_server_refuses_a_stream_with_retry_after(both):
    rest, grpc_ = both
    held = [open_when_free(rest, session_id="hold-1"), open_when_free(grpc_, session_id="hold-2")]  # the capacity: 2
    try:
        for c in both:
            with pytest.raises(mc.ResourceExhausted) as e:
                c.stream(HISTORY, session_id="refused")
            assert e.value.retry_after_s is not None and e.value.retry_after_s > 0 and "capacity" in e.value.message
    finally:
        for s in held:
            s.close()
    open_when_free(rest, session_id="after").close()  # closing a stream frees its slot


# --------------------------------------------------------------------------- errors


def test_a_bad_field_is_invalid_argument_with_the_servers_message(both):
    short = {"poses": [p[:-1] if i == 3 else p for i, p in enumerate(HISTORY["poses"])], "controls": HISTORY["controls"]}
    raised = []
    for c in both:
        with pytest.raises(mc.InvalidArgument) as e:
            c.generate(CONTROLS, short)
        raised.append(e.value)
        with pytest.raises(mc.InvalidArgument, match=r"start\.history\.poses\[3\]: expected 45 numbers, got 44"):
            c.stream(short)
        with pytest.raises(mc.InvalidArgument, match=r"style: expected one of \['neutral', 'elderly'\]"):
            c.generate(CONTROLS, HISTORY, model=STYLED, style="sad")
    rest, grpc_ = raised
    assert rest.message == grpc_.message and rest.message.startswith("history.poses[3]: expected 45 numbers, got 44")
    assert (rest.status, rest.code, grpc_.grpc_code) == (422, "invalid_argument", "INVALID_ARGUMENT")


def test_a_bad_control_mid_stream_ends_it_with_the_servers_message(server):
    with mc.RestClient(server.url, api_key=KEY) as c, c.stream(HISTORY) as stream:
        stream.send(CONTROLS[:2])
        stream.send([[0.0, float("nan"), 0.0]])
        with pytest.raises(mc.InvalidArgument, match=r"message 3: controls\[0\]\[1\]: expected a finite float32 number"):
            list(stream)


def test_a_wrong_or_missing_key_is_unauthenticated(server):
    for key in (None, "wrong"):
        for c in (mc.RestClient(server.url, api_key=key), mc.GrpcClient(server.grpc_target, api_key=key)):
            with c:
                for call in (c.models, lambda: c.generate(CONTROLS, HISTORY), lambda: c.stream(HISTORY)):
                    with pytest.raises(mc.Unauthenticated) as e:
                        call()
                    assert "authorization" in e.value.message
                    assert e.value.status == 401 or e.value.grpc_code == "UNAUTHENTICATED"
                assert c.ready()  # health stays open


def test_a_body_over_the_limit_is_payload_too_large(client):
    controls = [[0.001 * i, 0.04, 0.0] for i in range(MAX_BODY // 6)]  # over the limit in JSON and protobuf
    with pytest.raises(mc.PayloadTooLarge):
        client.generate(controls, HISTORY)
