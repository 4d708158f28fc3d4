"""Builds the configured calibrator store from Settings: one line per backend."""

from __future__ import annotations

from collections.abc import Callable

from detector.bundle import Bundle

from ..settings import Settings
from .base import CalibrationStore
from .files import FileStore
from .postgres import PostgresStore


def _file_store(settings: Settings, bundle: Bundle) -> CalibrationStore:
    return FileStore(
        settings.state_dir, bundle.onnx_sha256, bundle.calibrators_path, settings.reload_interval_s
    )


def _postgres_store(settings: Settings, bundle: Bundle) -> CalibrationStore:
    return PostgresStore(
        str(settings.store_url), bundle.onnx_sha256, bundle.calibrators_path, settings.reload_interval_s
    )


BACKENDS: dict[str, Callable[[Settings, Bundle], CalibrationStore]] = {
    "file": _file_store,
    "postgres": _postgres_store,
}


def backend_of(settings: Settings) -> str:
    """``postgres`` for a ``postgresql://`` CALIDET_STORE_URL, else the file store under the state dir."""
    url = settings.store_url or ""
    return "postgres" if url.startswith(("postgresql://", "postgres://")) else "file"


def open_store(settings: Settings, bundle: Bundle, backend: str | None = None) -> CalibrationStore:
    """The store the service uses; ``backend`` names an entry of :data:`BACKENDS` (default: by settings)."""
    backend = backend or backend_of(settings)
    try:
        make = BACKENDS[backend]
    except KeyError:
        raise ValueError(
            f"unknown calibration store backend {backend!r}: expected one of {sorted(BACKENDS)}"
        ) from None
    return make(settings, bundle)
