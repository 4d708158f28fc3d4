"""Builds the configured calibrator store from Settings: one line per backend."""

from __future__ import annotations

from collections.abc import Callable

from detector.bundle import Bundle

from ..settings import Settings
from .base import CalibrationStore
from .files import FileStore


def _file_store(settings: Settings, bundle: Bundle) -> CalibrationStore:
    return FileStore(
        settings.state_dir, bundle.onnx_sha256, bundle.calibrators_path, settings.reload_interval_s
    )


BACKENDS: dict[str, Callable[[Settings, Bundle], CalibrationStore]] = {
    "file": _file_store,
}


def open_store(settings: Settings, bundle: Bundle, backend: str = "file") -> CalibrationStore:
    """The store the service uses; ``backend`` names an entry of :data:`BACKENDS`."""
    try:
        make = BACKENDS[backend]
    except KeyError:
        raise ValueError(
            f"unknown calibration store backend {backend!r}: expected one of {sorted(BACKENDS)}"
        ) from None
    return make(settings, bundle)
