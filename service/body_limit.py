"""A pure-ASGI guard on request bodies: 413 for bodies over the limit (by Content-Length, before a byte
is read, or while streaming), 408 for bodies that do not arrive in time, and ``Connection: close`` on any
response sent before its request body was read, so an unread (or endless) body never keeps a connection
busy. The checks run when the app reads the body (inside the route: the metrics know which route it was);
a route that never reads its body is not refused, and its connection is closed after the response.

The time limit: a body must be complete ``timeout_s`` after the request's headers, plus the time its
bytes take at ``min_rate`` bytes/s (the deadline moves 1 s later per ``min_rate`` bytes received). A client
that sends at least ``min_rate`` is never cut; one that trickles a few bytes of a large declared body (a
slowloris) is answered 408 after ``timeout_s`` and its connection is closed."""

from __future__ import annotations

import asyncio
import json
import math
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyError(Exception):
    """The request body cannot be read as sent; raised through the app from ``receive``."""

    status = 400
    error = "bad_request"


class BodyTooLarge(BodyError):
    status = 413
    error = "body_too_large"


class BodyTimeout(BodyError):
    status = 408
    error = "body_timeout"


def _has_body(scope: Scope) -> bool:
    for name, value in scope.get("headers", []):
        if name == b"transfer-encoding":
            return True
        if name == b"content-length":
            return value.strip() not in (b"0", b"")
    return False


class BodyLimitMiddleware:
    def __init__(
        self, app: ASGIApp, max_bytes: int, timeout_s: float = math.inf, min_rate: float = math.inf
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s
        self.min_rate = min_rate

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = 0
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
        seen = 0
        started = False
        body_done = not _has_body(scope)
        t0 = time.monotonic()

        async def guarded_receive() -> Message:
            nonlocal seen, body_done
            if body_done:  # after the body: a wait for http.disconnect, no deadline
                return await receive()
            if declared > self.max_bytes:  # refused when the app asks for it, so the route is known
                raise BodyTooLarge(f"request body exceeds {self.max_bytes} bytes")
            left = t0 + self.timeout_s + seen / self.min_rate - time.monotonic()
            try:
                async with asyncio.timeout(None if math.isinf(left) else max(left, 0.0)):
                    msg = await receive()
            except TimeoutError:
                raise BodyTimeout(
                    f"the request body did not arrive in time ({seen} bytes in "
                    f"{time.monotonic() - t0:.1f} s; send it within {self.timeout_s:g} s, or at "
                    f"{self.min_rate / 1024:g} KiB/s or faster)"
                ) from None
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(f"request body exceeds {self.max_bytes} bytes")
                if not msg.get("more_body", False):
                    body_done = True
            else:  # http.disconnect
                body_done = True
            return msg

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
                if not body_done:  # answered before the body was read: the rest is not worth reading
                    msg = {**msg, "headers": [*msg.get("headers", []), (b"connection", b"close")]}
            await send(msg)

        try:
            await self.app(scope, guarded_receive, tracking_send)
        except BodyError as exc:
            if not started:
                await self._reject(send, exc)

    async def _reject(self, send: Send, exc: BodyError) -> None:
        body = json.dumps({"error": exc.error, "detail": str(exc)}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": exc.status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
