"""The step path's Redis connection (services.safeguard.resp) against a real redis-server, and the
binary trace entry the Redis store appends every step."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import signal
import struct

import pytest

from services.safeguard.model import TraceEntry, TraceKind
from services.safeguard.resp import RespAddress, RespConnection, RespError, RespScript, RespUnavailable


def test_address_from_url() -> None:
    a = RespAddress.from_url("redis://user:p%40ss@db.example:6380/3")
    assert (a.host, a.port, a.db, a.username, a.password, a.tls) == (
        "db.example",
        6380,
        3,
        "user",
        "p@ss",
        False,
    )
    assert RespAddress.from_url("rediss://h/0").tls
    u = RespAddress.from_url("unix:///run/redis.sock?db=2")
    assert (u.path, u.db) == ("/run/redis.sock", 2)
    with pytest.raises(ValueError, match="not a redis URL"):
        RespAddress.from_url("http://h:1")


async def test_pipelined_calls_keep_their_replies_in_order(redis_server) -> None:
    conn = RespConnection(RespAddress.from_url(redis_server.url.replace("/0", "/1")), timeout_s=5)
    try:
        # Issued in one turn: they leave in one write and each caller gets its own reply.
        replies = await asyncio.gather(*(conn.call("INCRBY", "n", i) for i in range(1, 101)))
        assert replies == [i * (i + 1) // 2 for i in range(1, 101)]
        assert await conn.call("GET", "n") == b"5050"
        assert redis_server.client().get("n") is None  # SELECT 1 took effect: db 0 is untouched
        with pytest.raises(RespError, match="WRONGTYPE"):
            await conn.call("LPUSH", "n", "x")
        assert await conn.call("PING") == b"PONG"  # an error reply does not break the connection
    finally:
        await conn.close()


async def test_script_is_loaded_again_after_a_script_flush(redis_server) -> None:
    conn = RespConnection(RespAddress.from_url(redis_server.url), timeout_s=5)
    script = RespScript(conn, "return redis.call('INCRBY', KEYS[1], ARGV[1])")
    try:
        assert await script(["c"], [2]) == 2
        redis_server.client().script_flush()
        assert await script(["c"], [3]) == 5  # NOSCRIPT -> EVAL: run once, not twice
    finally:
        await conn.close()


async def test_a_stopped_redis_times_out_and_a_restarted_one_reconnects(redis_server) -> None:
    conn = RespConnection(RespAddress.from_url(redis_server.url), timeout_s=0.3)
    try:
        assert await conn.call("SET", "k", "v") == b"OK"
        assert redis_server.proc is not None
        redis_server.proc.send_signal(signal.SIGSTOP)
        try:
            with pytest.raises(RespUnavailable, match="did not answer"):
                await conn.call("GET", "k")
        finally:
            redis_server.proc.send_signal(signal.SIGCONT)
        # The late reply of the timed-out call is dropped; the next call gets its own.
        assert await conn.call("ECHO", "mine") == b"mine"
        redis_server.stop()
        with pytest.raises(RespUnavailable):
            await conn.call("GET", "k")
        redis_server.start()
        assert await conn.call("GET", "k") == b"v"  # persisted, and a fresh connection
    finally:
        await conn.close()


def test_binary_trace_entry_round_trips_and_json_entries_still_load() -> None:
    entry = TraceEntry(
        step_index=41, kind=TraceKind.RESPAWN, tide=math.inf, threshold=0.5, failing=True,
        similarities=(0.25, math.nan, -1.0), unix_ms=1_700_000_000_123, reason="respawn to \u00e9",
        detector="tide,change", progress_s=1.5, change=math.nan, respawn_slot=1,
        respawn_slot_name="grasp", respawn_steps=12, rung=2, event="respawn",
    )  # fmt: skip
    data = entry.to_bytes()
    back = TraceEntry.from_stored(data)
    for a, b in zip(
        (*back.similarities, back.tide, back.change),
        (*entry.similarities, entry.tide, entry.change),
        strict=True,
    ):
        assert a == b or (math.isnan(a) and math.isnan(b))
    assert (back.step_index, back.kind, back.reason, back.respawn_slot_name, back.event, back.rung) == (
        41, TraceKind.RESPAWN, "respawn to \u00e9", "grasp", "respawn", 2,
    )  # fmt: skip
    assert data[:1] != b"["  # not JSON
    # Entries written as JSON before the binary form still read back.
    old = TraceEntry.from_stored(entry.to_json().encode())
    assert (old.step_index, old.kind, old.reason, old.rung) == (41, TraceKind.RESPAWN, "respawn to \u00e9", 2)
    with pytest.raises(ValueError, match="length"):
        TraceEntry.from_stored(data[:-1])
    # The change score's gate (open, closed, unknown in entries written before it was kept).
    for steady in (True, False, None):
        kept = dataclasses.replace(entry, steady=steady)
        assert TraceEntry.from_stored(kept.to_bytes()).steady is steady
        assert TraceEntry.from_stored(kept.to_json().encode()).steady is steady


def test_the_grip_score_is_kept_and_entries_written_before_it_still_load() -> None:
    import struct

    entry = TraceEntry(
        step_index=7, kind=TraceKind.ACT, tide=0.1, threshold=0.5, failing=True, similarities=(0.5,),
        unix_ms=1_700_000_000_000, reason="gripper moved", detector="grip", progress_s=0.2, change=0.01,
        steady=True, grip=0.018,
    )  # fmt: skip
    assert TraceEntry.from_stored(entry.to_bytes()).grip == 0.018
    assert TraceEntry.from_stored(entry.to_json().encode()).grip == 0.018
    nan = dataclasses.replace(entry, grip=math.nan)
    assert math.isnan(TraceEntry.from_stored(nan.to_bytes()).grip)
    assert math.isnan(TraceEntry.from_stored(nan.to_json().encode()).grip)
    # A binary entry of the layout before the grip score (magic 0xB1): everything else reads
    # back, the grip score is unknown (NaN).
    texts = [t.encode() for t in (entry.reason, entry.detector, "", "")]
    head = struct.pack(
        "<BqBdd?qddiiiBHHHHH", 0xB1, 7, 1, 0.1, 0.5, True, 1_700_000_000_000, 0.2, 0.01, -2, 0, 0, 1, 1,
        *(len(t) for t in texts),
    )  # fmt: skip
    old = TraceEntry.from_stored(head + struct.pack("<f", 0.5) + b"".join(texts))
    assert (old.step_index, old.detector, old.change, old.steady, old.similarities) == (
        7, "grip", 0.01, True, (0.5,),
    )  # fmt: skip
    assert math.isnan(old.grip)
    # A JSON entry from before the grip score: 17 fields.
    fields = json.loads(entry.to_json())[:17]
    assert math.isnan(TraceEntry.from_stored(json.dumps(fields).encode()).grip)


# An entry as the Redis store appended it before the hold score was kept (magic 0xB2: grip, no
# hold), written by that code: TraceEntry(step_index=9, kind=ACT, tide=0.1, threshold=0.5,
# failing=False, similarities=(0.5, 0.25), unix_ms=1_700_000_000_000, detector="hold",
# progress_s=0.2, change=0.01, steady=True, grip=0.002, event="alarm").to_bytes().
_BEFORE_HOLD = bytes.fromhex(
    "b20900000000000000019a9999999999b93f000000000000e03f000068e5cf8b0100009a9999999999c93f7b14ae47"
    "e17a843ffca9f1d24d62603ffeffffff000000000000000001020000000400000005000000003f0000803e686f6c64"
    "616c61726d"
)


def test_the_hold_score_is_kept_and_entries_written_before_it_still_load() -> None:
    entry = TraceEntry(
        step_index=7, kind=TraceKind.ACT, tide=0.1, threshold=0.5, failing=True, similarities=(0.5,),
        unix_ms=1_700_000_000_000, reason="gripper closed", detector="hold", progress_s=0.2, change=0.01,
        steady=True, grip=0.018, hold=-0.004, scene=0.003,  # every score finite: == compares them
    )  # fmt: skip
    data = entry.to_bytes()
    back = TraceEntry.from_stored(data)
    assert (back.hold, back.grip) == (-0.004, 0.018)
    assert back == TraceEntry.from_stored(entry.to_json().encode()) == entry
    nan = dataclasses.replace(entry, hold=math.nan)
    assert math.isnan(TraceEntry.from_stored(nan.to_bytes()).hold)
    assert math.isnan(TraceEntry.from_stored(nan.to_json().encode()).hold)
    # A binary entry of the layout before the hold score (0xB2): everything else reads back,
    # the hold score is unknown (NaN).
    old = TraceEntry.from_stored(_BEFORE_HOLD)
    assert (old.step_index, old.kind, old.detector, old.event, old.steady, old.similarities) == (
        9, TraceKind.ACT, "hold", "alarm", True, (0.5, 0.25),
    )  # fmt: skip
    assert (old.tide, old.progress_s, old.change, old.grip) == (0.1, 0.2, 0.01, 0.002)
    assert math.isnan(old.hold)
    with pytest.raises(ValueError, match="length"):
        TraceEntry.from_stored(_BEFORE_HOLD[:-1])
    # The layout before the grip score (0xB1) still reads too, with neither score.
    texts = [t.encode() for t in (entry.reason, entry.detector, "", "")]
    head = struct.pack(
        "<BqBdd?qddiiiBHHHHH", 0xB1, 7, 1, 0.1, 0.5, True, 1_700_000_000_000, 0.2, 0.01, -2, 0, 0, 1, 1,
        *(len(t) for t in texts),
    )  # fmt: skip
    older = TraceEntry.from_stored(head + struct.pack("<f", 0.5) + b"".join(texts))
    assert (older.step_index, older.detector, older.change) == (7, "hold", 0.01)
    assert math.isnan(older.grip)
    assert math.isnan(older.hold)
    # JSON entries from before the hold score (18 fields: grip last) and before the grip score.
    fields = json.loads(entry.to_json())
    before = TraceEntry.from_stored(json.dumps(fields[:18]).encode())
    assert before.grip == 0.018
    assert math.isnan(before.hold)
    assert math.isnan(TraceEntry.from_stored(json.dumps(fields[:17]).encode()).hold)


# An entry as the Redis store appended it before the scene score was kept (magic 0xB3: grip and
# hold, no scene), written by that code: TraceEntry(step_index=9, kind=ACT, tide=0.1,
# threshold=0.5, failing=False, similarities=(0.5, 0.25), unix_ms=1_700_000_000_000,
# detector="scene", progress_s=0.2, change=0.01, steady=True, grip=0.002, hold=-0.02,
# event="alarm").to_bytes().
_BEFORE_SCENE = bytes.fromhex(
    "b30900000000000000019a9999999999b93f000000000000e03f000068e5cf8b0100009a9999999999c93f7b14ae47"
    "e17a843ffca9f1d24d62603f7b14ae47e17a94bffeffffff000000000000000001020000000500000005000000003f"
    "0000803e7363656e65616c61726d"
)


def test_the_scene_score_is_kept_and_entries_written_before_it_still_load() -> None:
    entry = TraceEntry(
        step_index=7, kind=TraceKind.ACT, tide=0.1, threshold=0.5, failing=True, similarities=(0.5,),
        unix_ms=1_700_000_000_000, reason="an object moved", detector="scene", progress_s=0.2, change=0.01,
        steady=True, grip=0.018, hold=-0.004, scene=0.057,
    )  # fmt: skip
    data = entry.to_bytes()
    assert data[0] == 0xB4
    back = TraceEntry.from_stored(data)
    assert (back.scene, back.hold, back.grip) == (0.057, -0.004, 0.018)
    assert back == TraceEntry.from_stored(entry.to_json().encode()) == entry
    for value in (math.nan, math.inf, 0.0):  # NaN: no scene this step or the one before
        kept = dataclasses.replace(entry, scene=value)
        for stored in (kept.to_bytes(), kept.to_json().encode()):
            got = TraceEntry.from_stored(stored).scene
            assert (math.isnan(got) and math.isnan(value)) or got == value
    # A binary entry of the layout before the scene score (0xB3): everything else reads back,
    # the scene score is unknown (NaN).
    old = TraceEntry.from_stored(_BEFORE_SCENE)
    assert (old.step_index, old.kind, old.detector, old.event, old.steady, old.similarities) == (
        9, TraceKind.ACT, "scene", "alarm", True, (0.5, 0.25),
    )  # fmt: skip
    assert (old.tide, old.progress_s, old.change, old.grip, old.hold) == (0.1, 0.2, 0.01, 0.002, -0.02)
    assert math.isnan(old.scene)
    with pytest.raises(ValueError, match="length"):
        TraceEntry.from_stored(_BEFORE_SCENE[:-1])
    with pytest.raises(ValueError, match="too short"):
        TraceEntry.from_stored(data[:20])
    # The older binary layouts read on, without the scene score as without the hold score.
    assert math.isnan(TraceEntry.from_stored(_BEFORE_HOLD).scene)
    texts = [t.encode() for t in (entry.reason, entry.detector, "", "")]
    head = struct.pack(
        "<BqBdd?qddiiiBHHHHH", 0xB1, 7, 1, 0.1, 0.5, True, 1_700_000_000_000, 0.2, 0.01, -2, 0, 0, 1, 1,
        *(len(t) for t in texts),
    )  # fmt: skip
    assert math.isnan(TraceEntry.from_stored(head + struct.pack("<f", 0.5) + b"".join(texts)).scene)
    # JSON entries from before the scene score (19 fields: hold last), and before the hold score.
    fields = json.loads(entry.to_json())
    assert len(fields) == 20
    before = TraceEntry.from_stored(json.dumps(fields[:19]).encode())
    assert (before.grip, before.hold) == (0.018, -0.004)
    assert math.isnan(before.scene)
    assert dataclasses.replace(before, scene=entry.scene) == entry  # (NaN never equals NaN)
    assert math.isnan(TraceEntry.from_stored(json.dumps(fields[:18]).encode()).scene)
