"""A bounded closed-loop load generator for a running service (``calidet loadtest``): N clients POST
the same frame to /v1/detect for a fixed time; 200s, 503s (shed by the concurrency limit) and anything
else (errors) are counted apart, with latency percentiles of the answered requests.

The clients are :class:`KeepAliveClient` (``http.client``, one connection each) unless ``httpx`` is
asked for: a load generator shares the server's cores, and httpx spends about 4 ms of CPU on a 1.9 MB
request where ``http.client`` spends about 1 (BENCHMARKS.md), time a benchmark would charge to the
server."""

from __future__ import annotations

import http.client
import json
import secrets
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple
from urllib.parse import urlsplit

import numpy as np

if TYPE_CHECKING:
    import httpx

CLIENTS = ("http.client", "httpx")


def _closed_by_peer(sock: socket.socket | None) -> bool:
    """Whether an idle connection's socket has something to read: on a connection with no request in
    flight that is the server's close (or bytes it should not have sent), so it is not reused."""
    if sock is None:
        return True
    try:
        readable, _, _ = select.select([sock], [], [], 0)
    except (OSError, ValueError):  # closed already
        return True
    return bool(readable)


class Answer(NamedTuple):
    status: int
    headers: dict[str, str]  # names lower-cased
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def _answer(resp: http.client.HTTPResponse, body: bytes) -> Answer:
    return Answer(resp.status, {k.lower(): v for k, v in resp.getheaders()}, body)


class KeepAliveClient:
    """POSTs over one keep-alive HTTP/1.1 connection (``http.client``, Nagle off; http or https): the
    body leaves in one ``sendall`` of the caller's bytes (no copy, no chunking), the answer is read
    whole. One caller at a time: each load-generating thread has its own.

    A POST is never sent twice once the server may have read it. Before a kept-alive connection is
    reused it is checked for having been closed by the server (an idle keep-alive timeout, a
    ``Connection: close`` it did not announce): such a connection is replaced first, as is one whose
    send fails; ``reopened`` counts both. Any failure after that closes the connection (the next request
    opens a new one) and is raised."""

    def __init__(self, url: str, timeout: float = 120.0) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"an http:// or https:// URL is needed, not {url!r}")
        self.https = parts.scheme == "https"
        self.host, self.port = parts.hostname, parts.port or (443 if self.https else 80)
        self.prefix = parts.path.rstrip("/")
        self.timeout = timeout
        self.reopened = 0
        self._conn: http.client.HTTPConnection | None = None

    def _usable(self) -> http.client.HTTPConnection:
        """The connection to send on: the kept one unless the server closed it, else a new one."""
        if self._conn is not None and _closed_by_peer(self._conn.sock):
            self.close()
            self.reopened += 1
        if self._conn is None:
            kind = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
            self._conn = kind(self.host, self.port, timeout=self.timeout)
        return self._conn

    def post(self, path: str, body: bytes, content_type: str) -> Answer:
        """The answer to ``POST path``; an answer sent before the server stopped reading (a 413 by
        Content-Length) is returned as well, when it can still be read."""
        headers = {"Content-Type": content_type, "Content-Length": str(len(body))}
        for attempt in (0, 1):
            conn = self._usable()
            reused = conn.sock is not None  # http.client connects on the first request
            try:
                try:
                    conn.request("POST", self.prefix + path, body=body, headers=headers)
                except (BrokenPipeError, ConnectionResetError):
                    if reused and not attempt:  # closed under us before a byte of this request
                        self.close()
                        self.reopened += 1
                        continue
                    early = self._early_answer()
                    if early is None:
                        raise
                    return early
                resp = conn.getresponse()
                data = resp.read()
            except BaseException:  # a timeout, a reset, a bad answer: closed, raised, never resent
                self.close()
                raise
            if resp.will_close:
                self.close()
            return _answer(resp, data)
        raise AssertionError("unreachable")

    def _early_answer(self) -> Answer | None:
        """What the server said before it closed a connection we were still sending on, if anything."""
        assert self._conn is not None
        try:
            resp = self._conn.getresponse()
            return _answer(resp, resp.read())
        except (OSError, http.client.HTTPException):
            return None
        finally:
            self.close()

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> KeepAliveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class LoadResult:
    clients: int
    seconds: float
    ok_latency: list[float] = field(default_factory=list)
    shed_latency: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    versions: set[int] = field(default_factory=set)
    reconnects: int = 0  # connections the clients replaced (KeepAliveClient.reopened)

    def summary(self) -> dict[str, Any]:
        ok = np.asarray(self.ok_latency) * 1000
        shed = np.asarray(self.shed_latency) * 1000
        return {
            "clients": self.clients,
            "seconds": round(self.seconds, 2),
            "ok": len(ok),
            "shed_503": len(shed),
            "errors": len(self.errors),
            "first_errors": self.errors[:5],
            "throughput_rps": round(len(ok) / self.seconds, 2) if self.seconds else 0.0,
            "p50_ms": round(float(np.percentile(ok, 50)), 1) if ok.size else None,
            "p99_ms": round(float(np.percentile(ok, 99)), 1) if ok.size else None,
            "max_ms": round(float(ok.max()), 1) if ok.size else None,
            "shed_p50_ms": round(float(np.percentile(shed, 50)), 1) if shed.size else None,
            "shed_p99_ms": round(float(np.percentile(shed, 99)), 1) if shed.size else None,
            "calibration_versions": sorted(self.versions),
            "reconnects": self.reconnects,
        }


def httpx_post(c: httpx.Client, url: str, body: bytes, content_type: str) -> Answer:
    """The same POST as :meth:`KeepAliveClient.post`, through an httpx client."""
    r = c.post(url, content=body, headers={"Content-Type": content_type})
    return Answer(r.status_code, dict(r.headers), r.content)


def run_load(
    url: str,
    body: bytes,
    clients: int,
    seconds: float,
    content_type: str = "application/octet-stream",
    client: str = "http.client",
    timeout: float = 30.0,
) -> LoadResult:
    """``clients`` threads, each with its own connection (``client``: one of :data:`CLIENTS`), send
    requests back to back for ``seconds``; a request unanswered after ``timeout`` seconds is an error
    (a peer that accepts and never answers ends the run ``timeout`` after ``seconds``, not 120 s)."""
    if client not in CLIENTS:
        raise ValueError(f"unknown client {client!r}: expected one of {', '.join(CLIENTS)}")
    KeepAliveClient(url)  # a URL it cannot use is refused here, not in every thread
    import httpx

    res = LoadResult(clients, seconds)
    lock = threading.Lock()
    stop_at = time.perf_counter() + seconds

    def one() -> None:
        with KeepAliveClient(url, timeout) if client == "http.client" else httpx.Client(timeout=timeout) as c:
            while time.perf_counter() < stop_at:
                t = time.perf_counter()
                try:
                    if isinstance(c, KeepAliveClient):
                        status, _, data = c.post("/v1/detect", body, content_type)
                    else:
                        status, _, data = httpx_post(c, url + "/v1/detect", body, content_type)
                except (httpx.HTTPError, OSError, http.client.HTTPException) as exc:
                    with lock:
                        res.errors.append(f"{type(exc).__name__}: {exc}")
                    time.sleep(0.05)  # a service that is down is not hammered in a tight loop
                    continue
                dt = time.perf_counter() - t
                with lock:
                    if status == 200:
                        try:
                            res.versions.add(int(json.loads(data)["calibration_version"]))
                        except (ValueError, KeyError, TypeError) as exc:
                            res.errors.append(f"200 without a calidet answer ({exc!r}): {data[:200]!r}")
                            continue
                        res.ok_latency.append(dt)
                    elif status == 503:
                        res.shed_latency.append(dt)
                        time.sleep(0.05)  # what a polite client does with Retry-After, shortened
                    else:
                        res.errors.append(f"{status}: {data[:200].decode(errors='replace')}")
            if isinstance(c, KeepAliveClient):
                with lock:
                    res.reconnects += c.reopened

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one) for _ in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    res.seconds = time.perf_counter() - t0
    return res


def multipart_file(field: str, filename: str, data: bytes) -> tuple[str, bytes]:
    """A ``multipart/form-data`` body of one file part: its Content-Type (with the boundary) and bytes,
    built once so that a benchmark's client does not rebuild it per request."""
    boundary = "calidet-" + secrets.token_hex(16)
    while boundary.encode() in data:  # the delimiter must not occur in the part
        boundary = "calidet-" + secrets.token_hex(16)
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="{field}"; filename="{filename}"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return f"multipart/form-data; boundary={boundary}", head + data + f"\r\n--{boundary}--\r\n".encode()
