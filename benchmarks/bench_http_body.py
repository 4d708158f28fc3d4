"""What receiving a /v1/detect-sized body (1.9 MB) costs on loopback, per HTTP parser and app layer, in
one interleaved run: plain TCP (a socket reading into a preallocated buffer), then uvicorn serving a
bare ASGI app, the same behind the service's body guard, a Starlette route reading ``request.body()``,
and that behind the guard, each under the guarded httptools and h11 protocols of ``calidet serve`` and
plain httptools. Every app answers with the moment its body was complete (``x-done``, perf_counter: one
clock on one machine), so "body" is the client's send start to that moment.

    python benchmarks/bench_http_body.py [--rounds 10] [--mb 1.9]
"""

from __future__ import annotations

import argparse
import http.client
import os
import random
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.launch import free_port  # noqa: E402

PARSERS = {
    "httptools, guarded": "service.protocol:GuardedHttpToolsProtocol",
    "h11, guarded": "service.protocol:GuardedH11Protocol",
    "httptools, plain": "httptools",
}
APPS = ("raw", "raw_guarded", "starlette", "starlette_guarded")


def build_app(name: str):  # noqa: ANN201 - an ASGI app
    """The app a worker serves (built in the worker from ``--serve-app``)."""
    from starlette.applications import Starlette
    from starlette.responses import Response
    from starlette.routing import Route

    from service.body_limit import BodyLimitMiddleware

    async def raw(scope, receive, send) -> None:  # noqa: ANN001
        if scope["type"] != "http":
            return
        more = True
        while more:
            msg = await receive()
            more = msg.get("more_body", False)
        done = str(time.perf_counter()).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [(b"content-length", b"2"), (b"x-done", done)],
            }
        )
        await send({"type": "http.response.body", "body": b"ok"})

    async def endpoint(request):  # noqa: ANN001, ANN202
        await request.body()
        return Response(b"ok", headers={"x-done": str(time.perf_counter())})

    star = Starlette(routes=[Route("/v1/detect", endpoint, methods=["POST"])])
    base = raw if name.startswith("raw") else star
    if name.endswith("_guarded"):
        return BodyLimitMiddleware(base, max_bytes=64 << 20, timeout_s=30.0, min_rate=65536.0)
    return base


def raw_tcp(body: bytes, reps: int) -> float:
    """p50 ms of sending ``body`` to a thread that reads it into a preallocated buffer and answers 2 bytes."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    n = len(body)

    def serve() -> None:
        conn, _ = srv.accept()
        view = memoryview(bytearray(n))
        while True:
            got = 0
            while got < n:
                k = conn.recv_into(view[got:], n - got)
                if not k:
                    return
                got += k
            conn.sendall(b"ok")

    threading.Thread(target=serve, daemon=True).start()
    cl = socket.create_connection(("127.0.0.1", srv.getsockname()[1]))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        cl.sendall(body)
        cl.recv(2)
        times.append((time.perf_counter() - t) * 1e3)
    cl.close()
    return statistics.median(times[5:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10, help="shuffled rounds of 5 requests per arm")
    ap.add_argument("--mb", type=float, default=1.9, help="body size in MB")
    ap.add_argument("--serve-app", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--http", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_app:  # a worker
        import uvicorn

        uvicorn.run(
            build_app(args.serve_app), host="127.0.0.1", port=args.port, http=args.http, log_level="warning"
        )
        return
    body = b"\0" * int(args.mb * 1e6)
    procs, conns = [], {}
    try:
        for pname, impl in PARSERS.items():
            for app in APPS:
                port = free_port()
                cmd = [sys.executable, __file__, "--serve-app", app, "--port", str(port), "--http", impl]
                env = {**os.environ, "PYTHONPATH": str(ROOT)}
                procs.append(subprocess.Popen(cmd, env=env, cwd=ROOT, start_new_session=True))
                for _ in range(100):
                    try:
                        httpx.get(f"http://127.0.0.1:{port}/", timeout=1.0)
                        break
                    except httpx.HTTPError:
                        time.sleep(0.1)
                conns[(pname, app)] = http.client.HTTPConnection("127.0.0.1", port)

        def one(key: tuple[str, str]) -> tuple[float, float]:
            conn = conns[key]
            t = time.perf_counter()
            conn.request(
                "POST", "/v1/detect", body=body, headers={"Content-Type": "application/octet-stream"}
            )
            r = conn.getresponse()
            r.read()
            assert r.status == 200, r.status
            return (time.perf_counter() - t) * 1e3, (float(r.getheader("x-done")) - t) * 1e3

        total: dict[tuple[str, str], list[float]] = {k: [] for k in conns}
        received: dict[tuple[str, str], list[float]] = {k: [] for k in conns}
        for k in conns:
            for _ in range(3):
                one(k)
        arms = list(conns)
        rng = random.Random(0)
        for _ in range(args.rounds):
            rng.shuffle(arms)
            for k in arms:
                for j in range(5):
                    a, b = one(k)
                    if j:  # the first request after a switch is discarded
                        total[k].append(a)
                        received[k].append(b)
    finally:
        for p in procs:
            p.terminate()
    print(f"{len(body) / 1e6:.1f} MB body, p50 ms ({args.rounds * 4} requests per arm, interleaved)")
    print(f"plain TCP round trip: {raw_tcp(body, 50):.2f} ms")
    print("| parser | app | body received | whole request |")
    print("|---|---|---|---|")
    for (pname, app), xs in total.items():
        print(
            f"| {pname} | {app} | {statistics.median(received[(pname, app)]):.2f} | {statistics.median(xs):.2f} |"
        )


if __name__ == "__main__":
    main()
