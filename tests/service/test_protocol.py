"""The request-head guard of both HTTP parsers (service/protocol.py) against a bare ASGI app served by
uvicorn on loopback: heads pipelined in one write, after empty lines, trickled while an earlier request is
still in the app, exactly at the limit; an answer given before its body was read leaves no stray 408 /
431 on a kept-alive connection. And bodies arrive whole however they are sent (httptools' held body)."""

from __future__ import annotations

import asyncio
import hashlib
import http.client
import re
import socket
import threading
import time

import pytest
import uvicorn

from service import protocol

LIMIT = 16384


SEND_ERRORS: list[str] = []  # what the app's sends raised (a send after the client left must not raise)


async def _app(scope, receive, send) -> None:  # noqa: ANN001
    if scope["type"] != "http":
        return
    if scope["path"] == "/echo":  # the body's sha256 and the number of messages it came in
        digest, messages, more = hashlib.sha256(), 0, True
        while more:
            msg = await receive()
            assert type(msg["body"]) is bytes  # ASGI's type, whatever the protocol holds
            digest.update(msg["body"])
            messages += 1
            more = msg.get("more_body", False)
        out = f"{digest.hexdigest()} {messages}".encode()
        if scope["query_string"] == b"late":  # the app awaits something before it answers
            await asyncio.sleep(0.3)
        await send(
            {"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"%d" % len(out))]}
        )
        await send({"type": "http.response.body", "body": out})
        return
    if scope["path"] == "/slow":
        await asyncio.sleep(1.5)
    body = b"ok"
    try:
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
        await send({"type": "http.response.body", "body": body})
    except Exception as exc:  # noqa: BLE001 - recorded for the test
        SEND_ERRORS.append(f"{scope['path']}: {type(exc).__name__}: {exc}")
        raise


@pytest.fixture(scope="module", params=["httptools", "h11"])
def server(request):
    protocol._HEADER_TIMEOUT_S = 1.0  # the worker's setting, read once per process
    cls = protocol.GuardedHttpToolsProtocol if request.param == "httptools" else protocol.GuardedH11Protocol
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    cfg = uvicorn.Config(
        _app,
        host="127.0.0.1",
        port=port,
        http=cls,
        log_level="critical",
        lifespan="off",
        h11_max_incomplete_event_size=LIMIT,
    )
    srv = uvicorn.Server(cfg)
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 10
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield port
    srv.should_exit = True
    th.join(10)
    protocol._HEADER_TIMEOUT_S = None


def _statuses(port: int, chunks: list[bytes], pause: float = 0.0, wait: float = 3.0) -> list[str]:
    """Send ``chunks`` (``pause`` s apart), then read until the server closes or ``wait`` s pass: the
    status of every response, then "closed" if the server closed the connection."""
    with socket.create_connection(("127.0.0.1", port), timeout=wait) as c:
        try:
            for ch in chunks:
                c.sendall(ch)
                time.sleep(pause)
        except (BrokenPipeError, ConnectionResetError):
            pass  # cut while sending
        raw, closed = b"", False
        end = time.monotonic() + wait
        try:
            while time.monotonic() < end:
                c.settimeout(max(0.01, end - time.monotonic()))
                got = c.recv(65536)
                if not got:
                    closed = True
                    break
                raw += got
        except TimeoutError:
            pass
        except ConnectionResetError:
            closed = True
    out = [m.decode() for m in re.findall(rb"HTTP/1\.1 (\d{3}) ", raw)]  # bodies here never hold one
    return [*out, "closed"] if closed else out


def _head(extra: int) -> bytes:
    """A GET whose head is exactly ``len(base) + extra`` bytes."""
    base = b"GET /x HTTP/1.1\r\nHost: x\r\nX-Pad: \r\n\r\n"
    return base[:-4] + b"p" * extra + b"\r\n\r\n"


SMALL = b"GET /x HTTP/1.1\r\nHost: x\r\n\r\n"


def test_a_head_at_the_limit_passes_and_one_byte_more_is_refused(server):
    at = _head(LIMIT - len(_head(0)))
    assert len(at) == LIMIT
    assert _statuses(server, [at], wait=0.5) == ["200"]
    assert _statuses(server, [at[:-4] + b"p\r\n\r\n"]) == ["431", "closed"]


def test_an_oversized_head_pipelined_behind_a_small_request_in_one_write(server):
    # httptools parses both heads in one go and is cut before the first answer; h11 answers it first
    got = _statuses(server, [SMALL + _head(40 * 1024)])
    assert got in (["200", "431", "closed"], ["431", "closed"]), got


def test_empty_lines_before_a_head_do_not_hide_its_size(server):
    assert _statuses(server, [b"\r\n\r\n" + _head(40 * 1024)]) == ["431", "closed"]


def test_a_head_trickled_while_an_earlier_request_is_in_the_app(server):
    lines = [b"X-%d: %s\r\n" % (i, b"d" * 2048) for i in range(40)]  # 80 KiB of header lines
    got = _statuses(
        server,
        [b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n", b"GET /x HTTP/1.1\r\nHost: x\r\n", *lines],
        pause=0.01,
        wait=4,
    )
    assert "431" in got and got[-1] == "closed" and got.count("200") <= 1, got


def test_an_answer_before_the_body_leaves_no_stray_refusal(server):
    # the app answers without reading; the body's bytes are not a head, and the next request is served
    head = b"POST /x HTTP/1.1\r\nHost: x\r\nContent-Length: 60000\r\n\r\n"
    got = _statuses(server, [head, *[b"z" * 10000] * 6, SMALL], pause=0.05, wait=2.5)
    assert "431" not in got and "408" not in got, got


@pytest.mark.parametrize(
    "head",
    [
        b"POST /x HTTP/1.1\r\nHost: x\r\nContent-Length: -1\r\n\r\n",
        b"POST /x HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nContent-Length: 5\r\n\r\n",
    ],
)
def test_a_bad_head_sent_with_a_large_body_is_400_not_431(server, head, request):
    # the head is small; the body bytes that came in the same write are not part of it
    if b"chunked" in head and request.node.callspec.params["server"] == "h11":
        pytest.skip("h11 takes Transfer-Encoding beside Content-Length (the chunked framing wins)")
    assert _statuses(server, [head + b"\0" * 16]) == ["400", "closed"]
    assert _statuses(server, [head + b"\0" * (2 * LIMIT)]) == ["400", "closed"]


def test_a_bad_chunk_after_a_good_head_is_400(server):
    head = b"POST /x HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
    assert _statuses(server, [head + b"zz\r\n" + b"\0" * (2 * LIMIT)]) == ["400", "closed"]


def test_a_client_leaving_during_pipelined_requests_is_no_error(server):
    # three requests in one write; the client reads the first answer and leaves while the second is in
    # the app: uvicorn marked only the last request disconnected, and the second's answer raised on the
    # closed transport (RuntimeError with httptools, logged as an unhandled error)
    SEND_ERRORS.clear()
    with socket.create_connection(("127.0.0.1", server), timeout=5) as c:
        c.sendall(SMALL + b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n" + SMALL)
        got = b""
        while b"ok" not in got:
            got += c.recv(65536)
    time.sleep(2.0)  # the slow request finishes after the client left
    assert SEND_ERRORS == []
    assert _statuses(server, [SMALL], wait=0.5) == ["200"]  # the server goes on


def _echo(port: int, raw: bytes, n: int = 1, half_close: bool = False) -> list[tuple[str, int]]:
    """Send ``raw`` (``n`` requests to /echo, possibly pipelined) in one write (then shut the sending
    side, ``half_close``); each answer's digest and message count, in order."""
    with socket.create_connection(("127.0.0.1", port), timeout=20) as c:
        c.sendall(raw)
        if half_close:
            c.shutdown(socket.SHUT_WR)
        f = c.makefile("rb")
        out = []
        for _ in range(n):
            assert f.readline().startswith(b"HTTP/1.1 200 ")
            length = None
            while (line := f.readline()) not in (b"\r\n", b""):
                name, _, value = line.partition(b":")
                if name.strip().lower() == b"content-length":
                    length = int(value)
            digest, messages = f.read(length).decode().split()
            out.append((digest, int(messages)))
        return out


def _post(body: bytes, path: str = "/echo") -> bytes:
    return b"POST %s HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % (path.encode(), len(body)) + body


@pytest.mark.parametrize("size", [10, 300_000, 1_871_184, 3 * protocol.BODY_HIGH_WATER + 7])
def test_a_body_arrives_whole(server, size):
    body = bytes(range(256)) * (size // 256) + b"x" * (size % 256)
    ((digest, _),) = _echo(server, _post(body))
    assert digest == hashlib.sha256(body).hexdigest()


def test_pipelined_bodies_arrive_whole_and_in_order(server):
    bodies = [b"a" * 700_000, b"b" * 5, b"c" * (protocol.BODY_HIGH_WATER + 1)]
    got = _echo(server, b"".join(_post(b) for b in bodies), n=3)
    assert [d for d, _ in got] == [hashlib.sha256(b).hexdigest() for b in bodies]


def test_a_trickled_and_a_chunked_body_arrive_whole(server):
    body = bytes(range(256)) * 4000  # 1 MB
    with socket.create_connection(("127.0.0.1", server), timeout=20) as c:
        c.sendall(b"POST /echo HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % len(body))
        for i in range(0, len(body), 50_000):  # in 21 writes, a little apart
            c.sendall(body[i : i + 50_000])
            time.sleep(0.005)
        resp = http.client.HTTPResponse(c)
        resp.begin()
        assert resp.read().decode().split()[0] == hashlib.sha256(body).hexdigest()
    chunked = b"".join(b"%x\r\n%s\r\n" % (len(p), p) for p in (body[:123_457], body[123_457:], b""))
    head = b"POST /echo HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
    ((digest, _),) = _echo(server, head + chunked)
    assert digest == hashlib.sha256(body).hexdigest()


def test_httptools_hands_a_point_cloud_to_the_app_in_a_few_messages(server, request):
    """uvicorn alone pauses reading at 64 KiB held: a 1.9 MB body came in a message per 256 kB read,
    with a pause and a resume each; held up to BODY_HIGH_WATER it comes in as many as the bursts it
    reached the socket in (one to three here; uvicorn's reading gave 8-10)."""
    if request.node.callspec.params["server"] != "httptools":
        pytest.skip("the held body is the httptools protocol's")
    body = b"\x00" * 1_871_184
    counts = [_echo(server, _post(body))[0][1] for _ in range(5)]
    assert max(counts) <= 4, counts


def test_a_held_body_passes_a_long_read_on_uncopied_and_gathers_short_ones():
    long_read = b"L" * (1 << 20)
    held = protocol._HeldBody()
    held.append(long_read)
    assert bytes(held) is long_read and len(held) == len(long_read)
    held = protocol._HeldBody()
    pieces = [b"ab"] * 50_000 + [b"M" * 300_000] + [b"c"] * 10 + [b"N" * 70_000]
    for p in pieces:
        held.append(p)
    assert bytes(held) == b"".join(pieces) and len(held) == sum(map(len, pieces))
    # the 50 000 short reads as one chunk, the long read, the 10 short ones as one, the last long read
    assert [len(c) for c in held.chunks] == [100_000, 300_000, 10, 70_000] and not held.tail


def test_a_body_of_tiny_chunks_arrives_whole(server):
    body = bytes(range(256)) * 800  # 200 kB in 100 000 two-byte chunks
    chunked = b"".join(b"2\r\n%s\r\n" % body[i : i + 2] for i in range(0, len(body), 2)) + b"0\r\n\r\n"
    head = b"POST /echo HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
    ((digest, _),) = _echo(server, head + chunked)
    assert digest == hashlib.sha256(body).hexdigest()


def test_the_body_mark_never_exceeds_the_body_limit(monkeypatch):
    monkeypatch.setattr(protocol, "_BODY_MARK", None)
    monkeypatch.setenv("CALIDET_MAX_BODY_MB", "1")
    assert protocol._body_mark() == 1 << 20
    monkeypatch.setattr(protocol, "_BODY_MARK", None)
    monkeypatch.setenv("CALIDET_MAX_BODY_MB", "0.01")  # below uvicorn's own mark: uvicorn's mark
    assert protocol._body_mark() == protocol.HIGH_WATER_LIMIT
    monkeypatch.setattr(protocol, "_BODY_MARK", None)
    monkeypatch.setenv("CALIDET_MAX_BODY_MB", "64")
    assert protocol._body_mark() == protocol.BODY_HIGH_WATER


def test_a_client_that_half_closes_after_a_large_request_still_gets_its_answer(server):
    body = bytes(range(256)) * 7310  # 1.9 MB: read whole with the end of the stream right behind it
    ((digest, _),) = _echo(server, _post(body, "/echo?late"), half_close=True)
    assert digest == hashlib.sha256(body).hexdigest()
