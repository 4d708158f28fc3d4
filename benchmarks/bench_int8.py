"""fp32 against int8, in one interleaved run: bare onnxruntime inference of the same BEV input with the
same threads (the fp32 bundle, its int8 copy with float output heads, and optionally a copy with every
layer int8), then ``/v1/detect`` served from each bundle (one service per bundle, 1 worker).

Arms run in blocks of ``--block`` calls, in a shuffled order each round; the first call of each block is
discarded (the switch).

    python benchmarks/bench_int8.py --int8 models/default-int8 [--int8-all /tmp/int8all] [--requests 40]
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fp32", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--int8", type=Path, default=ROOT / "models" / "default-int8")
    ap.add_argument("--int8-all", type=Path, default=None, help="an int8 bundle with int8 heads too")
    ap.add_argument("--requests", type=int, default=40, help="measured calls per arm")
    ap.add_argument("--block", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    bundles = {"fp32": args.fp32, "int8": args.int8}
    if args.int8_all is not None:
        bundles["int8, heads int8 too"] = args.int8_all
    loaded = {k: load_bundle(p) for k, p in bundles.items()}
    if any(b.geometry != loaded["fp32"].geometry for b in loaded.values()):
        raise SystemExit("the bundles encode their input differently: not comparable")
    pts = simulate_frame("kitti64", 0, 0).scan.points
    body = pts.tobytes()
    bev = encode_bev(pts, loaded["fp32"].geometry)[None]
    runtimes = {k: DetectorRuntime(b, threads=args.threads, spinning="run") for k, b in loaded.items()}
    arms: dict[str, object] = {
        f"bare inference, {k}": (lambda rt=rt: rt.infer(bev)) for k, rt in runtimes.items()
    }
    lat: dict[str, list[float]] = {name: [] for name in arms}
    with tempfile.TemporaryDirectory() as state:
        served = ("fp32", "int8")
        services = {k: ServiceProcess(bundles[k], Path(state) / k, threads=str(args.threads)) for k in served}
        try:
            for s in services.values():
                s.start()
            client = httpx.Client(timeout=60)
            for k, s in services.items():
                url = s.url + "/v1/detect"
                name = f"/v1/detect, {k}"

                def post(url: str = url) -> None:
                    r = client.post(url, content=body, headers={"Content-Type": "application/octet-stream"})
                    r.raise_for_status()

                arms[name] = post
                lat[name] = []
                for _ in range(3):
                    post()
            rng = random.Random(args.seed)
            order = list(arms)
            rounds = -(-args.requests // (args.block - 1))
            for _ in range(rounds):
                rng.shuffle(order)
                for name in order:
                    f = arms[name]
                    for j in range(args.block):
                        t = time.perf_counter()
                        f()
                        if j:
                            lat[name].append((time.perf_counter() - t) * 1e3)
        finally:
            for s in services.values():
                s.stop()
    base = statistics.median(lat["bare inference, fp32"])
    print(f"| arm ({args.threads} threads) | p50 ms | p99 ms | p50 / fp32 bare |")
    print("|---|---|---|---|")
    for name, v in lat.items():
        p50, p99 = statistics.median(v), float(np.percentile(v, 99))
        print(f"| {name} | {p50:.1f} | {p99:.1f} | {p50 / base:.2f}x |")
    for k, b in loaded.items():
        print(f"{k}: {b.onnx_path.stat().st_size / 1e6:.2f} MB ONNX, sha256 {b.onnx_sha256[:8]}")


if __name__ == "__main__":
    main()
