"""calidet's /v1/detect against the floor under it, in one interleaved run: the same pipeline in-process
(parse, BEV, onnxruntime, decode + NMS, calibration, the JSON answer; no HTTP) and bare onnxruntime
inference of the same input and threads, for one client (p50 / p99) and for ``--clients`` concurrent
clients (throughput), at each workers x threads split; with ``--bentoml PYTHON`` (the interpreter of a
virtual environment holding bentoml, e.g. ``python -m venv /tmp/bento && /tmp/bento/bin/pip install
bentoml==1.4.40``) also the same pipeline served by BentoML (benchmarks/peers/bento_calidet.py; the
frame as a file upload), its detections checked equal to calidet's. Arms are interleaved in a shuffled
order each round, and the first request after each switch is discarded.

    python benchmarks/bench_peers.py [--splits 1x2,2x1] [--requests 40] [--clients 4] [--seconds 6]
        [--bentoml /tmp/bento/bin/python] [--client http.client|httpx]

The HTTP arms' client is ``http.client`` on one keep-alive connection (service/loadgen.py:
KeepAliveClient; BentoML's multipart body built once), unless ``--client httpx``: httpx spends ~3 ms
more CPU per request on this machine's cores, which the HTTP arms would otherwise carry.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import random
import shutil
import signal
import site
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess, free_port  # noqa: E402
from service.loadgen import CLIENTS, KeepAliveClient, multipart_file, run_load  # noqa: E402

THRESHOLD, LEVELS = 0.1, (0.68, 0.95)


def _pipeline(bundle_dir: Path, state: Path, threads: int, bare: bool):
    """One request's work in-process, as a function of the body: the service's pipeline (parse,
    engine, JSON), or bare inference of the frame's BEV."""
    from detector.bev import encode_bev
    from detector.bundle import load_bundle
    from detector.pointio import parse_raw
    from detector.runtime import DetectorRuntime
    from service.engine import Engine
    from service.settings import Settings
    from service.store import open_store

    bundle = load_bundle(bundle_dir)
    # bare inference as onnxruntime comes (its threads spinning); the pipeline as the service runs it
    rt = DetectorRuntime(bundle, threads=threads, spinning=True if bare else Settings().onnx_spinning)
    if bare:
        cache: dict[int, np.ndarray] = {}

        def run_bare(body: bytes) -> None:
            if id(body) not in cache:
                cache[id(body)] = encode_bev(parse_raw(body, "kitti"), bundle.geometry)[None]
            rt.infer(cache[id(body)])

        return run_bare
    engine = Engine(bundle, rt, open_store(Settings(bundle=bundle_dir, state_dir=state), bundle))

    def run(body: bytes) -> None:
        result = engine.detect([parse_raw(body, "kitti", "body", 400_000)], THRESHOLD, LEVELS, True)
        orjson.dumps(result, option=orjson.OPT_SERIALIZE_NUMPY)  # as the service serialises it

    return run


def _proc_load(bundle_dir, state, threads, bare, body, n_threads, seconds, max_concurrency, out) -> None:
    """In a process of its own (one per worker): ``n_threads`` closed-loop callers of the in-process
    pipeline for ``seconds``, at most ``max_concurrency`` inside it at once (the service's limit)."""
    f = _pipeline(Path(bundle_dir), Path(state), threads, bare)
    f(body)
    gate = threading.Semaphore(max_concurrency)
    lat: list[float] = []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def caller() -> None:
        while time.perf_counter() < stop:
            t = time.perf_counter()
            with gate:
                f(body)
            with lock:
                lat.append(time.perf_counter() - t)

    t0 = time.perf_counter()
    ts = [threading.Thread(target=caller) for _ in range(n_threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put((lat, time.perf_counter() - t0))  # elapsed: the window plus the requests still in it


def inprocess_load(bundle_dir, state, workers, threads, bare, body, clients, seconds) -> dict:
    """Closed-loop throughput of the in-process pipeline: ``workers`` processes sharing ``clients``."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    share = [clients // workers + (1 if i < clients % workers else 0) for i in range(workers)]
    procs = [
        ctx.Process(
            target=_proc_load,
            args=(str(bundle_dir), str(Path(state) / f"w{i}"), threads, bare, body, n, seconds, 2, q),
        )
        for i, n in enumerate(share)
        if n
    ]
    for p in procs:
        p.start()
    got = [q.get() for _ in procs]
    for p in procs:
        p.join()
    ms = np.asarray([x for lat, _ in got for x in lat]) * 1e3
    # completed requests over the elapsed time, as run_load counts calidet's: a request started just
    # before the window closed counts, and so does the time it took
    return {"req_s": sum(len(lat) / elapsed for lat, elapsed in got), "p50": float(np.percentile(ms, 50))}


@contextmanager
def bentoml_service(python: str, bundle: Path, state: Path, workers: int, threads: int):
    """``bentoml serve`` of benchmarks/peers/bento_calidet.py with the given interpreter; calidet's
    code and this environment's packages are appended to its path (a sitecustomize), after bentoml's
    own. Yields the base URL."""
    work = Path(tempfile.mkdtemp(prefix="bento-"))
    shutil.copy(ROOT / "benchmarks" / "peers" / "bento_calidet.py", work / "bento_calidet.py")
    extra = [str(ROOT), *site.getsitepackages()]
    (work / "sitecustomize.py").write_text(f"import sys\nsys.path.extend({extra!r})\n")
    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(work),
        "PEER_BUNDLE": str(bundle),
        "PEER_STATE": str(state),
        "PEER_WORKERS": str(workers),
        "PEER_THREADS": str(threads),
    }
    cmd = [python, "-m", "bentoml", "serve", "bento_calidet:Calidet", "--port", str(port)]
    log = (work / "bentoml.log").open("wb")
    proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=log, stderr=log, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while True:
            if proc.poll() is not None or time.time() > deadline:
                tail = (work / "bentoml.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"bentoml serve did not start; its log ends:\n{tail}")
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        yield url
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:  # it exited on its own (a failed start): nothing to stop
            pass
        log.close()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(work, ignore_errors=True)


def upload_load(url: str, body: bytes, clients: int, seconds: float, client: str) -> float:
    """Closed-loop requests per second of BentoML's /detect (the frame as a file upload)."""
    done = []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def one() -> None:
        post, close = _poster(url, client)  # a connection per client thread
        try:
            while time.perf_counter() < stop:
                status, text = post("/detect", body, upload=True)
                assert status == 200, text
                with lock:
                    done.append(1)
        finally:
            close()

    t0 = time.perf_counter()
    ts = [threading.Thread(target=one) for _ in range(clients)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return len(done) / (time.perf_counter() - t0)  # over the elapsed time, as run_load counts


def _poster(url: str, client: str):
    """``(post, close)``: ``post(path, body, upload=False) -> (status, text)`` over one connection of
    ``client``, for one thread; an upload sends ``body`` as BentoML's ``points`` file part."""
    if client == "httpx":
        c = httpx.Client(timeout=120)

        def post(path: str, body: bytes, upload: bool = False) -> tuple[int, str]:
            if upload:
                r = c.post(url + path, files={"points": ("frame.bin", body)})
            else:
                r = c.post(url + path, content=body, headers={"Content-Type": "application/octet-stream"})
            return r.status_code, r.text

        return post, c.close
    k = KeepAliveClient(url)
    forms: dict[int, tuple[str, bytes]] = {}

    def post(path: str, body: bytes, upload: bool = False) -> tuple[int, str]:
        if upload:
            if id(body) not in forms:
                forms[id(body)] = multipart_file("points", "frame.bin", body)
            ctype, data = forms[id(body)]
        else:
            ctype, data = "application/octet-stream", body
        a = k.post(path, data, ctype)
        return a.status, a.body.decode(errors="replace")

    return post, k.close


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--splits", default="1x2,2x1", help="WORKERSxTHREADS, comma-separated")
    ap.add_argument("--requests", type=int, default=40, help="sequential requests per arm (latency)")
    ap.add_argument("--block", type=int, default=5, help="requests per arm in a row, the first discarded")
    ap.add_argument("--clients", type=int, default=4, help="concurrent clients for the throughput column")
    ap.add_argument("--seconds", type=float, default=6.0, help="per throughput cell")
    ap.add_argument("--bentoml", default=None, help="python of a venv with bentoml: add BentoML as a peer")
    ap.add_argument("--client", choices=CLIENTS, default=CLIENTS[0], help="the HTTP arms' client")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    body = simulate_frame("kitti64", 0, 0).scan.points.tobytes()
    rng = random.Random(args.seed)
    rows = []
    for split in args.splits.split(","):
        workers, threads = (int(v) for v in split.split("x"))
        with tempfile.TemporaryDirectory() as state, contextlib.ExitStack() as stack:
            svc = stack.enter_context(
                ServiceProcess(
                    args.bundle, Path(state) / "svc", workers=workers, threads=str(threads), max_queue="64"
                )
            )
            bento = (
                stack.enter_context(
                    bentoml_service(args.bentoml, args.bundle, Path(state) / "bento", workers, threads)
                )
                if args.bentoml
                else None
            )
            to_svc, close_svc = _poster(svc.url, args.client)
            stack.callback(close_svc)

            def http(body=body, post=to_svc) -> None:
                status, text = post("/v1/detect", body)
                assert status == 200, text

            arms = {
                "calidet": http,
                "in-process pipeline": _pipeline(args.bundle, Path(state) / "inproc", threads, False),
                "bare inference": _pipeline(args.bundle, Path(state) / "bare", threads, True),
            }
            if bento is not None:
                to_bento, close_bento = _poster(bento, args.client)
                stack.callback(close_bento)

                def peer(body=body, post=to_bento) -> None:
                    status, text = post("/detect", body, upload=True)
                    assert status == 200, text

                arms["BentoML"] = peer
                mine = json.loads(to_svc("/v1/detect", body)[1])["frames"][0]["detections"]
                theirs = json.loads(to_bento("/detect", body, upload=True)[1])
                if theirs["frames"][0]["detections"] != mine:
                    sys.exit("BentoML's detections differ from calidet's")
            http_arms = (http, arms.get("BentoML"))
            lat: dict[str, list[float]] = {k: [] for k in arms}
            for f in arms.values():
                for _ in range(3):
                    f() if f in http_arms else f(body)
            names = list(arms)
            for _ in range(-(-args.requests // (args.block - 1))):
                rng.shuffle(names)
                for name in names:
                    f = arms[name]
                    for k in range(args.block):
                        t = time.perf_counter()
                        f() if f in http_arms else f(body)
                        if k:
                            lat[name].append((time.perf_counter() - t) * 1e3)
            del arms  # the in-process sessions: their memory and threads out of the way
            tput: dict[str, list[float]] = {"calidet": [], "in-process pipeline": []}
            if bento is not None:
                tput["BentoML"] = []
            order = list(tput) * 2
            rng.shuffle(order)
            run_load(
                svc.url, body, clients=args.clients, seconds=1.0, client=args.client
            )  # warm every worker
            for name in order:
                if name == "calidet":
                    s = run_load(
                        svc.url, body, clients=args.clients, seconds=args.seconds, client=args.client
                    ).summary()
                    tput[name].append(s["throughput_rps"])
                elif name == "BentoML":
                    tput[name].append(upload_load(bento, body, args.clients, args.seconds, args.client))
                else:
                    r = inprocess_load(
                        args.bundle, state, workers, threads, False, body, args.clients, args.seconds
                    )
                    tput[name].append(r["req_s"])
        bare = statistics.median(lat["bare inference"])
        for name, xs in lat.items():
            rows.append(
                {
                    "split": split,
                    "arm": name,
                    "p50_ms": round(float(np.percentile(xs, 50)), 1),
                    "p99_ms": round(float(np.percentile(xs, 99)), 1),
                    "p50_over_bare": round(float(np.percentile(xs, 50)) / bare, 2),
                    "req_s": round(statistics.mean(tput[name]), 1) if name in tput else None,
                }
            )
    print(
        f"{len(body) // 16} points, {args.requests} sequential requests per arm; "
        f"throughput: {args.clients} closed-loop clients, {args.seconds:g} s per cell, 2 cells each; "
        f"HTTP client {args.client}"
    )
    print(f"| split | arm | p50 ms | p99 ms | p50 / bare inference | req/s, {args.clients} clients |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        rps = "" if r["req_s"] is None else f"{r['req_s']:.1f}"
        print(
            f"| {r['split']} | {r['arm']} | {r['p50_ms']} | {r['p99_ms']} | {r['p50_over_bare']:.2f}x | {rps} |"
        )
    for split in args.splits.split(","):
        got = {r["arm"]: r for r in rows if r["split"] == split}
        print(
            f"{split}: calidet throughput {got['calidet']['req_s'] / got['in-process pipeline']['req_s']:.2f}x "
            f"the in-process floor's"
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
