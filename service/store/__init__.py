"""Calibrator versions: the store interface (base), the directory backend (files), the factory."""

from .base import MAX_VERSION, ActiveCalibration, CalibrationStore, StoreUnwritable, VersionNotFound
from .factory import BACKENDS, open_store
from .files import FileStore
from .postgres import PostgresStore

__all__ = [
    "BACKENDS",
    "MAX_VERSION",
    "ActiveCalibration",
    "CalibrationStore",
    "FileStore",
    "PostgresStore",
    "StoreUnwritable",
    "VersionNotFound",
    "open_store",
]
