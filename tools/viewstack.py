"""The operator's view, running: Redis, inference, safeguard and admin as real local processes
(the shipped pick_place/act model with its product-default artifacts), the sim client, and a
headless Chromium driven by Selenium. Used by the browser test (tests/e2e/test_admin_browser.py)
and by tools/screenshots.py.

The browser is Debian's ``chromium`` with its ``chromium-driver`` (``make setup`` installs both);
nothing is downloaded. It starts with a fresh profile and without background networking.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rewind.commands.localstack import (
    ARTIFACTS,
    ServiceProcess,
    free_port,
    stage_artifacts,
    wait_grpc_serving,
    wait_http_ok,
)

if TYPE_CHECKING:
    from selenium.webdriver.remote.webdriver import WebDriver

POLICY = ARTIFACTS / "pick_place" / "act"
NAME = "pp"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
# A seed whose knocked cube the shipped policy does not recover from by itself, as in the demo.
SEED = 7004


class RedisProcess:
    """redis-server on a free loopback port, no persistence."""

    def __init__(self, log_dir: Path) -> None:
        if shutil.which("redis-server") is None:
            raise RuntimeError("redis-server is not installed (make setup installs it)")
        self.port = free_port()
        self._log = (log_dir / "redis.log").open("w")
        self.proc = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        import redis

        client = redis.Redis(port=self.port, socket_connect_timeout=0.5)
        deadline = time.monotonic() + 30
        while True:
            try:
                if client.ping():
                    break
            except redis.ConnectionError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("redis-server did not start") from None
                time.sleep(0.05)
        client.close()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=15)
        self._log.close()


@dataclass
class ViewStack:
    root: Path
    safeguard: str
    admin_url: str
    exits: ExitStack

    def run_client(
        self,
        out: Path,
        *,
        robot_id: str = "sim-0",
        paced: bool = True,
        perturbation: str | None = "knock_cube",
    ) -> subprocess.Popen[bytes]:
        """Start one sim episode against the safeguard (real time unless ``paced`` is False)."""
        cmd = [
            sys.executable, "-m", "clients.sim", "--safeguard", self.safeguard, "--task", "pick_place",
            "--episodes", "1", "--seed", str(SEED), "--checkpoint-db", NAME, "--calibration", NAME,
            "--robot-id", robot_id, "--deadline-ms", "1000", "--out", str(out), "--quiet",
        ]  # fmt: skip
        if perturbation:
            cmd += ["--perturbation", perturbation]
        if not paced:
            cmd.append("--as-fast-as-possible")
        log = (self.root / "logs" / f"client-{robot_id}.log").open("w")
        self.exits.callback(log.close)
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)

    def upload(
        self, kind: str, name: str, files: dict[str, Path], alias: str = "production"
    ) -> dict[str, object]:
        """Publish an artifact version to the admin (multipart, as `curl -F` would)."""
        import httpx

        multipart = [("files", (f, p.read_bytes(), "application/octet-stream")) for f, p in files.items()]
        r = httpx.post(
            f"{self.admin_url}/v1/{kind}/{name}/versions", files=multipart, data={"alias": alias}, timeout=60
        )
        r.raise_for_status()
        result: dict[str, object] = r.json()
        return result


def start_stack(root: Path, exits: ExitStack) -> ViewStack:
    """Redis, inference, safeguard (Redis store, the shipped DB and detector suite staged as
    ``pp``) and admin (reading the same Redis); each stopped by ``exits``."""
    logs = root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    stage_artifacts(POLICY, root / "artifacts", NAME, "calibration/detectors.json", "recovery_db")
    redis = RedisProcess(logs)
    exits.callback(redis.stop)
    inf_port, sg_port, admin_port = free_port(), free_port(), free_port()
    inf = ServiceProcess(
        "inference",
        "services.inference",
        {"REWIND_INFERENCE_PORT": str(inf_port), "REWIND_INFERENCE_POLICIES": str(POLICY),
         "REWIND_INFERENCE_TORCH_THREADS": "1"},
        logs,
    )  # fmt: skip
    exits.callback(inf.stop)
    sg = ServiceProcess(
        "safeguard",
        "services.safeguard",
        {"REWIND_SAFEGUARD_PORT": str(sg_port), "REWIND_SAFEGUARD_INFERENCE_TARGET": f"127.0.0.1:{inf_port}",
         "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(root / "artifacts"), "REWIND_SAFEGUARD_STATE_URL": redis.url,
         "REWIND_SAFEGUARD_STORE_TIMEOUT_S": "1.0"},
        logs,
    )  # fmt: skip
    exits.callback(sg.stop)
    admin = ServiceProcess(
        "admin",
        "services.admin",
        {"REWIND_ADMIN_PORT": str(admin_port), "REWIND_ADMIN_HOST": "127.0.0.1",
         "REWIND_ADMIN_DATA_DIR": str(root / "admin"), "REWIND_ADMIN_STATE_URL": redis.url},
        logs,
    )  # fmt: skip
    exits.callback(admin.stop)
    admin_url = f"http://127.0.0.1:{admin_port}"
    wait_grpc_serving(inf, f"127.0.0.1:{inf_port}", 180)
    wait_grpc_serving(sg, f"127.0.0.1:{sg_port}", 120)
    wait_http_ok(admin, f"{admin_url}/healthz", 120)
    return ViewStack(root, f"127.0.0.1:{sg_port}", admin_url, exits)


def headless_chromium(exits: ExitStack, *, width: int = 1280, height: int = 1000) -> WebDriver:
    """Debian's Chromium under Selenium: headless, no sandbox (root in a container), no GPU, no
    first-run or background network traffic, a fresh profile removed afterwards."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for path in (CHROMIUM, CHROMEDRIVER):
        if not path.exists():
            raise RuntimeError(
                f"{path} is missing: apt-get install chromium chromium-driver (make setup does)"
            )
    profile = tempfile.mkdtemp(prefix="rewind-chromium-")
    exits.callback(shutil.rmtree, profile, ignore_errors=True)
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in (
        "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
        "--disable-dev-shm-usage", "--disable-extensions", "--disable-sync", "--no-default-browser-check",
        f"--user-data-dir={profile}", f"--window-size={width},{height}",
    ):  # fmt: skip
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "SEVERE"})  # JavaScript errors, failed loads
    os.environ.setdefault("SE_OFFLINE", "true")  # Selenium Manager must not look anything up
    driver = webdriver.Chrome(options=opts, service=Service(executable_path=str(CHROMEDRIVER)))
    exits.callback(driver.quit)
    driver.set_page_load_timeout(120)
    driver.set_script_timeout(120)
    return driver


def get_json(url: str) -> object:
    with urllib.request.urlopen(url, timeout=30) as resp:
        return json.loads(resp.read())
