"""Scaling out, with real processes on one real Redis: several workers on one port
(``REWIND_SAFEGUARD_WORKERS``, SO_REUSEPORT) and two safeguard replicas, a robot's steps landing
on any of them. Either way the decisions are those of one in-process core fed the same steps, no
step is lost or answered twice, and the store's trace holds every step exactly once, in order."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import urllib.request
from pathlib import Path

import grpc
import grpc.aio
import pytest
from reliability_helpers import REPO, ServiceProcess, until
from svc_helpers import assert_same, episode, evaluate_request, local_setup, reference

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.safeguard.redis_store import RedisSessionStore

STEPS = 60


@pytest.fixture
def synthetic(tmp_path):
    return local_setup(tmp_path / "synthetic", "5e" * 32, chunk_size=8, action_dim=4, feature_dim=12)


def safeguard_env(setup, redis_url: str, **extra: str) -> dict[str, str]:
    return {
        "REWIND_SAFEGUARD_PORT": "0",
        "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(setup.root),
        "REWIND_SAFEGUARD_STATE_URL": redis_url,
        "REWIND_SAFEGUARD_LOG_JSON": "true",
        # A loaded machine can delay a Redis reply past the default 0.25 s, which makes the step
        # a HOLD (correct, but not the reference decision these tests compare with).
        "REWIND_SAFEGUARD_STORE_TIMEOUT_S": "5",
        **extra,
    }


def channel(address: str) -> grpc.aio.Channel:
    # Its own TCP connection (no subchannel shared with the other channels to the same address):
    # with workers, each connection is handed to one worker by the kernel.
    return grpc.aio.insecure_channel(address, options=[("grpc.use_local_subchannel_pool", 1)])


async def drive(stubs, setup, robots: int) -> list[str]:
    """``robots`` sessions of STEPS steps each, step t of robot r sent over stub (r + t) % n: a
    robot's consecutive steps land on different connections. Checks every decision."""
    steps = episode(setup, STEPS, jump_at=35)
    ref = reference(setup, steps)
    sids = [(await stubs[r % len(stubs)].OpenSession(open_request(r))).session_id for r in range(robots)]

    async def robot(r: int) -> None:
        for t in range(STEPS):
            reply = await stubs[(r + t) % len(stubs)].Evaluate(
                evaluate_request(sids[r], t, steps[t]), timeout=30
            )
            assert_same(reply.decision, ref[t])

    await asyncio.gather(*(robot(r) for r in range(robots)))
    for sid in sids:
        info = (await stubs[0].GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session
        assert info.summary.steps == STEPS
        assert info.summary.respawns == sum(x.respawn is not None for x in ref)
        assert info.session_epoch == 1
    return sids


def open_request(r: int) -> sg_pb2.OpenSessionRequest:
    return sg_pb2.OpenSessionRequest(robot_id=f"arm{r}", checkpoint_db="db", calibration="cal", mode=1)


async def assert_traces_complete(redis_url: str, sids: list[str]) -> None:
    store = RedisSessionStore(redis_url, ttl_s=60, trace_length=1000)
    try:
        for sid in sids:
            trace = await store.trace(sid)
            assert [e.step_index for e in trace] == list(range(STEPS))  # none lost, none twice
    finally:
        await store.close()


def decisions_served(metrics_port: int) -> float:
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as r:
        text = r.read().decode()
    return sum(
        float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if line.startswith("rewind_safeguard_decisions_total{")
    )


async def test_workers_share_one_port_and_answer_as_one_process(synthetic, redis_server):
    proc = ServiceProcess(
        "services.safeguard",
        safeguard_env(
            synthetic, redis_server.url, REWIND_SAFEGUARD_WORKERS="2", REWIND_SAFEGUARD_METRICS_PORT="0"
        ),
    )
    try:
        # Connections made before the second worker listens all go to the first.
        await until(lambda: listening(proc, 2), "both workers to listen")
        worker_pids = workers_of(proc)
        assert len(worker_pids) == 2
        channels = [channel(proc.address) for _ in range(16)]
        try:
            stubs = [sg_grpc.SafeguardServiceStub(ch) for ch in channels]
            sids = await drive(stubs, synthetic, robots=4)
        finally:
            for ch in channels:
                await ch.close()
        await assert_traces_complete(redis_server.url, sids)
        ports = [int(r["port"]) for r in proc.records if r.get("msg") == "metrics listening"]
        assert len(ports) == 2, "one metrics endpoint per worker"
        served = [decisions_served(p) for p in ports]
        assert sum(served) == 4 * STEPS
        assert all(n > 0 for n in served), f"both workers should serve steps: {served}"
        assert proc.stop() == 0  # SIGTERM reaches the workers, which drain and exit
    finally:
        proc.kill()
    for pid in worker_pids:
        await until(lambda pid=pid: gone(pid), f"worker {pid} to exit")


async def test_workers_exit_when_their_supervisor_is_killed(synthetic, redis_server):
    proc = ServiceProcess(
        "services.safeguard", safeguard_env(synthetic, redis_server.url, REWIND_SAFEGUARD_WORKERS="2")
    )
    try:
        await until(lambda: listening(proc, 2), "both workers to listen")
        pids = workers_of(proc)
        assert len(pids) == 2
    finally:
        proc.kill()  # SIGKILL: the supervisor cannot pass anything on
    for pid in pids:
        await until(lambda pid=pid: gone(pid), f"orphaned worker {pid} to exit")


def workers_of(proc: ServiceProcess) -> list[int]:
    started = [r for r in proc.records if r.get("msg") == "safeguard workers started"]
    return [int(p) for p in started[0]["pids"]] if started else []


async def listening(proc: ServiceProcess, n: int) -> bool:
    return sum(r.get("msg") == "grpc server listening" for r in proc.records) >= n


async def gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"  # exited, not yet reaped by its (dead) parent's reaper


async def test_two_replicas_on_one_redis_answer_as_one(synthetic, redis_server):
    a = ServiceProcess("services.safeguard", safeguard_env(synthetic, redis_server.url))
    b = ServiceProcess("services.safeguard", safeguard_env(synthetic, redis_server.url))
    try:
        channels = [channel(a.address), channel(b.address)]
        try:
            sids = await drive([sg_grpc.SafeguardServiceStub(ch) for ch in channels], synthetic, robots=3)
        finally:
            for ch in channels:
                await ch.close()
        await assert_traces_complete(redis_server.url, sids)
    finally:
        a.stop()
        b.stop()


def test_workers_with_the_memory_store_are_refused_at_startup(synthetic):
    env = {**os.environ, "REWIND_SAFEGUARD_WORKERS": "3", "REWIND_SAFEGUARD_STATE_URL": "memory://"}
    done = subprocess.run(
        [sys.executable, "-m", "services.safeguard"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "workers=3 needs a session store the workers share" in lines[0]
    assert "REWIND_SAFEGUARD_STATE_URL=redis://" in lines[0]
