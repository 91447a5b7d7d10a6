"""Prometheus metrics: present from the start, moving with traffic, bounded labels, one registry per app."""

from __future__ import annotations

import re

from prometheus_client.parser import text_string_to_metric_families

from service_support import generate_body

SERIES = [
    "modiff_requests_total", "modiff_request_latency_seconds_bucket", "modiff_frames_generated_total",
    "modiff_diffusion_steps_total", "modiff_batch_size_bucket", "modiff_model_call_seconds_bucket",
    "modiff_queue_depth", "modiff_active_jobs", "modiff_active_streams", "modiff_model_info", "modiff_ready",
]


def _samples(text: str) -> dict[tuple, float]:
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples, series, **labels) -> float:
    """The sum of the samples of ``series`` whose labels include ``labels``."""
    return sum(v for (name, have), v in samples.items() if name == series and set(labels.items()) <= set(have))


async def test_metrics_present_and_moving(http_app):
    async with http_app() as (app, client):
        before = await client.get("/metrics")
        assert before.status_code == 200 and before.headers["content-type"].startswith("text/plain")
        s0 = _samples(before.text)
        assert _value(s0, "modiff_model_info", name="analytic-humanoid3d", version="0.0.1", default="true") == 1
        assert _value(s0, "modiff_ready") == 1
        body = generate_body(app.state.engine, frames=5, sampler={"name": "ddim", "steps": 4}, session_id="secret-session-42")
        assert (await client.post("/generate", json=body)).status_code == 200
        assert (await client.post("/generate", json={**body, "seed": -3})).status_code == 422
        after = await client.get("/metrics")
        s1 = _samples(after.text)
        for name in SERIES:
            assert any(k[0] == name for k in s1), name
        assert _value(s1, "modiff_frames_generated_total") - _value(s0, "modiff_frames_generated_total") == 5
        assert _value(s1, "modiff_diffusion_steps_total") - _value(s0, "modiff_diffusion_steps_total") == 20
        model = "analytic-humanoid3d"
        assert _value(s1, "modiff_requests_total", transport="http", endpoint="generate", outcome="200", model=model) == 1
        # the body's types fail before the request names its model: counted under model "none"
        assert _value(s1, "modiff_requests_total", transport="http", endpoint="generate", outcome="422",
                      model="none") == 1
        assert _value(s1, "modiff_frames_generated_total", model=model) - _value(s0, "modiff_frames_generated_total") == 5
        assert _value(s1, "modiff_batch_size_count", model=model, graph="encoder") == 5
        assert _value(s1, "modiff_batch_size_count", model=model, graph="decoder") == 20
        assert _value(s1, "modiff_model_call_seconds_count", model=model, graph="decoder") == 20
        assert _value(s1, "modiff_request_latency_seconds_count", transport="http", endpoint="generate") == 2
        # Bounded labels: no session id, no raw paths.
        assert "secret-session-42" not in after.text
        assert (await client.get("/no/such/path/123")).status_code == 404
        text = (await client.get("/metrics")).text
        assert "/no/such/path" not in text and 'endpoint="other"' in text


async def test_each_app_has_its_own_registry(http_app):
    async with http_app() as (app_a, client_a):
        async with http_app() as (app_b, client_b):
            await client_a.post("/generate", json=generate_body(app_a.state.engine, frames=2))
            a = _samples((await client_a.get("/metrics")).text)
            b = _samples((await client_b.get("/metrics")).text)
            assert _value(a, "modiff_frames_generated_total") == 2
            assert _value(b, "modiff_frames_generated_total") == 0


async def test_metrics_can_be_turned_off(http_app):
    async with http_app(metrics_enabled=False) as (app, client):
        assert (await client.get("/metrics")).status_code == 404


async def test_grpc_calls_are_counted(grpc_app):
    from modiff.v1 import modiff_pb2 as pb
    from modiff.v1 import modiff_pb2_grpc as pb_grpc

    async with grpc_app() as (engine, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        await stub.GetModelInfo(pb.GetModelInfoRequest())
        text = engine.metrics.exposition().decode()
        assert re.search(r'modiff_requests_total\{endpoint="GetModelInfo",model="analytic-humanoid3d",outcome="OK",transport="grpc"\} 1\.0', text)
