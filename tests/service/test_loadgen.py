"""The load generator's lean client against the real service and a server that drops its connections:
the same answers as httpx, one connection kept alive, a dropped or refused connection opened again, a
prebuilt multipart body the service reads as the same frame; ``calidet loadtest`` with both clients."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.loadgen import CLIENTS, KeepAliveClient, multipart_file, run_load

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


class _Dropping(BaseHTTPRequestHandler):
    """Answers 200 and then closes the socket without saying so (no Connection: close): the next
    request on that connection finds it gone."""

    protocol_version = "HTTP/1.1"
    seen: list[int] = []

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        n = int(self.headers["Content-Length"])
        self.seen.append(len(self.rfile.read(n)))
        out = json.dumps({"got": n}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)
        self.close_connection = True

    def log_message(self, *args: object) -> None:
        pass


def test_keepalive_client_retries_a_dropped_connection_once():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Dropping)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}"
        with KeepAliveClient(url, timeout=10) as c:
            answers = [c.post("/x", b"a" * k, RAW) for k in (10, 20, 30)]
        assert [a.json()["got"] for a in answers] == [10, 20, 30]
        assert _Dropping.seen == [10, 20, 30]  # each body arrived once: the retry resends, never doubles
    finally:
        srv.shutdown()
        srv.server_close()


def test_keepalive_client_raises_when_nothing_listens():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Dropping)
    port = srv.server_address[1]
    srv.server_close()  # the port is free again: a refused connection
    with pytest.raises(ConnectionRefusedError), KeepAliveClient(f"http://127.0.0.1:{port}", timeout=5) as c:
        c.post("/x", b"a", RAW)
    with pytest.raises(ValueError, match="http://"):
        KeepAliveClient("https://127.0.0.1:1")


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
