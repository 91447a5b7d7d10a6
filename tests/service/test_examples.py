"""The examples and the snippets of docs/SERVICE.md work as written against the service."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


async def test_generate_request_json_is_a_valid_request(http_app):
    body = json.loads((EXAMPLES / "generate_request.json").read_text())
    assert len(body["controls"]) == 40 and len(body["history"]["poses"]) == 20
    async with http_app() as (app, client):
        r = await client.post("/generate", json=body)
        assert r.status_code == 200, r.text
        assert np.array(r.json()["frames"]).shape == (40, 45)


def test_generate_request_json_is_made_from_the_prepared_clip():
    data = REPO / "data" / "prepared" / "humanoid3d.npz"
    if not data.exists():
        return
    made = _load("make_generate_request").build(data, 6)
    assert made == json.loads((EXAMPLES / "generate_request.json").read_text())


async def test_stream_client_example(grpc_app, capsys):
    """The gRPC example (``modiff.client``'s blocking GrpcClient, in a thread beside this loop's server)."""
    import asyncio

    client = _load("grpc_stream_client")
    async with grpc_app() as env:
        target = env.target
        args = client.parse_args(["--target", target, "--frames", "12", "--turn-at", "6", "--rate", "200",
                                  "--sampler", "ddim:4", "--wait", "5"])
        assert await asyncio.to_thread(client.run, args) == 0
    out = capsys.readouterr().out
    assert "frame   11" in out and "status OK" in out and "<- turning" in out
    async with grpc_app(stream_capacity=0, max_streams=0) as env:  # no stream admitted: the handshake says so
        args = client.parse_args(["--target", env.target, "--frames", "12", "--wait", "5"])
        assert await asyncio.to_thread(client.run, args) == 1
    out = capsys.readouterr().out
    assert "refused: RESOURCE_EXHAUSTED: at capacity" in out and "(retry after 1 s)" in out and "frame" not in out


async def test_service_md_stream_snippet(grpc_app, capsys, monkeypatch):
    code = re.findall(r"```python\n(.*?)```", (REPO / "docs" / "SERVICE.md").read_text(), re.S)[0]
    monkeypatch.chdir(REPO)
    async with grpc_app() as env:
        target = env.target
        code = code.replace('"localhost:50051"', repr(target)).replace("await asyncio.sleep(0.05)", "await asyncio.sleep(0)")
        code = code.replace("asyncio.run(main())", "")
        namespace: dict = {}
        exec(compile(code, "SERVICE.md", "exec"), namespace)
        await namespace["main"]()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 40 and lines[0].startswith("0 ") and lines[-1].startswith("39 ")
    headings = [float(line.split()[3]) for line in lines]
    assert headings[21] > headings[20] == headings[0]  # the turn starts after control 20


async def test_ws_stream_client_example(make_settings, loaded_bundle, capsys):
    """The WebSocket example against a real uvicorn server (``modiff.client``'s RestClient, in a thread)."""
    import asyncio

    import uvicorn

    from service.app import create_app
    from service.engine import Engine
    from service.metrics import Metrics
    from service_support import free_port, wait_until

    settings = make_settings()
    engine = Engine(settings, Metrics(), bundle=loaded_bundle)
    await engine.start()
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings, engine), host="127.0.0.1", port=port,
                                           lifespan="off", log_config=None))
    task = asyncio.create_task(server.serve())
    try:
        await wait_until(lambda: server.started, timeout=30)
        client = _load("ws_stream_client")
        args = client.parse_args(["--url", f"http://127.0.0.1:{port}", "--frames", "12", "--turn-at", "6",
                                  "--rate", "200", "--sampler", "ddim:4"])
        assert await asyncio.to_thread(client.run, args) == 0
    finally:
        server.should_exit = True
        await task
        engine.begin_drain()
        await engine.stop()
    out = capsys.readouterr().out
    assert "frame   11" in out and "12 frames, ended OK" in out and "<- turning" in out
    headings = [float(line.split("heading=")[1].split()[0]) for line in out.splitlines() if line.startswith("frame")]
    assert headings[7] > headings[6] and headings[11] > headings[7]  # turn-left: dr > 0 here, ramping up
