"""Prometheus metrics of the service, summed over its workers.

``calidet serve`` sets ``PROMETHEUS_MULTIPROC_DIR`` to a fresh directory before the workers start;
prometheus_client then keeps every worker's values in files there, and ``/metrics``, whichever worker
answers it, reads them all (:meth:`ServiceMetrics.exposition`): counters and histograms are the sums over
the workers (dead ones included, so they never go back), ``calidet_workers`` counts the live workers.
Without that variable (an app built in-process) the metrics are this process's own, as before."""

from __future__ import annotations

import os
import re
from pathlib import Path

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, values
from prometheus_client import multiprocess as mp

_LIVE_FILE = re.compile(r"gauge_live\w+?_(\d+)\.db$")


def multiprocess_dir() -> Path | None:
    """The shared directory, when prometheus_client runs in multiprocess mode (chosen at its import)."""
    path = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if not path or values.ValueClass is values.MutexValue:
        return None
    return Path(path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def forget_dead_workers(path: Path) -> None:
    """Drop the live-gauge files of workers that are gone (a worker uvicorn restarted), so
    ``calidet_workers`` and ``calidet_inflight_requests`` count live workers only."""
    dead = {int(m.group(1)) for f in path.glob("gauge_live*.db") if (m := _LIVE_FILE.search(f.name))}
    for pid in dead:
        if not _alive(pid):
            mp.mark_process_dead(pid, str(path))


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.multiprocess_dir = multiprocess_dir()
        if self.multiprocess_dir is not None:
            forget_dead_workers(self.multiprocess_dir)
        self.requests = Counter(
            "calidet_requests_total", "HTTP requests", ["route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "calidet_request_seconds",
            "request latency",
            ["route"],
            registry=self.registry,
            buckets=(0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1, 2, 5, 10, 30),
        )
        self.errors = Counter(
            "calidet_errors_total",
            "responses with status >= 400",
            ["route", "status"],
            registry=self.registry,
        )
        self.stage = Histogram(
            "calidet_stage_seconds",
            "detect time per stage",
            ["stage"],
            registry=self.registry,
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1),
        )
        self.detections = Counter("calidet_detections_total", "detections returned", registry=self.registry)
        self.calibration_version = Gauge(
            "calidet_calibration_version",
            "active calibration version (as the worker that reported last sees it)",
            registry=self.registry,
            multiprocess_mode="livemostrecent",
        )
        self.recalibrations = Counter(
            "calidet_recalibrations_total", "recalibrations", ["activated"], registry=self.registry
        )
        self.inflight = Gauge(
            "calidet_inflight_requests",
            "requests holding an admission slot (body complete, parsing or waiting for or in inference), "
            "all workers",
            registry=self.registry,
            multiprocess_mode="livesum",
        )
        self.workers = Gauge(
            "calidet_workers", "live worker processes", registry=self.registry, multiprocess_mode="livesum"
        )
        self.workers.set(1)
        # an info metric in gauge form (prometheus_client's Info does not work across worker processes)
        self.execution_provider = Gauge(
            "calidet_execution_provider",
            "1 for each onnxruntime execution provider the sessions use (rank 0 first); workers agree",
            ["provider", "rank"],
            registry=self.registry,
            multiprocess_mode="livemax",
        )
        self.providers_missing = Gauge(
            "calidet_execution_providers_missing",
            "CALIDET_PROVIDERS entries not in use (absent from this onnxruntime build, or failed to start)",
            registry=self.registry,
            multiprocess_mode="livemax",
        )

    def set_providers(self, in_use: list[str], missing: list[str]) -> None:
        for rank, provider in enumerate(in_use):
            self.execution_provider.labels(provider=provider, rank=str(rank)).set(1)
        self.providers_missing.set(len(missing))

    def exposition(self) -> bytes:
        """The text format of every worker's metrics (this process's only, outside multiprocess mode)."""
        if self.multiprocess_dir is None:
            return generate_latest(self.registry)
        registry = CollectorRegistry()
        mp.MultiProcessCollector(registry, path=str(self.multiprocess_dir))
        return generate_latest(registry)
