"""Where session state lives between steps: the contract and the embedded in-memory store.

Every step is committed with a compare-and-set on the session's ``version``: a writer states the
version it read, and the commit fails with `VersionConflict` (carrying the version found) when
another writer got there first, or when the store lost writes and went back in time. The caller
tells the two apart (found > expected: another replica advanced; found < expected or gone: lost
or stale state) and never acts on state it cannot vouch for. Abandoned sessions expire (TTL).

Closing a session moves it to the history (`archive`): its record and full trace stay readable,
an operator can label it, and retention drops the oldest beyond a count and those older than an
age. The live session is gone from the live listing in the same operation.

`services.safeguard.redis_store.RedisSessionStore` implements the same contract over Redis.
"""

from __future__ import annotations

import abc
import collections
import dataclasses
import time
from dataclasses import dataclass, field

from services.safeguard.model import (
    HistoryQuery,
    HistoryRecord,
    Label,
    SessionMeta,
    SessionSummary,
    StoredSession,
    TraceEntry,
)


class StoreError(Exception):
    """Base class of session-store failures."""


class SessionNotFound(StoreError):
    """No such session (never opened, closed, or expired)."""


class StoreUnavailable(StoreError):
    """The store cannot be reached or did not answer in time."""


class VersionConflict(StoreError):
    """The compare-and-set failed: ``found`` is the version in the store (None: the session is gone)."""

    def __init__(self, expected: int, found: int | None) -> None:
        super().__init__(f"expected session version {expected}, store has {found}")
        self.expected = expected
        self.found = found


@dataclass(frozen=True, slots=True)
class Commit:
    """One step's write.

    state: the core session's new ``to_bytes`` blob, or None to leave the stored state as it is
        (a HOLD that did not advance the core, or a store that does not hold state).
    trace: the decision to append to the session's trace (None: nothing to append).
    """

    expected_version: int
    epoch: int
    state: bytes | None
    summary: SessionSummary
    last_step: int
    trace: TraceEntry | None


def now_unix_ms() -> int:
    return time.time_ns() // 1_000_000


class SessionStore(abc.ABC):
    """Async session store. Every method may raise `StoreUnavailable`."""

    #: True when the store keeps the core state blob (another process can resume a session from it).
    holds_state: bool
    #: True when commits travel to a server and the commits issued in one event-loop turn share
    #: one round trip (Redis): a batch of steps then runs its items concurrently.
    pipelines_commits: bool = False

    @abc.abstractmethod
    async def create(self, meta: SessionMeta, state: bytes, *, epoch: int = 1) -> StoredSession:
        """Store a new session at version 1; raises `VersionConflict` if the id exists."""

    @abc.abstractmethod
    async def load(self, session_id: str) -> StoredSession:
        """Raises `SessionNotFound`."""

    @abc.abstractmethod
    async def commit(self, session_id: str, commit: Commit) -> int:
        """Compare-and-set one step; returns the new version, raises `VersionConflict`."""

    @abc.abstractmethod
    async def delete(self, session_id: str) -> StoredSession:
        """Remove a session and its trace, returning its last record; raises `SessionNotFound`."""

    @abc.abstractmethod
    async def list_sessions(self, limit: int = 100) -> list[StoredSession]:
        """Live sessions, newest first (``state`` left empty)."""

    @abc.abstractmethod
    async def trace(self, session_id: str, limit: int = 1000) -> list[TraceEntry]:
        """The last ``limit`` decisions, oldest first; raises `SessionNotFound`."""

    @abc.abstractmethod
    async def archive(self, session_id: str) -> StoredSession:
        """Close a session into the history (record and trace kept, state dropped), returning its
        last record; raises `SessionNotFound`. With history retention 0 it is simply deleted."""

    @abc.abstractmethod
    async def list_history(self, query: HistoryQuery) -> list[HistoryRecord]:
        """Completed sessions matching ``query``, most recently closed first."""

    @abc.abstractmethod
    async def history(self, session_id: str) -> HistoryRecord:
        """A completed session; raises `SessionNotFound`."""

    @abc.abstractmethod
    async def history_trace(self, session_id: str, limit: int = 100_000) -> list[TraceEntry]:
        """A completed session's trace (its last ``limit`` steps), oldest first; raises `SessionNotFound`."""

    @abc.abstractmethod
    async def set_label(self, session_id: str, label: Label | None) -> HistoryRecord:
        """Label a completed session (None clears the label); raises `SessionNotFound`."""

    @abc.abstractmethod
    async def ping(self) -> None:
        """Raises `StoreUnavailable` when the store cannot serve."""

    async def close(self) -> None:  # noqa: B027 - nothing to release by default
        """Release connections."""


@dataclass(slots=True)
class _Entry:
    meta: SessionMeta
    version: int
    epoch: int
    state: bytes
    summary: SessionSummary
    last_step: int
    updated_unix_ms: int
    expires_at: float
    # Packed (`TraceEntry.to_bytes`): bytes are not tracked by the garbage collector, so a full
    # collection does not walk 18 000 entries per session (a pause of 100 ms and more, every
    # robot late, when they were objects).
    trace: collections.deque[bytes] = field(default_factory=collections.deque)

    def record(self, *, with_state: bool = True) -> StoredSession:
        return StoredSession(
            meta=self.meta,
            version=self.version,
            epoch=self.epoch,
            state=self.state if with_state else b"",
            summary=self.summary,
            last_step=self.last_step,
            updated_unix_ms=self.updated_unix_ms,
        )


class MemorySessionStore(SessionStore):
    """The embedded default: one process, no dependencies.

    It does not hold the core state (``holds_state`` is False): the safeguard keeps its live
    sessions in memory anyway, and serializing them every step would only cost time. A restart
    therefore loses sessions; use Redis where that matters.
    """

    holds_state = False

    def __init__(
        self,
        *,
        ttl_s: float,
        trace_length: int,
        history_max_sessions: int = 1000,
        history_max_age_s: float | None = None,
    ) -> None:
        if ttl_s <= 0 or trace_length < 1:
            raise ValueError("ttl_s must be > 0 and trace_length >= 1")
        check_retention(history_max_sessions, history_max_age_s)
        self._ttl_s = ttl_s
        self._trace_length = trace_length
        self._entries: dict[str, _Entry] = {}
        self._history_max = history_max_sessions
        self._history_age_ms = None if history_max_age_s is None else int(history_max_age_s * 1000)
        # Insertion order is closing order: the oldest first.
        self._history: dict[str, tuple[HistoryRecord, list[bytes]]] = {}

    def _live(self, session_id: str) -> _Entry:
        entry = self._entries.get(session_id)
        if entry is None:
            raise SessionNotFound(session_id)
        if entry.expires_at <= time.monotonic():
            del self._entries[session_id]
            raise SessionNotFound(session_id)
        return entry

    def _sweep(self) -> None:
        now = time.monotonic()
        for sid in [sid for sid, e in self._entries.items() if e.expires_at <= now]:
            del self._entries[sid]

    async def create(self, meta: SessionMeta, state: bytes, *, epoch: int = 1) -> StoredSession:
        self._sweep()
        if meta.session_id in self._entries:
            raise VersionConflict(0, self._entries[meta.session_id].version)
        entry = _Entry(
            meta=meta,
            version=1,
            epoch=epoch,
            state=state,
            summary=SessionSummary(),
            last_step=-1,
            updated_unix_ms=now_unix_ms(),
            expires_at=time.monotonic() + self._ttl_s,
            trace=collections.deque(maxlen=self._trace_length),
        )
        self._entries[meta.session_id] = entry
        return entry.record()

    async def load(self, session_id: str) -> StoredSession:
        return self._live(session_id).record()

    async def commit(self, session_id: str, commit: Commit) -> int:
        try:
            entry = self._live(session_id)
        except SessionNotFound:
            raise VersionConflict(commit.expected_version, None) from None
        if entry.version != commit.expected_version:
            raise VersionConflict(commit.expected_version, entry.version)
        entry.version += 1
        entry.epoch = commit.epoch
        if commit.state is not None:
            entry.state = commit.state
        entry.summary = commit.summary
        entry.last_step = commit.last_step
        entry.updated_unix_ms = now_unix_ms()
        entry.expires_at = time.monotonic() + self._ttl_s
        if commit.trace is not None:
            entry.trace.append(commit.trace.to_bytes())
        return entry.version

    async def delete(self, session_id: str) -> StoredSession:
        entry = self._live(session_id)
        del self._entries[session_id]
        return entry.record()

    async def list_sessions(self, limit: int = 100) -> list[StoredSession]:
        self._sweep()
        entries = sorted(self._entries.values(), key=lambda e: e.meta.created_unix_ms, reverse=True)
        return [e.record(with_state=False) for e in entries[:limit]]

    async def trace(self, session_id: str, limit: int = 1000) -> list[TraceEntry]:
        return _unpack(self._live(session_id).trace, limit)

    def _prune_history(self) -> None:
        if self._history_age_ms is not None:
            horizon = now_unix_ms() - self._history_age_ms
            for sid in [sid for sid, (rec, _) in self._history.items() if rec.closed_unix_ms < horizon]:
                del self._history[sid]
        while len(self._history) > self._history_max:
            del self._history[next(iter(self._history))]

    async def archive(self, session_id: str) -> StoredSession:
        entry = self._live(session_id)
        del self._entries[session_id]
        rec = entry.record(with_state=False)
        if self._history_max > 0:
            done = HistoryRecord(rec.meta, rec.summary, rec.epoch, rec.last_step, now_unix_ms())
            self._history[session_id] = (done, list(entry.trace))
            self._prune_history()
        return rec

    def _done(self, session_id: str) -> tuple[HistoryRecord, list[bytes]]:
        self._prune_history()
        found = self._history.get(session_id)
        if found is None:
            raise SessionNotFound(session_id)
        return found

    async def list_history(self, query: HistoryQuery) -> list[HistoryRecord]:
        self._prune_history()
        out: list[HistoryRecord] = []
        for rec, _ in reversed(self._history.values()):
            if query.matches(rec):
                out.append(rec)
                if len(out) >= query.limit:
                    break
        return out

    async def history(self, session_id: str) -> HistoryRecord:
        return self._done(session_id)[0]

    async def history_trace(self, session_id: str, limit: int = 100_000) -> list[TraceEntry]:
        return _unpack(self._done(session_id)[1], limit)

    async def set_label(self, session_id: str, label: Label | None) -> HistoryRecord:
        rec, trace = self._done(session_id)
        rec = dataclasses.replace(rec, label=label, labelled_unix_ms=now_unix_ms() if label else 0)
        self._history[session_id] = (rec, trace)
        return rec

    async def ping(self) -> None:
        return None


def _unpack(packed: collections.deque[bytes] | list[bytes], limit: int) -> list[TraceEntry]:
    """The last ``limit`` packed trace entries, oldest first (as the stores always sliced)."""
    items = list(packed)
    return [TraceEntry.from_stored(b) for b in (items[-limit:] if limit < len(items) else items)]


def check_retention(max_sessions: int, max_age_s: float | None) -> None:
    if max_sessions < 0 or (max_age_s is not None and not max_age_s > 0):
        raise ValueError("history_max_sessions must be >= 0 and history_max_age_s > 0 (or None)")
