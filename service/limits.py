"""Bounded concurrency: at most ``max_concurrency`` inference jobs run, at most ``max_queue`` wait;
anything beyond is answered 503 with Retry-After instead of piling up in an unbounded queue.

Only requests whose body is complete are admitted (the routes read the body first): a client that is
slow to send its body, or never finishes it, holds a connection (until the body deadline of
:mod:`service.body_limit` answers 408) but never a slot, so it cannot starve the others."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from .errors import APIError


class ConcurrencyLimiter:
    def __init__(self, max_concurrency: int, max_queue: int, gauge: Any | None = None) -> None:
        self._sem = asyncio.Semaphore(max_concurrency)
        self._max_waiting = max_concurrency + max_queue
        self._inflight = 0
        self.gauge = gauge  # a prometheus Gauge kept equal to inflight (optional)

    @property
    def inflight(self) -> int:
        return self._inflight

    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """Count a request whose body has arrived; 503 at once when the server is full."""
        if self._inflight >= self._max_waiting:
            raise APIError(
                503, "overloaded", "too many requests in flight; retry shortly", {"Retry-After": "1"}
            )
        self._inflight += 1
        if self.gauge is not None:
            self.gauge.inc()
        try:
            yield
        finally:
            self._inflight -= 1
            if self.gauge is not None:
                self.gauge.dec()

    @asynccontextmanager
    async def compute(self) -> AsyncIterator[None]:
        """One of ``max_concurrency`` CPU slots (parsing, inference; inside :meth:`admit`)."""
        async with self._sem:
            yield

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        async with self.admit(), self.compute():
            yield
