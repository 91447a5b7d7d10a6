"""``modiff serve`` as a process: both servers up, SIGTERM drains in-flight work then exits 0; a bad
bundle fails fast with a message naming the file."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _serve(bundle, http_port, grpc_port, **env) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "modiff.cli", "serve", "--bundle", str(bundle), "--host", "127.0.0.1",
         "--port", str(http_port), "--grpc-port", str(grpc_port)],
        cwd=REPO, env=_env(**env), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stdout.read()
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError("the service did not become ready")


def test_bad_bundle_fails_fast(service_bundle_dir, tmp_path):
    bad = tmp_path / "bad_bundle"
    shutil.copytree(service_bundle_dir, bad)
    (bad / "decoder.onnx").write_bytes(b"not an onnx graph")
    proc = _serve(bad, _free_port(), _free_port())
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 2
    assert "decoder.onnx" in out and "sha256" in out


def test_sigterm_drains_then_exits_zero(service_bundle_dir):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    http_port, grpc_port = _free_port(), _free_port()
    proc = _serve(service_bundle_dir, http_port, grpc_port, MODIFF_SHUTDOWN_GRACE_S=30, MODIFF_INTRA_OP_THREADS=1)
    url = f"http://127.0.0.1:{http_port}"
    try:
        _wait_ready(url, proc)
        info = httpx.get(url + "/model").json()
        pose = [0.0] * info["pose_dim"]
        body = {"session_id": "drain-1", "history": {"poses": [pose] * info["history_frames"],
                                                    "controls": [[0.0, 0.06, 0.0]] * info["history_frames"]},
                "controls": [[0.0, 0.06, 0.0]] * 25, "seed": 3, "sampler": {"name": "ddpm", "steps": 100}}
        result = {}

        def slow_request():
            result["response"] = httpx.post(url + "/generate", json=body, timeout=60)

        worker = threading.Thread(target=slow_request)
        worker.start()
        time.sleep(0.5)  # the request is in flight
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        assert httpx.get(url + "/readyz", timeout=5).status_code == 503  # not ready first ...
        refused = httpx.post(url + "/generate", json=body, timeout=5)
        assert refused.status_code == 503 and "retry-after" in refused.headers
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.NOT_SERVING
        worker.join(60)
        response = result["response"]
        assert response.status_code == 200 and len(response.json()["frames"]) == 25  # ... in-flight work finishes
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        assert "received SIGTERM" in out and "Traceback" not in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_bad_flag_exits_2(capsys):
    from modiff.cli import main

    try:
        main(["serve", "--port", "not-a-port"])
    except SystemExit as e:
        assert e.code == 2
    assert "--port" in capsys.readouterr().err


def test_bad_settings_exit_2(service_bundle_dir, monkeypatch, caplog):
    import argparse

    from service import cli

    monkeypatch.setenv("MODIFF_MAX_BATCH_ROWS", "0")
    args = argparse.Namespace(bundle=str(service_bundle_dir), host=None, port=None, grpc_port=None, log_level="INFO")
    assert cli.run(args) == 2
    assert "max_batch_rows" in caplog.text
