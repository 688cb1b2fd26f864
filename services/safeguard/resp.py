"""A small pipelining Redis connection for the step path (RESP2 over one asyncio connection).

Why not redis-py for this: its asyncio client spends about 200 us of Python per command (a
connection taken from and returned to a pool, the command packed and the reply parsed a layer at
a time), which was most of the safeguard's CPU per decision with the Redis store. Here a command
is packed and its reply parsed by hiredis (C), and every command issued in one event-loop turn
leaves in one write: with many robots the step commits of a turn share one round trip.

Replies come back in order; a caller that timed out leaves its reply to be read and dropped, so
the replies of the others stay aligned. A lost connection fails every waiting call and the next
call reconnects (once, within the timeout: no retries, a step that cannot reach the store must
become a HOLD within its deadline).
"""

from __future__ import annotations

import asyncio
import collections
import hashlib
import ssl as ssl_module
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast
from urllib.parse import unquote, urlsplit

import hiredis

# hiredis's stubs type the argument as a one-element tuple; it takes any number of arguments.
_pack = cast(Callable[[tuple[Any, ...]], bytes], hiredis.pack_command)


class RespError(Exception):
    """Redis answered with an error reply (a bug or a misconfigured server, not a lost store)."""


class RespUnavailable(Exception):
    """The connection failed, closed, or a reply did not come in time."""


@dataclass(frozen=True, slots=True)
class RespAddress:
    """Where to connect: TCP host/port (optionally TLS) or a unix socket path, db, credentials."""

    host: str = "127.0.0.1"
    port: int = 6379
    path: str | None = None
    db: int = 0
    username: str | None = None
    password: str | None = None
    tls: bool = False

    @classmethod
    def from_url(cls, url: str) -> RespAddress:
        """``redis://[user:pass@]host:port/db``, ``rediss://...`` (TLS) or ``unix:///path?db=N``."""
        parts = urlsplit(url)
        user = unquote(parts.username) if parts.username else None
        password = unquote(parts.password) if parts.password else None
        query = dict(q.split("=", 1) for q in parts.query.split("&") if "=" in q)
        if parts.scheme == "unix":
            return cls(path=parts.path, db=int(query.get("db", 0)), username=user, password=password)
        if parts.scheme not in ("redis", "rediss"):
            raise ValueError(f"not a redis URL: {url!r}")
        db = parts.path.lstrip("/") or query.get("db", "0")
        return cls(
            host=parts.hostname or "127.0.0.1",
            port=parts.port or 6379,
            db=int(db),
            username=user,
            password=password,
            tls=parts.scheme == "rediss",
        )


class _Pipe(asyncio.Protocol):
    """One connection: commands queued in a turn go out in one write, replies fill the futures
    in order."""

    def __init__(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        self._loop = loop
        self._timeout_s = timeout_s
        self._reader = hiredis.Reader()
        self._waiting: collections.deque[asyncio.Future[Any]] = collections.deque()
        # When each waiting command was sent (monotonic s), in the same order.
        self._sent: collections.deque[float] = collections.deque()
        self._watchdog: asyncio.TimerHandle | None = None
        self._out: list[bytes] = []
        self._transport: asyncio.Transport | None = None
        self.closed = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._transport = transport

    def data_received(self, data: bytes) -> None:
        reader = self._reader
        reader.feed(data)
        waiting = self._waiting
        while True:
            try:
                reply = reader.gets()
            except hiredis.ProtocolError as exc:
                self._fail(RespUnavailable(f"redis protocol error: {exc}"))
                if self._transport is not None:
                    self._transport.abort()
                return
            if reply is False or not waiting:  # (a reply nobody waits for: the pipe failed)
                return
            fut = waiting.popleft()
            self._sent.popleft()
            if not fut.done():  # a caller that timed out is gone: its reply is dropped
                fut.set_result(reply)

    def connection_lost(self, exc: Exception | None) -> None:
        self._fail(RespUnavailable(f"redis connection lost: {exc or 'closed by the server'}"))

    def _fail(self, exc: Exception) -> None:
        self.closed = True
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        self._sent.clear()
        while self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():
                fut.set_exception(exc)

    def send(self, command: bytes) -> asyncio.Future[Any]:
        if self.closed or self._transport is None:
            raise RespUnavailable("redis connection closed")
        loop = self._loop
        fut = loop.create_future()
        self._waiting.append(fut)
        self._sent.append(loop.time())
        if self._watchdog is None:
            self._watchdog = loop.call_later(self._timeout_s / 4, self._expire)
        if not self._out:
            loop.call_soon(self._flush)
        self._out.append(command)
        return fut

    def _expire(self) -> None:
        """Time out the commands older than the timeout: one timer per connection, not one per
        command (a per-call timer cost as much CPU as the rest of the call). Their replies, if
        they come, are read and dropped."""
        self._watchdog = None
        if self.closed:
            return
        horizon = self._loop.time() - self._timeout_s
        for fut, sent in zip(self._waiting, self._sent, strict=True):
            if sent > horizon:
                break
            if not fut.done():
                fut.set_exception(RespUnavailable(f"redis did not answer within {self._timeout_s:g} s"))
        if self._waiting:
            self._watchdog = self._loop.call_later(self._timeout_s / 4, self._expire)

    def _flush(self) -> None:
        out, self._out = self._out, []
        if self._transport is not None and not self.closed:
            self._transport.write(out[0] if len(out) == 1 else b"".join(out))

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()


class RespConnection:
    """``await call(*args)`` -> the reply (bytes, int, list, None); raises `RespUnavailable`
    (unreachable, lost, or no reply within ``timeout_s``) or `RespError` (an error reply)."""

    def __init__(self, address: RespAddress, *, timeout_s: float) -> None:
        self._address = address
        self._timeout_s = timeout_s
        self._pipe: _Pipe | None = None
        self._connecting: asyncio.Lock | None = None

    async def _connected(self) -> _Pipe:
        pipe = self._pipe
        if pipe is not None and not pipe.closed:
            return pipe
        if self._connecting is None:
            self._connecting = asyncio.Lock()
        async with self._connecting:
            pipe = self._pipe
            if pipe is not None and not pipe.closed:
                return pipe
            self._pipe = pipe = await self._connect()
            return pipe

    async def _connect(self) -> _Pipe:
        loop = asyncio.get_running_loop()
        a = self._address
        try:
            async with asyncio.timeout(self._timeout_s):
                if a.path is not None:
                    _, pipe = await loop.create_unix_connection(lambda: _Pipe(loop, self._timeout_s), a.path)
                else:
                    ctx = ssl_module.create_default_context() if a.tls else None
                    _, pipe = await loop.create_connection(
                        lambda: _Pipe(loop, self._timeout_s), a.host, a.port, ssl=ctx
                    )
                hello: list[asyncio.Future[Any]] = []
                if a.password is not None:
                    auth = (a.username, a.password) if a.username else (a.password,)
                    hello.append(pipe.send(_pack(("AUTH", *auth))))
                if a.db:
                    hello.append(pipe.send(_pack(("SELECT", a.db))))
                for fut in hello:
                    reply = await fut
                    if isinstance(reply, hiredis.ReplyError):
                        pipe.close()
                        raise RespUnavailable(f"redis refused the connection setup: {reply}")
        except (OSError, TimeoutError, ssl_module.SSLError) as exc:
            raise RespUnavailable(f"redis unreachable: {exc or type(exc).__name__}") from exc
        return pipe

    async def call(self, *args: bytes | str | int | float) -> Any:
        pipe = self._pipe
        if pipe is None or pipe.closed:
            pipe = await self._connected()
        reply = await pipe.send(_pack(args))  # the pipe times it out
        if isinstance(reply, hiredis.ReplyError):
            raise RespError(str(reply))
        return reply

    async def close(self) -> None:
        if self._pipe is not None:
            self._pipe.close()
            self._pipe = None


class RespScript:
    """A Lua script run by EVALSHA, loaded with EVAL when the server does not have it (a restart,
    SCRIPT FLUSH): running a script that was never loaded cannot have changed anything."""

    def __init__(self, connection: RespConnection, source: str) -> None:
        self._conn = connection
        self._source = source
        self._sha = hashlib.sha1(source.encode()).hexdigest()

    async def __call__(self, keys: list[str], args: list[bytes | str | int | float]) -> Any:
        try:
            return await self._conn.call("EVALSHA", self._sha, len(keys), *keys, *args)
        except RespError as exc:
            if not str(exc).startswith("NOSCRIPT"):
                raise
        return await self._conn.call("EVAL", self._source, len(keys), *keys, *args)
