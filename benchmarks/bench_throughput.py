"""Throughput of the real service under 1, 2, 4, 8 concurrent clients for each split of uvicorn workers
and onnxruntime threads on this machine, with p50 / p99 latency, 503s shed, and the service's resident
memory (all its processes). Each client sends a ~120 k-point kitti64 frame back to back.

``--spinning run,off,on`` runs every split with each onnxruntime spinning mode (CALIDET_ONNX_SPINNING),
both services up at once and their cells interleaved (``--reps`` times each, in a shuffled order), and
reports the CPU time the idle service burns in the half second after one request.

``--trees A,B`` does the same with the service served from several source trees (before / after a
change: ``git worktree add /tmp/before <commit>``).

    python benchmarks/bench_throughput.py [--seconds 10] [--splits 1x2,2x1,1x1,2x2] [--spinning run,off,on]
        [--trees .,/tmp/before] [--reps 2]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import httpx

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


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo.extend(int(c) for c in (task / "children").read_text().split())
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its descendants so far."""
    total = 0.0
    for p in _tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def idle_cpu_ms(url: str, pid: int, body: bytes, after_s: float = 0.5, reps: int = 5) -> float:
    """Median CPU milliseconds the service uses in the ``after_s`` seconds after one answered request
    (onnxruntime threads spinning for work that does not come)."""
    got = []
    with httpx.Client(timeout=60) as c:
        for _ in range(reps):
            c.post(url + "/v1/detect", content=body, headers={"Content-Type": "application/octet-stream"})
            t0 = cpu_s(pid)
            time.sleep(after_s)
            got.append((cpu_s(pid) - t0) * 1e3)
            time.sleep(0.5)
    return sorted(got)[len(got) // 2]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", default="1,2,4,8")
    ap.add_argument("--splits", default="1x2,2x1,1x1,2x2", help="WORKERSxTHREADS, comma-separated")
    ap.add_argument("--spinning", default="", help="onnxruntime spinning modes to compare, e.g. run,off,on")
    ap.add_argument("--trees", default="", help="source trees to compare (git worktrees), comma-separated")
    ap.add_argument("--reps", type=int, default=1, help="cells per variant and client count (interleaved)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    body = simulate_frame("kitti64", 0, 0).scan.points.tobytes()
    clients = [int(c) for c in args.clients.split(",")]
    spins = [v for v in args.spinning.split(",") if v] or [None]
    trees = [Path(t).resolve() for t in args.trees.split(",") if t] or [ROOT]
    variants = [(t, spin) for t in trees for spin in spins]

    def label(v: tuple[Path, str | None]) -> str:
        tree, spin = v
        name = "" if len(trees) == 1 else ("this tree" if tree == ROOT else tree.name)
        return ", ".join(x for x in (name, "" if spin is None else f"spinning {spin}") if x) or "-"

    rng = random.Random(args.seed)
    rows = []
    print(f"{args.seconds:g} s per cell, ~{len(body) // 16} points per request")
    print("| workers x threads | variant | clients | req/s | p50 ms | p99 ms | 503s | errors | RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for split in args.splits.split(","):
        workers, threads = (int(v) for v in split.split("x"))
        with tempfile.TemporaryDirectory() as state, ExitStack() as stack:
            svcs = {}
            for k, (tree, spin) in enumerate(variants):
                extra = {} if spin is None else {"onnx_spinning": spin}
                svcs[(tree, spin)] = stack.enter_context(
                    ServiceProcess(
                        args.bundle,
                        Path(state) / f"v{k}",
                        workers=workers,
                        root=tree,
                        threads=str(threads),
                        max_queue="64",
                        **extra,
                    )
                )
            for svc in svcs.values():
                run_load(svc.url, body, clients=max(clients), seconds=2.0)  # warm every worker
            if spins != [None]:
                for v, svc in svcs.items():
                    ms = idle_cpu_ms(svc.url, svc.proc.pid, body)
                    print(f"{workers} x {threads}, {label(v)}: {ms:.0f} CPU-ms in the 0.5 s after a request")
                    rows.append(
                        {"workers": workers, "threads": threads, "variant": label(v), "idle_cpu_ms": ms}
                    )
            for n in clients:
                order = [v for v in variants for _ in range(args.reps)]
                rng.shuffle(order)
                for v in order:
                    svc = svcs[v]
                    s = run_load(svc.url, body, clients=n, seconds=args.seconds).summary()
                    mem = rss_mb(svc.proc.pid)
                    rows.append(
                        {
                            "workers": workers,
                            "threads": threads,
                            "variant": label(v),
                            **s,
                            "rss_mb": round(mem, 1),
                        }
                    )
                    print(
                        f"| {workers} x {threads} | {label(v)} | {n} | {s['throughput_rps']:.1f} | {s['p50_ms']} "
                        f"| {s['p99_ms']} | {s['shed_503']} | {s['errors']} | {mem:.0f} |",
                        flush=True,
                    )
    cells = [r for r in rows if "clients" in r]
    best = {}
    for n in clients:
        cell = max((r for r in cells if r["clients"] == n), key=lambda r: r["throughput_rps"])
        best[n] = f"{cell['workers']}x{cell['threads']} {cell['variant']}"
    print("best split per client count:", json.dumps(best))
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
