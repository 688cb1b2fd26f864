"""Local processes of the Rewind stack for the demo and the end-to-end tests (no Docker).

Each service runs as ``python -m services.<name>`` with its log in a file; readiness is the gRPC
health service reporting SERVING (or the admin's /healthz), never a sleep.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """A child service with its log in the run directory; stopped with SIGTERM, then SIGKILL."""

    def __init__(self, name: str, module: str, env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module],
            env={**os.environ, **env},
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches us, and we stop the children in order
        )

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            tail = self.log_path.read_text()[-2000:]
            raise RuntimeError(f"{self.name} exited with {self.proc.returncode}; log tail:\n{tail}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def wait_grpc_serving(proc: ServiceProcess, address: str, timeout_s: float) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + timeout_s
    with grpc.insecure_channel(address) as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        while time.monotonic() < deadline:
            proc.check_alive()
            try:
                status = stub.Check(health_pb2.HealthCheckRequest(), timeout=1.0).status
                if status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    raise TimeoutError(f"{proc.name} at {address} not SERVING after {timeout_s:.0f} s (log: {proc.log_path})")


def wait_http_ok(proc: ServiceProcess, url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        proc.check_alive()
        try:
            with urllib.request.urlopen(url, timeout=1.0) as resp:
                if resp.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{proc.name} at {url} not ready after {timeout_s:.0f} s (log: {proc.log_path})")


def stage_artifacts(
    policy_dir: Path, dest: Path, name: str, calibration: str, checkpoint_db: str = "checkpoint_db"
) -> None:
    """Lay the shipped DB and calibration out as the safeguard's local artifact directory."""
    db_dir = dest / "checkpoint-dbs" / name
    cal_dir = dest / "calibrations" / name
    db_dir.mkdir(parents=True)
    cal_dir.mkdir(parents=True)
    for f in ("checkpoint_db.json", "checkpoint_db.safetensors"):
        shutil.copy2(policy_dir / checkpoint_db / f, db_dir / f)
    shutil.copy2(policy_dir / calibration, cal_dir / "calibration.json")
