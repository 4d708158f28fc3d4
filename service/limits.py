"""Bounded concurrency: at most ``max_concurrency`` inference jobs run, at most ``max_queue`` wait;
anything beyond is answered 503 with Retry-After instead of piling up in an unbounded queue."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from .errors import APIError


class ConcurrencyLimiter:
    def __init__(self, max_concurrency: int, max_queue: int) -> None:
        self._sem = asyncio.Semaphore(max_concurrency)
        self._max_waiting = max_concurrency + max_queue
        self._inflight = 0

    @property
    def inflight(self) -> int:
        return self._inflight

    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """Count a request from before its body is read; 503 at once when the server is full, so an
        overloaded server does not spend time reading bodies it cannot serve."""
        if self._inflight >= self._max_waiting:
            raise APIError(
                503, "overloaded", "too many requests in flight; retry shortly", {"Retry-After": "1"}
            )
        self._inflight += 1
        try:
            yield
        finally:
            self._inflight -= 1

    @asynccontextmanager
    async def compute(self) -> AsyncIterator[None]:
        """One of ``max_concurrency`` inference slots (inside :meth:`admit`)."""
        async with self._sem:
            yield

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        async with self.admit(), self.compute():
            yield
