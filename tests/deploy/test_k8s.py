"""deploy/k8s: every manifest valid against the Kubernetes schemas (kubernetes-validate, offline,
strict, one fixed version), and the Deployment's probes, grace, security and sizing consistent
with the image and the service."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.deploy.helpers import (
    DRAIN_S, GRPC_PORT, HTTP_PORT, K8S, KUBERNETES_VERSION, dockerfile_stages, require_tool,
)

KUSTOMIZATION = K8S / "kustomization.yaml"


def manifest_files() -> list[Path]:
    """Every Kubernetes manifest under deploy/k8s (optional/ and the Secret example included)."""
    return sorted(p for p in K8S.rglob("*.yaml") if p.name != "kustomization.yaml")


def load_all() -> dict[tuple[str, str, Path], dict]:
    docs = {}
    for path in manifest_files():
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                docs[(doc["kind"], doc["metadata"]["name"], path)] = doc
    return docs


def one(kind: str, directory: Path = K8S) -> dict:
    found = [d for (k, _, p), d in load_all().items() if k == kind and p.parent == directory]
    assert len(found) == 1, f"expected one {kind} in {directory.name}/, found {len(found)}"
    return found[0]


@pytest.fixture(scope="module")
def deployment() -> dict:
    return one("Deployment")


@pytest.fixture(scope="module")
def container(deployment) -> dict:
    (c,) = deployment["spec"]["template"]["spec"]["containers"]
    return c


@pytest.fixture(scope="module")
def configmap() -> dict:
    return one("ConfigMap")


def kubernetes_validate(paths: list[Path]) -> subprocess.CompletedProcess:
    exe = require_tool("kubernetes-validate", "kubernetes-validate")
    return subprocess.run(
        [exe, "--kubernetes-version", KUBERNETES_VERSION, "--strict", *map(str, paths)],
        capture_output=True, text=True, timeout=300,
    )


def test_every_manifest_is_schema_valid():
    paths = manifest_files()
    assert len(paths) >= 9, paths
    proc = kubernetes_validate(paths)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for path in paths:
        assert f"{path} passed" in out, f"{path} not validated:\n{out}"
    assert "ERROR" not in out and "WARN" not in out, out


def test_validator_is_strict(tmp_path):
    broken = tmp_path / "deployment.yaml"
    broken.write_text((K8S / "deployment.yaml").read_text().replace("readOnlyRootFilesystem", "readOnlyRootFileSystem"))
    proc = kubernetes_validate([broken])
    assert proc.returncode != 0 and "readOnlyRootFileSystem" in proc.stdout + proc.stderr


def test_kustomization_lists_the_manifests():
    kustomization = yaml.safe_load(KUSTOMIZATION.read_text())
    resources = kustomization["resources"]
    for name in resources:
        assert (K8S / name).is_file(), name
    top_level = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml", "secret.example.yaml"}
    assert set(resources) == top_level, "every top-level manifest (but the Secret example) is a resource"
    assert "secret.example.yaml" not in resources, "the example Secret must never be applied"
    assert all(i["newName"] for i in kustomization.get("images", []))


def test_kustomize_build_renders_valid_manifests(tmp_path):
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl (with its built-in kustomize) is not installed; the manifests are validated one by one above")
    proc = subprocess.run([kubectl, "kustomize", str(K8S)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rendered = tmp_path / "rendered.yaml"
    rendered.write_text(proc.stdout)
    kinds = {d["kind"] for d in yaml.safe_load_all(proc.stdout) if d}
    assert {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "ConfigMap"} <= kinds
    assert "Secret" not in kinds
    check = kubernetes_validate([rendered])
    assert check.returncode == 0, check.stdout + check.stderr


def test_probes(container):
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["startupProbe"]["httpGet"]["path"] in ("/healthz", "/readyz")
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"http": HTTP_PORT, "grpc": GRPC_PORT}
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["port"] in ports, probe
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 30, "room to load and warm the model"


def test_grace_covers_prestop_and_drain(deployment, container, configmap):
    drain = float(configmap["data"]["MODIFF_SHUTDOWN_GRACE_S"])
    assert drain == DRAIN_S
    command = container["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep"
    pre_stop = float(command[1])
    assert pre_stop > 0
    grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace > pre_stop + drain, f"terminationGracePeriodSeconds {grace} <= preStop {pre_stop} + drain {drain}"


def test_security_context(deployment, container):
    pod = deployment["spec"]["template"]["spec"]
    image_uid = int(dockerfile_stages()[-1].last("USER").args.split(":")[0])
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["seccompProfile"]["type"] == "RuntimeDefault"
    sc = container["securityContext"]
    assert sc["runAsNonRoot"] is True and sc["runAsUser"] == image_uid != 0
    assert sc["readOnlyRootFilesystem"] is True
    assert sc["allowPrivilegeEscalation"] is False
    assert sc["capabilities"]["drop"] == ["ALL"] and not sc["capabilities"].get("add")
    assert sc["seccompProfile"]["type"] == "RuntimeDefault"
    assert pod["automountServiceAccountToken"] is False
    tmp = [m for m in container["volumeMounts"] if m["mountPath"] == "/tmp"]
    assert tmp, "a writable /tmp"
    volume = next(v for v in pod["volumes"] if v["name"] == tmp[0]["name"])
    assert "emptyDir" in volume


def test_resources_and_threads(container, configmap):
    res = container["resources"]
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(res[kind]), kind
    assert str(res["limits"]["cpu"]) == "2" and res["limits"]["memory"] == "1Gi"
    data = configmap["data"]
    threads = int(data["MODIFF_INTRA_OP_THREADS"]) * int(data.get("MODIFF_ROW_SPLIT", "1"))
    assert 1 <= threads < int(res["limits"]["cpu"]), (
        "model threads leave a CPU of the limit to the event loop and gRPC (docs/BENCHMARKS.md, 'Real-time streams')"
    )


def test_settings_come_from_configmap_and_optional_secret(container, configmap):
    assert {"configMapRef": {"name": configmap["metadata"]["name"]}} in container["envFrom"]
    from service.settings import Settings

    fields = {f"MODIFF_{name.upper()}" for name in Settings.model_fields}
    unknown = set(configmap["data"]) - fields
    assert not unknown, f"not service settings: {sorted(unknown)}"
    assert configmap["data"]["MODIFF_HOST"] == "0.0.0.0"
    assert configmap["data"]["MODIFF_HTTP_PORT"] == str(HTTP_PORT)
    assert configmap["data"]["MODIFF_GRPC_PORT"] == str(GRPC_PORT)
    assert "MODIFF_API_KEY" not in configmap["data"], "the key belongs in a Secret"
    key = next(e for e in container["env"] if e["name"] == "MODIFF_API_KEY")
    ref = key["valueFrom"]["secretKeyRef"]
    assert ref["optional"] is True
    example = yaml.safe_load((K8S / "secret.example.yaml").read_text())
    assert example["metadata"]["name"] == ref["name"] and ref["key"] in example["stringData"]
    assert example["stringData"][ref["key"]] == "replace-me", "only a placeholder is committed"


def test_services_select_the_pods(deployment):
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    services = {name: d for (k, name, p), d in load_all().items() if k == "Service"}
    http, grpc = services["modiff"], services["modiff-grpc"]
    for svc in (http, grpc):
        assert svc["spec"]["selector"].items() <= pod_labels.items()
    assert [p["targetPort"] for p in http["spec"]["ports"]] == ["http"]
    assert [p["targetPort"] for p in grpc["spec"]["ports"]] == ["grpc"]
    assert grpc["spec"]["clusterIP"] == "None", "headless: clients balance gRPC calls across pods"
    assert grpc["spec"]["ports"][0]["appProtocol"] == "grpc"


def test_hpa_and_pdb(deployment):
    hpa = one("HorizontalPodAutoscaler")
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", deployment["metadata"]["name"])
    assert hpa["spec"]["minReplicas"] >= 2
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
    pdb = one("PodDisruptionBudget")
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert pdb["spec"].get("maxUnavailable", 0) < hpa["spec"]["minReplicas"]


def _optional_hpa(file: str) -> dict:
    (hpa,) = [d for d in yaml.safe_load_all((K8S / "optional" / file).read_text()) if d]
    assert hpa["kind"] == "HorizontalPodAutoscaler" and hpa["apiVersion"] == "autoscaling/v2"
    # each is a drop-in for ../hpa.yaml: the same name and target, so only one can be applied
    base = one("HorizontalPodAutoscaler")
    assert hpa["metadata"]["name"] == base["metadata"]["name"] and hpa["spec"]["scaleTargetRef"] == base["spec"]["scaleTargetRef"]
    return hpa


@pytest.mark.parametrize("file,metric,target", [("hpa-queue-depth.yaml", "modiff_queue_depth", "2"),
                                                ("hpa-stream-load.yaml", "modiff_stream_load", "700m")])
def test_optional_custom_metric_hpas(file, metric, target):
    """The queue-depth HPA (REST load) and the stream-load HPA (streams: the share of the live
    limit taken), each on a per-pod custom metric that the adapter rule serves, CPU second."""
    hpa = _optional_hpa(file)
    pods = [m for m in hpa["spec"]["metrics"] if m["type"] == "Pods"]
    assert [m["pods"]["metric"]["name"] for m in pods] == [metric]
    assert pods[0]["pods"]["target"] == {"type": "AverageValue", "averageValue": target}
    assert any(m["type"] == "Resource" and m["resource"]["name"] == "cpu" for m in hpa["spec"]["metrics"])
    adapter = one("ConfigMap", K8S / "optional")
    rules = yaml.safe_load(adapter["data"]["config.yaml"])["rules"]
    assert any(metric in r["seriesQuery"] and r["name"]["as"] == metric for r in rules)
