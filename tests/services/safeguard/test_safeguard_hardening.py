"""Regressions from the fault and bad-input campaign (issue 14, items 1, 3, 4, 5, 7 and 11), each
over real gRPC and, where the store matters, a real redis-server."""

from __future__ import annotations

import asyncio
import math
import re
import signal
import time

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import REPO, TINY_POLICY, episode, local_setup

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from rewind.policies import read_spec
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession
from services.common.channel import aio_channel
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor, encode_tensor
from services.inference.server import create_server as create_inference
from services.inference.settings import InferenceSettings
from services.safeguard.model import TraceEntry, TraceKind
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

DIGEST = "ef" * 32


@pytest.fixture
def setup(tmp_path):
    return local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)


def open_req(**kw) -> sg_pb2.OpenSessionRequest:
    base = {"robot_id": "arm", "checkpoint_db": "db", "calibration": "cal", "mode": sg_pb2.SESSION_MODE_GUARD}
    base.update(kw)
    return sg_pb2.OpenSessionRequest(**base)


def ev(sid: str, t: int, step, proprio=None) -> sg_pb2.EvaluateRequest:
    c, f, p = step
    return sg_pb2.EvaluateRequest(
        session_id=sid,
        step_index=t,
        chunk=encode_tensor(c),
        feature=encode_tensor(f),
        proprio=encode_tensor(p if proprio is None else proprio),
    )


class Served:
    def __init__(self, server) -> None:
        self.server = server
        self.channel = aio_channel(server.address)
        self.stub = sg_grpc.SafeguardServiceStub(self.channel)

    async def close(self) -> None:
        await self.channel.close()
        await self.server.stop(0)


async def serve(setup, **kw) -> Served:
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, **kw))
    await server.start()
    return Served(server)


async def code_of(coro) -> grpc.StatusCode:
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await coro
    return err.value.code()


async def until(condition, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not await condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.1)


def kill9(redis_server) -> None:
    """SIGKILL: no save on the way out, so a restart loads the last snapshot on disk."""
    assert redis_server.proc is not None
    redis_server.proc.send_signal(signal.SIGKILL)
    redis_server.proc.wait(timeout=10)
    redis_server.proc = None


# --- item 1: HOLDs with NaN similarities are stored, not INTERNAL --------------------------------


def test_trace_entry_with_nan_similarities_round_trips() -> None:
    entry = TraceEntry(0, TraceKind.HOLD, math.nan, 0.3, False, (math.nan, 0.5), 0)
    back = TraceEntry.from_json(entry.to_json())
    assert math.isnan(back.tide)
    assert math.isnan(back.similarities[0])
    assert back.similarities[1] == 0.5
    assert back.threshold == 0.3
    assert back.kind is TraceKind.HOLD


async def test_inference_down_with_redis_answers_hold_and_records_it(tmp_path, redis_server):
    spec = read_spec(TINY_POLICY)
    setup = local_setup(
        tmp_path / "artifacts", spec.digest, chunk_size=spec.chunk_size,
        action_dim=spec.action_size, feature_dim=spec.feature_dim,
    )  # fmt: skip
    inference = create_inference(InferenceSettings(port=0, policies=str(TINY_POLICY), max_wait_ms=0.5))
    await inference.start()
    sg = await serve(setup, inference_target=inference.address, state_url=redis_server.url)
    try:
        rng = np.random.default_rng(0)
        obs = []
        for t in range(3):
            state = rng.normal(0, 0.1, spec.state_size).astype(np.float32)
            images = {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in spec.cameras}
            env = np.zeros(spec.environment_state_size, np.float32) if spec.environment_state_size else None
            obs.append(
                encode_observation(
                    Observation(
                        state=state, environment_state=env, images=images, step_index=t, timestamp_ns=t
                    )
                )
            )
        sid = (await sg.stub.OpenSession(open_req())).session_id
        first = await sg.stub.Step(sg_pb2.StepRequest(session_id=sid, observation=obs[0], deadline_ms=2000))
        assert first.decision.kind == types_pb2.DECISION_KIND_ACT
        await inference.stop(0)
        for t in (1, 2):
            d = (
                await sg.stub.Step(sg_pb2.StepRequest(session_id=sid, observation=obs[t], deadline_ms=300))
            ).decision
            assert d.kind == types_pb2.DECISION_KIND_HOLD, d.reason
            assert all(math.isnan(s) for s in d.slot_similarities)
        info = (await sg.stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session
        assert info.summary.steps == 3
        assert info.summary.holds == 2
        trace = await sg.server.manager.store.trace(sid)
        assert [e.kind for e in trace] == [TraceKind.ACT, TraceKind.HOLD, TraceKind.HOLD]
    finally:
        await sg.close()
        await inference.stop(0)


# --- item 3: Redis restored from an older snapshot ---------------------------------------------


async def test_redis_rollback_to_an_older_snapshot_is_never_continued(setup, redis_server):
    sg = await serve(setup, state_url=redis_server.url, store_timeout_s=0.2)
    client = redis_server.client()
    try:
        steps = episode(setup, 12)
        sid = (await sg.stub.OpenSession(open_req())).session_id
        for t in range(3):
            await sg.stub.Evaluate(ev(sid, t, steps[t]))
        client.save()  # the snapshot Redis will come back from
        client.close()
        for t in range(3, 6):  # answered and acknowledged after the snapshot
            d = (await sg.stub.Evaluate(ev(sid, t, steps[t]))).decision
            assert d.kind == types_pb2.DECISION_KIND_ACT
        kill9(redis_server)
        d = (await sg.stub.Evaluate(ev(sid, 6, steps[6]))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD
        assert d.reason.startswith("UNAVAILABLE")
        redis_server.start()  # back, 3 steps older
        client = redis_server.client()
        assert int(client.hget(f"rewind:s:{{{sid}}}", "last_step")) == 2
        # The old state is not continued in the same epoch: HOLD, at a new epoch.
        d = (await sg.stub.Evaluate(ev(sid, 7, steps[7]))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD
        assert "back in time" in d.reason
        assert d.session_epoch == 2
        # A step already answered (before the rollback) is never answered with a fresh ACT.
        for t in (4, 6, 7):
            assert await code_of(sg.stub.Evaluate(ev(sid, t, steps[t]))) == grpc.StatusCode.ABORTED
        assert int(client.hget(f"rewind:s:{{{sid}}}", "epoch")) == 2
        # The session goes on from a fresh core at the new epoch.
        fresh = SafeguardSession(SafeguardConfig(), setup.calibration, setup.db)
        d = (await sg.stub.Evaluate(ev(sid, 8, steps[8]))).decision
        np.testing.assert_array_equal(decode_tensor(d.action), fresh.step(*steps[8]).action)
        assert d.session_epoch == 2
    finally:
        client.close()
        await sg.close()


async def test_a_held_step_is_not_answered_again(setup, redis_server):
    sg = await serve(setup, state_url=redis_server.url, store_timeout_s=0.2)
    try:
        steps = episode(setup, 6)
        sid = (await sg.stub.OpenSession(open_req())).session_id
        await sg.stub.Evaluate(ev(sid, 0, steps[0]))
        redis_server.stop()
        d = (await sg.stub.Evaluate(ev(sid, 1, steps[1]))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD
        redis_server.start()
        # The HOLD for step 1 was an answer: a retry of step 1 is refused, step 2 acts.
        assert await code_of(sg.stub.Evaluate(ev(sid, 1, steps[1]))) == grpc.StatusCode.ABORTED
        d = (await sg.stub.Evaluate(ev(sid, 2, steps[1]))).decision
        assert d.kind == types_pb2.DECISION_KIND_ACT
        assert d.session_epoch == 1
    finally:
        await sg.close()


# --- item 4: a respawn trajectory is bounded ----------------------------------------------------


def _alarm_step(setup, steps) -> int:
    core = SafeguardSession(SafeguardConfig(), setup.calibration, setup.db)
    for t, s in enumerate(steps):
        if core.step(*s).kind is DecisionKind.RESPAWN:
            return t
    raise AssertionError("the episode never respawns")


async def test_absurd_proprio_at_an_alarm_holds_with_a_bounded_state(setup, redis_server):
    sg = await serve(setup, state_url=redis_server.url)
    client = redis_server.client()
    try:
        steps = episode(setup, 70, jump_at=40)
        alarm = _alarm_step(setup, steps)
        sid = (await sg.stub.OpenSession(open_req())).session_id
        for t in range(alarm):
            await sg.stub.Evaluate(ev(sid, t, steps[t]))
        absurd = np.full(setup.action_dim, 1e4, np.float32)
        d = (await sg.stub.Evaluate(ev(sid, alarm, steps[alarm], proprio=absurd))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD
        assert "max_respawn_s" in d.reason
        assert not d.HasField("respawn")
        state = client.hget(f"rewind:s:{{{sid}}}", "state")
        assert state is not None
        assert len(state) < 4096
        d = (await sg.stub.Evaluate(ev(sid, alarm + 1, steps[alarm + 1]))).decision
        assert d.kind == types_pb2.DECISION_KIND_HOLD  # held for a person
    finally:
        client.close()
        await sg.close()


async def test_respawn_state_does_not_grow_with_the_trajectory(setup, redis_server):
    sg = await serve(setup, state_url=redis_server.url)
    client = redis_server.client()
    try:
        steps = episode(setup, 70, jump_at=40)
        alarm = _alarm_step(setup, steps)
        sid = (await sg.stub.OpenSession(open_req())).session_id
        for t in range(alarm):
            await sg.stub.Evaluate(ev(sid, t, steps[t]))
        before = len(client.hget(f"rewind:s:{{{sid}}}", "state"))
        far = steps[alarm][2] + 3.0  # a long but plausible way back: 3 rad at 0.5 rad/s, 180 rows
        d = (await sg.stub.Evaluate(ev(sid, alarm, steps[alarm], proprio=far))).decision
        assert d.kind == types_pb2.DECISION_KIND_RESPAWN
        rows = decode_tensor(d.respawn.trajectory).shape[0]
        assert rows >= 180
        during = len(client.hget(f"rewind:s:{{{sid}}}", "state"))
        assert during - before <= 8 * setup.action_dim  # two (D,) ends, not N rows
    finally:
        client.close()
        await sg.close()


# --- item 5: nothing kept for unknown ids or abandoned sessions -------------------------------


async def test_unknown_ids_leave_no_locks_and_idle_sessions_are_forgotten(setup, redis_server):
    sg = await serve(setup, state_url=redis_server.url, session_ttl_s=1.0)
    client = redis_server.client()
    manager = sg.server.manager
    try:
        step = episode(setup, 1)[0]
        for i in range(200):
            assert await code_of(sg.stub.Evaluate(ev(f"nope-{i}", 0, step))) == grpc.StatusCode.NOT_FOUND
        assert manager._locks == {}
        abandoned = []
        for _ in range(20):
            sid = (await sg.stub.OpenSession(open_req())).session_id
            await sg.stub.Evaluate(ev(sid, 0, step))
            abandoned.append(sid)
        assert set(abandoned) <= set(manager._live)
        assert client.zcard("rewind:sessions") == 20

        # Wait out the TTL (a condition on the store, polled); opening sessions sweeps the rest.
        async def expired() -> bool:
            return not client.exists(*[f"rewind:s:{{{sid}}}" for sid in abandoned])

        async def forgotten() -> bool:
            await sg.stub.OpenSession(open_req())
            return not set(abandoned) & set(manager._live)

        await until(expired, "the TTL")
        await until(forgotten, "the idle sweep")
        assert client.zcard("rewind:sessions") <= 64
        for sid in abandoned:  # expired is expired: NOT_FOUND, not a resurrected core
            assert await code_of(sg.stub.Evaluate(ev(sid, 1, step))) == grpc.StatusCode.NOT_FOUND
    finally:
        client.close()
        await sg.close()


# --- item 7: absurd numbers are INVALID_ARGUMENT -------------------------------------------------


@pytest.mark.parametrize(
    "key", ["peak_gap_s", "cooldown_s", "ladder_window_s", "max_respawn_s", "control_hz"]
)
async def test_huge_duration_overrides_are_refused_at_open(setup, key):
    sg = await serve(setup)
    try:
        req = open_req(config_overrides=[sg_pb2.ConfigOverride(key=key, number_value=1e308)])
        assert await code_of(sg.stub.OpenSession(req)) == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        await sg.close()


async def test_absurd_tensor_dims_are_invalid_argument(setup):
    sg = await serve(setup)
    try:
        sid = (await sg.stub.OpenSession(open_req())).session_id
        req = ev(sid, 0, episode(setup, 1)[0])
        del req.chunk.shape[:]
        req.chunk.shape.extend([0, 2**62])
        req.chunk.data = b""
        assert await code_of(sg.stub.Evaluate(req)) == grpc.StatusCode.INVALID_ARGUMENT
        req.chunk.shape[:] = [0] * 40
        assert await code_of(sg.stub.Evaluate(req)) == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        await sg.close()


async def test_deeply_nested_calibration_is_failed_precondition_not_internal(setup):
    cal_dir = setup.root / "calibrations" / "deep"
    cal_dir.mkdir(parents=True)
    (cal_dir / "calibration.json").write_text("[" * 100_000 + "]" * 100_000)
    sg = await serve(setup)
    try:
        code = await code_of(sg.stub.OpenSession(open_req(calibration="deep")))
        assert code in (grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.INVALID_ARGUMENT)
    finally:
        await sg.close()


# --- item 11: the contract says what the service does ---------------------------------------------


def _comment_before(proto: str, field: str) -> str:
    """The // comment block right above the field declaration ``field``."""
    lines = (REPO / "proto" / "rewind" / "api" / "v1" / proto).read_text().splitlines()
    for i, line in enumerate(lines):
        if re.match(rf"\s*\S+ {field} = \d+;", line):
            block = []
            for prev in reversed(lines[:i]):
                if not prev.strip().startswith("//"):
                    break
                block.append(prev.strip()[2:].strip())
            return " ".join(reversed(block))
    raise AssertionError(f"{field} not in {proto}")


async def test_decision_contract_matches_behaviour(setup):
    sg = await serve(setup, default_deadline_ms=33)
    try:
        steps = episode(setup, 70, jump_at=40)
        sid = (await sg.stub.OpenSession(open_req())).session_id
        decisions = [(await sg.stub.Evaluate(ev(sid, t, s))).decision for t, s in enumerate(steps)]
    finally:
        await sg.close()
    respawns = [i for i, d in enumerate(decisions) if d.kind == types_pb2.DECISION_KIND_RESPAWN]
    assert len(respawns) > 1
    # The plan travels on the deciding step only; its rows follow as RESPAWN actions.
    assert [i for i, d in enumerate(decisions) if d.HasField("respawn")] == [respawns[0]]
    assert "only on the step that decides" in _comment_before("types.proto", "respawn")
    # TIDE is NaN at step 0 and on the trajectory rows after the deciding step.
    assert math.isnan(decisions[0].tide)
    assert all(math.isnan(decisions[i].tide) for i in respawns[1:])
    doc = _comment_before("types.proto", "tide")
    assert "NaN" in doc
    assert "step 0" in doc
    assert "respawn trajectory" in doc
    # deadline_ms = 0 and EvaluateRequest.step_index are documented.
    assert "0 means the service's default" in _comment_before("safeguard_service.proto", "deadline_ms")
    assert "ABORTED" in _comment_before("safeguard_service.proto", "step_index")
