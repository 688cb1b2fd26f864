"""Several safeguard worker processes on one port (``REWIND_SAFEGUARD_WORKERS``).

One Python process serves one core. With ``workers`` > 1, ``python -m services.safeguard`` starts
that many worker processes, each a complete safeguard binding the same host:port with
``SO_REUSEPORT`` (gRPC option ``grpc.so_reuseport``): the kernel spreads incoming connections over
them. Sessions live in the shared store (Redis), so any worker can serve any step of any session;
the per-session compare-and-set that makes replicas safe (`services.safeguard.store`) makes
workers safe the same way. The memory store lives in one process and is refused with workers.

This process only supervises: SIGTERM/SIGINT are passed on to every worker (each drains its
in-flight steps), a worker that dies is started again, and the supervisor exits when all are gone.
Worker ``i`` (0-based) serves Prometheus metrics on ``metrics_port + i`` (0: any free port).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from types import FrameType

from services.safeguard.settings import SafeguardSettings

log = logging.getLogger(__name__)
# A worker restarted more often than this (in a minute) is a crash loop: give up.
_MAX_RESTARTS_PER_MINUTE = 5


# Set by the supervisor in each worker's environment: the supervisor's pid.
SUPERVISOR_PID_ENV = "_REWIND_SAFEGUARD_SUPERVISOR_PID"


def exit_with_supervisor() -> None:
    """In a worker, first thing after it starts: SIGTERM when the supervisor dies, even by SIGKILL,
    so that no worker outlives it serving a port nobody manages (Linux ``PR_SET_PDEATHSIG``).

    The worker arms this itself rather than through ``Popen(preexec_fn=...)``: Python code between
    fork and exec in a process with threads (gRPC's) can deadlock or abort the child. A supervisor
    that died before the worker armed it is seen as a changed parent, and the worker exits."""
    supervisor = os.environ.get(SUPERVISOR_PID_ENV)
    if supervisor is None:
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != int(supervisor):
        log.error("safeguard worker: its supervisor is gone; exiting")
        raise SystemExit(1)


def reserve_port(host: str) -> socket.socket:
    """A bound (not listening) ``SO_REUSEPORT`` socket on a free port: it keeps the port while
    the workers bind it too, and never receives a connection itself."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((host, 0))
    return sock


def worker_env(settings: SafeguardSettings, port: int, index: int) -> dict[str, str]:
    env = dict(os.environ)
    env["REWIND_SAFEGUARD_WORKERS"] = "1"
    env["REWIND_SAFEGUARD_PORT"] = str(port)
    env["REWIND_SAFEGUARD_REUSE_PORT"] = "true"
    env[SUPERVISOR_PID_ENV] = str(os.getpid())
    if settings.metrics_port is not None:
        env["REWIND_SAFEGUARD_METRICS_PORT"] = str(
            settings.metrics_port + index if settings.metrics_port else 0
        )
    return env


def run_workers(settings: SafeguardSettings) -> int:
    """Start ``settings.workers`` workers on one port and supervise them until a signal."""
    # Port 0: pick one for all; the reservation is kept so that a restarted worker gets it too.
    reserved = reserve_port(settings.host) if settings.port == 0 else None
    port = settings.port if reserved is None else int(reserved.getsockname()[1])
    stopping = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stopping.set()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signum)

    def start(index: int) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-m", "services.safeguard"],
            env=worker_env(settings, port, index),
        )

    procs: dict[int, subprocess.Popen[bytes]] = {}
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    for i in range(settings.workers):
        procs[i] = start(i)
    log.info("safeguard workers started", extra={"workers": settings.workers, "port": port,
             "pids": [p.pid for p in procs.values()]})  # fmt: skip
    restarts: list[float] = []
    status = 0
    try:
        while procs:
            for i, p in list(procs.items()):
                code = p.poll()
                if code is None:
                    continue
                del procs[i]
                if stopping.is_set():
                    status = status or (code if code > 0 else 0)
                    continue
                now = time.monotonic()
                restarts = [t for t in restarts if now - t < 60] + [now]
                if len(restarts) > _MAX_RESTARTS_PER_MINUTE:
                    log.error(
                        "safeguard workers keep dying; stopping", extra={"worker": i, "exit_code": code}
                    )
                    on_signal(signal.SIGTERM, None)
                    status = 1
                    continue
                log.error("safeguard worker died; starting it again", extra={"worker": i, "exit_code": code})
                procs[i] = start(i)
            stopping.wait(0.2)
    finally:
        if reserved is not None:
            reserved.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    return status
