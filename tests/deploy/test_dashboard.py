"""The Grafana dashboard and the queue-depth HPA query only metrics the service really exports:
checked against service/metrics.py and against a live /metrics, so names cannot drift."""

from __future__ import annotations

import json
import subprocess

import yaml

from tests.deploy.helpers import (
    DASHBOARD, DEPLOY, K8S, METRIC_RE, dashboard_exprs, exposition_sample_names, http_get,
    prometheus_tool, promql_for_prometheus, service_metric_names,
)


def queried_metrics() -> dict[str, str]:
    """metric name -> where it is queried (dashboard panels and the optional HPA / adapter)."""
    found: dict[str, str] = {}
    for expr in dashboard_exprs():
        for name in METRIC_RE.findall(expr):
            found.setdefault(name, f"dashboard: {expr}")
    for path in sorted((K8S / "optional").glob("hpa-*.yaml")):
        for metric in yaml.safe_load(path.read_text())["spec"]["metrics"]:
            if metric["type"] in ("Pods", "Object", "External"):
                name = metric[metric["type"].lower()]["metric"]["name"]
                found.setdefault(name, f"optional/{path.name}")
    adapter = yaml.safe_load((K8S / "optional" / "prometheus-adapter-rules.yaml").read_text())
    for rule in yaml.safe_load(adapter["data"]["config.yaml"])["rules"]:
        for name in METRIC_RE.findall(rule["seriesQuery"]):
            found.setdefault(name, "optional/prometheus-adapter-rules.yaml")
    return found


def test_dashboard_is_valid_json_with_queries():
    dash = json.loads(DASHBOARD.read_text())
    assert dash["uid"] and dash["title"]
    exprs = dashboard_exprs()
    assert len(exprs) >= 10
    ids = []

    def walk(panels):
        for p in panels:
            ids.append(p["id"])
            if p["type"] != "row":
                assert p.get("targets"), f"panel {p['title']!r} has no query"
            walk(p.get("panels", []))

    walk(dash["panels"])
    assert len(ids) == len(set(ids)), "panel ids must be unique"


def test_dashboard_covers_the_service():
    exprs = " ".join(dashboard_exprs())
    wanted = {
        "request rate": "rate(modiff_requests_total",
        "latency quantiles": "histogram_quantile(0.99, sum by (le) (rate(modiff_request_latency_seconds_bucket",
        "frames per second": "rate(modiff_frames_generated_total",
        "batch sizes": "modiff_batch_size_bucket",
        "queue depth": "modiff_queue_depth",
        "active jobs": "modiff_active_jobs",
        "active streams": "modiff_active_streams",
        "model call latency": "modiff_model_call_seconds_bucket",
    }
    missing = [topic for topic, needle in wanted.items() if needle not in exprs]
    assert not missing, f"no panel for: {missing}"


def test_every_queried_metric_is_declared_in_service_metrics():
    declared = service_metric_names()
    queried = queried_metrics()
    missing = {name: where for name, where in queried.items() if name not in declared}
    assert not missing, f"queried but not in service/metrics.py: {json.dumps(missing, indent=1)}"


def test_every_queried_metric_is_in_live_metrics(modiff_server):
    status, body = http_get(modiff_server.base + "/metrics")
    assert status == 200, body[:300]
    live = exposition_sample_names(body.decode())
    missing = sorted(set(queried_metrics()) - live)
    assert not missing, f"queried but not exported by a running modiff serve: {missing}"


def test_panels_use_the_provisioned_datasource():
    dash = json.loads(DASHBOARD.read_text())
    var = next(v for v in dash["templating"]["list"] if v["type"] == "datasource")
    assert var["query"] == "prometheus"
    provisioned = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    assert var["current"]["value"] == provisioned["datasources"][0]["uid"]

    def walk(panels):
        for p in panels:
            if p["type"] != "row":
                assert p["datasource"]["uid"] == "${" + var["name"] + "}", p["title"]
            walk(p.get("panels", []))

    walk(dash["panels"])


def test_dashboard_queries_are_valid_promql(tmp_path):
    """promtool parses each expression (as a recording rule) after Grafana's variables are filled."""
    promtool = prometheus_tool("promtool")
    rules = {"groups": [{"name": "dashboard", "rules": [
        {"record": f"dashboard:expr_{i}", "expr": promql_for_prometheus(e)} for i, e in enumerate(dashboard_exprs())
        if not e.startswith("label_values(")
    ]}]}
    path = tmp_path / "rules.yml"
    path.write_text(yaml.safe_dump(rules))
    proc = subprocess.run([promtool, "check", "rules", str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_dashboard_has_a_model_variable_that_every_model_series_follows():
    """Several models serve from one process: a `model` variable, and each query of a series with a
    `model` label filters on it (modiff_model_info by its `name`)."""
    import re

    dash = json.loads(DASHBOARD.read_text())
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert "label_values(modiff_model_info" in variables["model"]["definition"] and variables["model"]["includeAll"]
    for expr in dashboard_exprs():
        if expr.startswith("label_values("):  # the variables' own queries
            continue
        for name, selector in re.findall(r"(modiff_[a-z_]+)\{([^}]*)\}", expr):
            if name in ("modiff_ready",):
                continue
            want = 'name=~"$model"' if name == "modiff_model_info" else 'model=~"$model"'
            assert want in selector, f"{name} in {expr!r} does not follow the model variable"
