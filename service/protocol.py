"""uvicorn's HTTP/1.1 protocols with a request-head deadline and size limit, for ``calidet serve``.

uvicorn bounds the idle time between keep-alive requests (``timeout_keep_alive``), but not the time a
client may take to send a request line and headers: a connection that opens and then sends nothing, or a
header byte now and then, is held forever; and with httptools nothing bounds a head's size. Here a
connection must deliver a complete request head ``header_timeout_s`` after it opens (or after the first
byte of a keep-alive request), else it is answered 408 and closed, and a head over
``h11_max_incomplete_event_size`` bytes is answered 431, however the bytes arrive: in one read or many,
after leading empty lines, pipelined behind other requests, or while an earlier request is in the app
(a pipelined head that starts inside a read may overshoot by the rest of that read before it is cut).
Bad heads get the service's JSON error body.

Two parsers carry the same guard: httptools (llhttp, C; the default: it receives a 1.9 MB point cloud in
about half the time h11 takes, BENCHMARKS.md) and h11 (pure Python; ``CALIDET_HTTP_PARSER=h11``). With
httptools a body is also read in one go and handed on uncopied (``on_body``), where uvicorn pauses and
resumes reading at every 64 KiB."""

from __future__ import annotations

import asyncio
import contextlib
import json

import h11
import httptools
from h11._connection import DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import HIGH_WATER_LIMIT, HttpToolsProtocol

PROTOCOLS = {
    "httptools": "service.protocol:GuardedHttpToolsProtocol",
    "h11": "service.protocol:GuardedH11Protocol",
}

_HEADER_TIMEOUT_S: float | None = None
_BODY_MARK: int | None = None

# Body bytes a connection may hold for the request in the app before reading pauses (uvicorn's own mark
# is 64 KiB, a pause and a resume per 256 kB socket read of a 1.9 MB point cloud); never more than the
# body limit, and a pipelined request waiting behind another keeps uvicorn's mark.
BODY_HIGH_WATER = 4 << 20
# Reads shorter than this are gathered into one buffer: a body of tiny chunks is not held as millions
# of objects (2-byte chunks held ~50 bytes of objects per body byte).
_GATHER_BELOW = 64 << 10


def _header_timeout_s() -> float:
    global _HEADER_TIMEOUT_S
    if _HEADER_TIMEOUT_S is None:  # the worker's settings, from the CALIDET_* environment of calidet serve
        from .settings import Settings

        _HEADER_TIMEOUT_S = Settings().header_timeout_s
    return _HEADER_TIMEOUT_S


def _body_mark() -> int:
    global _BODY_MARK
    if _BODY_MARK is None:
        from .settings import Settings

        _BODY_MARK = max(HIGH_WATER_LIMIT, min(BODY_HIGH_WATER, Settings().max_body_bytes))
    return _BODY_MARK


def _error_response(status: int, reason: bytes, error: str, detail: str) -> bytes:
    body = json.dumps({"error": error, "detail": detail}).encode()
    head = (
        b"HTTP/1.1 %d %s\r\ncontent-type: application/json\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
        % (status, reason, len(body))
    )
    return head + body


def head_size(buf: bytes, limit: int) -> int:
    """Bytes of the request head at the start of ``buf``: up to and including the blank line that ends it
    (leading empty lines, which parsers skip, count too), or all of ``buf`` while it has none; only the
    first ``limit + 4`` bytes past the leading empty lines are searched, enough to tell "over limit"."""
    start = len(buf) - len(buf.lstrip(b"\r\n"))
    end = buf.find(b"\r\n\r\n", start, start + limit + 4)
    return end + 4 if end >= 0 else len(buf)


class _HeadTooLarge(Exception):
    """Raised from a parser callback: the head being parsed outgrew the limit."""


class _HeadGuard:
    """The deadline and the refusals, shared by both parsers; each says when it awaits a head and how
    many head bytes it holds."""

    header_timer: asyncio.TimerHandle | None = None
    upgraded = False
    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport

    def __init__(self, config, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, *args, **kwargs)  # type: ignore[call-arg]
        self.max_head: int = config.h11_max_incomplete_event_size or DEFAULT_MAX_INCOMPLETE_EVENT_SIZE

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)  # type: ignore[misc]
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)  # type: ignore[misc]

    def _awaiting_head(self) -> bool:
        raise NotImplementedError

    def _head_bytes(self) -> int:
        raise NotImplementedError

    def _after_read(self) -> None:
        if self.transport.is_closing() or self.upgraded:
            self._cancel_header_timer()
        elif self._awaiting_head():
            self._arm_header_timer()  # (part of) a request head, not complete yet: its clock runs
        else:
            self._cancel_header_timer()  # a request is in the app; its body has the app's deadline

    def _arm_header_timer(self) -> None:
        if self.header_timer is None and not self.upgraded:
            self.header_timer = self.loop.call_later(_header_timeout_s(), self._header_timeout)

    def _cancel_header_timer(self) -> None:
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None

    def _header_timeout(self) -> None:
        self.header_timer = None
        if self.transport.is_closing() or self.upgraded or not self._awaiting_head():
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

    def _head_over_limit(self) -> bool:
        """Whether the head being read is over the size limit (the bytes held may run on into a body)."""
        raise NotImplementedError

    def _refuse_malformed(self, msg: str) -> None:
        """A request the parser refuses: 431 when its head outgrew the size limit, else 400; JSON, then
        close. The bytes held may hold body bytes after a complete head, or a body alone (a bad chunk):
        only a head's own bytes count (a bad header sent with 20 KB of body was answered 431)."""
        if self._head_over_limit():
            self._refuse_head_too_large()
            return
        self._cancel_header_timer()
        self.transport.write(
            _error_response(400, b"Bad Request", "bad_request", f"malformed HTTP request ({msg})")
        )
        self.transport.close()

    def _method(self) -> bytes:
        raise NotImplementedError

    def _should_upgrade(self) -> bool:
        """A WebSocket handshake is a GET (RFC 6455, 4.1): another method's ``Upgrade: websocket`` is
        ignored, as RFC 9110 allows and as an ``h2c`` offer is, and its request served as HTTP/1.1 (the
        websockets library answered it a plain-text 400)."""
        return super()._should_upgrade() and self._method() == b"GET"  # type: ignore[misc]

    def handle_websocket_upgrade(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        # the connection leaves this protocol (its connection_lost is never called): no head to wait for
        self.upgraded = True
        self._cancel_header_timer()
        super().handle_websocket_upgrade(*args, **kwargs)  # type: ignore[misc]


class GuardedH11Protocol(_HeadGuard, H11Protocol):
    """h11 checks its limit only while a head is incomplete: a larger head that arrives in one read would
    pass. The limit is checked here whenever h11 is about to parse a head from its buffer (after each
    read, and for a pipelined request once the previous response is done)."""

    def __init__(self, config, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, *args, **kwargs)
        self.error_hint: int | None = None  # the status h11 suggests for the error it last raised
        next_event = self.conn.next_event

        def next_event_noting_hint():  # type: ignore[no-untyped-def]
            try:
                return next_event()
            except h11.RemoteProtocolError as exc:
                self.error_hint = exc.error_status_hint
                raise

        self.conn.next_event = next_event_noting_hint  # type: ignore[method-assign]

    def _awaiting_head(self) -> bool:
        return self.conn.their_state is h11.IDLE and (self.cycle is None or self.cycle.response_complete)

    def _head_bytes(self) -> int:
        return len(self.conn.trailing_data[0])

    def _head_over_limit(self) -> bool:
        # h11 says which of its errors is a head over its limit; after another one its buffer holds no
        # head (a bad header's head is consumed, the body's bytes remain)
        return self.error_hint == 431

    def _method(self) -> bytes:
        return self.scope["method"].encode("ascii")  # set just before uvicorn asks _should_upgrade

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if not self.upgraded:
            self._after_read()

    def handle_events(self) -> None:
        if self._awaiting_head() and head_size(self.conn.trailing_data[0], self.max_head) > self.max_head:
            self._refuse_head_too_large()
            return
        super().handle_events()

    def send_400_response(self, msg: str) -> None:
        self._refuse_malformed(msg)


class _HeldBody:
    """Body bytes read but not yet handed to the app, kept as the parser gave them: uvicorn's ``receive``
    hands the app ``bytes(held)``, which is the one read itself or the reads joined once (uvicorn's own
    ``bytearray`` copies every byte in and again out). Short reads are gathered into one buffer."""

    __slots__ = ("chunks", "tail", "size")

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.tail = bytearray()  # short reads since the last long one
        self.size = 0

    def append(self, chunk: bytes) -> None:
        self.size += len(chunk)
        if len(chunk) < _GATHER_BELOW:
            self.tail += chunk
            return
        if self.tail:
            self.chunks.append(bytes(self.tail))
            self.tail = bytearray()
        self.chunks.append(chunk)

    def __len__(self) -> int:
        return self.size

    def __bytes__(self) -> bytes:
        if not self.tail and len(self.chunks) == 1:
            return self.chunks[0]
        return b"".join([*self.chunks, self.tail])


class GuardedHttpToolsProtocol(_HeadGuard, HttpToolsProtocol):
    """httptools keeps no head bytes of its own to measure, and llhttp has no head limit. The parser's
    own callbacks say where it is: from the end of a message (or the connection's start) to the end of
    the next head it is in a head, and every byte read then counts (kept, up to the limit, to find the
    blank line across reads); heads that begin later in the same read (pipelined) are counted by their
    request line and header callbacks."""

    def __init__(self, config, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(config, *args, **kwargs)
        self.in_head = True  # the parser is between messages or inside a request head
        self.head_buf = b""  # the bytes of the current, incomplete head read so far
        self.parsed_head = 0  # request line + header bytes of the head being parsed, from callbacks
        self.open_cycles: list = []  # the requests read and not answered yet, oldest first
        self.body_bytes = 0  # of the message being read

    def connection_lost(self, exc: Exception | None) -> None:
        # uvicorn marks only the newest request disconnected (``self.cycle``); with pipelining the one in
        # the app may be an older one, whose answer then raised on the closed transport (RuntimeError,
        # logged as an unhandled error). Every unanswered request of the connection is marked.
        for cycle in self.open_cycles:
            if cycle is not self.cycle and not cycle.response_complete:
                cycle.disconnected = True
                cycle.message_event.set()
        super().connection_lost(exc)

    def _awaiting_head(self) -> bool:
        # the parser in a head, and no response owed: a head that arrives while a request is in the app
        # is counted but not timed (the app may take its time)
        return self.in_head and (self.cycle is None or self.cycle.response_complete)

    def _head_bytes(self) -> int:
        return max(len(self.head_buf), self.parsed_head)

    def _head_over_limit(self) -> bool:
        if self.parsed_head > self.max_head:
            return True
        return self.in_head and head_size(self.head_buf, self.max_head) > self.max_head

    def _method(self) -> bytes:
        return self.parser.get_method()

    def data_received(self, data: bytes) -> None:
        rest: bytes | None = data
        while rest is not None:  # an ignored Upgrade hands back its request, head rebuilt, to parse again
            rest = self._feed(rest)

    def _feed(self, data: bytes) -> bytes | None:
        """uvicorn's data_received with the head guard, except that an Upgrade this server does not
        speak (``h2c``, which Java's RestClient and Ktor offer on every request) is ignored, as RFC 9110
        allows: llhttp ends such a message at its head and would drop its body (uvicorn#2722), so the
        request is handed back, its ``Connection: upgrade`` token removed, for a fresh parser to read
        whole; uvicorn's own pipelining, flow control and keep-alive then apply as to any request."""
        if self.in_head:
            probe = self.head_buf + data[: self.max_head + 4]
            if head_size(probe, self.max_head) > self.max_head:
                self._refuse_head_too_large()
                return None
            self.head_buf = probe  # the head ends in this read or later; reset when it does
        self._unset_keepalive_if_required()
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserError:
            msg = "Invalid HTTP request received."
            self.logger.warning(msg)
            self.send_400_response(msg)
            return None
        except httptools.HttpParserUpgrade as exc:
            if self._should_upgrade():
                self.handle_websocket_upgrade()
                return None
            head = self._head_without_upgrade()
            self.parser = httptools.HttpRequestParser(self)
            with contextlib.suppress(AttributeError):  # as uvicorn's own (httptools < 0.6.3 lacks it)
                self.parser.set_dangerous_leniencies(lenient_data_after_close=True)
            return head + data[int(exc.args[0]) :]
        if self.parser is not None and not self.upgraded:  # None once the connection is lost
            self._after_read()
        return None

    def _head_without_upgrade(self) -> bytes:
        """The request head just parsed, as sent but for the ``upgrade`` token of its Connection header
        (llhttp treats a request as an upgrade only with that token and an Upgrade header)."""
        lines = [self.parser.get_method(), b" ", self.url, b" HTTP/", self.parser.get_http_version().encode()]
        lines.append(b"\r\n")
        for name, value in self.headers:
            if name == b"connection":
                value = b",".join(t for t in value.split(b",") if t.strip().lower() != b"upgrade")
                if not value.strip():
                    continue
            lines.append(b"%s: %s\r\n" % (name, value))
        lines.append(b"\r\n")
        return b"".join(lines)

    def on_message_begin(self) -> None:
        self.parsed_head = 0
        self.body_bytes = 0
        super().on_message_begin()

    def on_url(self, url: bytes) -> None:
        self._count(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value) + 4)
        super().on_header(name, value)

    def _count(self, n: int) -> None:
        self.parsed_head += n
        if self.parsed_head > self.max_head:
            raise _HeadTooLarge  # httptools raises it as a parser error: send_400_response answers 431

    def _ignored_upgrade(self) -> bool:
        """An Upgrade offer llhttp stops at and uvicorn will not take (anything but a WebSocket GET)."""
        return self.parser.should_upgrade() and not self._should_upgrade()

    def on_headers_complete(self) -> None:
        self.in_head, self.head_buf = False, b""
        if self._ignored_upgrade():
            return  # no request cycle: the request is parsed again without its Upgrade (_feed)
        super().on_headers_complete()
        self.open_cycles = [c for c in self.open_cycles if not c.response_complete]
        self.open_cycles.append(self.cycle)

    def on_body(self, body: bytes) -> None:
        """uvicorn's, with the body held uncopied (:class:`_HeldBody`) and reading paused only above
        :func:`_body_mark` held for the request in the app (BENCHMARKS.md, issue 18: a 1.9 MB body
        reaches the app in 1-3 messages instead of 8-10, ~0.3 ms sooner end to end); a pipelined request
        queued behind it (uvicorn's ``pipeline``) keeps uvicorn's 64 KiB."""
        cycle = self.cycle
        if (self.parser.should_upgrade() and self._should_upgrade()) or cycle.response_complete:
            return
        held = cycle.body
        if not isinstance(held, _HeldBody):  # uvicorn's bytearray, new (and empty) after each receive
            fresh = _HeldBody()
            if held:
                fresh.append(bytes(held))
            held = cycle.body = fresh
        held.append(body)
        self.body_bytes += len(body)
        if len(held) > (HIGH_WATER_LIMIT if self.pipeline else _body_mark()):
            self.flow.pause_reading()
        cycle.message_event.set()

    def on_message_complete(self) -> None:
        self.in_head, self.head_buf, self.parsed_head = True, b"", 0
        if self._ignored_upgrade():
            return  # llhttp's end of a message it cut at the head
        super().on_message_complete()
        if self.body_bytes > HIGH_WATER_LIMIT:
            # nothing more to read for this request: where uvicorn's reading would have paused on such a
            # body, pause until the app reads again or has answered, so that a client that half-closes
            # after its request is not taken for gone before its answer
            self.flow.pause_reading()

    def send_400_response(self, msg: str) -> None:
        self._refuse_malformed(msg)
