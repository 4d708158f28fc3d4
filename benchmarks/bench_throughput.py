"""Throughput of the real service under 1, 2, 4, 8 concurrent clients for each split of uvicorn workers
and onnxruntime threads on this machine, with p50 / p99 latency, 503s shed, and the service's resident
memory (all its processes). Each client sends a ~120 k-point kitti64 frame back to back.

    python benchmarks/bench_throughput.py [--seconds 10] [--splits 1x2,2x1,1x1,2x2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402
from service.loadgen import run_load  # noqa: E402


def rss_mb(pid: int) -> float:
    """Resident memory of a process and all its descendants, from /proc."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            status = Path(f"/proc/{p}/status").read_text()
            total += int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("VmRSS:")))
            for task in Path(f"/proc/{p}/task").iterdir():
                children = (task / "children").read_text().split()
                todo.extend(int(c) for c in children)
        except (FileNotFoundError, ProcessLookupError, StopIteration):
            continue
    return total / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", default="1,2,4,8")
    ap.add_argument("--splits", default="1x2,2x1,1x1,2x2", help="WORKERSxTHREADS, comma-separated")
    args = ap.parse_args()
    body = simulate_frame("kitti64", 0, 0).scan.points.tobytes()
    clients = [int(c) for c in args.clients.split(",")]
    rows = []
    print(f"{args.seconds:g} s per cell, ~{len(body) // 16} points per request")
    print("| workers x threads | clients | req/s | p50 ms | p99 ms | 503s | errors | RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    for split in args.splits.split(","):
        workers, threads = (int(v) for v in split.split("x"))
        with (
            tempfile.TemporaryDirectory() as state,
            ServiceProcess(
                args.bundle, Path(state), workers=workers, threads=str(threads), max_queue="64"
            ) as svc,
        ):
            run_load(svc.url, body, clients=max(clients), seconds=2.0)  # warm every worker
            for n in clients:
                s = run_load(svc.url, body, clients=n, seconds=args.seconds).summary()
                mem = rss_mb(svc.proc.pid)
                rows.append({"workers": workers, "threads": threads, **s, "rss_mb": round(mem, 1)})
                print(
                    f"| {workers} x {threads} | {n} | {s['throughput_rps']:.1f} | {s['p50_ms']} | {s['p99_ms']} "
                    f"| {s['shed_503']} | {s['errors']} | {mem:.0f} |",
                    flush=True,
                )
    best = {}
    for n in clients:
        cell = max((r for r in rows if r["clients"] == n), key=lambda r: r["throughput_rps"])
        best[n] = f"{cell['workers']}x{cell['threads']}"
    print("best split per client count:", json.dumps(best))
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
