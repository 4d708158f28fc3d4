"""``calidet serve``: uvicorn over the app factory; flags override the CALIDET_* environment."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from detector.cliargs import port, positive_int, seconds


def _metrics_dir() -> str:
    """A fresh prometheus_client multiprocess directory for this server start, set before any worker
    (or this process, with one worker) imports prometheus_client: the workers' counters add up in
    /metrics. An operator's PROMETHEUS_MULTIPROC_DIR is used, emptied of a previous run's files."""
    import tempfile

    given = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if given:
        path = Path(given)
        path.mkdir(parents=True, exist_ok=True)
        for f in path.glob("*.db"):
            f.unlink()
    else:
        path = Path(tempfile.mkdtemp(prefix="calidet-metrics-"))
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(path)
    return "" if given else str(path)


def _serve(args: argparse.Namespace) -> int:
    import shutil
    import signal
    import sys
    import tempfile

    import uvicorn

    if args.bundle:
        os.environ["CALIDET_BUNDLE"] = str(args.bundle)
    if args.state_dir:
        os.environ["CALIDET_STATE_DIR"] = str(args.state_dir)
    if args.threads:
        os.environ["CALIDET_THREADS"] = str(args.threads)
    if args.workers:
        os.environ["CALIDET_WORKERS"] = str(args.workers)
    from .protocol import PROTOCOLS
    from .settings import STARTED_DIR_ENV, Settings

    settings = Settings()  # fail fast on bad settings, before workers start
    # uvicorn re-raises the SIGTERM it shut down on once it is done: leave through the finally below
    signal.signal(signal.SIGTERM, lambda signum, _: sys.exit(128 + signum))
    own_dir = _metrics_dir()
    # each worker leaves a file here once its app has loaded: uvicorn's supervisor of several workers
    # exits 0 when every worker failed to start, which a process manager would take for a clean stop
    started = tempfile.mkdtemp(prefix="calidet-started-")
    os.environ[STARTED_DIR_ENV] = started
    try:
        uvicorn.run(
            "service.app:app_from_env",
            factory=True,
            host=args.host,
            port=args.port,
            workers=settings.workers,
            log_level=args.log_level,
            # a request-head deadline and a head size limit on either parser (service/protocol.py):
            # uvicorn's own have no deadline, so a slow or endless head would hold a connection
            http=PROTOCOLS[settings.http_parser],
            h11_max_incomplete_event_size=settings.max_header_kb * 1024,
            timeout_keep_alive=settings.keep_alive_s,
            timeout_graceful_shutdown=settings.graceful_shutdown_s,
        )
        if not any(Path(started).iterdir()):
            print("calidet serve: error: no worker started (see the log above)", file=sys.stderr)
            return 3  # uvicorn's own code for a failed start (it exits so itself with one worker)
    finally:
        shutil.rmtree(started, ignore_errors=True)
        if own_dir:
            shutil.rmtree(own_dir, ignore_errors=True)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve the model over HTTP (FastAPI + onnxruntime, no torch)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    p.add_argument("--port", type=port, default=8000, help="port (8000)")
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (default CALIDET_WORKERS or 2)"
    )
    p.add_argument(
        "--bundle", type=Path, default=None, help="model bundle (default: CALIDET_BUNDLE or models/default)"
    )
    p.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        help="calibrator store (default CALIDET_STATE_DIR or ~/.local/state/calidet)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="onnxruntime threads per worker (default: cores / workers)"
    )
    p.add_argument("--log-level", default="info", help="uvicorn log level")
    p.set_defaults(func=_serve)
    register_loadtest(sub)


def _loadtest(args: argparse.Namespace) -> int:
    import json

    from detector.pointio import read_points

    from .loadgen import run_load

    body = read_points(args.frame).astype("<f4").tobytes()
    res = run_load(
        args.url.rstrip("/"), body, args.clients, args.seconds, client=args.client, timeout=args.timeout
    )
    print(json.dumps(res.summary()))
    return 0 if not res.errors else 1


def register_loadtest(sub: argparse._SubParsersAction) -> None:
    from .loadgen import CLIENTS

    p = sub.add_parser("loadtest", help="N clients POST a frame to a running service for a bounded time")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the running service")
    p.add_argument("--frame", type=Path, required=True, help="a point file (.bin, .pcd.bin, .pcd, .npy)")
    p.add_argument("--clients", type=positive_int, default=8, help="concurrent clients")
    p.add_argument("--seconds", type=seconds, default=30.0, help="how long to send")
    p.add_argument(
        "--timeout",
        type=seconds,
        default=30.0,
        help="seconds a request may take before it counts as an error (a peer that never answers)",
    )
    p.add_argument(
        "--client",
        choices=CLIENTS,
        default=CLIENTS[0],
        help="HTTP client of each sender (http.client: ~1 ms of CPU a 1.9 MB request, httpx ~4)",
    )
    p.set_defaults(func=_loadtest)
