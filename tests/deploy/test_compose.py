"""The local stack's compose file and Dockerfiles.

`docker-compose config -q` needs docker-compose (v1, the Debian package); `make setup` installs it,
so this test skips only on a machine set up some other way.
"""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
BASE_IMAGE = "python:3.11.11-slim-bookworm"
SERVICES = {"redis", "inference", "safeguard", "admin", "sim-client"}
PORTS = {"inference": 50051, "safeguard": 50052, "admin": 8000}


def _compose_env(**extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("REWIND_")}
    env.update(extra)
    return env


def _docker_compose(*args, env):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (make setup installs it)")
    return subprocess.run(
        [exe, "-f", str(COMPOSE), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_compose_config_is_valid_with_the_token_set():
    result = _docker_compose("config", "-q", env=_compose_env(REWIND_TOKEN="test-token"))
    assert result.returncode == 0, result.stderr
    with_sim = _docker_compose("--profile", "sim", "config", "-q", env=_compose_env(REWIND_TOKEN="t"))
    assert with_sim.returncode == 0, with_sim.stderr


def test_compose_refuses_to_run_without_the_token():
    result = _docker_compose("config", "-q", env=_compose_env())
    assert result.returncode != 0
    assert "set REWIND_TOKEN" in result.stderr


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def test_services_and_profiles(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    assert services["sim-client"]["profiles"] == ["sim"]
    assert all("profiles" not in s for name, s in services.items() if name != "sim-client")
    for name in ("inference", "safeguard", "admin"):
        assert services[name]["command"][:3] == ["python", "-m", f"services.{name}"]
    assert services["sim-client"]["command"][:3] == ["python", "-m", "clients.sim"]


def test_every_service_has_a_healthcheck_and_waits_for_healthy_dependencies(compose):
    services = compose["services"]
    for name in SERVICES - {"sim-client"}:
        assert services[name]["healthcheck"]["test"], name
    for name in ("inference", "safeguard"):
        test = services[name]["healthcheck"]["test"]
        assert "/usr/local/bin/grpc_health_probe.py" in test
        assert f"127.0.0.1:{PORTS[name]}" in test
    for name, svc in services.items():
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert dep in services, (name, dep)
            assert cond == {"condition": "service_healthy"}, (name, dep)
    assert set(services["safeguard"]["depends_on"]) == {"redis", "inference", "admin"}
    assert set(services["sim-client"]["depends_on"]) == {"safeguard"}


def test_secrets_come_from_required_environment_variables(compose):
    for name, svc in compose["services"].items():
        for key, value in (svc.get("environment") or {}).items():
            if "TOKEN" in key:
                assert value == "${REWIND_TOKEN:?set REWIND_TOKEN}", (name, key)
    env = compose["services"]["safeguard"]["environment"]
    assert env["REWIND_SAFEGUARD_STATE_URL"] == "redis://redis:6379/0"
    assert env["REWIND_SAFEGUARD_INFERENCE_TARGET"] == f"inference:{PORTS['inference']}"
    for name, port in PORTS.items():
        prefix = f"REWIND_{name.upper()}_"
        svc_env = compose["services"][name]["environment"]
        assert svc_env[prefix + "HOST"] == "0.0.0.0"
        assert int(svc_env[prefix + "PORT"]) == port


def test_published_ports_are_loopback_only(compose):
    for name, svc in compose["services"].items():
        for mapping in svc.get("ports", []):
            assert str(mapping).startswith("127.0.0.1:"), (name, mapping)


def _dockerfiles(compose):
    return {
        name: ROOT / svc["build"]["context"] / svc["build"]["dockerfile"]
        for name, svc in compose["services"].items()
        if "build" in svc
    }


def test_dockerfiles_are_multi_stage_pinned_and_non_root(compose):
    files = _dockerfiles(compose)
    assert set(files) == SERVICES - {"redis"}
    for path in files.values():
        assert path.is_file(), path
        text = path.read_text()
        assert len(re.findall(r"^FROM ", text, re.M)) >= 2, f"{path.name}: not multi-stage"
        assert f"ARG PYTHON_IMAGE={BASE_IMAGE}" in text
        users = re.findall(r"^USER (\S+)", text, re.M)
        assert users, f"{path.name}: no USER"
        assert users[-1].split(":")[0] not in ("root", "0")
        for src in re.findall(r"^COPY (?!--from)(\S+) ", text, re.M):
            assert (ROOT / src).exists(), f"{path.name}: COPY source {src} missing"
        assert (path.parent / (path.name + ".dockerignore")).is_file(), f"{path.name}: no .dockerignore"
    redis_image = compose["services"]["redis"]["image"]
    assert re.fullmatch(r"redis:\d+\.\d+\.\d+-\S+", redis_image), "pin the Redis image"


def test_only_the_inference_image_has_torch(compose):
    files = _dockerfiles(compose)
    inference = files["inference"].read_text()
    assert "torch==${TORCH_VERSION}" in inference
    assert "ARG TORCH_VERSION=2.13.0" in inference
    assert "download.pytorch.org/whl/cpu" in inference
    for name in ("safeguard", "admin", "sim-client"):
        text = files[name].read_text()
        installs = " ".join(re.findall(r"pip install [^\n]+", text))
        assert "torch" not in installs, name
        assert "policy" not in installs, name
        assert "find_spec('torch')" in text, f"{name}: the image should assert that torch is absent"


def test_admin_reads_the_safeguards_redis_for_the_operators_view():
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    assert services["admin"]["environment"]["REWIND_ADMIN_STATE_URL"] == "redis://redis:6379/0"
