"""deploy/k8s: every manifest parses and is internally consistent (labels, ports, probes, secrets)."""

from pathlib import Path

import pytest
import yaml

K8S = Path(__file__).resolve().parents[2] / "deploy" / "k8s"
WORKLOADS = ("Deployment", "StatefulSet")
GRPC_SERVICES = {"inference": 50051, "safeguard": 50052}
SECRET = "rewind-auth"


def _docs():
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for doc in yaml.safe_load_all(path.read_text()):
            if doc is not None:
                out.append((path.name, doc))
    return out


DOCS = _docs()


def _of_kind(*kinds):
    return [d for _, d in DOCS if d["kind"] in kinds]


def _containers(workload):
    return workload["spec"]["template"]["spec"]["containers"]


def _named_ports(workload):
    return {p["name"]: p["containerPort"] for c in _containers(workload) for p in c.get("ports", [])}


@pytest.mark.parametrize(
    ("file", "doc"), DOCS, ids=[f"{f}:{d.get('kind')}/{d.get('metadata', {}).get('name')}" for f, d in DOCS]
)
def test_every_manifest_has_api_version_kind_and_name(file, doc):
    assert doc.get("apiVersion"), file
    assert doc.get("kind"), file
    assert doc.get("metadata", {}).get("name"), file


def test_kustomization_lists_exactly_the_manifests():
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert kust["kind"] == "Kustomization"
    files = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kust["resources"]) == files
    images = {c["image"].split(":")[0] for w in _of_kind(*WORKLOADS) for c in _containers(w)}
    for entry in kust.get("images", []):
        assert entry["name"] in images, entry


def test_names_are_unique_per_kind():
    keys = [(d["kind"], d["metadata"]["name"]) for _, d in DOCS]
    assert len(keys) == len(set(keys))


@pytest.mark.parametrize("workload", _of_kind(*WORKLOADS), ids=lambda w: w["metadata"]["name"])
def test_workloads_have_images_probes_resources_and_run_as_non_root(workload):
    spec = workload["spec"]
    pod_labels = spec["template"]["metadata"]["labels"]
    assert spec["selector"]["matchLabels"].items() <= pod_labels.items(), (
        "selector must match the pod template"
    )
    pod = spec["template"]["spec"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    ports = _named_ports(workload)
    for c in _containers(workload):
        assert c.get("image"), c["name"]
        assert ":" in c["image"], f"{c['name']}: pin an image tag"
        for probe in ("readinessProbe", "livenessProbe"):
            assert probe in c, f"{c['name']}: no {probe}"
        res = c["resources"]
        for section in ("requests", "limits"):
            assert {"cpu", "memory"} <= set(res[section]), f"{c['name']}: {section}"
        assert c["securityContext"]["allowPrivilegeEscalation"] is False
        for probe_name in ("startupProbe", "readinessProbe", "livenessProbe"):
            probe = c.get(probe_name)
            if not probe:
                continue
            for kind in ("grpc", "httpGet", "tcpSocket"):
                if kind in probe:
                    port = probe[kind]["port"]
                    assert port in ports or port in ports.values(), f"{c['name']} {probe_name}: port {port}"


@pytest.mark.parametrize(("name", "port"), GRPC_SERVICES.items())
def test_grpc_services_use_native_grpc_probes_and_headless_services(name, port):
    (deploy,) = [w for w in _of_kind("Deployment") if w["metadata"]["name"] == name]
    (container,) = _containers(deploy)
    assert container["ports"][0]["containerPort"] == port
    for probe in ("readinessProbe", "livenessProbe"):
        assert container[probe]["grpc"]["port"] == port
    env = {e["name"]: e for e in container.get("env", [])}
    prefix = f"REWIND_{name.upper()}_"
    assert env[prefix + "HOST"]["value"] == "0.0.0.0"
    assert int(env[prefix + "PORT"]["value"]) == port
    assert env[prefix + "AUTH_TOKEN"]["valueFrom"]["secretKeyRef"] == {"name": SECRET, "key": "token"}
    (svc,) = [s for s in _of_kind("Service") if s["metadata"]["name"] == name]
    assert svc["spec"]["clusterIP"] == "None", "headless, so gRPC clients balance per call"
    assert svc["spec"]["ports"][0]["port"] == port


@pytest.mark.parametrize("service", _of_kind("Service"), ids=lambda s: s["metadata"]["name"])
def test_services_select_a_workload_and_target_its_ports(service):
    selector = service["spec"]["selector"]
    matches = [
        w
        for w in _of_kind(*WORKLOADS)
        if selector.items() <= w["spec"]["template"]["metadata"]["labels"].items()
    ]
    assert matches, f"service {service['metadata']['name']} selects no pod template"
    for port in service["spec"]["ports"]:
        target = port.get("targetPort", port["port"])
        for w in matches:
            ports = _named_ports(w)
            assert target in ports or target in ports.values(), (service["metadata"]["name"], target)


def test_secret_and_config_references_resolve():
    (config,) = _of_kind("ConfigMap")
    assert all(isinstance(v, str) for v in config["data"].values()), "ConfigMap values must be strings"
    assert config["data"]["REWIND_SAFEGUARD_STATE_URL"] == "redis://redis:6379/0"
    secrets_defined = {d["metadata"]["name"] for d in _of_kind("Secret")}
    assert not secrets_defined, "no Secret with a value is committed; it is created out of band"
    claims = {d["metadata"]["name"] for d in _of_kind("PersistentVolumeClaim")}
    for w in _of_kind(*WORKLOADS):
        pod = w["spec"]["template"]["spec"]
        for c in _containers(w):
            for e in c.get("env", []):
                ref = e.get("valueFrom", {})
                if "secretKeyRef" in ref:
                    assert ref["secretKeyRef"]["name"] == SECRET
                if "configMapKeyRef" in ref:
                    assert ref["configMapKeyRef"]["name"] == config["metadata"]["name"]
                    assert ref["configMapKeyRef"]["key"] in config["data"]
            for src in c.get("envFrom", []):
                assert src["configMapRef"]["name"] == config["metadata"]["name"]
            assert not [e for e in c.get("env", []) if "TOKEN" in e["name"] and "value" in e], (
                "no literal tokens"
            )
        mounts = {m["name"] for c in _containers(w) for m in c.get("volumeMounts", [])}
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        assert mounts <= set(volumes), w["metadata"]["name"]
        for v in volumes.values():
            if "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims
