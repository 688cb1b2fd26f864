"""The history of completed sessions in both stores (memory, real Redis): closing keeps the record
and the full trace, filters, labels, retention by count and by age; and the safeguard's events
(one structured log line per alarm / respawn / fallback / hold, kept in the trace)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import time

import pytest
from svc_helpers import episode, local_setup

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.common.channel import aio_channel
from services.common.logging import JsonFormatter
from services.common.tensors import encode_tensor
from services.safeguard.model import (
    ArtifactPin,
    HistoryQuery,
    Label,
    SessionMeta,
    SessionMode,
    TraceEntry,
    TraceKind,
)
from services.safeguard.redis_store import RedisSessionStore
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings
from services.safeguard.store import Commit, MemorySessionStore, SessionNotFound, SessionStore

DIGEST = "de" * 32


def make_store(kind: str, redis_server, **kw) -> SessionStore:
    if kind == "memory":
        return MemorySessionStore(ttl_s=60, trace_length=5000, **kw)
    return RedisSessionStore(redis_server.url, ttl_s=60, trace_length=5000, timeout_s=2.0, **kw)


@pytest.fixture(params=["memory", "redis"])
def store_kind(request):
    return request.param


def meta(sid: str, robot: str = "arm-1", policy: str = "pp", cal: str = "cal") -> SessionMeta:
    return SessionMeta(
        session_id=sid, robot_id=robot, policy_id=policy, policy_digest=DIGEST,
        checkpoint_db=ArtifactPin("db", "1" * 64, "db"), calibration=ArtifactPin(cal, "2" * 64, cal),
        mode=SessionMode.GUARD, overrides=(("control_hz", 20.0),), created_unix_ms=int(time.time() * 1000),
        slot_names=("grasped", "placed"),
    )  # fmt: skip


async def run_session(store: SessionStore, m: SessionMeta, steps: int) -> None:
    rec = await store.create(m, b"")
    version, summary = rec.version, rec.summary
    for t in range(steps):
        summary = summary.after(failing=t == 3, respawn=t == 3, hold=False, tide=0.1 * t)
        entry = TraceEntry(
            t, TraceKind.RESPAWN if t == 3 else TraceKind.ACT, 0.1 * t, 0.25, t == 3, (0.5, 0.25), 1000 + t,
            detector="tide" if t == 3 else "", progress_s=t / 20, change=math.nan,
            respawn_slot=-1 if t == 3 else -2, respawn_slot_name="start" if t == 3 else "",
            respawn_steps=12 if t == 3 else 0, event="respawn" if t == 3 else "",
        )  # fmt: skip
        version = await store.commit(m.session_id, Commit(version, 1, None, summary, t, entry))


async def test_closing_keeps_record_and_full_trace_and_labels_filter(store_kind, redis_server):
    store = make_store(store_kind, redis_server)
    try:
        await run_session(store, meta("a" * 32), 1200)  # beyond the old 900-step trace
        await run_session(store, meta("b" * 32, robot="arm-2", cal="other"), 5)
        await run_session(store, meta("c" * 32), 5)  # stays live
        closed = await store.archive("a" * 32)
        assert closed.summary.steps == 1200
        await store.archive("b" * 32)
        assert [r.meta.session_id for r in await store.list_sessions()] == ["c" * 32]
        with pytest.raises(SessionNotFound):
            await store.load("a" * 32)
        with pytest.raises(SessionNotFound):
            await store.archive("a" * 32)

        done = await store.list_history(HistoryQuery())
        assert [r.meta.session_id for r in done] == ["b" * 32, "a" * 32]  # most recently closed first
        a = await store.history("a" * 32)
        assert a.summary.respawns == 1
        assert a.label is None
        assert a.outcome == "unlabelled"
        assert a.meta.slot_names == ("grasped", "placed")
        assert a.meta.control_hz == 20.0
        trace = await store.history_trace("a" * 32)
        assert [e.step_index for e in trace] == list(range(1200))
        e3 = trace[3]
        assert (e3.event, e3.respawn_slot_name, e3.respawn_steps, e3.detector) == (
            "respawn",
            "start",
            12,
            "tide",
        )
        assert e3.similarities == (0.5, 0.25)
        assert math.isnan(e3.change)
        assert e3.progress_s == pytest.approx(0.15)

        labelled = await store.set_label("a" * 32, Label.SUCCESS)
        assert labelled.label is Label.SUCCESS
        assert labelled.labelled_unix_ms > 0
        assert (await store.history("a" * 32)).label is Label.SUCCESS
        with pytest.raises(SessionNotFound):
            await store.set_label("c" * 32, Label.FAILURE)  # live, not completed

        async def q(**kw) -> list[str]:
            return [r.meta.session_id[0] for r in await store.list_history(HistoryQuery(**kw))]

        assert await q(robot_id="arm-2") == ["b"]
        assert await q(policy_id="pp") == ["b", "a"]
        assert await q(calibration="other") == ["b"]
        assert await q(calibration="2" * 64) == ["b", "a"]  # by version too
        assert await q(outcome="success") == ["a"]
        assert await q(outcome="unlabelled") == ["b"]
        assert await q(outcome="failure") == []
        assert await q(limit=1) == ["b"]
        t_a = a.closed_unix_ms
        assert "a" in await q(until_unix_ms=t_a)
        assert await q(since_unix_ms=t_a) == ["b", "a"]
        assert await q(since_unix_ms=t_a + 60_000) == []
        cleared = await store.set_label("a" * 32, None)
        assert cleared.label is None
        assert await q(outcome="success") == []
    finally:
        await store.close()


async def test_retention_by_count_and_by_age(store_kind, redis_server):
    store = make_store(store_kind, redis_server, history_max_sessions=2)
    try:
        for c in "xyz":
            await run_session(store, meta(c * 32), 3)
            await store.archive(c * 32)
        assert [r.meta.session_id[0] for r in await store.list_history(HistoryQuery())] == ["z", "y"]
        with pytest.raises(SessionNotFound):
            await store.history_trace("x" * 32)
    finally:
        await store.close()

    store = make_store(store_kind, redis_server, history_max_age_s=0.5, prefix="aged") if store_kind == "redis" else (
        make_store(store_kind, redis_server, history_max_age_s=0.5)
    )  # fmt: skip
    try:
        await run_session(store, meta("q" * 32), 3)
        await store.archive("q" * 32)
        assert len(await store.list_history(HistoryQuery())) == 1
        deadline = time.monotonic() + 30
        while await store.list_history(HistoryQuery()):  # wait on the condition: aged out
            assert time.monotonic() < deadline, "the history did not age out"
            await asyncio.sleep(0.05)
        with pytest.raises(SessionNotFound):
            await store.history("q" * 32)
    finally:
        await store.close()

    none = make_store(
        store_kind,
        redis_server,
        history_max_sessions=0,
        **({"prefix": "none"} if store_kind == "redis" else {}),
    )
    try:
        await run_session(none, meta("n" * 32), 3)
        assert (await none.archive("n" * 32)).summary.steps == 3
        assert await none.list_history(HistoryQuery()) == []
    finally:
        await none.close()


def test_retention_settings_are_validated():
    with pytest.raises(ValueError, match="history_max"):
        MemorySessionStore(ttl_s=1, trace_length=1, history_max_sessions=-1)
    with pytest.raises(ValueError, match="history_max"):
        MemorySessionStore(ttl_s=1, trace_length=1, history_max_age_s=0)
    with pytest.raises(ValueError, match="history_max_sessions"):
        SafeguardSettings(history_max_sessions=-1)


@pytest.mark.parametrize("state", ["memory", "redis"])
async def test_safeguard_logs_one_event_per_respawn_and_keeps_it_in_the_history(
    state, tmp_path, redis_server, caplog
):
    setup = local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)
    url = "memory://" if state == "memory" else redis_server.url
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, state_url=url))
    await server.start()
    caplog.set_level(logging.INFO, logger="services.safeguard.sessions")
    try:
        async with aio_channel(server.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            opened = await stub.OpenSession(
                sg_pb2.OpenSessionRequest(robot_id="arm-9", checkpoint_db="db", calibration="cal", mode=1)
            )
            sid = opened.session_id
            for t, (c, f, p) in enumerate(episode(setup, 70, jump_at=45)):
                await stub.Evaluate(
                    sg_pb2.EvaluateRequest(
                        session_id=sid, step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f),
                        proprio=encode_tensor(p),
                    )
                )  # fmt: skip
            await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid))
        store = server.manager.store
        rec = await store.history(sid)
        assert rec.summary.steps == 70
        assert rec.summary.respawns == 1
        assert rec.meta.slot_names == ("slot0", "slot1")
        trace = await store.history_trace(sid)
        assert len(trace) == 70
        respawns = [e for e in trace if e.event == "respawn"]
        assert len(respawns) == 1
        r = respawns[0]
        assert r.kind is TraceKind.RESPAWN
        assert r.detector == "tide"
        assert r.step_index >= 45
        assert r.respawn_slot == -1
        assert r.respawn_slot_name == "start"
        assert r.respawn_steps >= 1
        assert r.tide > r.threshold
        # the trajectory rows that follow are RESPAWN decisions without an event of their own
        follow = trace[r.step_index + 1 : r.step_index + r.respawn_steps]
        assert all(e.kind is TraceKind.RESPAWN and not e.event for e in follow)

        lines = [rec for rec in caplog.records if rec.getMessage().startswith("safeguard ")]
        assert [x.getMessage() for x in lines] == [f"safeguard {e.event}" for e in trace if e.event]
        logged = json.loads(
            JsonFormatter().format(lines[[e.event for e in trace if e.event].index("respawn")])
        )
        assert logged["session_id"] == sid
        assert logged["robot_id"] == "arm-9"
        assert logged["step"] == r.step_index
        assert logged["detector"] == "tide"
        assert logged["target_slot"] == -1
        assert logged["target_slot_name"] == "start"
        assert logged["trajectory_steps"] == r.respawn_steps
        assert logged["tide"] == pytest.approx(r.tide)
        assert logged["thresholds"]["tide"] == pytest.approx(r.threshold)
    finally:
        await server.stop(0)


def test_records_written_before_the_operator_view_still_load():
    old = TraceEntry.from_json('[4,2,0.3,0.25,true,[0.5,0.1],1234,"why","tide"]')
    assert (old.step_index, old.kind, old.detector, old.event, old.respawn_slot) == (
        4,
        TraceKind.RESPAWN,
        "tide",
        "",
        -2,
    )
    assert math.isnan(old.progress_s)
    assert old.steady is None  # unknown, so a fleet calibration of the change score leaves it out
    new = TraceEntry.from_json(old.to_json())
    assert new.to_json() == old.to_json()
    # Entries of the operator view, before the change score's gate was kept: 16 fields.
    view = TraceEntry.from_json('[4,1,0.3,0.25,false,[0.5],1234,"","",0.1,0.02,-2,"",0,0,""]')
    assert (view.change, view.steady) == (0.02, None)
    for steady in (True, False):
        e = TraceEntry.from_json(dataclasses.replace(view, steady=steady).to_json())
        assert e.steady is steady
    m = meta("m" * 32)
    doc = json.loads(m.to_json())
    del doc["slot_names"], doc["detectors"]
    back = SessionMeta.from_json(json.dumps(doc))
    assert back.slot_names == ()
    assert back.detectors == ()
    assert back.control_hz == 20.0
    with_inf = SessionMeta.from_json(dataclasses.replace(m, detectors=(("tide", math.inf),)).to_json())
    assert with_inf.detectors == (("tide", math.inf),)


@pytest.mark.parametrize(
    ("mode", "overrides", "jump_at", "expected"),
    [
        # monitor: a run of flagged steps is one alarm, the answer stays ACT
        (2, (), 45, [("alarm", "ACT", "")]),
        # no slot has peaked at step 3 and the policy is to hold: one hold event for the whole hold
        (1, (("respawn_target", "latest_peaked"), ("no_peak_policy", "hold")), 3, [("hold", "HOLD", "")]),
        # the ladder has no valid checkpoint yet: the start pose is its fallback
        (1, (("respawn_target", "ladder"),), 3, [("fallback", "RESPAWN", "start")]),
    ],
)
async def test_alarm_hold_and_fallback_events(mode, overrides, jump_at, expected, tmp_path, caplog):
    setup = local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root))
    await server.start()
    caplog.set_level(logging.INFO, logger="services.safeguard.sessions")
    try:
        async with aio_channel(server.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            opened = await stub.OpenSession(
                sg_pb2.OpenSessionRequest(
                    robot_id="arm", checkpoint_db="db", calibration="cal", mode=mode,
                    config_overrides=[sg_pb2.ConfigOverride(key=k, string_value=v) for k, v in overrides],
                )
            )  # fmt: skip
            sid = opened.session_id
            for t, (c, f, p) in enumerate(episode(setup, 80, jump_at=jump_at)):
                await stub.Evaluate(
                    sg_pb2.EvaluateRequest(
                        session_id=sid, step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f),
                        proprio=encode_tensor(p),
                    )
                )  # fmt: skip
            await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid))
        trace = await server.manager.store.history_trace(sid)
        events = [e for e in trace if e.event]
        assert [(e.event, e.kind.name, e.respawn_slot_name) for e in events] == expected
        assert events[0].step_index >= jump_at
        assert events[0].detector == "tide"
        assert sum(e.failing for e in trace) >= 1
        if expected[0][0] == "hold":
            assert sum(e.kind.name == "HOLD" for e in trace) > 1  # held for many steps, one event
        logged = [r for r in caplog.records if r.getMessage().startswith("safeguard ")]
        assert [r.getMessage() for r in logged] == [f"safeguard {e.event}" for e in events]
    finally:
        await server.stop(0)


async def test_the_memory_store_keeps_its_traces_out_of_the_garbage_collectors_walk():
    """A full collection walks every tracked object with the event loop stopped: 18 000 trace
    entries per session as objects made it pause for 100 ms and more (every robot late). The
    memory store keeps them packed (bytes, untracked) and gives back equal entries."""
    import gc

    store = MemorySessionStore(ttl_s=60, trace_length=5000)
    m = meta("gc-1")
    await run_session(store, m, 10)
    live = store._entries["gc-1"].trace
    assert len(live) == 10
    assert not any(gc.is_tracked(e) for e in live)
    entries = await store.trace("gc-1")
    assert [e.step_index for e in entries] == list(range(10))
    assert entries[3].detector == "tide"
    assert entries[3].respawn_slot_name == "start"
    assert entries[3].similarities == (0.5, 0.25)
    assert [e.step_index for e in await store.trace("gc-1", limit=3)] == [7, 8, 9]
    await store.archive("gc-1")
    done = store._history["gc-1"][1]
    assert not any(gc.is_tracked(e) for e in done)
    assert [e.step_index for e in await store.history_trace("gc-1")] == list(range(10))
