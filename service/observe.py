"""A pure-ASGI middleware that counts requests, errors and latency per route (no exception wrapping).

It is the outermost of the service's middleware, so it counts the body guard's answers too (413,
408), under the route the request was for. A request is counted as its response's last
byte is handed to the server, so a scrape that follows a response always sees it. A client that goes
away before its request was read is counted as 499 (nginx's "client closed request") and logged in one
line, not as a 500 with a traceback."""

from __future__ import annotations

import logging
import time

from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .metrics import ServiceMetrics

log = logging.getLogger("calidet.service")

CLIENT_CLOSED = 499


def route_path(scope: Scope) -> str:
    """The path template of the route that served a request; "unmatched" for paths no route serves (so
    raw paths never become labels). The body guard answers inside the route, so its 413 / 408 have one."""
    return getattr(scope.get("route"), "path", "unmatched")


class ObserveMiddleware:
    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status: int | None = None
        recorded = False

        def record(code: int) -> None:
            nonlocal recorded
            if recorded:
                return
            recorded = True
            path = route_path(scope)
            self.metrics.requests.labels(path, str(code)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)
            if code >= 400:
                self.metrics.errors.labels(path, str(code)).inc()

        async def tracking_send(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = int(msg["status"])
            elif msg["type"] == "http.response.body" and not msg.get("more_body", False):
                record(status or 500)
            await send(msg)

        try:
            await self.app(scope, receive, tracking_send)
        except ClientDisconnect:
            record(CLIENT_CLOSED)
            log.info(
                "%s %s: the client closed the connection before its request was read",
                scope.get("method"),
                scope.get("path"),
            )
            return
        except BaseException:
            record(status or 500)
            raise
        record(status or 500)
