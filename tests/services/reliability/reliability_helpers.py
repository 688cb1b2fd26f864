"""Shared by the standing fault, fuzz and leak suite: servers on a background event loop (so that
hypothesis can drive them from plain synchronous tests), subprocess services, process signals."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

REPO = Path(__file__).resolve().parents[3]
_T = TypeVar("_T")


class LoopThread:
    """An asyncio loop in a daemon thread: ``run(coro)`` from the test's thread, blocking."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coro: Coroutine[Any, Any, _T], timeout_s: float = 120.0) -> _T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


# The child arms its own death signal, after exec: ``Popen(preexec_fn=...)`` runs Python between
# fork and exec, which in this multi-threaded test process (gRPC's threads) can abort the child
# (CI once saw one die by SIGABRT before it started). A parent that died before the child armed it is
# seen as a changed parent pid.
_BOOT = (
    "import ctypes, os, runpy, signal, sys; "
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL); "  # PR_SET_PDEATHSIG
    "os.getppid() == int(sys.argv[2]) or os._exit(3); "
    "module = sys.argv[1]; del sys.argv[1:3]; "
    "runpy.run_module(module, run_name='__main__', alter_sys=True)"
)


class ServiceProcess:
    """``python -m services.<name>`` with JSON logs; ``address`` from its "grpc server listening"
    record (the port is 0: the OS picks). ``stop()`` SIGTERMs, ``kill()`` SIGKILLs. The child is
    SIGKILLed when the test process dies, even by pytest-timeout's ``os._exit``: no service outlives
    a test run."""

    def __init__(self, module: str, env: dict[str, str]) -> None:
        self.module = module
        full = {**os.environ, **env}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _BOOT, module, str(os.getpid())], cwd=REPO, env=full,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.records: list[dict[str, Any]] = []
        self.other_lines: list[str] = []  # what it printed that is not a JSON log record
        self.address = self._wait_listening()

    def _wait_listening(self) -> str:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                self.other_lines.append(line.rstrip())
                continue
            self.records.append(record)
            if record.get("msg") == "grpc server listening":
                threading.Thread(target=self._drain, daemon=True).start()
                return str(record["address"])
        said = "\n".join(self.other_lines[-30:])
        code = self.proc.wait()
        raise RuntimeError(f"{self.module} exited with {code} before listening; it printed:\n{said}")

    def _drain(self) -> None:
        # Keep reading: a full pipe would block the service on its next log line.
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                self.records.append(json.loads(line))
            except json.JSONDecodeError:
                continue

    @property
    def pid(self) -> int:
        return self.proc.pid

    def signal(self, sig: signal.Signals) -> None:
        self.proc.send_signal(sig)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=20)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            self.proc.terminate()
        return self.proc.wait(timeout=30)

    def rss_bytes(self) -> int:
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS")


async def until(condition: Callable[[], Awaitable[bool]], what: str, timeout_s: float = 60.0) -> None:
    """Poll ``condition`` until true (a condition, not a fixed sleep), failing after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not await condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)


def bytes_queued_to(port: int) -> int:
    """Bytes waiting in the kernel's receive queues of the TCP sockets whose local port is
    ``port``: what a stopped (SIGSTOP) server has been sent but not read."""
    total = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):  # gRPC listens dual-stack: IPv4-mapped
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, queues = fields[1], fields[4]
            if int(local.rsplit(":", 1)[1], 16) == port:
                total += int(queues.split(":")[1], 16)
    return total
