"""Shared helpers of the deploy tests: repo paths, the linters' executables, a Dockerfile parser,
the metric names the service exports, and a real ``modiff serve`` subprocess on loopback."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
PROMETHEUS_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "modiff.json"
DOCKERFILE = REPO / "Dockerfile"

# The Kubernetes version every manifest is validated against (kubernetes-validate ships it offline).
KUBERNETES_VERSION = "1.30.0"
HTTP_PORT = 8000
GRPC_PORT = 50051
DRAIN_S = 20  # MODIFF_SHUTDOWN_GRACE_S everywhere in deploy/


def tool(name: str) -> str | None:
    """Path of a console script: beside this interpreter first (a venv's bin/ is often not on
    PATH when pytest runs as ``.venv/bin/python -m pytest``), then PATH."""
    for folder in (sysconfig.get_path("scripts"), str(Path(sys.executable).parent)):
        candidate = Path(folder) / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    return shutil.which(name)


def require_tool(name: str, package: str) -> str:
    path = tool(name)
    assert path, f"{name} not found: install the pip package {package} (it is in the dev extra)"
    return path


# --------------------------------------------------------------------------------------------
# Dockerfile


@dataclass
class Instruction:
    keyword: str  # upper case
    args: str  # the rest of the logical line, continuations joined
    flags: dict[str, str] = field(default_factory=dict)  # --from=..., --interval=...

    def exec_form(self) -> list[str] | None:
        """The JSON (exec) form of the arguments, or None for the shell form."""
        text = self.args
        if self.keyword == "HEALTHCHECK":
            text = re.sub(r"^CMD\s+", "", text)
        text = text.strip()
        if text.startswith("["):
            try:
                value = json.loads(text)
            except ValueError:
                return None
            return value if isinstance(value, list) else None
        return None


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[Instruction]

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def last(self, keyword: str) -> Instruction | None:
        found = self.all(keyword)
        return found[-1] if found else None


def parse_dockerfile(text: str) -> list[Stage]:
    """Split a Dockerfile into stages of instructions (comments dropped, continuations joined)."""
    logical: list[str] = []
    current = ""
    for raw in text.splitlines():
        line = raw.rstrip()
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if current and line.lstrip().startswith("#"):
            continue  # comment lines inside a continuation are dropped by Docker too
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        current += line
        logical.append(current.strip())
        current = ""
    if current.strip():
        logical.append(current.strip())

    stages: list[Stage] = []
    for line in logical:
        keyword, _, rest = line.partition(" ")
        keyword = keyword.upper()
        rest = rest.strip()
        flags: dict[str, str] = {}
        while rest.startswith("--"):
            flag, _, rest = rest.partition(" ")
            key, _, value = flag[2:].partition("=")
            flags[key] = value
            rest = rest.strip()
        if keyword == "FROM":
            parts = rest.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(base=parts[0], name=name, instructions=[]))
        if not stages:
            continue  # ARG before the first FROM
        stages[-1].instructions.append(Instruction(keyword, rest, flags))
    return stages


def dockerfile_stages() -> list[Stage]:
    return parse_dockerfile(DOCKERFILE.read_text())


# --------------------------------------------------------------------------------------------
# Build context (.dockerignore) and the builder stage's wheel


def _dockerignore_rules() -> list[tuple[bool, str, re.Pattern]]:
    rules = []
    for line in (REPO / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = (line[1:] if negate else line).strip("/")
        regex, i = "", 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                regex, i = regex + "(?:.*/)?", i + 3
            elif pattern.startswith("**", i):
                regex, i = regex + ".*", i + 2
            elif pattern[i] == "*":
                regex, i = regex + "[^/]*", i + 1
            elif pattern[i] == "?":
                regex, i = regex + "[^/]", i + 1
            elif pattern[i] == "[":
                end = pattern.index("]", i)
                regex, i = regex + pattern[i:end + 1], end + 1
            else:
                regex, i = regex + re.escape(pattern[i]), i + 1
        rules.append((negate, pattern, re.compile(f"^{regex}$")))
    return rules


def _excluded(rel: str, rules) -> bool:
    parents = ["/".join(rel.split("/")[: k + 1]) for k in range(rel.count("/") + 1)]
    excluded = False
    for negate, _, regex in rules:
        if any(regex.match(p) for p in parents):
            excluded = not negate
    return excluded


def build_context_files() -> list[str]:
    """Files Docker would send as the build context (moby patternmatcher semantics: last match
    wins; a pattern that matches a directory matches everything below it)."""
    rules = _dockerignore_rules()
    negations = [pattern for negate, pattern, _ in rules if negate]
    files = []
    for root, dirs, names in os.walk(REPO):
        rel_root = Path(root).relative_to(REPO).as_posix()
        rel_root = "" if rel_root == "." else rel_root + "/"
        # Skip directories nothing can re-include (.git, .venv, ...): walking them is slow.
        dirs[:] = sorted(
            d for d in dirs
            if not (_excluded(rel_root + d, rules)
                    and not any(n.startswith(rel_root + d + "/") or n.startswith("*") for n in negations))
        )
        for name in sorted(names):
            if not _excluded(rel_root + name, rules):
                files.append(rel_root + name)
    return files


def build_serving_wheel(workdir: Path) -> Path:
    """The builder stage without Docker: ``pip wheel --no-deps`` on a copy of the build context."""
    context = workdir / "context"
    for rel in build_context_files():
        (context / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, context / rel)
    out = workdir / "wheels"
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-cache-dir", "-q", "--wheel-dir", str(out)]
    try:
        import setuptools  # noqa: F401  (a local setuptools lets the build run offline)

        cmd.append("--no-build-isolation")
    except ImportError:
        pass
    proc = subprocess.run(cmd + [str(context)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"pip wheel of the build context failed:\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}"
    wheels = list(out.glob("modiff-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


# --------------------------------------------------------------------------------------------
# Durations (compose "30s", "1m30s")


def duration_s(value: str | int | float) -> float:
    if isinstance(value, (int, float)):
        return float(value)
    units = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    total, pos = 0.0, 0
    for match in re.finditer(r"(\d+(?:\.\d+)?)(h|ms|us|m|s)", value):
        assert match.start() == pos, f"bad duration {value!r}"
        total += float(match.group(1)) * units[match.group(2)]
        pos = match.end()
    assert pos == len(value) and pos > 0, f"bad duration {value!r}"
    return total


# --------------------------------------------------------------------------------------------
# Metric names


def sample_names(family_name: str, family_type: str) -> set[str]:
    """The sample names a Prometheus server stores for a metric family of the text format."""
    n = family_name
    return {
        "counter": {f"{n}_total", f"{n}_created"},
        "gauge": {n},
        "histogram": {f"{n}_bucket", f"{n}_sum", f"{n}_count", f"{n}_created"},
        "summary": {n, f"{n}_sum", f"{n}_count", f"{n}_created"},
        "info": {f"{n}_info"},
        "stateset": {n},
        "gaugehistogram": {f"{n}_bucket", f"{n}_gsum", f"{n}_gcount"},
    }.get(family_type, {n})


def exposition_sample_names(text: str) -> set[str]:
    """Every sample name a text exposition declares, labelled families without children too."""
    from prometheus_client.parser import text_string_to_metric_families

    names: set[str] = set()
    for family in text_string_to_metric_families(text):
        names |= sample_names(family.name, family.type)
        names |= {s.name for s in family.samples}
    return names


def service_metric_names() -> set[str]:
    """The sample names declared by service/metrics.py (a fresh ``Metrics()`` registry)."""
    from service.metrics import Metrics

    exposition = Metrics().exposition()
    return exposition_sample_names(exposition.decode() if isinstance(exposition, bytes) else exposition)


METRIC_RE = re.compile(r"\bmodiff_[A-Za-z0-9_]+\b")


def dashboard_exprs() -> list[str]:
    """Every PromQL expression of the Grafana dashboard (panels, nested rows, variables)."""
    dash = json.loads(DASHBOARD.read_text())
    exprs: list[str] = []

    def walk(panels):
        for panel in panels:
            for target in panel.get("targets", []):
                if target.get("expr"):
                    exprs.append(target["expr"])
            walk(panel.get("panels", []))

    walk(dash.get("panels", []))
    for var in dash.get("templating", {}).get("list", []):
        query = var.get("query")
        if isinstance(query, dict):
            query = query.get("query")
        if var.get("type") == "query" and isinstance(query, str):
            exprs.append(query)
    return exprs


def promql_for_prometheus(expr: str) -> str:
    """A dashboard expression with Grafana's variables replaced, as Prometheus would receive it."""
    return (
        expr.replace("$__rate_interval", "1m")
        .replace("$__interval", "15s")
        .replace("$__range", "5m")
        .replace('=~"$job"', '=~".*"')
        .replace('=~"$instance"', '=~".*"')
        .replace('=~"$model"', '=~".*"')
    )


# --------------------------------------------------------------------------------------------
# A real `modiff serve` on loopback


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_get(url: str, timeout: float = 2.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return resp.status, resp.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def http_post_json(url: str, body: dict, timeout: float = 30.0) -> tuple[int, dict | str]:
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode(errors="replace")


def make_test_bundle(directory: Path) -> Path:
    """The analytic test bundle when its fixture exists, else the shipped default bundle."""
    try:
        from tests.fixtures.bundles import make_analytic_bundle
    except ImportError:
        make_analytic_bundle = None
    if make_analytic_bundle is not None:
        return Path(make_analytic_bundle(directory / "bundle"))
    shipped = REPO / "modiff" / "bundles" / "default"
    assert (shipped / "manifest.json").is_file(), (
        "no bundle to serve: neither tests/fixtures/bundles.py:make_analytic_bundle nor "
        "modiff/bundles/default/manifest.json exists"
    )
    target = directory / "bundle"
    shutil.copytree(shipped, target)
    return target


def service_env(home: Path, **extra: str) -> dict[str, str]:
    """The environment of a test server: no inherited MODIFF_* settings, HOME/TMPDIR private."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
    env.update(
        HOME=str(home), TMPDIR=str(home), PYTHONDONTWRITEBYTECODE="1", PYTHONUNBUFFERED="1",
        MODIFF_LOG_LEVEL="INFO", MODIFF_SHUTDOWN_GRACE_S="3", MODIFF_INTRA_OP_THREADS="1",
    )
    env.update(extra)
    return env


@dataclass
class Server:
    proc: subprocess.Popen
    http_port: int
    grpc_port: int
    log: Path

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def wait_ready(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"modiff serve exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                last = http_get(self.base + "/readyz", timeout=1.0)[0]
                if last == 200:
                    return
            except OSError as err:
                last = err
            time.sleep(0.25)
        raise AssertionError(f"modiff serve not ready after {timeout:.0f} s (last: {last}):\n{self.log_tail()}")

    def stop(self, timeout: float = 20.0) -> int | None:
        """SIGTERM, bounded wait, then SIGKILL. Returns the exit code after SIGTERM, or None when
        it had to be killed."""
        if self.proc.poll() is not None:
            return self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
            return None


def serve_command(bundle: Path, http_port: int, grpc_port: int, python: str | None = None) -> list[str]:
    return [
        python or sys.executable, "-m", "modiff.cli", "serve", "--bundle", str(bundle),
        "--host", "127.0.0.1", "--port", str(http_port), "--grpc-port", str(grpc_port),
    ]


@contextlib.contextmanager
def running_server(bundle: Path, workdir: Path, env: dict[str, str] | None = None,
                   wrapper: list[str] | None = None, cwd: Path | None = None, python: str | None = None):
    """Start ``modiff serve`` (optionally under ``wrapper``, with another interpreter), wait for
    /readyz, always stop it."""
    http_port, grpc_port = free_port(), free_port()
    while grpc_port == http_port:
        grpc_port = free_port()
    log = workdir / f"modiff-serve-{http_port}.log"
    cmd = (wrapper or []) + serve_command(bundle, http_port, grpc_port, python)
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            cmd, cwd=str(cwd or REPO), env=env or service_env(workdir), stdin=subprocess.DEVNULL,
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )
    server = Server(proc, http_port, grpc_port, log)
    try:
        server.wait_ready()
        yield server
    finally:
        server.stop()


def generate_once(server: Server, frames: int = 4, session_id: str = "deploy-test") -> dict:
    """One small POST /generate built from GET /model, so the work metrics get samples."""
    status, body = http_get(server.base + "/model")
    assert status == 200, f"GET /model: {status} {body[:500]!r}"
    info = json.loads(body)
    pose = [0.0] * int(info["pose_dim"])
    t_h = int(info["history_frames"])
    request = {
        "session_id": session_id,
        "history": {"poses": [pose] * t_h, "controls": [[0.0, 0.05, 0.0]] * t_h},
        "controls": [[0.0, 0.05, 0.0]] * frames,
        "seed": 7,
    }
    status, answer = http_post_json(server.base + "/generate", request)
    assert status == 200, f"POST /generate: {status} {answer!r:.800}"
    assert len(answer["frames"]) == frames
    return answer


def prometheus_tool(name: str = "prometheus") -> str:
    """The Prometheus server (or promtool) binary. Absent: skip, unless MODIFF_REQUIRE_PROMETHEUS=1
    (CI sets it after installing the Debian package), which makes it a failure."""
    import pytest

    path = shutil.which(name)
    if path:
        return path
    message = f"{name} is not installed (Debian: apt-get install -y --no-install-recommends prometheus)"
    if os.environ.get("MODIFF_REQUIRE_PROMETHEUS") == "1":
        pytest.fail(message + " and MODIFF_REQUIRE_PROMETHEUS=1")
    pytest.skip(message)
