"""Prometheus metrics of one worker (each worker exports its own; scrape them all or sum)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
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
            "calidet_calibration_version", "active calibration version", registry=self.registry
        )
        self.recalibrations = Counter(
            "calidet_recalibrations_total", "recalibrations", ["activated"], registry=self.registry
        )
        self.inflight = Gauge(
            "calidet_inflight_requests", "inference requests in flight", registry=self.registry
        )
