"""What the lifespan loads once per worker: bundle, onnxruntime session, calibrator store, limits."""

from __future__ import annotations

from dataclasses import dataclass

from detector.bundle import Bundle, load_bundle
from detector.runtime import DetectorRuntime

from .engine import Engine
from .limits import ConcurrencyLimiter
from .metrics import ServiceMetrics
from .settings import Settings
from .store import CalibrationStore, open_store


@dataclass
class AppState:
    settings: Settings
    bundle: Bundle
    engine: Engine
    store: CalibrationStore
    limiter: ConcurrencyLimiter
    metrics: ServiceMetrics

    @classmethod
    def load(cls, settings: Settings, metrics: ServiceMetrics) -> AppState:
        bundle = load_bundle(settings.bundle)  # verifies the ONNX sha256
        runtime = DetectorRuntime(
            bundle,
            threads=settings.onnx_threads,
            providers=settings.execution_providers,
            spinning=settings.onnx_spinning,
        )
        runtime.warm_up()  # the first request should not pay numba's compile or onnxruntime's first run
        metrics.set_providers(runtime.providers, runtime.missing_providers)
        store = open_store(settings, bundle)
        limiter = ConcurrencyLimiter(settings.max_concurrency, settings.max_queue, metrics.inflight)
        return cls(settings, bundle, Engine(bundle, runtime, store), store, limiter, metrics)
