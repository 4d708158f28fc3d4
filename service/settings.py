"""All service settings in one place: environment variables ``CALIDET_*`` (and ``calidet serve`` flags)."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "models" / "default"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CALIDET_", extra="ignore")

    bundle: Path = Field(DEFAULT_BUNDLE, description="model bundle directory")
    state_dir: Path = Field(Path("state"), description="calibrator versions and the active pointer")
    admin_token: str | None = Field(None, description="bearer token of the admin endpoints; unset = refused")
    # Measured on 2 cores (BENCHMARKS.md): 2 workers x 1 thread serve 27-29 req/s from 2 clients on, against
    # 21-22 for 1 x 2; 1 x 2 answers a lone client sooner (38 vs 61 ms p50). Throughput wins the default.
    workers: int = Field(2, ge=1, le=64, description="uvicorn worker processes (calidet serve)")
    threads: int = Field(0, ge=0, le=64, description="onnxruntime threads per worker; 0 = cores / workers")
    max_body_mb: float = Field(64.0, gt=0, description="request body limit (413 above)")
    max_points: int = Field(400_000, ge=1, description="points per frame")
    max_frames: int = Field(8, ge=1, description="frames per detect request")
    max_recal_frames: int = Field(400, ge=1, description="frames per recalibration request")
    max_concurrency: int = Field(2, ge=1, description="inference jobs at once per worker")
    max_queue: int = Field(16, ge=0, description="requests waiting for inference before 503")
    reload_interval_s: float = Field(
        0.25, gt=0, description="how often workers look for a new active version"
    )
    default_score_threshold: float = Field(0.1, ge=0, le=1)

    @property
    def onnx_threads(self) -> int:
        return self.threads or max(1, (os.cpu_count() or 1) // self.workers)

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)
