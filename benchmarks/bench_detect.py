"""Where a /v1/detect request's time goes, against bare onnxruntime inference of the same input with the
same threads, in one interleaved run: per-stage medians reported by the service itself (parse, BEV,
inference, decode + NMS, calibration and response building, JSON serialisation) and what is left for
HTTP and the Python between stages; optionally several source trees side by side (before / after a
change: ``git worktree add /tmp/before <commit>``) and the same pipeline in-process (no HTTP).

Arms run in blocks of ``--block`` requests, in a shuffled order each round; the first request of each
block is discarded (the switch). The answers of every tree must be byte-identical (timings aside).

    python benchmarks/bench_detect.py [--requests 40] [--threads 2] [--trees .,/tmp/before] [--inprocess]
        [--client http.client|httpx]

The client is ``http.client`` on one keep-alive connection (service/loadgen.py: KeepAliveClient) unless
``--client httpx``, which spends ~3 ms more of these cores per request.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from detector.bev import encode_bev  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402
from service.loadgen import CLIENTS, Answer, KeepAliveClient, httpx_post  # noqa: E402

STAGES = (
    "parse",
    "bev",
    "session_wait",
    "inference",
    "decode_nms",
    "calibration",
    "build",
    "respond",
    "serialize",
)


def untimed(body: bytes) -> str:
    doc = json.loads(body)
    doc.pop("timing_ms", None)
    for f in doc.get("frames", []):
        f.pop("timing_ms", None)
    return json.dumps(doc)


def server_stages(r: Answer) -> dict[str, float]:
    """The service's own stage times of one answer (body timings and its Server-Timing header)."""
    js = r.json()
    fr = js["frames"][0]["timing_ms"]
    out = {k: fr[k] for k in ("bev", "inference", "decode_nms", "calibration")}
    out["session_wait"] = fr.get("session_wait", 0.0)  # trees before 2026-12-24 count it in inference
    out["parse"] = js["timing_ms"]["parse"]
    out["respond"] = js["timing_ms"].get("respond", 0.0)
    timing = dict(part.split(";dur=") for part in r.headers.get("server-timing", "").split(", ") if part)
    out["serialize"] = float(timing.get("serialize", 0.0))
    if "build" in timing:  # response building, inside "calibration" in the body's timings
        out["build"] = float(timing["build"])
        out["calibration"] -= out["build"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--requests", type=int, default=40, help="measured requests per arm")
    ap.add_argument("--block", type=int, default=5, help="requests per arm in a row (the first discarded)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--trees", default=str(ROOT), help="source trees to serve from, comma-separated")
    ap.add_argument("--inprocess", action="store_true", help="also the pipeline in-process (this tree)")
    ap.add_argument("--env", default="", help="extra CALIDET_ settings for every service, k=v,k=v")
    ap.add_argument("--client", choices=CLIENTS, default=CLIENTS[0], help="the HTTP client")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    extra = dict(kv.split("=", 1) for kv in args.env.split(",") if kv)
    bundle = load_bundle(args.bundle)
    pts = simulate_frame("kitti64", 0, 0).scan.points
    body = pts.tobytes()
    bev = encode_bev(pts, bundle.geometry)[None]
    trees = [Path(t).resolve() for t in args.trees.split(",")]
    names = [t.name if t != ROOT else "this tree" for t in trees]
    rt = DetectorRuntime(bundle, threads=args.threads)  # as onnxruntime comes: its threads spin
    rt_still = DetectorRuntime(bundle, threads=args.threads, spinning="off")
    rt_run = DetectorRuntime(bundle, threads=args.threads, spinning="run")  # the service's default
    lat: dict[str, list[float]] = {
        "bare inference": [],
        "bare inference, no spinning": [],
        "bare inference, spinning only in a run": [],
    }
    stages: dict[str, dict[str, list[float]]] = {}
    answers: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as state:
        services = [
            ServiceProcess(args.bundle, Path(state) / f"s{i}", root=t, threads=str(args.threads), **extra)
            for i, t in enumerate(trees)
        ]
        engine = None
        if args.inprocess:
            from service.engine import Engine
            from service.settings import Settings
            from service.store import open_store

            settings = Settings(bundle=args.bundle, state_dir=Path(state) / "inproc")
            runtime = DetectorRuntime(bundle, threads=args.threads, spinning=settings.onnx_spinning)
            engine = Engine(bundle, runtime, open_store(settings, bundle))
            lat["in-process pipeline"] = []
        try:
            for s in services:
                s.start()
            if args.client == "httpx":
                clients = [httpx.Client(timeout=60) for _ in services]

                def post(i: int) -> Answer:
                    return httpx_post(
                        clients[i], services[i].url + "/v1/detect", body, "application/octet-stream"
                    )
            else:
                lean = [KeepAliveClient(s.url) for s in services]

                def post(i: int) -> Answer:
                    return lean[i].post("/v1/detect", body, "application/octet-stream")

            arms: list[tuple[str, object]] = [
                ("bare inference", lambda: rt.infer(bev)),
                ("bare inference, no spinning", lambda: rt_still.infer(bev)),
                ("bare inference, spinning only in a run", lambda: rt_run.infer(bev)),
            ]
            if engine is not None:
                from detector.pointio import parse_raw

                arms.append(
                    (
                        "in-process pipeline",
                        lambda: engine.detect([parse_raw(body, "kitti", "body")], 0.1, (0.68, 0.95), True),
                    )
                )
            for i, name in enumerate(names):
                lat[name] = []
                stages[name] = {k: [] for k in STAGES}
                arms.append((name, i))
                r = post(i)
                answers[name] = untimed(r.body)
                for _ in range(2):
                    post(i)
            for _name, f in arms:
                if callable(f):
                    f()
            rng = random.Random(args.seed)
            per_block = args.block - 1
            rounds = -(-args.requests // per_block)
            for _ in range(rounds):
                rng.shuffle(arms)
                for name, f in arms:
                    for k in range(args.block):
                        t = time.perf_counter()
                        if callable(f):
                            f()
                            r = None
                        else:
                            r = post(f)
                        ms = (time.perf_counter() - t) * 1e3
                        if k == 0:
                            continue
                        lat[name].append(ms)
                        if r is not None:
                            assert r.status == 200, r.body[:300]
                            for st, v in server_stages(r).items():
                                stages[name][st].append(v)
        finally:
            for s in services:
                s.stop()
    bare = statistics.median(lat["bare inference"])
    print(
        f"/v1/detect, {len(pts)} points (kitti64 sim frame), 1 worker x {args.threads} onnxruntime threads, "
        f"{args.requests} requests per arm in blocks of {args.block}, HTTP client {args.client}"
    )
    print("| arm | p50 ms | p99 ms | p50 / bare inference |")
    print("|---|---|---|---|")
    for name, xs in lat.items():
        p50, p99 = float(np.percentile(xs, 50)), float(np.percentile(xs, 99))
        print(f"| {name} | {p50:.1f} | {p99:.1f} | {p50 / bare:.2f}x |")
    for name in names:
        st = {k: statistics.median(v) for k, v in stages[name].items() if v}
        p50 = float(np.percentile(lat[name], 50))
        rest = p50 - sum(st.values())
        parts = ", ".join(f"{k} {v:.2f}" for k, v in st.items())
        print(f"{name}: {parts}; HTTP + between stages {rest:.2f} ms (medians, ms)")
    if len(set(answers.values())) > 1:
        print("ANSWERS DIFFER between trees:", {n: len(a) for n, a in answers.items()})
        sys.exit(1)
    print("answers (timings aside) byte-identical across trees:", len(answers) > 1 or "one tree")


if __name__ == "__main__":
    main()
