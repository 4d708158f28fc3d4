"""The load generator's lean client against the real service and a server that drops its connections:
the same answers as httpx, one connection kept alive, a dropped or refused connection opened again, a
prebuilt multipart body the service reads as the same frame; ``calidet loadtest`` with both clients."""

from __future__ import annotations

import http.client
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.loadgen import CLIENTS, KeepAliveClient, _closed_by_peer, multipart_file, run_load

from .helpers import silent_peer

RAW = "application/octet-stream"


@pytest.fixture(scope="module")
def body():
    return simulate_frame("kitti64", 5, 0).scan.points.tobytes()


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    with ServiceProcess(default_bundle, state, max_body_mb="1.0") as svc:  # the frame: 1.9 MB
        yield svc


def _detections(doc: dict) -> list:
    return [f["detections"] for f in doc["frames"]]


def test_keepalive_client_answers_as_httpx_on_one_connection(service, body):
    half = body[: len(body) // 32 * 16]  # under the 1 MiB limit
    ref = httpx.post(service.url + "/v1/detect", content=half, headers={"Content-Type": RAW}, timeout=60)
    assert ref.status_code == 200
    with KeepAliveClient(service.url) as c:
        first = c.post("/v1/detect", half, RAW)
        conn = c._conn
        second = c.post("/v1/detect", half, RAW)
        assert c._conn is conn and conn is not None  # kept alive, not reopened
    assert first.status == second.status == 200
    assert _detections(first.json()) == _detections(second.json()) == _detections(ref.json())
    assert first.headers["content-type"] == "application/json"
    assert "pipeline;dur=" in first.headers["server-timing"]


def test_keepalive_client_reopens_after_the_service_closes(service, body):
    half = body[: len(body) // 32 * 16]
    with KeepAliveClient(service.url) as c:
        big = c.post("/v1/detect", body, RAW)  # over the limit: 413 with Connection: close
        assert big.status == 413 and big.json()["error"] == "body_too_large"
        assert c._conn is None
        ok = c.post("/v1/detect", half, RAW)
    assert ok.status == 200 and ok.json()["frames"][0]["points_in_range"] > 0


class _Scripted(BaseHTTPRequestHandler):
    """Reads each request whole, then does what ``script`` says for that request's number: "ok"
    (answer, keep the connection), "drop" (answer, then close without saying so), "partial" (a status
    line and half a body, then a reset), "mute" (close without a byte of answer), "slow" (answer after
    1 s)."""

    protocol_version = "HTTP/1.1"
    script: list[str] = []
    seen: list[int] = []

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        n = int(self.headers["Content-Length"])
        self.seen.append(len(self.rfile.read(n)))
        act = self.script[len(self.seen) - 1] if len(self.seen) <= len(self.script) else "ok"
        if act == "mute":
            self._reset()
            return
        if act == "slow":
            time.sleep(1.0)
        out = json.dumps({"got": n}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        if act == "partial":
            self.wfile.write(out[: len(out) // 2])
            self.wfile.flush()
            self._reset()
            return
        self.wfile.write(out)
        self.close_connection = act == "drop"

    def _reset(self) -> None:
        self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.close_connection = True

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def scripted():
    """A server running ``_Scripted``; yields (url, script list, seen list)."""
    _Scripted.script, _Scripted.seen = [], []
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}", _Scripted.script, _Scripted.seen
    finally:
        srv.shutdown()
        srv.server_close()


def test_keepalive_client_replaces_a_connection_the_server_closed(scripted):
    url, script, seen = scripted
    script += ["drop", "drop", "ok", "ok"]
    with KeepAliveClient(url, timeout=10) as c:
        answers = []
        for k, act in zip((10, 20, 30, 40), script, strict=True):
            answers.append(c.post("/x", b"a" * k, RAW))
            # the connection sits idle until the server's close has arrived (as after a keep-alive
            # timeout): a request sent before it would race the close, which no client can see coming
            deadline = time.monotonic() + 5
            while act == "drop" and not _closed_by_peer(c._conn.sock) and time.monotonic() < deadline:
                time.sleep(0.005)
        assert c.reopened == 2  # after each silent close, found closed before the next send
    assert [a.json()["got"] for a in answers] == [10, 20, 30, 40]
    assert seen == [10, 20, 30, 40]  # each body arrived once


def test_an_idle_connection_closed_by_the_server_is_seen_before_the_send():
    a, b = socket.socketpair()
    try:
        assert not _closed_by_peer(a)  # open and idle: reused
        b.sendall(b"x")
        assert _closed_by_peer(a)  # bytes nobody asked for: not reused
        a.recv(1)
        b.close()
        assert _closed_by_peer(a)  # the server's FIN
    finally:
        a.close()
    assert _closed_by_peer(a) and _closed_by_peer(None)


@pytest.mark.parametrize("act", ["partial", "mute"])
def test_keepalive_client_never_resends_what_the_server_read(scripted, act):
    """A reset in the middle of an answer, or a close without one, on a reused connection: the server
    had the request, so it is an error, not a retry; the next request gets a new connection."""
    url, script, seen = scripted
    script += ["ok", act, "ok"]
    with KeepAliveClient(url, timeout=10) as c:
        assert c.post("/x", b"a" * 10, RAW).status == 200
        with pytest.raises((http.client.HTTPException, ConnectionError)):
            c.post("/x", b"b" * 20, RAW)
        assert c.post("/x", b"c" * 30, RAW).json()["got"] == 30
    assert seen == [10, 20, 30]  # the failed one was sent once


def test_keepalive_client_recovers_after_a_timeout(scripted):
    url, script, seen = scripted
    script += ["ok", "slow", "ok"]
    with KeepAliveClient(url, timeout=0.3) as c:
        assert c.post("/x", b"a" * 10, RAW).status == 200
        with pytest.raises(TimeoutError):
            c.post("/x", b"b" * 20, RAW)
        assert c.post("/x", b"c" * 30, RAW).json()["got"] == 30  # not "Request-sent" forever
    assert seen == [10, 20, 30]


def test_keepalive_client_raises_when_nothing_listens():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    port = srv.server_address[1]
    srv.server_close()  # the port is free again: a refused connection
    with pytest.raises(ConnectionRefusedError), KeepAliveClient(f"http://127.0.0.1:{port}", timeout=5) as c:
        c.post("/x", b"a", RAW)
    for bad in ("ftp://127.0.0.1:1", "127.0.0.1:8000"):
        with pytest.raises(ValueError, match="http:// or https://"):
            KeepAliveClient(bad)
    with pytest.raises(ValueError, match="http:// or https://"):
        run_load("127.0.0.1:8000", b"", clients=1, seconds=0.1)  # refused before any thread starts


def test_prebuilt_multipart_body_is_the_same_frame(service, body):
    half = body[: len(body) // 32 * 16]
    ctype, data = multipart_file("file", "frame.bin", half)
    assert ctype.startswith("multipart/form-data; boundary=calidet-")
    assert ctype.split("boundary=")[1].encode() not in half
    with KeepAliveClient(service.url) as c:
        raw = c.post("/v1/detect", half, RAW)
        form = c.post("/v1/detect", data, ctype)
    assert form.status == 200, form.body[:300]
    assert _detections(form.json()) == _detections(raw.json())
    assert form.json()["frames"][0]["name"] == "frame.bin"


@pytest.mark.parametrize("client", CLIENTS)
def test_run_load_with_each_client(service, body, client):
    half = body[: len(body) // 32 * 16]
    res = run_load(service.url, half, clients=2, seconds=1.5, client=client).summary()
    assert res["errors"] == 0, res["first_errors"]
    assert res["ok"] >= 2 and res["calibration_versions"]
    with pytest.raises(ValueError, match="unknown client"):
        run_load(service.url, half, clients=1, seconds=0.1, client="curl")


def test_loadtest_cli_reports_errors_in_its_exit_status(service, body, tmp_path):
    frame = tmp_path / "frame.bin"
    frame.write_bytes(body[: len(body) // 32 * 16])
    cmd = [sys.executable, "-m", "calidet.cli", "loadtest", "--url", service.url, "--frame", str(frame)]
    run = subprocess.run(
        [*cmd, "--clients", "2", "--seconds", "1"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["errors"] == 0 and summary["ok"] >= 2
    frame.write_bytes(body)  # over the service's 1 MiB: every request an error
    run = subprocess.run(
        [*cmd, "--clients", "1", "--seconds", "1", "--client", "httpx"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1
    assert json.loads(run.stdout.strip().splitlines()[-1])["first_errors"][0].startswith("413")


def test_loadtest_against_a_peer_that_never_answers_ends_on_its_timeout(body, tmp_path):
    frame = tmp_path / "frame.bin"
    frame.write_bytes(body)
    with silent_peer() as url:
        cmd = [sys.executable, "-m", "calidet.cli", "loadtest", "--url", url, "--frame", str(frame)]
        t = time.perf_counter()
        run = subprocess.run(
            [*cmd, "--clients", "2", "--seconds", "0.5", "--timeout", "1.5"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        took = time.perf_counter() - t
    assert run.returncode == 1, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["ok"] == 0 and summary["errors"] == 2  # one timed-out request per client
    assert "timed out" in summary["first_errors"][0]
    assert took < 20  # 120 s per request before --timeout
