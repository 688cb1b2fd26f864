"""The README's "Running the pieces yourself" block, run by bash as written.

Only two things change, both textual and listed in SUBSTITUTIONS: the fixed ports become free
ones (tests never bind fixed ports) and the episode counts shrink (40 rollouts and 50
demonstrations would take an hour on two cores). Every other word, path and flag is the
README's: the layout `calibrate` / `build-db` write is what the safeguard's artifacts directory
and `rewind push` take, and the pushed versions are what a safeguard behind the admin serves.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from contextlib import ExitStack
from pathlib import Path

import pytest

from rewind.commands.localstack import free_port, wait_grpc_serving, wait_http_ok
from services.common.artifacts import ArtifactKind, artifact_digest

REPO = Path(__file__).resolve().parents[2]
TOKEN = "readme-token"


def readme_block() -> list[str]:
    """The commands of the section's first bash block: continuation lines joined, comments dropped."""
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Running the pieces yourself") :]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block is not None
    commands, current = [], ""
    for line in block.group(1).splitlines():
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        current += line.rstrip("\\").rstrip() + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            commands.append(" ".join(current.split()))
            current = ""
    return commands


class BashService:
    """A README service line run by bash in the background (duck-types localstack.ServiceProcess)."""

    def __init__(self, name: str, command: str, cwd: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = cwd / "logs" / f"{name}.log"
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(
            ["bash", "-c", command],
            cwd=cwd,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: stop() reaches whatever bash started
        )

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(
                f"{self.name} exited with {self.proc.returncode}:\n{self.log_path.read_text()[-2000:]}"
            )

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


@pytest.mark.slow
def test_the_readme_pieces_run_as_written(tmp_path: Path) -> None:
    ports = {p: str(free_port()) for p in ("50051", "50052", "50053", "8000")}
    substitutions = {
        **{f"{p}": q for p, q in ports.items()},
        "--episodes 40": "--episodes 3",
        "--episodes 50": "--episodes 3",
    }
    commands = readme_block()
    assert len(commands) == 12, commands
    # The working directory holds what the README's relative paths name: the shipped model.
    (tmp_path / "rewind").symlink_to(REPO / "rewind")
    (tmp_path / "logs").mkdir()
    venv_bin = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{venv_bin}:{os.environ['PATH']}", "REWIND_TOKEN": TOKEN}
    env.pop("REWIND_SAFEGUARD_TARGET", None)

    def expand(cmd: str) -> str:
        for old, new in substitutions.items():
            cmd = re.sub(rf"(?<![0-9]){re.escape(old)}(?![0-9])", new, cmd)
        return cmd

    with ExitStack() as stack:
        for i, raw in enumerate(commands):
            cmd = expand(raw)
            if " -m services." in cmd:
                name = f"{i:02d}_{cmd.split(' -m services.')[1].split()[0]}"
                svc = BashService(name, cmd, tmp_path, env)
                stack.callback(svc.stop)
                port = re.search(r"_PORT=(\d+)", cmd)
                assert port is not None
                if "services.admin" in cmd:
                    wait_http_ok(svc, f"http://127.0.0.1:{port.group(1)}/healthz", 60)
                else:
                    wait_grpc_serving(svc, f"127.0.0.1:{port.group(1)}", 180)  # type: ignore[arg-type]
                continue
            proc = subprocess.run(
                ["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
            )
            assert proc.returncode == 0, f"{raw}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"

        art = tmp_path / "artifacts"
        cal = {"calibration.json": (art / "calibrations" / "pick_place" / "calibration.json").read_bytes()}
        db_dir = art / "checkpoint-dbs" / "pick_place"
        db = {f: (db_dir / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files}
        admin = f"http://127.0.0.1:{ports['8000']}"
        for kind, files in ((ArtifactKind.CALIBRATION, cal), (ArtifactKind.CHECKPOINT_DB, db)):
            with urllib.request.urlopen(f"{admin}/v1/{kind.value}/pick_place/versions/production") as r:
                assert json.load(r)["version"] == artifact_digest(files)
