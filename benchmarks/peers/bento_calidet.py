"""calidet's pipeline as a BentoML 1.4 service, for benchmarks/bench_peers.py (--bentoml): the same
Engine, bundle, threads and spinning as the service; the frame arrives as a file upload (BentoML's way
to take binary input), the answer is the engine's dict as JSON. Started by bench_peers.py with
PEER_BUNDLE, PEER_STATE, PEER_WORKERS, PEER_THREADS set."""

from __future__ import annotations

import os
from pathlib import Path

import bentoml


@bentoml.service(workers=int(os.environ.get("PEER_WORKERS", "1")), traffic={"timeout": 60})
class Calidet:
    def __init__(self) -> None:
        from detector.bundle import load_bundle
        from detector.runtime import DetectorRuntime
        from service.engine import Engine
        from service.settings import Settings
        from service.store import open_store

        bundle = load_bundle(os.environ["PEER_BUNDLE"])
        settings = Settings(bundle=os.environ["PEER_BUNDLE"], state_dir=os.environ["PEER_STATE"])
        runtime = DetectorRuntime(
            bundle, threads=int(os.environ.get("PEER_THREADS", "2")), spinning=settings.onnx_spinning
        )
        self.engine = Engine(bundle, runtime, open_store(settings, bundle))

    @bentoml.api
    def detect(self, points: Path) -> dict:
        from detector.pointio import parse_raw

        cloud = parse_raw(points.read_bytes(), "kitti", "body", 400_000)
        return self.engine.detect([cloud], 0.1, (0.68, 0.95), True)
