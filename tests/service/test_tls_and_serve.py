"""serve_forever in process: both servers with TLS on one loop, and a graceful stop."""

from __future__ import annotations

import asyncio
import shutil
import ssl
import subprocess

import grpc
import httpx
import pytest

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc
from service_support import free_port


@pytest.fixture(scope="module")
def certificate(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make a test certificate")
    d = tmp_path_factory.mktemp("tls")
    cert, key = d / "cert.pem", d / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                   check=True, capture_output=True)
    return cert, key


async def test_serve_forever_with_tls(make_settings, certificate):
    from service.server import serve_forever

    cert, key = certificate
    http_port, grpc_port = free_port(), free_port()
    settings = make_settings(http_port=http_port, grpc_port=grpc_port, tls_cert=cert, tls_key=key, api_key="k")
    ready, stop = asyncio.Event(), asyncio.Event()
    served = asyncio.create_task(serve_forever(settings, ready_event=ready, stop_event=stop))
    try:
        await asyncio.wait_for(ready.wait(), 60)
        async with httpx.AsyncClient(verify=ssl.create_default_context(cafile=str(cert)), base_url=f"https://localhost:{http_port}") as client:
            assert (await client.get("/readyz")).status_code == 200
            assert (await client.get("/model")).status_code == 401
            r = await client.get("/model", headers={"authorization": "Bearer k"})
            assert r.status_code == 200 and r.json()["pose_dim"] == 45
        creds = grpc.ssl_channel_credentials(cert.read_bytes())
        async with grpc.aio.secure_channel(f"localhost:{grpc_port}", creds) as channel:
            info = await pb_grpc.MotionServiceStub(channel).GetModelInfo(
                pb.GetModelInfoRequest(), metadata=(("authorization", "Bearer k"),), timeout=10)
            assert info.pose_dim == 45
    finally:
        stop.set()
        code = await asyncio.wait_for(served, 30)
    assert code == 0
