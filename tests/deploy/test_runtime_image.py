"""The runtime stage without a container engine: a fresh virtual environment (no system site
packages) gets exactly what the Dockerfile's runtime stage installs, the serving wheel and the
dependencies it declares, and ``modiff serve`` from it loads a bundle, answers and has no torch.
This catches a service import that only the dev/train extras happen to satisfy. It downloads the
runtime dependencies from the package index (or pip's cache)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.deploy.helpers import build_serving_wheel, generate_once, http_get, running_server, service_env


@pytest.fixture(scope="module")
def runtime_venv(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("runtime_stage")
    wheel = build_serving_wheel(workdir)
    venv = workdir / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PIP_REQUIRE_VIRTUALENV")}
    # The Dockerfile's runtime stage: pip install --compile /wheels/*.whl
    proc = subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--compile", str(wheel)],
        capture_output=True, text=True, timeout=900, env=env, cwd=str(workdir),
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return python, workdir


@pytest.mark.slow
@pytest.mark.timeout(900)  # the fixture downloads the runtime dependencies
def test_runtime_environment_has_no_torch(runtime_venv):
    python, workdir = runtime_venv
    probe = subprocess.run(
        [str(python), "-c", "import importlib.util as u, service, modiff; "
         "print(service.__file__); print(u.find_spec('torch') is None, u.find_spec('onnx') is None)"],
        capture_output=True, text=True, timeout=60, cwd=str(workdir),
    )
    assert probe.returncode == 0, probe.stderr
    location, absent = probe.stdout.splitlines()[:2]
    assert location.startswith(str(workdir / "venv")), f"imported from {location}, not the installed wheel"
    assert absent == "True True", "torch / onnx must not be in the serving environment"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_installed_wheel_serves(runtime_venv, deploy_bundle):
    python, workdir = runtime_venv
    env = service_env(workdir)
    env.pop("PYTHONPATH", None)
    with running_server(deploy_bundle, workdir, env=env, cwd=workdir, python=str(python)) as server:
        assert http_get(server.base + "/healthz")[0] == 200
        status, body = http_get(server.base + "/metrics")
        assert status == 200 and b"modiff_model_info" in body
        generate_once(server, frames=3)
        code = server.stop()
    assert code == 0, server.log_tail()
