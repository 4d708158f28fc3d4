"""All service settings in one place: environment variables ``CALIDET_*`` (and ``calidet serve`` flags)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "models" / "default"


def default_state_dir() -> Path:
    """``$XDG_STATE_HOME/calidet`` (``~/.local/state/calidet``): the same place wherever the server starts."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "calidet"


STARTED_DIR_ENV = (
    "CALIDET_STARTED_DIR"  # set by calidet serve (not a setting): where workers mark their start
)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CALIDET_", extra="ignore")

    bundle: Path = Field(DEFAULT_BUNDLE, description="model bundle directory")
    state_dir: Path = Field(
        default_factory=default_state_dir,
        description="calibrator versions and the active pointer (default $XDG_STATE_HOME/calidet)",
    )
    store_url: str | None = Field(
        None,
        description="postgresql://user@host:port/db selects the PostgreSQL calibrator store (replicas on "
        "several machines); unset = the file store under state_dir",
    )
    admin_token: str | None = Field(None, description="bearer token of the admin endpoints; unset = refused")
    # Measured on 2 cores (BENCHMARKS.md): 2 workers x 1 thread serve 27-29 req/s from 2 clients on, against
    # 21-22 for 1 x 2; 1 x 2 answers a lone client sooner (38 vs 61 ms p50). Throughput wins the default.
    workers: int = Field(2, ge=1, le=64, description="uvicorn worker processes (calidet serve)")
    threads: int = Field(0, ge=0, le=64, description="onnxruntime threads per worker; 0 = cores / workers")
    onnx_spinning: Literal["run", "on", "off"] = Field(
        "run",
        description="onnxruntime's pool threads: 'run' busy-wait for work only while a run is active and "
        "stop at its end (session.force_spinning_stop), 'on' keep spinning after each run (onnxruntime's "
        "default), 'off' never spin; true / false mean on / off (BENCHMARKS.md)",
    )
    providers: str = Field(
        "cpu",
        description="onnxruntime execution providers in order of preference, comma-separated (cuda, "
        "tensorrt, rocm, openvino, directml, coreml, cpu); CPU is always the last resort, and a provider "
        "this onnxruntime build lacks is skipped with a warning (the gpu extra brings onnxruntime-gpu)",
    )
    max_body_mb: float = Field(64.0, gt=0, description="request body limit (413 above)")
    max_points: int = Field(400_000, ge=1, description="points per frame")
    max_frames: int = Field(8, ge=1, description="frames per detect request")
    max_recal_frames: int = Field(400, ge=1, description="frames per recalibration request")
    max_concurrency: int = Field(2, ge=1, description="inference jobs at once per worker")
    max_queue: int = Field(16, ge=0, description="requests waiting for inference before 503")
    reload_interval_s: float = Field(
        0.25, gt=0, description="how often workers look for a new active version"
    )
    default_score_threshold: float = Field(
        0.1,
        ge=0,
        le=1,
        description="/v1/detect's score_threshold when a request gives none (calibrated score)",
    )
    # Hostile clients: a request holds an admission slot only once its body is complete; these bound what
    # a connection may cost before that (time, header bytes) and how long a shutdown waits for requests.
    body_timeout_s: float = Field(
        30.0,
        gt=0,
        description="a request body must be complete this many seconds after its headers (plus the time "
        "its bytes take at body_min_rate_kbps); else 408 and the connection is closed",
    )
    body_min_rate_kbps: float = Field(
        64.0,
        gt=0,
        description="each KiB received extends the body deadline by 1 / this many seconds: a client "
        "sending at least this rate is never cut, a trickle is cut after body_timeout_s",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="a connection must deliver a request's complete headers this many seconds after it "
        "opens (or after the first byte of a keep-alive request); else 408 and the connection is closed",
    )
    http_parser: Literal["httptools", "h11"] = Field(
        "httptools",
        description="HTTP/1.1 parser of calidet serve: httptools (C, the faster) or h11 (pure Python); "
        "both with the head deadline and size limit of service/protocol.py",
    )
    keep_alive_s: int = Field(5, ge=1, description="idle keep-alive connections are closed after this")
    max_header_kb: int = Field(
        16, ge=1, le=1024, description="request line + headers limit in KiB (431 above)"
    )
    max_labels_mb: float = Field(
        4.0,
        gt=0,
        description="labels of a /v1/recalibrate request, JSON or label_2 + calib files (413 above)",
    )
    graceful_shutdown_s: float = Field(
        30.0,
        ge=0,
        description="on SIGTERM, requests in flight get this many seconds to finish before they are cut",
    )

    @field_validator("onnx_spinning", mode="before")
    @classmethod
    def _spinning(cls, v: object) -> str:
        from detector.runtime import spinning_mode

        return spinning_mode(v)  # ValueError names the accepted values

    @field_validator("providers")
    @classmethod
    def _known_providers(cls, v: str) -> str:
        from detector.runtime import parse_providers

        parse_providers(v)  # ValueError: unknown, repeated or empty names
        return v

    @property
    def execution_providers(self) -> list[str]:
        """onnxruntime provider names, CPU last (:func:`detector.runtime.parse_providers`)."""
        from detector.runtime import parse_providers

        return parse_providers(self.providers)

    @property
    def onnx_threads(self) -> int:
        return self.threads or max(1, (os.cpu_count() or 1) // self.workers)

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)

    @property
    def max_labels_bytes(self) -> int:
        return int(self.max_labels_mb * 1024 * 1024)

    @property
    def body_min_rate_bytes(self) -> float:
        return self.body_min_rate_kbps * 1024
