"""uvicorn's HTTP/1.1 protocols with a request-head deadline and size limit, for ``calidet serve``.

uvicorn bounds the idle time between keep-alive requests (``timeout_keep_alive``), but not the time a
client may take to send a request line and headers: a connection that opens and then sends nothing, or a
header byte now and then, is held forever; and with httptools nothing bounds a head's size. Here a
connection must deliver a complete request head ``header_timeout_s`` after it opens (or after the first
byte of a keep-alive request), else it is answered 408 and closed, and a head over
``h11_max_incomplete_event_size`` bytes is answered 431 on the read that crosses the limit, however the
bytes arrive. Bad heads get the service's JSON error body.

Two parsers carry the same guard: httptools (llhttp, C; the default: it receives a 1.9 MB point cloud in
about half the time h11 takes, BENCHMARKS.md) and h11 (pure Python; ``CALIDET_HTTP_PARSER=h11``)."""

from __future__ import annotations

import asyncio
import json

import h11
from h11._connection import DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

PROTOCOLS = {
    "httptools": "service.protocol:GuardedHttpToolsProtocol",
    "h11": "service.protocol:GuardedH11Protocol",
}

_HEADER_TIMEOUT_S: float | None = None


def _header_timeout_s() -> float:
    global _HEADER_TIMEOUT_S
    if _HEADER_TIMEOUT_S is None:  # the worker's settings, from the CALIDET_* environment of calidet serve
        from .settings import Settings

        _HEADER_TIMEOUT_S = Settings().header_timeout_s
    return _HEADER_TIMEOUT_S


def _error_response(status: int, reason: bytes, error: str, detail: str) -> bytes:
    body = json.dumps({"error": error, "detail": detail}).encode()
    head = (
        b"HTTP/1.1 %d %s\r\ncontent-type: application/json\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
        % (status, reason, len(body))
    )
    return head + body


class _HeadGuard:
    """The deadline and the refusals, shared by both parsers; each says when it awaits a head and how
    many head bytes it holds."""

    header_timer: asyncio.TimerHandle | None = None
    max_head: int
    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport

    def _awaiting_head(self) -> bool:
        raise NotImplementedError

    def _head_bytes(self) -> int:
        raise NotImplementedError

    def _after_read(self) -> None:
        if self.transport.is_closing():
            self._cancel_header_timer()
        elif self._awaiting_head():
            self._arm_header_timer()  # (part of) a request head, not complete yet: its clock runs
        else:
            self._cancel_header_timer()  # a request is in the app; its body has the app's deadline

    def _arm_header_timer(self) -> None:
        if self.header_timer is None:
            self.header_timer = self.loop.call_later(_header_timeout_s(), self._header_timeout)

    def _cancel_header_timer(self) -> None:
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None

    def _header_timeout(self) -> None:
        self.header_timer = None
        if self.transport.is_closing() or not self._awaiting_head():
            return
        if self._head_bytes():  # a client that started a request head: tell it why it is cut
            detail = f"the request headers did not arrive within {_header_timeout_s():g} s"
            self.transport.write(_error_response(408, b"Request Timeout", "header_timeout", detail))
        self.transport.close()

    def _refuse_head_too_large(self) -> None:
        self._cancel_header_timer()
        detail = f"the request line and headers exceed {self.max_head} bytes"
        self.transport.write(
            _error_response(431, b"Request Header Fields Too Large", "headers_too_large", detail)
        )
        self.transport.close()

    def _refuse_malformed(self, msg: str) -> None:
        """A request head the parser refuses: 431 when it outgrew the size limit, else 400; JSON, then
        close."""
        if self._head_bytes() > self.max_head:
            self._refuse_head_too_large()
            return
        self._cancel_header_timer()
        self.transport.write(
            _error_response(400, b"Bad Request", "bad_request", f"malformed HTTP request ({msg})")
        )
        self.transport.close()


class GuardedH11Protocol(_HeadGuard, H11Protocol):
    def __init__(self, config, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, *args, **kwargs)
        # h11 checks its limit only while a head is incomplete: a larger head that arrives in one read
        # would pass. The limit is checked here on every read, so it holds however the bytes arrive.
        self.max_head = config.h11_max_incomplete_event_size or DEFAULT_MAX_INCOMPLETE_EVENT_SIZE

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    def _awaiting_head(self) -> bool:
        return self.conn.their_state is h11.IDLE and (self.cycle is None or self.cycle.response_complete)

    def _head_bytes(self) -> int:
        return len(self.conn.trailing_data[0])

    def data_received(self, data: bytes) -> None:
        if self._awaiting_head():
            pending, _ = self.conn.trailing_data
            probe = pending + data[: self.max_head + 4]
            end = probe.find(b"\r\n\r\n")
            if (end + 4 if end >= 0 else len(probe)) > self.max_head:
                self._refuse_head_too_large()
                return
        super().data_received(data)
        self._after_read()

    def send_400_response(self, msg: str) -> None:
        self._refuse_malformed(msg)


class GuardedHttpToolsProtocol(_HeadGuard, HttpToolsProtocol):
    """httptools keeps no head bytes of its own to measure: this counts them as they arrive (up to the
    blank line that ends the head), and starts again after each complete head."""

    def __init__(self, config, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, *args, **kwargs)
        self.max_head = config.h11_max_incomplete_event_size or DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
        self.head_seen = 0  # bytes of the current, incomplete request head
        self.head_tail = b""  # its last 3 bytes: a blank line may straddle two reads

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    def _awaiting_head(self) -> bool:
        # each complete head starts a new cycle: the latest cycle is the request being answered
        return self.cycle is None or self.cycle.response_complete

    def _head_bytes(self) -> int:
        return self.head_seen

    def data_received(self, data: bytes) -> None:
        if self._awaiting_head():
            probe = self.head_tail + data[: self.max_head + 4]
            end = probe.find(b"\r\n\r\n")
            taken = end + 4 - len(self.head_tail) if end >= 0 else len(data)
            self.head_seen += taken
            if self.head_seen > self.max_head:
                self._refuse_head_too_large()
                return
            self.head_tail = probe[-3:] if end < 0 else b""
        super().data_received(data)
        if self.parser is not None:  # None once the connection is lost
            self._after_read()

    def on_headers_complete(self) -> None:
        self.head_seen, self.head_tail = 0, b""
        super().on_headers_complete()

    def send_400_response(self, msg: str) -> None:
        self._refuse_malformed(msg)
