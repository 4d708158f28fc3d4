"""Calibrator versions: the store interface (base), the directory backend (files), the factory."""

from .base import MAX_VERSION, ActiveCalibration, CalibrationStore, StoreUnwritable, VersionNotFound
from .factory import BACKENDS, open_store
from .files import FileStore

__all__ = [
    "BACKENDS",
    "MAX_VERSION",
    "ActiveCalibration",
    "CalibrationStore",
    "FileStore",
    "StoreUnwritable",
    "VersionNotFound",
    "open_store",
]
