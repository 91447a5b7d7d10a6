"""Security: constant-time key checks on both transports, what stays open with a key, limits
enforced before any work, no pose data in INFO logs, TLS refuses plaintext and unknown CAs.

Covered elsewhere and not repeated: HTTP 401s and open health (tests/service/test_http_api.py::
test_api_key), gRPC UNAUTHENTICATED (test_grpc_api.py::test_auth), /metrics off
(test_service_metrics.py::test_metrics_can_be_turned_off), TLS on both servers
(test_tls_and_serve.py), non-root and read-only root filesystem (tests/deploy).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import socket
import ssl
import subprocess

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from reliability_support import MAX_BODY, MAX_FRAMES, TRIED, example_generate, example_reconstruct
from service_support import build_settings, chunk, generate_pb, stream_start
from tests.fixtures.live import parse_metrics

KEY = "rel-key-0123456789"


@contextlib.asynccontextmanager
async def in_process(bundle_dir, **overrides):
    """The HTTP app (ASGI, in process) and the gRPC server on a free loopback port, one engine."""
    from service.app import create_app
    from service.engine import Engine
    from service.grpc_server import create_grpc_server
    from service.metrics import Metrics

    settings = build_settings(bundle_dir, **overrides)
    engine = Engine(settings, Metrics())
    app = create_app(settings, engine)
    server = create_grpc_server(engine, settings, host="127.0.0.1", port=0)
    await server.start()
    await engine.start()
    try:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://modiff.test") as client, \
                grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
            yield engine, client, channel
    finally:
        engine.begin_drain()
        await server.stop(0)
        await engine.stop()


async def test_key_is_compared_in_constant_time_on_both_transports(service_bundle_dir, monkeypatch):
    import hmac

    import service.auth

    calls = []
    real = hmac.compare_digest

    def spy(a, b):
        calls.append((type(a), type(b)))
        return real(a, b)

    monkeypatch.setattr(service.auth.hmac, "compare_digest", spy)
    async with in_process(service_bundle_dir, api_key=KEY) as (engine, client, channel):
        stub = pb_grpc.MotionServiceStub(channel)
        for token in ("wrong", KEY[:-1], KEY + "x", KEY):
            calls.clear()
            r = await client.get("/model", headers={"authorization": f"Bearer {token}"})
            assert r.status_code == (200 if token == KEY else 401)
            assert calls == [(bytes, bytes)]  # the token went through hmac.compare_digest, as bytes
            calls.clear()
            try:
                await stub.GetModelInfo(pb.GetModelInfoRequest(), metadata=(("authorization", f"Bearer {token}"),), timeout=10)
                code = grpc.StatusCode.OK
            except grpc.aio.AioRpcError as e:
                code = e.code()
            assert code == (grpc.StatusCode.OK if token == KEY else grpc.StatusCode.UNAUTHENTICATED)
            assert calls == [(bytes, bytes)]
            TRIED["security/key_checks"] += 2


async def test_with_a_key_only_health_is_open(service_bundle_dir):
    async with in_process(service_bundle_dir, api_key=KEY) as (engine, client, channel):
        gen = engine.example_generate_request()
        rec = engine.example_reconstruct_request()
        for method, path, body in (("POST", "/generate", gen), ("POST", "/reconstruct", rec), ("GET", "/model", None)):
            r = await client.request(method, path, json=body)
            assert r.status_code == 401 and r.json()["code"] == "unauthenticated", path
            assert KEY not in r.text
        for path in ("/healthz", "/readyz"):
            assert (await client.get(path)).status_code == 200
        stub = pb_grpc.MotionServiceStub(channel)
        calls = {
            "Generate": lambda: stub.Generate(generate_pb({**gen, "sampler": None}), timeout=10),
            "Reconstruct": lambda: stub.Reconstruct(pb.ReconstructRequest(session_id="a"), timeout=10),
            "GetModelInfo": lambda: stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10),
        }
        for name, call in calls.items():
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await call()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED, name
        stream = stub.StreamGenerate(iter([stream_start({**gen, "sampler": None})]), timeout=10)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            async for _ in stream:
                pass
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        health = await health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        frames = [s.value for f in engine.metrics.registry.collect() for s in f.samples
                  if s.name == "modiff_frames_generated_total"]
        assert frames and sum(frames) == 0.0


def _model_calls(url: str) -> float:
    m = parse_metrics(httpx.get(url + "/metrics", timeout=10).text)
    return sum(v for k, v in m.items() if k.startswith("modiff_model_call_seconds_count"))


def test_limits_are_enforced_before_any_work(live):
    """Over-size bodies, too many frames, bad lengths: refused, and not one model call made."""
    gen, rec = example_generate(live.url), example_reconstruct(live.url)
    before = _model_calls(live.url)
    over_frames = {**gen, "controls": gen["controls"][:1] * (MAX_FRAMES + 1)}
    over_clip = {**rec, "poses": rec["poses"][:1] * (MAX_FRAMES + 1), "controls": rec["controls"][:1] * (MAX_FRAMES + 1)}
    over_body = {**gen, "controls": gen["controls"][:1] * (MAX_BODY // 10)}
    with httpx.Client(base_url=live.url, timeout=30) as client:
        assert client.post("/generate", json=over_frames).status_code == 422
        assert client.post("/reconstruct", json=over_clip).status_code == 422
        r = client.post("/generate", json=over_body)
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
        # A chunked upload with no Content-Length is counted as it streams.
        raw = json.dumps(over_body).encode()
        r = client.post("/generate", content=(raw[i:i + 65536] for i in range(0, len(raw), 65536)))
        assert r.status_code == 413
    with grpc.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        with pytest.raises(grpc.RpcError) as e:
            stub.Generate(generate_pb(over_frames), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith("controls: expected 1 to")
        with pytest.raises(grpc.RpcError) as e:
            list(stub.StreamGenerate(iter([stream_start(gen), chunk(gen["controls"][:1] * 51)]), timeout=10))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    TRIED["security/limits_before_work"] += 6
    # The stream was admitted (its start is valid) but no frame was generated for it.
    assert _model_calls(live.url) == before


def test_pose_data_is_never_logged_at_info(live):
    marker = 0.7654321
    gen = example_generate(live.url)
    gen["history"]["poses"] = [[marker] * len(p) for p in gen["history"]["poses"]]
    gen["controls"] = [[0.0123457, 0.0456789, 0.0013579]] * 3
    bad = json.loads(json.dumps(gen))
    bad["history"]["poses"][2] = bad["history"]["poses"][2][:-1]
    with httpx.Client(base_url=live.url, timeout=30) as client:
        assert client.post("/generate", json=gen).status_code == 200
        assert client.post("/generate", json=bad).status_code == 422
        assert client.post("/generate", content=b"{" + json.dumps(gen).encode()).status_code == 422
    with grpc.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.MotionServiceStub(ch)
        stub.Generate(generate_pb(gen), timeout=30)
        list(stub.StreamGenerate(iter([stream_start(gen), chunk(gen["controls"])]), timeout=30))
        with pytest.raises(grpc.RpcError):
            stub.Generate(generate_pb(bad), timeout=30)
    text = live.log_text()
    for needle in ("0.765432", "0.0123457", "0.0456789", "0.001357"):
        assert needle not in text, needle
    assert "grpc Generate" in text  # the log did record the calls (by method, not content)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cert(d, cn):
    cert, key = d / f"{cn}.pem", d / f"{cn}.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", f"/CN={cn}", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                   check=True, capture_output=True)
    return cert, key


async def test_tls_refuses_plaintext_and_unknown_authorities(service_bundle_dir, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make a test certificate")
    from service.server import serve_forever

    cert, key = _cert(tmp_path, "localhost")
    other, _ = _cert(tmp_path, "someone-else")
    http_port, grpc_port = _free_port(), _free_port()
    settings = build_settings(service_bundle_dir, http_port=http_port, grpc_port=grpc_port, tls_cert=cert, tls_key=key)
    ready, stop = asyncio.Event(), asyncio.Event()
    served = asyncio.create_task(serve_forever(settings, ready_event=ready, stop_event=stop))
    try:
        await asyncio.wait_for(ready.wait(), 60)
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{http_port}", timeout=5) as plain:
            with pytest.raises(httpx.HTTPError):
                await plain.get("/healthz")  # plaintext to the TLS port gets no HTTP answer
        async with httpx.AsyncClient(base_url=f"https://localhost:{http_port}", timeout=5,
                                     verify=ssl.create_default_context(cafile=str(other))) as wrong_ca:
            with pytest.raises(httpx.ConnectError):
                await wrong_ca.get("/healthz")
        async with httpx.AsyncClient(base_url=f"https://localhost:{http_port}", timeout=5,
                                     verify=ssl.create_default_context(cafile=str(cert))) as good:
            assert (await good.get("/healthz")).status_code == 200
        for channel in (grpc.aio.insecure_channel(f"127.0.0.1:{grpc_port}"),
                        grpc.aio.secure_channel(f"localhost:{grpc_port}", grpc.ssl_channel_credentials(other.read_bytes()))):
            async with channel:
                with pytest.raises(grpc.aio.AioRpcError) as e:
                    await pb_grpc.MotionServiceStub(channel).GetModelInfo(pb.GetModelInfoRequest(), timeout=5)
                assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        async with grpc.aio.secure_channel(f"localhost:{grpc_port}", grpc.ssl_channel_credentials(cert.read_bytes())) as ok:
            assert (await pb_grpc.MotionServiceStub(ok).GetModelInfo(pb.GetModelInfoRequest(), timeout=10)).pose_dim == 45
        TRIED["security/tls_refusals"] += 4
    finally:
        stop.set()
        assert await asyncio.wait_for(served, 30) == 0
