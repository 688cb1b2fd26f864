"""Run a documentation page's bash block as written: its commands, services in the background.

A block's lines are commands; a trailing backslash continues one, comment and empty lines are
dropped. A command with `` -m services.<name>`` is a service: bash starts it in its own process
group, and the next command runs once it answers (gRPC health, or the admin's /healthz) on the
port its ``*_PORT=`` variable names. Every other command runs to completion and must exit 0.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path

from rewind.commands.localstack import wait_grpc_serving, wait_http_ok


def bash_block(path: Path, heading: str, index: int = 0) -> list[str]:
    """The commands of the ``index``-th bash block after ``heading`` in ``path``."""
    text = path.read_text()
    section = text[text.index(heading) :]
    blocks = re.findall(r"```bash\n(.*?)```", section, re.S)
    assert len(blocks) > index, f"{path.name}: no bash block {index} after {heading!r}"
    commands, current = [], ""
    for line in blocks[index].splitlines():
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        current += line.rstrip("\\").rstrip() + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            commands.append(" ".join(current.split()))
            current = ""
    return commands


def substitute(command: str, substitutions: dict[str, str]) -> str:
    """Whole-token replacements (a number is not replaced inside a longer number)."""
    for old, new in substitutions.items():
        command = re.sub(rf"(?<![0-9]){re.escape(old)}(?![0-9])", new, command)
    return command


class BashService:
    """A service line run by bash in the background (duck-types localstack.ServiceProcess)."""

    def __init__(self, name: str, command: str, cwd: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = cwd / "logs" / f"{name}.log"
        self.log_path.parent.mkdir(exist_ok=True)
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


def run_block(
    commands: Sequence[str],
    cwd: Path,
    env: dict[str, str],
    stack: ExitStack,
    expand: Callable[[str], str] = lambda c: c,
    timeout_s: float = 900,
) -> None:
    """Run ``commands`` in order in ``cwd``; services stay up until ``stack`` closes."""
    for i, raw in enumerate(commands):
        cmd = expand(raw)
        if " -m services." in cmd:
            name = f"{i:02d}_{cmd.split(' -m services.')[1].split()[0]}"
            svc = BashService(name, cmd, cwd, env)
            stack.callback(svc.stop)
            port = re.search(r"_PORT=(\d+)", cmd)
            assert port is not None, cmd
            if "services.admin" in cmd:
                wait_http_ok(svc, f"http://127.0.0.1:{port.group(1)}/healthz", 60)
            else:
                wait_grpc_serving(svc, f"127.0.0.1:{port.group(1)}", 180)  # type: ignore[arg-type]
            continue
        proc = subprocess.run(
            ["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s
        )
        assert proc.returncode == 0, f"{raw}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
