"""The real service (uvicorn subprocesses on loopback) under hostile clients: slow bodies and heads,
huge headers, a huge ASCII PCD, deep or huge labels, oversized chunked uploads, aborted uploads; the
metrics of two workers; SIGTERM with requests in flight. Every socket has a timeout, every test a few
seconds at most."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MAX_POINTS = 300_000


@pytest.fixture(scope="module")
def svc(default_bundle, tmp_path_factory):
    """One worker with one admission slot and one queue place, short body and head deadlines."""
    with ServiceProcess(
        default_bundle,
        tmp_path_factory.mktemp("hostile_state"),
        token=TOKEN,
        max_concurrency="1",
        max_queue="1",
        body_timeout_s="2",
        header_timeout_s="2",
        max_body_mb="40",
        max_points=str(MAX_POINTS),
        max_labels_mb="1",
        max_header_kb="16",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def svc_h11(default_bundle, tmp_path_factory):
    """The same head limits on the other HTTP parser (h11; the default is httptools)."""
    with ServiceProcess(
        default_bundle,
        tmp_path_factory.mktemp("hostile_h11_state"),
        token=TOKEN,
        header_timeout_s="2",
        max_header_kb="16",
        http_parser="h11",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def points():
    return simulate_frame("kitti64", 123, 0).scan.points


def _detect(svc, content: bytes, **kw) -> httpx.Response:
    headers = {"Content-Type": "application/octet-stream"}
    return httpx.post(svc.url + "/v1/detect", content=content, headers=headers, timeout=30, **kw)


def _connect(svc, timeout: float = 5.0) -> socket.socket:
    return socket.create_connection(("127.0.0.1", svc.port), timeout=timeout)


def _read_response(sock: socket.socket, timeout: float) -> tuple[int, dict[str, str], bytes]:
    """One HTTP/1.1 response (Content-Length framed) off a raw socket, within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    data = b""
    while b"\r\n\r\n" not in data:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError(f"closed before a response: {data!r}")
        data += chunk
    head, body = data.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
    while len(body) < int(headers.get("content-length", 0)):
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return int(lines[0].split()[1]), headers, body


def _closed(sock: socket.socket, timeout: float) -> bool:
    """True when the server closes the connection within ``timeout`` seconds (any bytes read are dropped)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            if not sock.recv(65536):
                return True
        except TimeoutError:
            return False
        except ConnectionResetError:
            return True
    return False


def _metric(text: str, name: str, **labels: str) -> float:
    for fam in text_string_to_metric_families(text):
        for sample in fam.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                return sample.value
    return 0.0


def _server_log(svc) -> str:
    """What the service has printed so far and not yet been read (non-blocking)."""
    os.set_blocking(svc.proc.stdout.fileno(), False)
    return (svc.proc.stdout.read() or b"").decode(errors="replace")


# 1. slowloris: slow bodies hold no admission slot, and are cut with 408 ------------------------------------


def test_slow_bodies_hold_no_slot_and_get_408(svc, points):
    slow = []
    for _ in range(6):  # 3x the slots (1 running + 1 queued): before, every detect got 503
        s = _connect(svc)
        s.sendall(
            b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            b"Content-Length: 4000000\r\n\r\n" + b"\0" * 16
        )
        slow.append(s)
    time.sleep(0.3)
    t0 = time.perf_counter()
    statuses = [_detect(svc, points.tobytes()).status_code for _ in range(3)]
    assert statuses == [200, 200, 200], statuses
    assert time.perf_counter() - t0 < 10
    for s in slow:  # body_timeout_s=2: each slow body is answered 408 (ErrorBody) and its connection closed
        status, headers, body = _read_response(s, timeout=6)
        assert status == 408 and headers["connection"] == "close"
        err = json.loads(body)
        assert set(err) == {"error", "detail"} and err["error"] == "body_timeout"
        assert _closed(s, timeout=2)
        s.close()
    m = httpx.get(svc.url + "/metrics", timeout=10).text
    assert _metric(m, "calidet_requests_total", route="/v1/detect", status="408") >= 6


@pytest.mark.parametrize("parser", ["httptools", "h11"])
def test_slow_or_oversized_request_heads_are_cut(parser, request):
    svc = request.getfixturevalue("svc" if parser == "httptools" else "svc_h11")
    partial = _connect(svc)
    partial.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # and never the blank line
    silent = _connect(svc)  # opens and sends nothing
    status, _, body = _read_response(partial, timeout=5)  # header_timeout_s=2
    assert status == 408 and json.loads(body)["error"] == "header_timeout"
    assert _closed(partial, timeout=2) and _closed(silent, timeout=3)
    partial.close()
    silent.close()
    huge = _connect(svc)  # a head over max_header_kb=16 (before: read whole, however large)
    huge.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (64 * 1024) + b"\r\n\r\n")
    status, _, body = _read_response(huge, timeout=5)
    assert status == 431 and json.loads(body)["error"] == "headers_too_large"
    huge.close()
    long_url = httpx.get(svc.url + "/healthz?" + "q" * (32 * 1024), timeout=10)
    assert long_url.status_code == 431
    trickle = _connect(svc)  # 20 reads of 1 KiB header lines: the limit counts across reads
    trickle.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    status = None
    try:
        for i in range(20):
            trickle.sendall(b"X-%d: %s\r\n" % (i, b"b" * 1024))
            time.sleep(0.02)
    except (BrokenPipeError, ConnectionResetError):
        pass  # cut once it crossed the limit
    status, _, body = _read_response(trickle, timeout=5)
    assert status == 431 and json.loads(body)["error"] == "headers_too_large"
    trickle.close()
    second = _connect(svc)  # keep-alive: a fine request, then one whose head is too large
    second.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    assert _read_response(second, timeout=5)[0] == 200
    second.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"c" * (20 * 1024) + b"\r\n\r\n")
    assert _read_response(second, timeout=5)[0] == 431
    second.close()
    junk = _connect(svc)
    junk.sendall(b"NOT AN HTTP REQUEST\r\n\r\n")
    status, headers, body = _read_response(junk, timeout=5)
    assert status == 400 and json.loads(body)["error"] == "bad_request"
    assert headers["content-type"] == "application/json"
    junk.close()
    assert httpx.get(svc.url + "/healthz", timeout=5).json() == {"status": "ok"}


# 2. a large ASCII PCD: the point limit checked before parsing, parsing off the event loop -----------------


def _pcd_head(n: int, fields: tuple[str, ...] = ("x", "y", "z")) -> bytes:
    k = len(fields)
    return (
        f"VERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA ascii\n"
    ).encode()


def test_large_ascii_pcd_is_refused_before_parsing_and_never_stalls_the_loop(svc, points):
    worst = []
    stop = threading.Event()

    def probe():  # /healthz latency while the big bodies are handled (one worker: the same event loop)
        with httpx.Client(timeout=10) as c:
            while not stop.is_set():
                t = time.perf_counter()
                c.get(svc.url + "/healthz")
                worst.append(time.perf_counter() - t)
                time.sleep(0.05)

    th = threading.Thread(target=probe)
    th.start()
    try:
        rows = _pcd_head(10) + b"0 0 0\n" * 5_000_000  # 30 MB: 5 M rows behind a header promising 10
        t = time.perf_counter()
        r = httpx.post(svc.url + "/v1/detect", files={"file": ("big.pcd", rows)}, timeout=30)
        took = time.perf_counter() - t
        assert r.status_code == 413 and r.json()["error"] == "too_many_points", r.text
        assert str(MAX_POINTS) in r.json()["detail"] and took < 5, took
        del rows
        r = httpx.post(svc.url + "/v1/detect", files={"file": ("nl.pcd", _pcd_head(10) + b"\n" * 30_000_000)})
        assert r.status_code == 422, r.text
        r = httpx.post(svc.url + "/v1/detect", files={"file": ("d.pcd", _pcd_head(10**9) + b"0 0 0\n")})
        assert r.status_code == 413 and str(MAX_POINTS) in r.json()["detail"], r.text
    finally:
        stop.set()
        th.join(10)
    assert worst and max(worst) < 1.0, max(worst)
    body = _pcd_head(len(points), ("x", "y", "z", "intensity"))  # a real frame as ascii still works
    body += "".join(f"{x:.4f} {y:.4f} {z:.4f} {i:.4f}\n" for x, y, z, i in points).encode()
    r = httpx.post(svc.url + "/v1/detect", files={"file": ("a.pcd", body)}, timeout=30)
    assert r.status_code == 200 and r.json()["frames"][0]["points"] == len(points), r.text


def test_pcd_header_bombs_are_refused_at_once_and_leave_the_slot_free(svc):
    """A 200-byte PCD whose header promises a 100-million-value field, or a FIELDS line of 100 000 names,
    held the only slot for minutes (numpy building the record type; a quadratic repeated-name check;
    splitting a header line of millions of words).
    Now a quick 422, and a normal detect right after it is served."""
    bomb = (
        b"VERSION 0.7\nFIELDS x y z foo\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 100000000\nWIDTH 5\n"
        b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\nDATA binary\n" + b"\0" * 80
    )
    n = 100_000
    wide = (
        f"VERSION 0.7\nFIELDS x y z {' '.join(['a'] * n)}\nSIZE {' '.join(['4'] * (n + 3))}\n"
        f"TYPE {' '.join(['F'] * (n + 3))}\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA binary\n"
    ).encode() + b"\0" * 8
    for body, detail in (
        (bomb, "COUNT sums to 100000003"),
        (wide, "a header line is longer than 8192 bytes"),
    ):
        for path, files, headers in (
            ("/v1/detect", [("file", ("a.pcd", body))], {}),
            (
                "/v1/recalibrate",
                [("frames", ("a.pcd", body)), ("labels", ("l.json", b'{"frames": [{"boxes": []}]}'))],
                AUTH,
            ),
        ):
            r = httpx.post(svc.url + path, files=files, headers=headers, timeout=10)
            assert r.status_code == 422 and detail in r.json()["detail"], r.text
    point = np.array([[10.0, 0.0, -1.0, 0.5]], np.float32).tobytes()
    r = httpx.post(
        svc.url + "/v1/detect", content=point, headers={"Content-Type": "application/octet-stream"}
    )
    assert r.status_code == 200, r.text


@pytest.mark.parametrize("parser", ["svc", "svc_h11"])
def test_an_h2c_upgrade_offer_is_served_as_http1_with_its_body(parser, request, points):
    """Java's RestClient and Ktor offer ``Upgrade: h2c`` on every request; httptools used to end such a
    request at its head and hand the app an empty body (uvicorn#2722). Served as plain HTTP/1.1, body and
    all (Content-Length or chunked, the body in the head's read or after it, pipelined behind other
    requests), and the connection goes on."""
    svc = request.getfixturevalue(parser)
    body = np.ascontiguousarray(points[:5000], "<f4").tobytes()
    offer = (
        b"Connection: Upgrade, HTTP2-Settings\r\nUpgrade: h2c\r\nHTTP2-Settings: AAMAAABkAAQCAAAAAAIAAAAA\r\n"
    )
    head = b"POST /v1/detect HTTP/1.1\r\nHost: t\r\nContent-Type: application/octet-stream\r\n" + offer
    chunked = b"".join(b"%x\r\n%s\r\n" % (len(c), c) for c in (body[:40000], body[40000:])) + b"0\r\n\r\n"
    with _connect(svc) as sock:
        for framing, payload, split in (
            (b"Content-Length: %d\r\n" % len(body), body, False),
            (b"Content-Length: %d\r\n" % len(body), body, True),
            (b"Transfer-Encoding: chunked\r\n", chunked, True),
        ):
            if split:  # the head, then the body in a later read
                sock.sendall(head + framing + b"\r\n")
                time.sleep(0.05)
                sock.sendall(payload)
            else:
                sock.sendall(head + framing + b"\r\n" + payload)
            status, _, answer = _read_response(sock, 20)
            assert status == 200, answer[:300]
            assert json.loads(answer)["frames"][0]["points"] == 5000
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")  # the same connection, kept alive
        assert _read_response(sock, 10)[0] == 200
        # pipelined in one read: a plain detection (in the app while the rest is parsed), an offer without
        # a body, one with a body; each answered, in order
        plain = b"POST /v1/detect HTTP/1.1\r\nHost: t\r\nContent-Type: application/octet-stream\r\n"
        length = b"Content-Length: %d\r\n\r\n" % len(body)
        ready = b"GET /readyz HTTP/1.1\r\nHost: t\r\n" + offer + b"\r\n"
        sock.sendall(plain + length + body + ready + head + length + body)
        answers = _read_responses(sock, 3, 20)
        assert [a[0] for a in answers] == [200, 200, 200], answers
        assert json.loads(answers[1][1])["status"] == "ready"
        assert all(json.loads(answers[i][1])["frames"][0]["points"] == 5000 for i in (0, 2))


@pytest.mark.parametrize("parser", ["svc", "svc_h11"])
def test_a_websocket_offer_on_a_post_is_served_as_http1(parser, request, points):
    """A WebSocket handshake is a GET: a POST that offers ``Upgrade: websocket`` was handed to the
    websockets library, which answered a plain-text 400. It is served as HTTP/1.1, body and all, and a
    real handshake still gets the service's JSON refusal."""
    svc = request.getfixturevalue(parser)
    body = np.ascontiguousarray(points[:3000], "<f4").tobytes()
    head = (
        b"POST /v1/detect HTTP/1.1\r\nHost: t\r\nContent-Type: application/octet-stream\r\n"
        b"Connection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nContent-Length: %d\r\n\r\n" % len(body)
    )
    with _connect(svc) as sock:
        sock.sendall(head + body)
        status, _, answer = _read_response(sock, 20)
        assert status == 200, answer[:300]
        assert json.loads(answer)["frames"][0]["points"] == 3000
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")  # the connection goes on
        assert _read_response(sock, 10)[0] == 200
    r = httpx.get(svc.url + "/healthz", headers={"Connection": "Upgrade", "Upgrade": "websocket",
        "Sec-WebSocket-Version": "13", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="}, timeout=10)  # fmt: skip
    assert r.status_code == 400 and r.json()["error"] == "websocket_not_served", (r.status_code, r.text)


def _read_responses(sock: socket.socket, n: int, timeout: float) -> list[tuple[int, bytes]]:
    """``n`` Content-Length framed responses off a raw socket, however their bytes arrive together."""
    deadline, buf, out = time.monotonic() + timeout, b"", []
    while len(out) < n:
        if b"\r\n\r\n" in buf:
            head, rest = buf.split(b"\r\n\r\n", 1)
            lines = head.decode("latin-1").split("\r\n")
            fields = dict((k.strip().lower(), v.strip()) for k, v in (ln.split(":", 1) for ln in lines[1:]))
            size = int(fields.get("content-length", 0))
            if len(rest) >= size:
                out.append((int(lines[0].split()[1]), rest[:size]))
                buf = rest[size:]
                continue
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError(f"closed after {len(out)} of {n} responses")
        buf += chunk
    return out


def test_odd_protocol_corners_get_json_answers(svc):
    """HEAD probes, a WebSocket handshake (no route speaks WebSocket), a compressed body where none is
    read, a truncated multipart body, a broken calib file of a recalibration, an endless frame_id."""
    for path in ("/healthz", "/readyz"):
        r = httpx.head(svc.url + path, timeout=10)
        assert r.status_code == 200 and r.content == b"", (path, r.status_code)
    r = httpx.get(svc.url + "/healthz", headers={"Connection": "Upgrade", "Upgrade": "websocket",
        "Sec-WebSocket-Version": "13", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="}, timeout=10)  # fmt: skip
    assert r.status_code == 400 and r.json()["error"] == "websocket_not_served", (r.status_code, r.text)
    point = np.array([[10.0, 0.0, -1.0, 0.5]], np.float32).tobytes()
    r = httpx.post(svc.url + "/v1/detect", content=point,
        headers={"Content-Type": "application/octet-stream", "Content-Encoding": "gzip"}, timeout=10)  # fmt: skip
    assert r.status_code == 415 and "Content-Encoding 'gzip'" in r.json()["detail"], r.text
    cut = b'--b\r\nContent-Disposition: form-data; name="file"; filename="a.bin"\r\n\r\n' + point[:8]
    r = httpx.post(svc.url + "/v1/detect", content=cut,
        headers={"Content-Type": "multipart/form-data; boundary=b"}, timeout=10)  # fmt: skip
    assert r.status_code == 400 and "cut short" in r.json()["detail"], r.text
    label = b"Car 0.00 0 0.0 100 100 200 200 1.5 1.6 3.9 0.0 1.7 10.0 0.0\n"
    r = httpx.post(svc.url + "/v1/recalibrate", headers=AUTH, timeout=10, files=[
        ("frames", ("0.bin", point)), ("label_2", ("0.txt", label)), ("calib", ("0.txt", b"P0: 1 2 3\n"))])  # fmt: skip
    assert r.status_code == 422 and r.json()["error"] == "invalid_calib", r.text
    cloud = {"width": 1, "point_step": 16, "row_step": 16, "data": "AAAgQQAAAAAAAIC/AAAAPw==",
        "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")],
        "header": {"frame_id": "f" * 100_000}}  # fmt: skip
    r = httpx.post(svc.url + "/v1/detect?format=pointcloud2&output=ros", json=cloud, timeout=10)
    assert r.status_code == 422 and "at most 256" in r.json()["detail"], r.text
    cloud["header"]["frame_id"] = "velodyne"
    r = httpx.post(svc.url + "/v1/detect?format=pointcloud2&output=ros", json=cloud, timeout=10)
    assert r.status_code == 200 and r.json()["header"]["frame_id"] == "velodyne", r.text


# 6. deep or huge labels: clear 4xx ------------------------------------------------------------------------


def _recalibrate(svc, labels: bytes, n_frames: int = 1) -> httpx.Response:
    point = np.array([[10.0, 0.0, 0.0, 0.5]], np.float32).tobytes()
    files = [("frames", (f"{i}.bin", point)) for i in range(n_frames)]
    files.append(("labels", ("labels.json", labels)))
    return httpx.post(svc.url + "/v1/recalibrate", files=files, headers=AUTH, timeout=30)


def test_deep_or_huge_labels_are_4xx(svc):
    deep = b'{"frames": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    r = _recalibrate(svc, deep)
    assert r.status_code == 422 and r.json()["error"] == "invalid_labels", r.text
    assert "nest" in r.json()["detail"]
    huge = b'{"frames": [' + b",".join([b'{"boxes": []}'] * 1_000_000) + b"]}"  # 14 MB, 1 M frames
    t = time.perf_counter()
    r = _recalibrate(svc, huge)
    assert r.status_code == 413 and r.json()["error"] == "labels_too_large", r.text
    assert time.perf_counter() - t < 5
    # refused by their size before any frame is parsed: a broken frame beside them is not reached
    files = [("frames", ("0.bin", b"\0" * 7)), ("labels", ("labels.json", huge))]
    r = httpx.post(svc.url + "/v1/recalibrate", files=files, headers=AUTH, timeout=30)
    assert r.status_code == 413 and r.json()["error"] == "labels_too_large", r.text
    many = b'{"frames": [' + b",".join([b'{"boxes": []}'] * 50_000) + b"]}"  # under the 1 MB limit
    r = _recalibrate(svc, many)
    assert r.status_code == 422 and r.json()["error"] == "labels_mismatch", r.text
    # as a plain form field, labels are held to the labels limit, not to Starlette's 1 MB part size
    point = np.array([[10.0, 0.0, 0.0, 0.5]], np.float32).tobytes()
    for text, status, error in ((many, 422, "labels_mismatch"), (many * 2, 413, "labels_too_large")):
        files = [("frames", ("0.bin", point))]
        r = httpx.post(
            svc.url + "/v1/recalibrate", files=files, data={"labels": text.decode()}, headers=AUTH, timeout=30
        )
        assert r.status_code == status and r.json()["error"] == error, r.text
    # a frame sent as a text field (no filename) is named as such
    r = httpx.post(
        svc.url + "/v1/detect",
        files=[("file", (None, b"1.0 2.0"))],
        timeout=30,
    )
    assert r.status_code == 400 and "'file' came as a text field" in r.json()["detail"], r.text
    r = httpx.post(svc.url + "/v1/detect", files=[("frames", (None, b"1.0 2.0"))], timeout=30)
    assert r.status_code == 400 and "'frames' came as a text field" in r.json()["detail"], r.text


# 8. 413 for chunked multipart, 413s in the metrics, aborted uploads are not 500s -------------------------


def _multipart_chunks(total: int, boundary: str = "b0undary"):
    yield f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.bin"\r\n\r\n'.encode()
    for _ in range(total // (1 << 20)):
        yield b"\0" * (1 << 20)
    yield f"\r\n--{boundary}--\r\n".encode()


def test_oversized_chunked_multipart_is_413_and_counted(svc):
    before = httpx.get(svc.url + "/metrics", timeout=10).text
    r = httpx.post(
        svc.url + "/v1/detect",
        content=_multipart_chunks(41 << 20),  # no Content-Length: over max_body_mb=40 while streaming
        headers={"Content-Type": "multipart/form-data; boundary=b0undary"},
        timeout=30,
    )
    assert r.status_code == 413 and r.json()["error"] == "body_too_large", r.text
    r = _detect(svc, b"\0" * (41 << 20))  # by Content-Length, before the app
    assert r.status_code == 413
    after = httpx.get(svc.url + "/metrics", timeout=10).text
    key = {"route": "/v1/detect", "status": "413"}
    assert (
        _metric(after, "calidet_requests_total", **key) - _metric(before, "calidet_requests_total", **key)
        == 2
    )


def test_aborted_uploads_count_as_499_without_a_traceback(svc):
    _server_log(svc)  # drop what earlier tests printed
    before = httpx.get(svc.url + "/metrics", timeout=10).text
    part = b'--b0undary\r\nContent-Disposition: form-data; name="file"; filename="a.bin"\r\n\r\n'
    for ctype in (b"application/octet-stream", b"multipart/form-data; boundary=b0undary"):
        s = _connect(svc)
        s.sendall(
            b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: " + ctype + b"\r\n"
            b"Content-Length: 1000000\r\n\r\n" + part + b"\0" * 1000
        )
        time.sleep(0.2)
        s.close()  # the client goes away mid-body
    time.sleep(0.5)
    after = httpx.get(svc.url + "/metrics", timeout=10).text

    def delta(status: str) -> float:
        key = {"route": "/v1/detect", "status": status}
        return _metric(after, "calidet_requests_total", **key) - _metric(
            before, "calidet_requests_total", **key
        )

    assert (delta("499"), delta("500"), delta("400")) == (2, 0, 0)
    log = _server_log(svc)
    assert "Traceback" not in log and "Exception in ASGI application" not in log, log


# metrics across workers -----------------------------------------------------------------------------------


def test_two_workers_report_the_same_counts(default_bundle, tmp_path, points):
    with ServiceProcess(default_bundle, tmp_path / "state", workers=2) as s:
        pids = {httpx.get(s.url + "/readyz", timeout=10).json()["worker_pid"] for _ in range(8)}
        n = 6
        for _ in range(n):  # a fresh connection each: the requests spread over the workers
            assert _detect(s, points.tobytes()).status_code == 200
        seen, workers = [], []
        for _ in range(8):  # each scrape on a fresh connection, to either worker
            m = httpx.get(s.url + "/metrics", timeout=10).text
            seen.append(_metric(m, "calidet_requests_total", route="/v1/detect", status="200"))
            workers.append(_metric(m, "calidet_workers"))
        assert seen == [n] * len(seen), (seen, pids)
        assert workers == [2] * len(workers)


# SIGTERM: requests in flight get the configured grace -----------------------------------------------------


def test_sigterm_waits_the_configured_grace_for_requests_in_flight(default_bundle, tmp_path, points):
    body = points.tobytes()
    head = (
        b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
        b"Content-Length: %d\r\n\r\n" % len(body)
    )
    with ServiceProcess(
        default_bundle, tmp_path / "state", graceful_shutdown_s="3", body_timeout_s="30"
    ) as s:
        quick, stuck = _connect(s), _connect(s)
        for sock in (quick, stuck):
            sock.sendall(head + body[:-16])
        time.sleep(0.3)
        t0 = time.monotonic()
        os.killpg(s.proc.pid, signal.SIGTERM)
        time.sleep(1.0)
        quick.sendall(body[-16:])  # finishes 1 s into the shutdown: answered
        status, _, reply = _read_response(quick, timeout=10)
        assert status == 200 and json.loads(reply)["frames"][0]["points"] == len(points)
        s.proc.wait(10)  # the stuck one is cut when the 3 s grace ends (it was 10 s whatever was set)
        waited = time.monotonic() - t0
        assert 2.5 < waited < 6, waited
        quick.close()
        stuck.close()
    from service.settings import Settings

    assert Settings.model_fields["graceful_shutdown_s"].default == 30  # was 10, fixed in service/cli.py
