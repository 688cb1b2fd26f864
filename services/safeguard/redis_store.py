"""The session store over Redis: one hash + one trace list per session, compare-and-set in Lua.

Layout (both keys share the ``{session_id}`` hash tag, so one script touches one Cluster slot):

    <prefix>:s:{<id>}        hash: meta (JSON), version, epoch, state (core blob), steps, alarms,
                             respawns, holds, max_tide, last_step, updated_ms
    <prefix>:s:{<id>}:trace  list of TraceEntry.to_bytes (JSON in records written before), capped
    <prefix>:sessions        sorted set id -> created ms (listing only; members whose hash
                             expired are dropped when listed, and a window of the oldest on
                             every create, so abandoned sessions leave nothing behind)
    <prefix>:h:{<id>}        hash of a completed session: meta, epoch, the summary fields,
                             last_step, closed_ms, label, labelled_ms (no state)
    <prefix>:h:{<id>}:trace  its trace (the live list, renamed on close)
    <prefix>:history         sorted set id -> closed ms; retention trims it (count, age) and the
                             history keys expire after the age limit

A commit is one EVALSHA round trip: check ``version``, write the step, bump ``version``, refresh
both TTLs. It travels over the store's own pipelining connection (`services.safeguard.resp`):
the commits of all sessions issued in one event-loop turn leave in one write. Nothing on the step
path is JSON: the state is the core's binary blob, the trace entry a packed struct; the meta
(JSON) is written once, at open. Redis replication is asynchronous, so a failover can lose acknowledged writes; the
version check makes that visible to the writer (the store went back in time) instead of letting it
act on an old state. Timeouts are short and there are no client-side retries: a step that cannot
reach the store must become a HOLD within its deadline, not wait for a reconnect.
"""

from __future__ import annotations

import math
from typing import Any

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import RedisError
from redis.exceptions import TimeoutError as RedisTimeoutError

from services.safeguard.model import (
    HistoryQuery,
    HistoryRecord,
    Label,
    SessionMeta,
    SessionSummary,
    StoredSession,
    TraceEntry,
)
from services.safeguard.resp import RespAddress, RespConnection, RespError, RespScript, RespUnavailable
from services.safeguard.store import (
    Commit,
    SessionNotFound,
    SessionStore,
    StoreUnavailable,
    VersionConflict,
    check_retention,
    now_unix_ms,
)

# KEYS: hash, trace. ARGV: expected version, ttl ms, epoch, has_state, state, steps, alarms,
# respawns, holds, max_tide, last_step, updated_ms, trace entry ('' = none), trace cap.
_COMMIT = """
local cur = redis.call('HGET', KEYS[1], 'version')
if not cur then return {2, 0} end
cur = tonumber(cur)
if cur ~= tonumber(ARGV[1]) then return {1, cur} end
local v = cur + 1
redis.call('HSET', KEYS[1], 'version', v, 'epoch', ARGV[3], 'steps', ARGV[6], 'alarms', ARGV[7],
  'respawns', ARGV[8], 'holds', ARGV[9], 'max_tide', ARGV[10], 'last_step', ARGV[11],
  'updated_ms', ARGV[12])
if ARGV[4] == '1' then redis.call('HSET', KEYS[1], 'state', ARGV[5]) end
redis.call('PEXPIRE', KEYS[1], ARGV[2])
if ARGV[13] ~= '' then
  redis.call('RPUSH', KEYS[2], ARGV[13])
  redis.call('LTRIM', KEYS[2], -tonumber(ARGV[14]), -1)
end
redis.call('PEXPIRE', KEYS[2], ARGV[2])
return {0, v}
"""

# KEYS: hash, trace. ARGV: ttl ms, meta, epoch, state, now ms. Refuses to overwrite.
_CREATE = """
if redis.call('EXISTS', KEYS[1]) == 1 then return tonumber(redis.call('HGET', KEYS[1], 'version') or '0') end
redis.call('DEL', KEYS[2])
redis.call('HSET', KEYS[1], 'meta', ARGV[2], 'version', 1, 'epoch', ARGV[3], 'state', ARGV[4],
  'steps', 0, 'alarms', 0, 'respawns', 0, 'holds', 0, 'max_tide', '0', 'last_step', -1,
  'updated_ms', ARGV[5])
redis.call('PEXPIRE', KEYS[1], ARGV[1])
return -1
"""

_PRUNE_WINDOW = 64  # index members checked per create
# KEYS: live hash, live trace, history hash, history trace. ARGV: closed ms, keep ('1'/'0'),
# history ttl ms ('0': none). Returns the live fields (as HMGET _FIELDS + _FIELDS_TAIL) or nil.
_ARCHIVE = """
local v = redis.call('HMGET', KEYS[1], 'meta', 'version', 'epoch', 'steps', 'alarms', 'respawns',
  'holds', 'max_tide', 'last_step', 'updated_ms')
if not v[1] or not v[2] then return false end
redis.call('DEL', KEYS[1])
if ARGV[2] ~= '1' then
  redis.call('DEL', KEYS[2])
  return v
end
redis.call('DEL', KEYS[3], KEYS[4])
redis.call('HSET', KEYS[3], 'meta', v[1], 'epoch', v[3] or '1', 'steps', v[4] or '0', 'alarms', v[5] or '0',
  'respawns', v[6] or '0', 'holds', v[7] or '0', 'max_tide', v[8] or '0', 'last_step', v[9] or '-1',
  'closed_ms', ARGV[1], 'label', '', 'labelled_ms', 0)
if redis.call('EXISTS', KEYS[2]) == 1 then redis.call('RENAME', KEYS[2], KEYS[4]) end
if tonumber(ARGV[3]) > 0 then
  redis.call('PEXPIRE', KEYS[3], ARGV[3])
  redis.call('PEXPIRE', KEYS[4], ARGV[3])
else
  redis.call('PERSIST', KEYS[4])
end
return v
"""

# KEYS: history hash. ARGV: label ('' clears), labelled ms. 0: no such session.
_LABEL = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[1], 'label', ARGV[1], 'labelled_ms', ARGV[2])
return 1
"""

_HISTORY_FIELDS = (
    b"meta", b"epoch", b"steps", b"alarms", b"respawns", b"holds", b"max_tide", b"last_step",
    b"closed_ms", b"label", b"labelled_ms",
)  # fmt: skip

_FIELDS = (b"meta", b"version", b"epoch", b"steps", b"alarms", b"respawns", b"holds", b"max_tide")
_FIELDS_TAIL = (b"last_step", b"updated_ms")


class RedisSessionStore(SessionStore):
    """`SessionStore` over Redis (``redis://host:port/db``); see the module docstring."""

    holds_state = True
    pipelines_commits = True

    def __init__(
        self,
        url: str,
        *,
        ttl_s: float,
        trace_length: int,
        timeout_s: float = 0.25,
        prefix: str = "rewind",
        history_max_sessions: int = 1000,
        history_max_age_s: float | None = None,
    ) -> None:
        if ttl_s <= 0 or trace_length < 1 or timeout_s <= 0:
            raise ValueError("ttl_s and timeout_s must be > 0, trace_length >= 1")
        check_retention(history_max_sessions, history_max_age_s)
        self._history_max = history_max_sessions
        self._history_age_ms = 0 if history_max_age_s is None else int(history_max_age_s * 1000)
        self._history_index = f"{prefix}:history"
        self._client: aioredis.Redis = aioredis.Redis.from_url(
            url,
            socket_timeout=timeout_s,
            socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 0),
            decode_responses=False,
        )
        self._ttl_ms = int(ttl_s * 1000)
        self._trace_length = trace_length
        self._prefix = prefix
        self._index = f"{prefix}:sessions"
        # The step path (commit, and load when a session must be resumed) goes over its own
        # pipelining connection (services.safeguard.resp); the rest over redis-py.
        self._fast = RespConnection(RespAddress.from_url(url), timeout_s=timeout_s)
        self._commit = RespScript(self._fast, _COMMIT)
        self._create = self._client.register_script(_CREATE)
        self._prune_after = "-inf"  # where the next index window starts (a score, exclusive)
        self._archive = self._client.register_script(_ARCHIVE)
        self._label = self._client.register_script(_LABEL)

    def _keys(self, session_id: str) -> tuple[str, str]:
        h = f"{self._prefix}:s:{{{session_id}}}"
        return h, f"{h}:trace"

    def _history_keys(self, session_id: str) -> tuple[str, str]:
        h = f"{self._prefix}:h:{{{session_id}}}"
        return h, f"{h}:trace"

    async def _call(self, coro: Any) -> Any:
        try:
            return await coro
        except (RedisConnectionError, RedisTimeoutError, OSError) as exc:
            raise StoreUnavailable(f"redis unreachable: {exc}") from exc
        except RedisError as exc:
            raise StoreUnavailable(f"redis error: {exc}") from exc

    async def _fast_call(self, coro: Any) -> Any:
        try:
            return await coro
        except RespUnavailable as exc:
            raise StoreUnavailable(str(exc)) from exc
        except RespError as exc:
            raise StoreUnavailable(f"redis error: {exc}") from exc

    async def create(self, meta: SessionMeta, state: bytes, *, epoch: int = 1) -> StoredSession:
        h, t = self._keys(meta.session_id)
        now = now_unix_ms()
        found = int(
            await self._call(
                self._create(keys=[h, t], args=[self._ttl_ms, meta.to_json(), epoch, state, now])
            )
        )
        if found >= 0:
            raise VersionConflict(0, found)
        await self._call(self._client.zadd(self._index, {meta.session_id: meta.created_unix_ms}))
        await self._prune_index()
        return StoredSession(meta, 1, epoch, state, SessionSummary(), -1, now)

    async def _prune_index(self) -> None:
        """Drop index members whose session expired, one window of the index per call, wrapping
        around: the index is a plain sorted set, which Redis does not expire member by member."""
        rows = await self._call(
            self._client.zrangebyscore(
                self._index, self._prune_after, "+inf", start=0, num=_PRUNE_WINDOW, withscores=True
            )
        )
        self._prune_after = "-inf" if len(rows) < _PRUNE_WINDOW else f"({rows[-1][1]!r}"
        if not rows:
            return
        async with self._client.pipeline(transaction=False) as pipe:
            for sid, _ in rows:
                pipe.exists(self._keys(sid.decode())[0])
            exists = await self._call(pipe.execute())
        gone = [sid for (sid, _), e in zip(rows, exists, strict=True) if not e]
        if gone:
            await self._call(self._client.zrem(self._index, *gone))

    @staticmethod
    def _record(values: list[bytes | None], state: bytes) -> StoredSession:
        meta, version, epoch, steps, alarms, respawns, holds, max_tide, last_step, updated = values
        if meta is None or version is None:
            raise StoreUnavailable("session hash without meta/version: not written by this store")
        return StoredSession(
            meta=SessionMeta.from_json(meta),
            version=int(version),
            epoch=int(epoch or 1),
            state=state,
            summary=_summary(steps, alarms, respawns, holds, max_tide),
            last_step=int(last_step if last_step is not None else -1),
            updated_unix_ms=int(updated or 0),
        )

    async def load(self, session_id: str) -> StoredSession:
        h, _ = self._keys(session_id)
        values = await self._fast_call(self._fast.call("HMGET", h, *_FIELDS, *_FIELDS_TAIL, b"state"))
        if values[0] is None or values[1] is None:
            raise SessionNotFound(session_id)
        return self._record(values[:-1], values[-1] or b"")

    async def commit(self, session_id: str, commit: Commit) -> int:
        h, t = self._keys(session_id)
        s = commit.summary
        max_tide = s.max_tide if math.isfinite(s.max_tide) else 0.0
        status, value = await self._fast_call(
            self._commit(
                keys=[h, t],
                args=[
                    commit.expected_version,
                    self._ttl_ms,
                    commit.epoch,
                    b"0" if commit.state is None else b"1",
                    commit.state or b"",
                    s.steps,
                    s.alarms,
                    s.respawns,
                    s.holds,
                    repr(max_tide),
                    commit.last_step,
                    now_unix_ms(),
                    b"" if commit.trace is None else commit.trace.to_bytes(),
                    self._trace_length,
                ],
            )
        )
        if int(status) == 0:
            return int(value)
        raise VersionConflict(commit.expected_version, int(value) if int(status) == 1 else None)

    async def delete(self, session_id: str) -> StoredSession:
        h, t = self._keys(session_id)
        async with self._client.pipeline(transaction=True) as pipe:
            pipe.hmget(h, [*_FIELDS, *_FIELDS_TAIL])
            pipe.delete(h, t)
            values, _ = await self._call(pipe.execute())
        await self._call(self._client.zrem(self._index, session_id))
        if values[0] is None or values[1] is None:
            raise SessionNotFound(session_id)
        return self._record(values, b"")

    async def list_sessions(self, limit: int = 100) -> list[StoredSession]:
        ids = await self._call(self._client.zrevrange(self._index, 0, max(limit, 1) - 1))
        if not ids:
            return []
        async with self._client.pipeline(transaction=False) as pipe:
            for sid in ids:
                pipe.hmget(self._keys(sid.decode())[0], [*_FIELDS, *_FIELDS_TAIL])
            rows = await self._call(pipe.execute())
        out, gone = [], []
        for sid, values in zip(ids, rows, strict=True):
            if values[0] is None or values[1] is None:
                gone.append(sid)
            else:
                out.append(self._record(values, b""))
        if gone:
            await self._call(self._client.zrem(self._index, *gone))
        return out

    async def trace(self, session_id: str, limit: int = 1000) -> list[TraceEntry]:
        return await self._read_trace(session_id, *self._keys(session_id), limit)

    async def _read_trace(self, session_id: str, record: str, trace: str, limit: int) -> list[TraceEntry]:
        """The last ``limit`` entries of a trace list, if its record (live or history) exists."""
        async with self._client.pipeline(transaction=False) as pipe:
            pipe.exists(record)
            pipe.lrange(trace, -max(limit, 1), -1)
            exists, items = await self._call(pipe.execute())
        if not exists:
            raise SessionNotFound(session_id)
        return [TraceEntry.from_stored(x) for x in items]

    async def archive(self, session_id: str) -> StoredSession:
        h, t = self._keys(session_id)
        hh, ht = self._history_keys(session_id)
        now = now_unix_ms()
        keep = self._history_max > 0
        values = await self._call(
            self._archive(keys=[h, t, hh, ht], args=[now, "1" if keep else "0", self._history_age_ms])
        )
        await self._call(self._client.zrem(self._index, session_id))
        if not values:
            raise SessionNotFound(session_id)
        if keep:
            await self._call(self._client.zadd(self._history_index, {session_id: now}))
            await self._prune_history(now)
        return self._record(list(values), b"")

    async def _prune_history(self, now_ms: int) -> None:
        drop: list[bytes] = []
        if self._history_age_ms:
            drop += await self._call(
                self._client.zrangebyscore(self._history_index, "-inf", f"({now_ms - self._history_age_ms}")
            )
        excess = (
            int(await self._call(self._client.zcard(self._history_index))) - len(drop) - self._history_max
        )
        if excess > 0:
            oldest = await self._call(self._client.zrange(self._history_index, 0, excess + len(drop) - 1))
            drop += [sid for sid in oldest if sid not in drop]
        if not drop:
            return
        async with self._client.pipeline(transaction=False) as pipe:
            for sid in drop:
                pipe.delete(*self._history_keys(sid.decode()))
            pipe.zrem(self._history_index, *drop)
            await self._call(pipe.execute())

    @staticmethod
    def _history_record(values: list[bytes | None]) -> HistoryRecord:
        meta, epoch, steps, alarms, respawns, holds, max_tide, last_step, closed, label, labelled = values
        if meta is None or closed is None:
            raise StoreUnavailable("history hash without meta/closed_ms: not written by this store")
        return HistoryRecord(
            meta=SessionMeta.from_json(meta),
            summary=_summary(steps, alarms, respawns, holds, max_tide),
            epoch=int(epoch or 1),
            last_step=int(last_step if last_step is not None else -1),
            closed_unix_ms=int(closed),
            label=Label(label.decode()) if label else None,
            labelled_unix_ms=int(labelled or 0),
        )

    async def list_history(self, query: HistoryQuery) -> list[HistoryRecord]:
        if self._history_age_ms:
            await self._prune_history(now_unix_ms())
        hi = "+inf" if query.until_unix_ms is None else query.until_unix_ms
        lo = "-inf" if query.since_unix_ms is None else query.since_unix_ms
        ids = await self._call(self._client.zrevrangebyscore(self._history_index, hi, lo))
        out: list[HistoryRecord] = []
        gone: list[bytes] = []
        for start in range(0, len(ids), 200):
            batch = ids[start : start + 200]
            async with self._client.pipeline(transaction=False) as pipe:
                for sid in batch:
                    pipe.hmget(self._history_keys(sid.decode())[0], list(_HISTORY_FIELDS))
                rows = await self._call(pipe.execute())
            for sid, values in zip(batch, rows, strict=True):
                if values[0] is None:
                    gone.append(sid)
                    continue
                rec = self._history_record(values)
                if query.matches(rec):
                    out.append(rec)
                    if len(out) >= query.limit:
                        break
            if len(out) >= query.limit:
                break
        if gone:
            await self._call(self._client.zrem(self._history_index, *gone))
        return out

    async def history(self, session_id: str) -> HistoryRecord:
        hh, _ = self._history_keys(session_id)
        values = await self._call(self._client.hmget(hh, list(_HISTORY_FIELDS)))
        if values[0] is None:
            raise SessionNotFound(session_id)
        return self._history_record(values)

    async def history_trace(self, session_id: str, limit: int = 100_000) -> list[TraceEntry]:
        return await self._read_trace(session_id, *self._history_keys(session_id), limit)

    async def set_label(self, session_id: str, label: Label | None) -> HistoryRecord:
        hh, _ = self._history_keys(session_id)
        args: list[str | int] = ["", 0] if label is None else [label.value, now_unix_ms()]
        if not int(await self._call(self._label(keys=[hh], args=args))):
            raise SessionNotFound(session_id)
        return await self.history(session_id)

    async def ping(self) -> None:
        await self._call(self._client.ping())

    async def close(self) -> None:
        await self._fast.close()
        await self._client.aclose()


def _summary(
    steps: bytes | None,
    alarms: bytes | None,
    respawns: bytes | None,
    holds: bytes | None,
    max_tide: bytes | None,
) -> SessionSummary:
    """The summary fields as both the live and the history hashes keep them (absent: zero)."""
    return SessionSummary(
        steps=int(steps or 0),
        alarms=int(alarms or 0),
        respawns=int(respawns or 0),
        holds=int(holds or 0),
        max_tide=float(max_tide or 0.0),
    )
