"""A real Prometheus server, with deploy/prometheus/prometheus.yml changed only in its target
address, scrapes a real ``modiff serve`` on loopback; the dashboard's queries run against it.

Needs the ``prometheus`` binary (Debian: ``apt-get install -y --no-install-recommends prometheus``);
skipped without it unless MODIFF_REQUIRE_PROMETHEUS=1."""

from __future__ import annotations

import contextlib
import json
import subprocess
import time
import urllib.parse

import pytest
import yaml

from tests.deploy.helpers import (
    HTTP_PORT, PROMETHEUS_CONFIG, dashboard_exprs, free_port, generate_once, http_get, prometheus_tool,
    promql_for_prometheus,
)
from tests.fixtures.processes import stop_process

COMPOSE_TARGET = f"modiff:{HTTP_PORT}"


def rewritten_config(target: str) -> str:
    """The repo's Prometheus config with only the scrape target replaced."""
    original = PROMETHEUS_CONFIG.read_text()
    assert original.count(COMPOSE_TARGET) == 1, f"expected one {COMPOSE_TARGET} target in {PROMETHEUS_CONFIG.name}"
    text = original.replace(COMPOSE_TARGET, target)
    # Nothing else changed: the parsed configs differ in that one target only.
    before, after = yaml.safe_load(original), yaml.safe_load(text)
    after_targets = after["scrape_configs"][0]["static_configs"][0]["targets"]
    after["scrape_configs"][0]["static_configs"][0]["targets"] = [COMPOSE_TARGET if t == target else t for t in after_targets]
    assert after == before
    return text


class Prometheus:
    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"

    def api(self, path: str, **params) -> dict:
        url = f"{self.base}/api/v1/{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params)
        status, body = http_get(url, timeout=5)
        assert status == 200, f"{url}: {status} {body[:500]!r}"
        answer = json.loads(body)
        assert answer["status"] == "success", answer
        return answer["data"]

    def query(self, expr: str) -> list[dict]:
        return self.api("query", query=expr)["result"]

    def wait_for(self, what: str, predicate, timeout: float = 60.0, interval: float = 0.5):
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            try:
                last = predicate()
                if last:
                    return last
            except (OSError, AssertionError, KeyError, ValueError) as err:
                last = err
            time.sleep(interval)
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


@contextlib.contextmanager
def running_prometheus(config_text: str, workdir):
    binary = prometheus_tool("prometheus")
    config = workdir / "prometheus.yml"
    config.write_text(config_text)
    port = free_port()
    log = workdir / "prometheus.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [binary, f"--config.file={config}", f"--storage.tsdb.path={workdir / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            cwd=str(workdir), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )
    prom = Prometheus(port)
    try:
        def ready():
            if proc.poll() is not None:
                raise RuntimeError(f"prometheus exited {proc.returncode}: {log.read_text()[-2000:]}")
            return http_get(prom.base + "/-/ready", timeout=1)[0] == 200

        try:
            prom.wait_for("Prometheus /-/ready", ready, timeout=30)
        except RuntimeError as err:
            raise AssertionError(str(err)) from None
        yield prom
    finally:
        stop_process(proc, timeout=15)


def test_repo_config_passes_promtool():
    promtool = prometheus_tool("promtool")
    proc = subprocess.run([promtool, "check", "config", str(PROMETHEUS_CONFIG)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow
def test_prometheus_scrapes_modiff(modiff_server, tmp_path):
    generate_once(modiff_server, frames=4)  # so the work series have samples from the first scrape
    target = f"127.0.0.1:{modiff_server.http_port}"
    with running_prometheus(rewritten_config(target), tmp_path) as prom:
        def target_up():
            active = [t for t in prom.api("targets")["activeTargets"] if t["labels"]["job"] == "modiff"]
            assert len(active) == 1, active
            return active[0] if active[0]["health"] == "up" else None

        active = prom.wait_for("the modiff target to be up", target_up, timeout=60)
        assert active["scrapeUrl"] == f"http://{target}/metrics"

        (up,) = prom.query('up{job="modiff"}')
        assert up["value"][1] == "1"

        names = prom.wait_for(
            "modiff_ series in Prometheus",
            lambda: {r["metric"]["__name__"] for r in prom.query('count by (__name__) ({__name__=~"modiff_.+", job="modiff"})')},
            timeout=30,
        )
        for name in ("modiff_model_info", "modiff_queue_depth", "modiff_active_jobs", "modiff_frames_generated_total",
                     "modiff_requests_total", "modiff_request_latency_seconds_bucket", "modiff_batch_size_bucket",
                     "modiff_model_call_seconds_bucket"):
            assert name in names, f"{name} not scraped; got {sorted(names)}"
        (frames,) = prom.query('modiff_frames_generated_total{job="modiff"}')
        assert float(frames["value"][1]) >= 4

        # More work after a few scrapes, so rate() has something to show.
        prom.wait_for("three scrapes", lambda: prom.query('count_over_time(up{job="modiff"}[1m]) >= 3'), timeout=60)
        generate_once(modiff_server, frames=8, session_id="deploy-test-2")
        prom.wait_for("the new frames to be scraped",
                      lambda: prom.query('modiff_frames_generated_total{job="modiff"} >= 12'), timeout=30)

        # Every dashboard query runs (Grafana's variables filled as Grafana would).
        failures = {}
        for expr in dashboard_exprs():
            if expr.startswith("label_values("):
                metric = expr[len("label_values("):].rsplit(",", 1)[0].strip()  # the selector may hold commas
                expr = f"count by (job, instance) ({promql_for_prometheus(metric)})"
            try:
                prom.query(promql_for_prometheus(expr))
            except AssertionError as err:
                failures[expr] = str(err)
        assert not failures, json.dumps(failures, indent=1)
        fps = prom.query(promql_for_prometheus(
            'sum(rate(modiff_frames_generated_total{job=~"$job", instance=~"$instance"}[$__rate_interval]))'))
        assert fps and float(fps[0]["value"][1]) > 0, f"frames-per-second panel shows nothing: {fps}"
        info = prom.query('modiff_model_info{job="modiff"}')
        assert info and info[0]["metric"].get("name"), info
