"""Refuse a request body before it is read: auth and size checks at the ASGI edge.

FastAPI parses a multipart body (spooling it to disk) before any dependency of the route runs, so
the bearer-token check and the upload limit inside the route came only after the whole body had
been received. This middleware answers 401 to an unauthenticated write and 413 to a body over the
limit (by its Content-Length, or while a chunked body streams in) before the application reads it.
"""

from __future__ import annotations

import hmac
import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

_WRITES = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# Multipart framing (boundaries, part headers, small form fields) on top of the files' bytes.
FRAMING_BYTES = 64 * 1024


class BodyGuard:
    """ASGI middleware: ``token`` (None: writes are open) and ``max_body_bytes`` for every write."""

    def __init__(self, app: ASGIApp, *, token: str | None, max_body_bytes: int) -> None:
        self.app = app
        self.token = token
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in _WRITES:
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        if self.token is not None and not self._authorized(headers.get(b"authorization", b"")):
            await _reply(send, 401, "missing or invalid bearer token", {"www-authenticate": "Bearer"})
            return
        length = headers.get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await _reply(send, 400, "invalid Content-Length")
                return
            if declared > self.max_body_bytes:
                await _reply(send, 413, f"request body exceeds {self.max_body_bytes} bytes")
                return
        await self._guarded(scope, receive, send)

    def _authorized(self, value: bytes) -> bool:
        assert self.token is not None
        scheme, _, credentials = value.partition(b" ")
        return scheme.lower() == b"bearer" and hmac.compare_digest(credentials.strip(), self.token.encode())

    async def _guarded(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Count the body as it streams in (a chunked body has no Content-Length): past the limit,
        answer 413 and tell the application the client went away."""
        received = 0
        refused = False
        started = False

        async def guarded_receive() -> Message:
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    refused = True
                    if not started:
                        await _reply(send, 413, f"request body exceeds {self.max_body_bytes} bytes")
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if refused:
                return  # the 413 went out already
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        except Exception:
            if not refused:
                raise
            # The application saw the disconnect we fed it; the client already has its 413.


async def _reply(send: Send, status: int, detail: str, extra: dict[str, str] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += [(k.encode(), v.encode()) for k, v in (extra or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
