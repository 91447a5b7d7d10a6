"""deploy/docker-compose.yml: valid against the Compose Specification schema (the copy vendored
in check-jsonschema, offline), hardened like the image, with Prometheus and Grafana wired to it."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from tests.deploy.helpers import (
    COMPOSE_FILE, DASHBOARD, DEPLOY, DRAIN_S, GRPC_PORT, HTTP_PORT, PROMETHEUS_CONFIG, dockerfile_stages,
    duration_s, free_port, require_tool,
)


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="module")
def service(compose) -> dict:
    return compose["services"]["modiff"]


def check_compose_schema(path) -> subprocess.CompletedProcess:
    exe = require_tool("check-jsonschema", "check-jsonschema")
    return subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", str(path)], capture_output=True, text=True, timeout=120,
    )


def test_compose_file_matches_the_compose_spec_schema():
    proc = check_compose_schema(COMPOSE_FILE)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_schema_check_rejects_a_broken_file(tmp_path, compose):
    """The validator is strict (so the test above means something): a misspelt key fails."""
    broken = dict(compose)
    broken["services"] = dict(compose["services"])
    broken["services"]["modiff"] = dict(compose["services"]["modiff"], read_onyl=True)
    path = tmp_path / "docker-compose.yml"
    path.write_text(yaml.safe_dump(broken))
    proc = check_compose_schema(path)
    assert proc.returncode != 0 and "read_onyl" in proc.stdout, proc.stdout


def test_service_is_hardened(service):
    assert service["read_only"] is True
    assert any(str(t).split(":")[0] == "/tmp" for t in service["tmpfs"]), "writable /tmp tmpfs"
    uid, _, gid = str(service["user"]).partition(":")
    assert uid.isdigit() and int(uid) != 0
    image_user = dockerfile_stages()[-1].last("USER").args
    assert str(service["user"]) == image_user, "compose user must match the image's USER"
    assert "ALL" in service.get("cap_drop", [])
    assert "no-new-privileges:true" in service.get("security_opt", [])
    assert service.get("init") is True, "an init forwards SIGTERM and reaps children"


def test_service_healthcheck_hits_healthz(service):
    test = service["healthcheck"]["test"]
    assert test[0] == "CMD" and test[1] in ("python", "python3") and "/healthz" in test[-1]
    for key in ("interval", "timeout", "retries", "start_period"):
        assert key in service["healthcheck"], key


def test_service_healthcheck_command_works_against_a_live_server(service, modiff_server):
    """The compose healthcheck itself (its port rewritten to the test server's)."""
    code = service["healthcheck"]["test"][-1]
    assert f":{HTTP_PORT}/healthz" in code
    ok = subprocess.run([sys.executable, "-c", code.replace(f":{HTTP_PORT}/", f":{modiff_server.http_port}/")],
                        capture_output=True, timeout=10)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, "-c", code.replace(f":{HTTP_PORT}/", f":{free_port()}/")],
                         capture_output=True, timeout=10)
    assert bad.returncode != 0


def test_stop_grace_exceeds_the_drain(service):
    env = service["environment"]
    drain = float(env["MODIFF_SHUTDOWN_GRACE_S"])
    assert drain == DRAIN_S
    assert service.get("stop_signal", "SIGTERM") == "SIGTERM"
    assert duration_s(service["stop_grace_period"]) > drain


def test_restart_ports_and_environment(service):
    assert service["restart"] in ("always", "unless-stopped", "on-failure")
    env = service["environment"]
    assert env["MODIFF_HOST"] == "0.0.0.0"
    assert env["MODIFF_HTTP_PORT"] == str(HTTP_PORT) and env["MODIFF_GRPC_PORT"] == str(GRPC_PORT)
    published = {str(p) for p in service["ports"]}
    assert f"{HTTP_PORT}:{HTTP_PORT}" in published and f"{GRPC_PORT}:{GRPC_PORT}" in published
    assert "MODIFF_API_KEY" in env and env["MODIFF_API_KEY"] is None, (
        "the API key is passed through from the shell, never written in the file"
    )
    limits = service["deploy"]["resources"]["limits"]
    threads = int(env["MODIFF_INTRA_OP_THREADS"]) * int(env.get("MODIFF_ROW_SPLIT", "1"))
    assert 1 <= threads < int(limits["cpus"]), "model threads leave a CPU of the limit to the event loop and gRPC"
    from service.settings import Settings

    fields = {f"MODIFF_{name.upper()}" for name in Settings.model_fields}
    unknown = {k for k in env if k.startswith("MODIFF_")} - fields
    assert not unknown, f"not service settings: {sorted(unknown)}"


def test_service_builds_from_the_repo_dockerfile(service):
    build = service["build"]
    assert (COMPOSE_FILE.parent / build["context"] / build.get("dockerfile", "Dockerfile")).resolve().is_file()


def test_prometheus_scrapes_the_service(compose):
    prom = compose["services"]["prometheus"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in prom["volumes"] if v.startswith("./")}
    config_in_container = next(a.split("=", 1)[1] for a in prom["command"] if a.startswith("--config.file="))
    assert (DEPLOY / mounts[config_in_container]).resolve() == PROMETHEUS_CONFIG.resolve()
    config = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    jobs = {j["job_name"]: j for j in config["scrape_configs"]}
    job = jobs["modiff"]
    assert job.get("metrics_path", "/metrics") == "/metrics"
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    assert targets == [f"modiff:{HTTP_PORT}"], "Prometheus must scrape the compose service by name"


def test_grafana_is_provisioned(compose):
    grafana = compose["services"]["grafana"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in grafana["volumes"] if v.startswith("./")}
    assert (DEPLOY / mounts["/etc/grafana/provisioning"]).resolve() == (DEPLOY / "grafana" / "provisioning").resolve()
    datasources = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    (ds,) = datasources["datasources"]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    providers = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/modiff.yml").read_text())
    (provider,) = providers["providers"]
    dashboards_dir = provider["options"]["path"]
    assert (DEPLOY / mounts[dashboards_dir]).resolve() == DASHBOARD.parent.resolve(), (
        "the provider's path must be where the dashboards folder is mounted"
    )
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{dashboards_dir}/{DASHBOARD.name}"
    assert "GF_SECURITY_ADMIN_PASSWORD" in grafana["environment"]
    assert "prometheus" in grafana.get("depends_on", {})
