"""One server, several models: the model repository, `model` and `style` in requests, shared admission.

Two analytic bundles serve together: ``default`` (humanoid3d, no styles, MIT) and ``styles``
(cmu21, three styles, CC-BY-NC-4.0, a perfect predictor so a style's effect is exact).
"""

from __future__ import annotations

import contextlib
import json
import logging

import httpx
import numpy as np
import pytest

from model.runtime.bundle import load_bundle, read_manifest, write_manifest
from model.runtime.rollout import GenerationJob, run_to_completion
from model.runtime.samplers import SamplerSpec
from model.skeleton import CMU21
from service_support import build_settings, sample_value
from tests.fixtures.bundles import make_analytic_bundle

STYLES = ("normal", "elderly", "exhausted")
STYLED_NAME = "analytic-styled"
DEFAULT_NAME = "analytic-humanoid3d"
# Command speeds calibrated per style (the manifest's `commands` section), far apart so a test can tell them.
SPEEDS = {"walk": 1.2, "run": 3.0, "strafe": 0.6, "turn_rate": 0.7, "accel": 2.0, "yaw_accel": 1.0}
ELDERLY = {**SPEEDS, "walk": 0.5}


@pytest.fixture(scope="module")
def repository(tmp_path_factory):
    """(default dir, styles dir): two bundles of a model repository."""
    root = tmp_path_factory.mktemp("repository")
    default = make_analytic_bundle(root / "default", imperfection=0.3, license="MIT")
    styles = make_analytic_bundle(root / "styles", skeleton=CMU21, styles=STYLES, style_ramp_frames=4,
                                  license="CC-BY-NC-4.0", name=STYLED_NAME, seed=3)
    manifest = read_manifest(styles).to_dict()
    manifest["commands"] = {"speeds": SPEEDS, "styles": {"elderly": ELDERLY}}
    write_manifest(styles, manifest)
    return default, styles


@pytest.fixture(scope="module")
def loaded(repository):
    return [load_bundle(d, intra_threads=1, inter_threads=1) for d in repository]


@pytest.fixture
def two_models(repository, loaded):
    """``async with two_models(**settings) as (app, client)``: both bundles in one app (styles listed first)."""
    from service.app import create_app
    from service.engine import Engine
    from service.metrics import Metrics

    @contextlib.asynccontextmanager
    async def open_app(**overrides):
        settings = build_settings(None, bundles=[str(repository[1]), str(repository[0])], **overrides)
        engine = Engine(settings, Metrics(), bundles=[loaded[1], loaded[0]])
        app = create_app(settings, engine)
        await engine.start()
        try:
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t", timeout=30) as c:
                yield app, c
        finally:
            engine.begin_drain()
            await engine.stop()

    return open_app


def body_for(engine, model: str | None, frames: int = 6, **extra) -> dict:
    body = json.loads(json.dumps(engine.model(model).example_generate_request(frames=frames)))
    body["sampler"] = {"name": "ddim", "steps": 4}
    if model is not None:
        body["model"] = model
    return {**body, **extra}


def reference(bundle, body: dict, style: str | None = None, changes=()) -> np.ndarray:
    """The frames the runtime alone gives for a /generate body with rows as controls."""
    job = GenerationJob(bundle.manifest, np.array(body["history"]["poses"], np.float32),
                        np.array(body["history"]["controls"], np.float32), np.array(body["controls"], np.float32),
                        seed=body["seed"], sampler=SamplerSpec("ddim", 4), style=style)
    for frame, name in changes:
        job.set_style(name, at_frame=frame)
    run_to_completion(bundle, [job])
    return job.output.frames


async def test_v1_models_lists_every_served_model(two_models):
    async with two_models() as (app, client):
        listed = (await client.get("/v1/models")).json()["models"]
        assert [m["name"] for m in listed] == [STYLED_NAME, DEFAULT_NAME]  # the order they were given
        by_name = {m["name"]: m for m in listed}
        # the bundle called "default" is the default, though listed second
        assert [m["name"] for m in listed if m["default"]] == [DEFAULT_NAME]
        assert by_name[STYLED_NAME]["license"] == "CC-BY-NC-4.0" and by_name[DEFAULT_NAME]["license"] == "MIT"
        assert by_name[STYLED_NAME]["styles"] == list(STYLES) and by_name[DEFAULT_NAME]["styles"] == []
        assert by_name[STYLED_NAME]["style"] == {"names": list(STYLES), "default": "normal", "ramp_frames": 4}
        assert by_name[STYLED_NAME]["skeleton"]["name"] == "cmu21" and by_name[STYLED_NAME]["pose_dim"] == 63
        assert (await client.get("/model")).json() == by_name[DEFAULT_NAME]
        one = (await client.get(f"/v1/models/{STYLED_NAME}")).json()
        assert one == by_name[STYLED_NAME] == (await client.get("/v1/models/styles")).json()  # its bundle's name
        missing = await client.get("/v1/models/nope")
        assert missing.status_code == 404 and missing.json()["code"] == "not_found"
        assert STYLED_NAME in missing.json()["message"] and DEFAULT_NAME in missing.json()["message"]


async def test_requests_that_name_no_model_are_the_default_models_as_before(two_models, http_app, repository, loaded):
    async with two_models() as (app, client):
        body = body_for(app.state.engine, None, seed=5)
        both = await client.post("/generate", json=body)
        named = await client.post("/generate", json={**body, "model": "default"})
    async with http_app(loaded=loaded[0]) as (_, alone):
        single = await alone.post("/generate", json=body)
    assert both.status_code == named.status_code == single.status_code == 200
    assert both.json() == single.json() == named.json()
    assert both.json()["model"] == {"name": DEFAULT_NAME, "version": "0.0.1"}


async def test_a_named_model_generates_in_the_asked_style(two_models, loaded):
    async with two_models() as (app, client):
        engine = app.state.engine
        body = body_for(engine, STYLED_NAME, seed=9)
        r = {s: await client.post("/generate", json={**body, "style": s}) for s in ("normal", "elderly")}
        plain = await client.post("/generate", json=body)
    for s, answer in r.items():
        assert answer.status_code == 200, answer.text
        got = np.array(answer.json()["frames"], np.float32)
        assert got.shape == (6, 63) and answer.json()["model"]["name"] == STYLED_NAME
        np.testing.assert_allclose(got, reference(loaded[1], body, style=s), atol=1e-5)
    assert plain.json()["frames"] == r["normal"].json()["frames"]  # no style: the model's default, normal
    assert not np.allclose(r["normal"].json()["frames"], r["elderly"].json()["frames"], atol=1e-3)


async def test_a_command_segment_changes_style_and_speed_from_its_first_frame(two_models, loaded):
    """Segments take their style's calibrated speeds; the style ramps from the segment's first frame."""
    async with two_models() as (app, client):
        engine = app.state.engine
        base = body_for(engine, STYLED_NAME, seed=2)
        segments = [{"command": "walk", "frames": 30}, {"command": "walk", "frames": 30, "style": "elderly"}]
        r = await client.post("/generate", json={**base, "controls": segments})
        assert r.status_code == 200, r.text
        step = np.linalg.norm(np.diff(np.array(r.json()["trajectory"])[:, :2], axis=0), axis=1) * 20.0  # m/s
        assert step[25:29] == pytest.approx(1.2, abs=0.01)  # normal's walk, reached by the ramp
        assert step[55:] == pytest.approx(0.5, abs=0.01)  # elderly's, from the second segment on
        # the same controls as rows, with the change at frame 30: the same frames
        rows = {**base, "controls": [[0.0, 0.0, 0.0]] * 60}
        rows_body = json.loads(json.dumps(rows))
        from model.runtime.commands import Command, command_controls, SpeedTable

        table = SpeedTable.from_dict({"speeds": SPEEDS, "styles": {"elderly": ELDERLY}})
        m = loaded[1].manifest
        controls = command_controls([Command("walk", 30), Command("walk", 30, style="elderly")], m.fps, m.dr_positive,
                                    start=np.array(base["history"]["controls"][-1], np.float32), speeds=table,
                                    style="normal")
        rows_body["controls"] = controls.tolist()
        np.testing.assert_allclose(np.array(r.json()["frames"]), reference(loaded[1], rows_body, changes=[(30, "elderly")]),
                                   atol=1e-5)


async def test_styles_and_models_are_checked_and_named(two_models):
    async with two_models() as (app, client):
        engine = app.state.engine
        styled, plain = body_for(engine, STYLED_NAME), body_for(engine, None)
        cases = [
            ({**styled, "style": "sad"}, 422, f"style: expected one of {list(STYLES)} (the styles of model "
                                              f"'{STYLED_NAME}'), got 'sad'"),
            ({**plain, "style": "elderly"}, 422, f"style: model '{DEFAULT_NAME}' has no styles, got 'elderly' "
                                                 "(leave style out)"),
            ({**plain, "model": STYLED_NAME}, 422, f"history.poses[0]: expected 63 numbers, got 45 (a pose of model "
                                                   f"'{STYLED_NAME}': skeleton cmu21, 21 joints)"),
            ({**styled, "controls": [{"command": "walk", "frames": 3}, {"command": "run", "frames": 2, "style": "x"}]},
             422, f"controls[1].style: expected one of {list(STYLES)} (the styles of model '{STYLED_NAME}'), got 'x'"),
        ]
        for body, status, message in cases:
            r = await client.post("/generate", json=body)
            assert (r.status_code, r.json()["message"]) == (status, message)
        r = await client.post("/generate", json={**plain, "model": "no-such-model"})
        assert r.status_code == 404 and "no-such-model" in r.json()["message"] and STYLED_NAME in r.json()["message"]
        r = await client.post("/reconstruct", json={**engine.example_reconstruct_request(), "model": "no-such-model"})
        assert r.status_code == 404


async def test_bvh_of_each_model_is_on_its_own_skeleton(two_models):
    async with two_models() as (app, client):
        engine = app.state.engine
        for name, skeleton in ((STYLED_NAME, CMU21), (None, engine.model().info()["skeleton"])):
            r = await client.post("/generate", json={**body_for(engine, name), "format": "bvh"})
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
            joints = [line.split()[1] for line in r.text.splitlines() if line.strip().split()[:1] in (["ROOT"], ["JOINT"])]
            want = list(skeleton.joints) if name else skeleton["joints"]
            assert sorted(joints) == sorted(want)


async def test_streams_and_slots_are_admitted_across_models(two_models):
    from service.errors import CapacityExceeded

    async with two_models(stream_capacity=2) as (app, _):
        engine = app.state.engine
        async with engine.open_stream(_stream_spec(engine, STYLED_NAME)), engine.open_stream(_stream_spec(engine, None)):
            assert engine.stream_load == pytest.approx(1.0)
            for name in (STYLED_NAME, None):  # the machine is full, whichever model asks
                with pytest.raises(CapacityExceeded, match="2 streams open"):
                    async with engine.open_stream(_stream_spec(engine, name)):
                        pass
        assert engine.stats().streams == 0 and engine.stream_load == 0
        assert sample_value(engine.metrics, "modiff_rejected_total", {"reason": "capacity", "model": STYLED_NAME}) == 1

    async with two_models(max_active_jobs=1, max_queue=0) as (app, client):  # one slot for both models
        engine = app.state.engine
        spec = _stream_spec(engine, STYLED_NAME)
        assert spec.model == STYLED_NAME
        async with engine.open_stream(spec):
            r = await client.post("/generate", json=body_for(engine, None))
            assert r.status_code == 429 and "1 jobs running or waiting" in r.json()["message"]
        assert (await client.post("/generate", json=body_for(engine, None))).status_code == 200


def _stream_spec(engine, name):
    from service.schemas.stream import StreamStartIn
    from service.schemas.validation import parse_model

    b = body_for(engine, name)
    start = {"session_id": "s", "history": b["history"], **({"model": name} if name else {})}
    return parse_model(StreamStartIn, start).to_spec(engine.model(name).limits)


async def test_each_stream_counts_its_share_of_the_machine(two_models, monkeypatch):
    """Capacities measured alone (4 streams of one model, 2 of the other): a stream of each counts
    1/4 and 1/2 of the machine, and a stream is refused when the sum would pass 1."""
    from service import model_worker
    from service.capacity import StreamCapacity
    from service.errors import CapacityExceeded

    alone = {DEFAULT_NAME: 4, STYLED_NAME: 2}
    monkeypatch.setattr(model_worker, "measure_capacity", lambda bundle, *a: StreamCapacity(
        alone[bundle.manifest.model["name"]], "self-benchmark", {1: 1.0}))
    async with two_models(stream_capacity=0) as (app, client):
        engine = app.state.engine
        assert [m["limits"]["stream_capacity"] for m in (await client.get("/v1/models")).json()["models"]] == [2, 4]
        async with contextlib.AsyncExitStack() as stack:
            for name in (None, None, STYLED_NAME):  # 1/4 + 1/4 + 1/2 = 1
                await stack.enter_async_context(engine.open_stream(_stream_spec(engine, name)))
            assert engine.stream_load == 1.0 and sample_value(engine.metrics, "modiff_stream_load") == 1.0
            with pytest.raises(CapacityExceeded):
                async with engine.open_stream(_stream_spec(engine, None)):
                    pass
        async with engine.open_stream(_stream_spec(engine, None)):  # 1/4: a stream of the styled model fits (3/4) ...
            async with engine.open_stream(_stream_spec(engine, STYLED_NAME)):
                with pytest.raises(CapacityExceeded):  # ... and then another styled one (5/4) does not
                    async with engine.open_stream(_stream_spec(engine, STYLED_NAME)):
                        pass
                async with engine.open_stream(_stream_spec(engine, None)):  # but a default one does (1)
                    assert engine.stats().streams == 3
        assert sample_value(engine.metrics, "modiff_streams_admitted_total", {"model": DEFAULT_NAME}) == 4


async def test_metrics_carry_the_model(two_models):
    async with two_models() as (app, client):
        engine = app.state.engine
        for name in (STYLED_NAME, None):
            assert (await client.post("/generate", json=body_for(engine, name, frames=3))).status_code == 200
        m = engine.metrics
        for name in (STYLED_NAME, DEFAULT_NAME):
            labels = {"transport": "http", "endpoint": "generate", "outcome": "200", "model": name}
            assert sample_value(m, "modiff_requests_total", labels) == 1
            assert sample_value(m, "modiff_frames_generated_total", {"model": name}) == 3
            assert sample_value(m, "modiff_batch_size_count", {"model": name, "graph": "encoder"}) == 3
        assert sample_value(m, "modiff_model_info", {"name": DEFAULT_NAME, "default": "true", "license": "MIT"}) == 1
        assert sample_value(m, "modiff_model_info", {"name": STYLED_NAME, "default": "false",
                                                      "license": "CC-BY-NC-4.0"}) == 1


def test_a_websocket_stream_names_its_model_and_changes_style(repository, loaded):
    """Frames up to the change's frame are the unchanged stream's; from the next one they differ
    (the ramp has begun); the whole stream is the runtime's own job with ``set_style`` at frame 10."""
    from starlette.testclient import TestClient

    from service.app import create_app

    rows = [[0.0, 0.05, 0.0]] * 10

    def run(change: dict) -> tuple[dict, np.ndarray]:
        app = create_app(build_settings(None, bundles=[str(d) for d in repository], stream_frames_per_step=1))
        with TestClient(app) as client, client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "w", "seed": 4, "model": "styles", "sampler": {"name": "ddim", "steps": 4}}})
            started = ws.receive_json()
            ws.send_json({"controls": rows})
            ws.send_json({"controls": rows, **change})
            ws.send_json({"end": True})
            frames = []
            while (m := ws.receive_json())["type"] == "frame":
                frames.append(m["pose"])
            assert m == {"type": "end", "frames": 20}
        return started, np.array(frames, np.float32)

    started, changed = run({"style": "exhausted"})
    _, same = run({})
    assert started["model"]["name"] == STYLED_NAME and started["style"] == "normal"
    assert started["styles"] == list(STYLES) and started["commands"]["defaults"]["walk"] == 1.2
    assert started["commands"]["styles"]["elderly"]["walk"] == 0.5
    np.testing.assert_array_equal(changed[:11], same[:11])  # frame 10 (the change's) is still all normal
    assert np.abs(changed[11:] - same[11:]).max(axis=1).min() > 1e-4
    m = loaded[1].manifest
    mean = m.normalization

    def standing(values):  # the start message without history: the mean pose, as the example writes it
        return np.repeat(np.array([round(float(v), 4) for v in values], np.float32)[None], m.history_frames, 0)

    job = GenerationJob(m, standing(mean.pose_mean), standing(mean.control_mean),
                        np.zeros((0, 3), np.float32), seed=4, sampler=SamplerSpec("ddim", 4), streaming=True,
                        frames_per_step=1, lookahead=0)
    job.push_controls(np.array(rows, np.float32))
    job.set_style("exhausted", at_frame=10)
    job.push_controls(np.array(rows, np.float32))
    job.close()
    run_to_completion(loaded[1], [job])
    np.testing.assert_allclose(changed, job.output.frames, atol=1e-5)


def test_a_websocket_stream_refuses_an_unknown_style_or_model(repository):
    from starlette.testclient import TestClient

    from service.app import create_app

    app = create_app(build_settings(None, bundles=[str(d) for d in repository]))
    with TestClient(app) as client:
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "w", "model": "styles"}})
            assert ws.receive_json()["type"] == "started"
            ws.send_json({"controls": [[0.0, 0.05, 0.0]], "style": "sad"})
            error = ws.receive_json()
            assert error["status"] == 422 and error["message"].startswith("message 2: style: expected one of")
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"start": {"session_id": "w", "model": "nope"}})
            error = ws.receive_json()
            assert error["status"] == 404 and STYLED_NAME in error["message"]
            assert ws.receive()["code"] == 4404


async def test_grpc_lists_models_and_takes_model_and_style(repository, loaded):
    import grpc

    from modiff.v1 import modiff_pb2 as pb
    from modiff.v1 import modiff_pb2_grpc as pb_grpc
    from service.engine import Engine
    from service.grpc_server import create_grpc_server
    from service.metrics import Metrics
    from service_support import generate_pb

    settings = build_settings(None, bundles=[str(d) for d in repository], stream_frames_per_step=1)
    engine = Engine(settings, Metrics(), bundles=list(loaded))
    server = create_grpc_server(engine, settings, host="127.0.0.1", port=0)
    await server.start()
    await engine.start()
    try:
        async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
            stub = pb_grpc.MotionServiceStub(channel)
            models = (await stub.ListModels(pb.ListModelsRequest())).models
            assert [(m.name, m.default, m.license, list(m.styles)) for m in models] == [
                (DEFAULT_NAME, True, "MIT", []), (STYLED_NAME, False, "CC-BY-NC-4.0", list(STYLES))]
            info = await stub.GetModelInfo(pb.GetModelInfoRequest(model="styles"))
            assert info.name == STYLED_NAME and info.pose_dim == 63 and list(info.joints) == list(CMU21.joints)
            assert (await stub.GetModelInfo(pb.GetModelInfoRequest())).name == DEFAULT_NAME
            body = body_for(engine, STYLED_NAME, seed=9)
            req = generate_pb({k: v for k, v in body.items() if k != "model"})
            req.model, req.style = STYLED_NAME, "elderly"
            got = np.array([list(p.values) for p in (await stub.Generate(req)).frames], np.float32)
            np.testing.assert_allclose(got, reference(loaded[1], body, style="elderly"), atol=1e-5)
            req.style = "sad"
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Generate(req)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "the styles of model" in e.value.details()
            req.model = "nope"
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await stub.Generate(req)
            assert e.value.code() == grpc.StatusCode.NOT_FOUND and STYLED_NAME in e.value.details()
            # a stream of the styled model, its style changed by a chunk: 20 frames, the change after frame 10
            call = stub.StreamGenerate()
            start = pb.StreamRequest(start=pb.StreamStart(session_id="g", history=req.history, seed=4,
                                                          sampler=pb.Sampler(name="ddim", steps=4), model="styles"))
            await call.write(start)
            rows = [pb.Control(dx=0.0, dz=0.05, dr=0.0)] * 10
            await call.write(pb.StreamRequest(controls=pb.ControlChunk(controls=rows)))
            await call.write(pb.StreamRequest(controls=pb.ControlChunk(controls=rows, style="exhausted")))
            await call.done_writing()
            frames = [r async for r in call]
            assert [f.index for f in frames] == list(range(20)) and len(frames[0].pose.values) == 63
            bad = stub.StreamGenerate()
            await bad.write(start)
            await bad.write(pb.StreamRequest(controls=pb.ControlChunk(controls=rows, style="sad")))
            await bad.done_writing()
            with pytest.raises(grpc.aio.AioRpcError) as e:
                async for _ in bad:
                    pass
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "message 1: controls.style" in e.value.details()
    finally:
        engine.begin_drain()
        await server.stop(0)
        await engine.stop()


async def test_start_up_of_a_repository(repository, tmp_path, monkeypatch, caplog):
    """Named bundles must all load; of the shipped ones, one that cannot is left out with a warning."""
    from service import settings as settings_module
    from service.engine import Engine
    from service.runtime_api import BundleError

    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{}")
    with pytest.raises(BundleError) as e:
        await Engine(build_settings(None, bundles=[str(repository[0]), str(broken)])).start()
    assert e.value.bundle_path == broken
    monkeypatch.setattr(settings_module, "shipped_bundles", lambda: [repository[0], broken, repository[1]])
    engine = Engine(build_settings(None, bundle=None))
    with caplog.at_level(logging.WARNING):
        await engine.start()
    try:
        assert [m.name for m in engine.models()] == [DEFAULT_NAME, STYLED_NAME]
        assert any("leaving the shipped bundle broken out" in r.getMessage() for r in caplog.records)
    finally:
        await engine.stop()
    twin = make_analytic_bundle(tmp_path / "twin", imperfection=0.3)  # the default's model name again
    with pytest.raises(BundleError, match="has the name of the model served from"):
        await Engine(build_settings(None, bundles=[str(repository[0]), str(twin)])).start()
    engine = Engine(build_settings(None, bundles=[str(d) for d in repository], default_model="styles"))
    await engine.start()
    try:
        assert engine.model().name == STYLED_NAME and engine.model_info()["default"] is True
    finally:
        await engine.stop()
    with pytest.raises(BundleError, match="default_model: 'nope' is not one of the served models"):
        await Engine(build_settings(None, bundles=[str(d) for d in repository], default_model="nope")).start()


def test_bundles_from_the_environment_and_the_command_line(monkeypatch):
    import argparse

    from service.cli import add_arguments
    from service.settings import Settings

    monkeypatch.setenv("MODIFF_BUNDLES", "default, styles,")
    monkeypatch.setenv("MODIFF_DEFAULT_MODEL", "styles")
    s = Settings()
    assert s.bundles == ["default", "styles"] and s.default_model == "styles" and s.bundles_named()
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--bundle", "default", "--bundle", "/some/dir", "--default-model", "x"])
    assert args.bundle == ["default", "/some/dir"] and args.default_model == "x"
    monkeypatch.delenv("MODIFF_BUNDLES")
    assert not Settings().bundles_named()  # nothing named: every shipped bundle
