"""What every calibrator store offers the service: the interface, the record it hands out, its errors.

The engine and the routes see only :class:`CalibrationStore`; a backend (files today, a database for
replicas tomorrow) implements it and adds one line to ``service.store.factory.BACKENDS``.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from calibrators import CalibratorSet

MAX_VERSION = 999_999  # version numbers lie in [0, MAX_VERSION]


@dataclass(frozen=True)
class ActiveCalibration:
    """One consistent calibrator set, handed whole to a request."""

    version: int
    calibrators: CalibratorSet
    record: dict[str, Any]


class VersionNotFound(LookupError):
    """No stored calibration version has that number (HTTP 404)."""

    def __init__(self, version: int) -> None:
        super().__init__(f"calibration version {version} does not exist")
        self.version = version


class StoreUnwritable(RuntimeError):
    """The store serves what it holds but cannot take a new version or activation now (HTTP 503)."""


@runtime_checkable
class CalibrationStore(Protocol):
    """Immutable numbered versions of the calibrators, one of them active, changed under a transaction."""

    read_only_reason: str | None  # None while writes are possible; else why not, for the 503

    def active(self) -> ActiveCalibration:
        """The active set, as fresh as the backend's reload interval."""
        ...

    def get(self, version: int) -> ActiveCalibration:
        """A stored version, verified (VersionNotFound, or CalibratorFormatError when it fails its checks)."""
        ...

    def versions(self) -> list[dict[str, Any]]:
        """Every version's record (no calibrators) with ``active`` and ``valid`` flags, oldest first."""
        ...

    def lineage(self, version: int) -> list[int]:
        """The parents of ``version``, nearest first."""
        ...

    def transaction(self) -> AbstractContextManager[None]:
        """Serialises writers across threads, processes and replicas; StoreUnwritable when read-only."""
        ...

    def add_version(
        self,
        cs: CalibratorSet,
        parent: int,
        method: str,
        evaluation: dict[str, Any],
        activate: bool,
        reason: str,
    ) -> int:
        """Store a new version (and activate it) inside :meth:`transaction`; its number."""
        ...

    def activate(self, version: int, reason: str) -> ActiveCalibration:
        """Point at a stored version (rollback); refuses one that fails its checks."""
        ...
