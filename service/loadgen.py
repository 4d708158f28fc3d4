"""A bounded closed-loop load generator for a running service (``calidet loadtest``): N clients POST
the same frame to /v1/detect for a fixed time; 200s, 503s (shed by the concurrency limit) and anything
else (errors) are counted apart, with latency percentiles of the answered requests."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np


@dataclass
class LoadResult:
    clients: int
    seconds: float
    ok_latency: list[float] = field(default_factory=list)
    shed_latency: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    versions: set[int] = field(default_factory=set)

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
        }


def run_load(
    url: str, body: bytes, clients: int, seconds: float, content_type: str = "application/octet-stream"
) -> LoadResult:
    """``clients`` threads, each with its own connection, send requests back to back for ``seconds``."""
    res = LoadResult(clients, seconds)
    lock = threading.Lock()
    stop_at = time.perf_counter() + seconds

    def client() -> None:
        with httpx.Client(timeout=120) as c:
            while time.perf_counter() < stop_at:
                t = time.perf_counter()
                try:
                    r = c.post(url + "/v1/detect", content=body, headers={"Content-Type": content_type})
                except httpx.HTTPError as exc:
                    with lock:
                        res.errors.append(f"{type(exc).__name__}: {exc}")
                    continue
                dt = time.perf_counter() - t
                with lock:
                    if r.status_code == 200:
                        res.ok_latency.append(dt)
                        res.versions.add(int(r.json()["calibration_version"]))
                    elif r.status_code == 503:
                        res.shed_latency.append(dt)
                        time.sleep(0.05)  # what a polite client does with Retry-After, shortened
                    else:
                        res.errors.append(f"{r.status_code}: {r.text[:200]}")

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    res.seconds = time.perf_counter() - t0
    return res
