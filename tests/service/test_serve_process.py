"""``modiff serve`` as a process: SIGTERM drains in-flight work then exits 0; a bad bundle fails fast
with a message naming the file."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx

from service_support import free_port

REPO = Path(__file__).resolve().parents[2]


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
    proc = _serve(bad, free_port(), free_port())
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 2
    assert "decoder.onnx" in out and "sha256" in out


def test_sigterm_drains_then_exits_zero(service_bundle_dir):
    """An open stream is the in-flight work: it outlives SIGTERM, keeps taking controls while the
    service reports not ready, and finishes with OK before the process exits 0."""
    import queue

    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from modiff.v1 import modiff_pb2 as pb
    from modiff.v1 import modiff_pb2_grpc as pb_grpc

    http_port, grpc_port = free_port(), free_port()
    proc = _serve(service_bundle_dir, http_port, grpc_port, MODIFF_SHUTDOWN_GRACE_S=30, MODIFF_INTRA_OP_THREADS=1)
    url = f"http://127.0.0.1:{http_port}"
    try:
        _wait_ready(url, proc)
        info = httpx.get(url + "/model").json()
        pose, walk = [0.0] * info["pose_dim"], [0.0, 0.06, 0.0]
        history = pb.History(poses=[pb.Pose(values=pose)] * info["history_frames"],
                             controls=[pb.Control(dx=walk[0], dz=walk[1], dr=walk[2])] * info["history_frames"])
        outbox: queue.Queue = queue.Queue()

        def requests():
            yield pb.StreamRequest(start=pb.StreamStart(session_id="drain-1", history=history, seed=3))
            while (n := outbox.get()) is not None:
                yield pb.StreamRequest(controls=pb.ControlChunk(controls=[pb.Control(dz=0.06)] * n))

        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            frames = pb_grpc.MotionServiceStub(channel).StreamGenerate(requests(), timeout=60)
            outbox.put(3)
            got = [next(frames) for _ in range(3)]  # the stream is live
            proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 10
            while httpx.get(url + "/readyz", timeout=5).status_code != 503:  # not ready first ...
                assert time.monotonic() < deadline
                time.sleep(0.02)
            refused = httpx.post(url + "/generate", json={"session_id": "late"}, timeout=5)
            assert refused.status_code == 503 and "retry-after" in refused.headers
            status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.NOT_SERVING
            outbox.put(4)  # ... while the stream in flight goes on
            outbox.put(None)  # half-close
            got += list(frames)
            assert [m.index for m in got] == list(range(7)) and frames.code() == grpc.StatusCode.OK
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


def test_serve_a_shipped_bundle_by_name(monkeypatch, tmp_path):
    """``--bundle default-int8`` serves the shipped int8 variant; a directory of that name wins."""
    from model.runtime.bundle import shipped_bundle
    from service.settings import Settings

    assert Settings(bundle="default-int8").bundle_path() == shipped_bundle("default-int8")
    assert Settings(bundle="no-such-bundle").bundle_path() == Path("no-such-bundle")  # left for the loader to refuse
    monkeypatch.chdir(tmp_path)
    (tmp_path / "default-int8").mkdir()
    assert Settings(bundle="default-int8").bundle_path() == Path("default-int8")

    http_port = free_port()
    proc = _serve("default-int8", http_port, free_port(), MODIFF_INTRA_OP_THREADS=1)
    url = f"http://127.0.0.1:{http_port}"
    try:
        _wait_ready(url, proc)
        info = httpx.get(url + "/model").json()
        assert info["name"] == "modiff-humanoid3d-cpu-int8"
        assert info["precision"]["serving"] == "int8" and info["precision"]["check"]["passed"]
        frames = info["history_frames"]
        body = {"session_id": "int8-1", "history": {"poses": [[0.0] * info["pose_dim"]] * frames,
                                                    "controls": [[0.0, 0.05, 0.0]] * frames},
                "controls": [[0.0, 0.05, 0.0]] * 8, "seed": 1}
        r = httpx.post(url + "/generate", json=body, timeout=60)
        assert r.status_code == 200 and len(r.json()["frames"]) == 8 and r.json()["model"]["name"].endswith("-int8")
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def test_a_port_in_use_exits_1_with_a_message(service_bundle_dir):
    """Both ports: a clear log line naming the address, exit code 1, no traceback."""
    import socket

    for which in ("grpc", "http"):
        with socket.socket() as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            port = taken.getsockname()[1]
            http_port, grpc_port = (free_port(), port) if which == "grpc" else (port, free_port())
            proc = _serve(service_bundle_dir, http_port, grpc_port)
            try:
                out, _ = proc.communicate(timeout=60)
            finally:
                proc.kill()
        assert proc.returncode == 1, (which, out)
        assert f"127.0.0.1:{port}" in out and "Traceback" not in out, (which, out)
