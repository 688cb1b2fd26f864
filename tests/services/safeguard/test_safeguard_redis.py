"""Sessions in a real Redis: restart continuity (a real process restart), two replicas racing,
Redis going away and coming back, stale state after a simulated failover, TTL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import REPO, assert_same, episode, evaluate_request, local_setup, reference

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.safeguard import SafeguardConfig, SafeguardSession
from services.common.channel import aio_channel
from services.common.tensors import decode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

DIGEST = "cd" * 32


@pytest.fixture
def setup(tmp_path):
    return local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)


def settings(setup, redis_server, **kw) -> SafeguardSettings:
    return SafeguardSettings(port=0, artifacts_dir=setup.root, state_url=redis_server.url, **kw)


class Replica:
    def __init__(self, server):
        self.server = server
        self.channel = aio_channel(server.address)
        self.stub = sg_grpc.SafeguardServiceStub(self.channel)

    async def close(self):
        await self.channel.close()
        await self.server.stop(0)


async def replica(setup, redis_server, **kw) -> Replica:
    server = create_server(settings(setup, redis_server, **kw))
    await server.start()
    return Replica(server)


def open_req() -> sg_pb2.OpenSessionRequest:
    return sg_pb2.OpenSessionRequest(robot_id="arm", checkpoint_db="db", calibration="cal", mode=1)


def start_process(setup, redis_server) -> tuple[subprocess.Popen[str], str]:
    env = {
        **os.environ,
        "REWIND_SAFEGUARD_PORT": "0",
        "REWIND_SAFEGUARD_STATE_URL": redis_server.url,
        "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(setup.root),
        "REWIND_SAFEGUARD_LOG_JSON": "true",
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.safeguard"], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True
    )
    assert proc.stderr is not None
    for line in proc.stderr:  # wait for the "listening" record, which carries the bound port
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if record.get("msg") == "grpc server listening":
            # Keep draining: a full pipe would block the server on its next log line.
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc, record["address"]
    raise RuntimeError(f"safeguard exited with {proc.wait()}")


async def test_restart_mid_episode_continues_identically(setup, redis_server):
    steps = episode(setup, 70, jump_at=40)
    ref = reference(setup, steps)
    proc, address = start_process(setup, redis_server)
    try:
        async with aio_channel(address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            sid = (await stub.OpenSession(open_req())).session_id
            for t in range(42):  # stop in the middle of the respawn trajectory
                assert_same(
                    (await stub.Evaluate(evaluate_request(sid, t, steps[t]))).decision,
                    ref[t],
                    similarities=True,
                )
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    proc, address = start_process(setup, redis_server)
    try:
        async with aio_channel(address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            for t in range(42, 70):
                d = (await stub.Evaluate(evaluate_request(sid, t, steps[t]))).decision
                assert_same(d, ref[t], similarities=True)
                assert d.session_epoch == 1
            info = (await stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session
            assert info.summary.steps == 70
            assert info.summary.respawns == 1
    finally:
        proc.terminate()
        proc.wait(timeout=20)


async def test_two_replicas_answer_as_one_and_never_replay_a_step(setup, redis_server):
    a = await replica(setup, redis_server)
    b = await replica(setup, redis_server)
    try:
        steps = episode(setup, 8)
        ref = reference(setup, steps)
        sid = (await a.stub.OpenSession(open_req())).session_id
        assert_same(
            (await a.stub.Evaluate(evaluate_request(sid, 0, steps[0]))).decision, ref[0], similarities=True
        )
        # B has never seen the session: it resumes from Redis and advances it.
        assert_same(
            (await b.stub.Evaluate(evaluate_request(sid, 1, steps[1]))).decision, ref[1], similarities=True
        )
        # A still holds version 2 in memory: its compare-and-set loses, it reloads what B
        # committed and redoes the step: the decision one replica would have made.
        assert_same(
            (await a.stub.Evaluate(evaluate_request(sid, 2, steps[2]))).decision, ref[2], similarities=True
        )
        # A step B already answered is not answered again by A (a replay, not a new step).
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await a.stub.Evaluate(evaluate_request(sid, 1, steps[1]))
        assert err.value.code() == grpc.StatusCode.ABORTED
        for t in range(3, 8):
            r = (a, b)[t % 2]
            assert_same(
                (await r.stub.Evaluate(evaluate_request(sid, t, steps[t]))).decision,
                ref[t],
                similarities=True,
            )
        info = (await b.stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session
        assert info.summary.steps == 8
        assert info.session_epoch == 1
    finally:
        await a.close()
        await b.close()


async def test_redis_down_holds_then_recovers_by_itself(setup, redis_server):
    r = await replica(setup, redis_server, store_timeout_s=0.2)
    try:
        steps = episode(setup, 12)
        ref = reference(setup, steps)
        sid = (await r.stub.OpenSession(open_req())).session_id
        for t in range(5):
            assert_same(
                (await r.stub.Evaluate(evaluate_request(sid, t, steps[t]))).decision,
                ref[t],
                similarities=True,
            )
        redis_server.stop()
        for t in (5, 6):  # the commit fails, then the reload fails: HOLD both times, never ACT
            d = (await r.stub.Evaluate(evaluate_request(sid, t, steps[t]))).decision
            assert d.kind == types_pb2.DECISION_KIND_HOLD
            assert d.reason.startswith("UNAVAILABLE")
            np.testing.assert_array_equal(decode_tensor(d.action), steps[t][2])
        redis_server.start()  # same port, same data (saved on shutdown)
        # The held steps did not advance the session: it continues with the next un-held input.
        for t, ref_t in ((7, 5), (8, 6), (9, 7)):
            d = (await r.stub.Evaluate(evaluate_request(sid, t, steps[ref_t]))).decision
            assert_same(d, ref[ref_t], similarities=True)
            assert d.session_epoch == 1
    finally:
        await r.close()


async def test_stale_state_after_failover_is_never_acted_on(setup, redis_server):
    r = await replica(setup, redis_server)
    client = redis_server.client()
    try:
        steps = episode(setup, 10)
        sid = (await r.stub.OpenSession(open_req())).session_id
        key = f"rewind:s:{{{sid}}}"
        for t in range(3):
            await r.stub.Evaluate(evaluate_request(sid, t, steps[t]))
        old = client.dump(key)
        for t in range(3, 6):
            await r.stub.Evaluate(evaluate_request(sid, t, steps[t]))
        # A failover to a replica that missed the last writes: the store goes back in time.
        client.restore(key, 0, old, replace=True)
        d = (await r.stub.Evaluate(evaluate_request(sid, 6, steps[6]))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD
        assert "stale" in d.reason
        assert d.session_epoch == 2
        # The session goes on from a fresh state at the new epoch (a clean start, no old plan).
        fresh = SafeguardSession(SafeguardConfig(), setup.calibration, setup.db)
        d = (await r.stub.Evaluate(evaluate_request(sid, 7, steps[7]))).decision
        assert_same(d, fresh.step(*steps[7]), similarities=True)
        assert d.session_epoch == 2
        assert int(client.hget(key, "epoch")) == 2
    finally:
        client.close()
        await r.close()


async def test_abandoned_sessions_expire(setup, redis_server):
    r = await replica(setup, redis_server, session_ttl_s=30)
    client = redis_server.client()
    try:
        sid = (await r.stub.OpenSession(open_req())).session_id
        await r.stub.Evaluate(evaluate_request(sid, 0, episode(setup, 1)[0]))
        for key in (f"rewind:s:{{{sid}}}", f"rewind:s:{{{sid}}}:trace"):
            assert 0 < client.pttl(key) <= 30_000
        client.delete(f"rewind:s:{{{sid}}}")  # what the TTL does when it runs out
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await r.stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
    finally:
        client.close()
        await r.close()
