"""End-to-end /v1/detect on a real uvicorn process (loopback): p50 / p99 latency of a ~120 k-point frame
and the server's own breakdown (parse, BEV, inference, decode + NMS, calibration, JSON serialisation), plus onnxruntime
against torch eager on the same model, threads and input (when torch is installed).

    python benchmarks/bench_service.py [--bundle models/default] [--requests 40]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from detector.bundle import load_bundle  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--threads", default="2")
    args = ap.parse_args()
    pts = simulate_frame("kitti64", 0, 0).scan.points
    body = pts.tobytes()
    with (
        tempfile.TemporaryDirectory() as state,
        ServiceProcess(args.bundle, Path(state), threads=args.threads) as svc,
    ):
        with httpx.Client(timeout=60) as c:
            for _ in range(3):
                c.post(
                    svc.url + "/v1/detect", content=body, headers={"Content-Type": "application/octet-stream"}
                )
            lat, stages = [], {}
            for _ in range(args.requests):
                t = time.perf_counter()
                r = c.post(
                    svc.url + "/v1/detect", content=body, headers={"Content-Type": "application/octet-stream"}
                )
                lat.append((time.perf_counter() - t) * 1e3)
                js = r.json()
                for k, v in js["frames"][0]["timing_ms"].items():
                    stages.setdefault(k, []).append(v)
                stages.setdefault("parse", []).append(js["timing_ms"]["parse"])
                timing = dict(part.split(";dur=") for part in r.headers["server-timing"].split(", "))
                stages.setdefault("serialize", []).append(float(timing["serialize"]))
    print(
        f"/v1/detect, {len(pts)} points, {args.requests} sequential requests, {args.threads} onnxruntime threads:"
    )
    print(f"  latency p50 {pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms")
    inf = statistics.median(stages["inference"])
    for k in ("parse", "bev", "session_wait", "inference", "decode_nms", "calibration", "serialize"):
        med = statistics.median(stages[k])
        print(f"  {k:<12} median {med:7.2f} ms  ({100 * med / inf:5.1f} % of inference)")
    from fastapi.encoders import jsonable_encoder

    def t_json(f) -> float:
        t = time.perf_counter()
        for _ in range(20):
            f()
        return (time.perf_counter() - t) / 20 * 1e3

    print(
        f"  serialising this response in-process: json.dumps {t_json(lambda: json.dumps(js)):.2f} ms, through"
        f" FastAPI's jsonable_encoder {t_json(lambda: json.dumps(jsonable_encoder(js))):.2f} ms"
    )
    rest = pct(lat, 50) - inf
    print(f"  everything outside inference: {rest:.1f} ms ({100 * rest / pct(lat, 50):.0f} % of p50)")

    try:
        import torch
    except ImportError:
        return
    from detector.bev import encode_bev
    from detector.runtime import DetectorRuntime

    bundle = load_bundle(args.bundle)
    bev = encode_bev(pts, bundle.geometry)[None]
    rt = DetectorRuntime(bundle, threads=int(args.threads))
    ckpt = ROOT / "runs" / "default" / "last.pt"
    if not ckpt.is_file():
        print("  (no runs/default/last.pt: torch comparison skipped)")
        return
    from training.train import load_checkpoint

    model, _, _, _ = load_checkpoint(ckpt)
    torch.set_num_threads(int(args.threads))
    x = torch.from_numpy(bev)

    def t_ort():
        rt.infer(bev)

    def t_torch():
        with torch.no_grad():
            model(x)

    for f in (t_ort, t_torch):
        f()
    reps = 15
    res = {}
    for name, f in (("onnxruntime", t_ort), ("torch eager", t_torch)):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        res[name] = statistics.median(ts) * 1e3
    print(
        f"  model only, batch 1: onnxruntime {res['onnxruntime']:.1f} ms, torch eager {res['torch eager']:.1f} ms,"
        f" ratio {res['torch eager'] / res['onnxruntime']:.2f}x"
    )


if __name__ == "__main__":
    main()
