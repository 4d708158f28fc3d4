"""The calibrator store: immutable version files, an atomically replaced active pointer, a file lock.

Layout under ``state_dir/calibration/``::

    versions/v000000.json   the bundle's calibrators (version 0), then one file per recalibration
    active.json             {"version": n, "sha256": <of that version file>, "activated_at": ..., "reason": ...}
    lock                    flock target: recalibrations and activations of all workers are serialized

Every worker re-reads ``active.json`` when it changes (checked at most every ``reload_interval``), so a
new version reaches all workers and replicas sharing the directory within a second. A version file that
fails its checksum or validation is refused, and the version in memory keeps serving.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import hashlib
import json
import logging
import re
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.calset import atomic_write

log = logging.getLogger("calidet.store")
_NAME = re.compile(r"^v(\d{6})\.json$")


@dataclass(frozen=True)
class ActiveCalibration:
    """One consistent calibrator set, handed whole to a request."""

    version: int
    calibrators: CalibratorSet
    record: dict[str, Any]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


class CalibratorStore:
    def __init__(
        self, state_dir: Path, model_sha256: str, bundle_calibrators: Path, reload_interval: float = 0.25
    ):
        self.root = Path(state_dir) / "calibration"
        self.versions_dir = self.root / "versions"
        self.versions_dir.mkdir(parents=True, exist_ok=True)
        self.model_sha256 = model_sha256
        self.reload_interval = reload_interval
        self._mutex = threading.Lock()
        self._checked = 0.0
        self._pointer_raw: bytes | None = None
        with self.locked():
            self._init_version_zero(bundle_calibrators)
        self._active = self._load_active_or_fallback()

    # -- locking ----------------------------------------------------------------------------------
    @contextmanager
    def locked(self) -> Iterator[None]:
        """Serialize writers across threads and processes."""
        with self._mutex, open(self.root / "lock", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    # -- files ------------------------------------------------------------------------------------
    def _path(self, version: int) -> Path:
        return self.versions_dir / f"v{version:06d}.json"

    def _init_version_zero(self, bundle_calibrators: Path) -> None:
        if self._path(0).is_file():
            return
        if bundle_calibrators.is_file():
            cs = CalibratorSet.load(bundle_calibrators, expected_model_sha256=self.model_sha256)
        else:
            cs = CalibratorSet.identity(self.model_sha256)
        record = {
            "version": 0,
            "parent": None,
            "created_at": _now(),
            "source": "bundle",
            "method": cs.method,
            "evaluation": None,
            "calibrators": cs.to_dict(),
        }
        sha = atomic_write(self._path(0), json.dumps(record, indent=1, allow_nan=False).encode())
        if not (self.root / "active.json").is_file():
            self._write_pointer(0, sha, "bundle calibrators")

    def _write_pointer(self, version: int, sha: str, reason: str) -> None:
        atomic_write(
            self.root / "active.json",
            json.dumps(
                {"version": version, "sha256": sha, "activated_at": _now(), "reason": reason}
            ).encode(),
        )

    def read_version(self, version: int, expected_sha: str | None = None) -> ActiveCalibration:
        path = self._path(version)
        if not path.is_file():
            raise KeyError(f"calibration version {version} does not exist")
        raw = path.read_bytes()
        if expected_sha is not None and hashlib.sha256(raw).hexdigest() != expected_sha:
            raise CalibratorFormatError(f"calibration version {version}: file fails its sha256 check")
        try:
            record = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibratorFormatError(f"calibration version {version}: not valid JSON ({exc})") from None
        if not isinstance(record, dict) or record.get("version") != version:
            raise CalibratorFormatError(f"calibration version {version}: record is malformed")
        cs = CalibratorSet.from_dict(record.get("calibrators"), expected_model_sha256=self.model_sha256)
        return ActiveCalibration(version, cs, {k: v for k, v in record.items() if k != "calibrators"})

    def version_numbers(self) -> list[int]:
        return sorted(int(m.group(1)) for p in self.versions_dir.iterdir() if (m := _NAME.match(p.name)))

    def _pointer(self) -> dict[str, Any]:
        raw = (self.root / "active.json").read_bytes()
        self._pointer_raw = raw
        return json.loads(raw)

    def _load_active_or_fallback(self) -> ActiveCalibration:
        try:
            ptr = self._pointer()
            active = self.read_version(int(ptr["version"]), ptr.get("sha256"))
            return ActiveCalibration(active.version, active.calibrators, {**active.record, "pointer": ptr})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.error("active calibration unusable (%s); falling back to the newest valid version", exc)
            for v in reversed(self.version_numbers()):
                try:
                    return self.read_version(v)
                except (ValueError, KeyError) as exc2:
                    log.error("calibration version %d refused: %s", v, exc2)
            raise RuntimeError("no valid calibration version in the store") from exc

    # -- reading ----------------------------------------------------------------------------------
    def active(self) -> ActiveCalibration:
        """The active set; picks up a version activated by another worker or replica."""
        now = time.monotonic()
        if now - self._checked >= self.reload_interval:
            self._checked = now
            self._refresh()
        return self._active

    def _refresh(self) -> None:
        try:
            raw = (self.root / "active.json").read_bytes()
        except OSError as exc:
            log.error("cannot read active.json: %s", exc)
            return
        if raw == self._pointer_raw:
            return
        try:
            ptr = json.loads(raw)
            new = self.read_version(int(ptr["version"]), ptr.get("sha256"))
            self._active = ActiveCalibration(new.version, new.calibrators, {**new.record, "pointer": ptr})
            self._pointer_raw = raw
        except (ValueError, KeyError, TypeError) as exc:
            log.error(
                "newly activated calibration refused, keeping version %d: %s", self._active.version, exc
            )
            self._pointer_raw = raw

    def list_versions(self) -> list[dict[str, Any]]:
        out = []
        active = self.active().version
        for v in self.version_numbers():
            try:
                rec = self.read_version(v).record
                out.append({**rec, "active": v == active, "valid": True})
            except (ValueError, KeyError) as exc:
                out.append({"version": v, "active": v == active, "valid": False, "problem": str(exc)})
        return out

    # -- writing ----------------------------------------------------------------------------------
    def add_version(
        self,
        cs: CalibratorSet,
        parent: int,
        method: str,
        evaluation: dict[str, Any],
        activate: bool,
        reason: str,
    ) -> int:
        """Store a new immutable version (and activate it); call under :meth:`locked`."""
        version = (max(self.version_numbers(), default=-1)) + 1
        record = {
            "version": version,
            "parent": parent,
            "created_at": _now(),
            "source": "recalibrate",
            "method": method,
            "evaluation": evaluation,
            "activated_on_creation": activate,
            "reason": reason,
            "calibrators": cs.to_dict(),
        }
        sha = atomic_write(self._path(version), json.dumps(record, indent=1, allow_nan=False).encode())
        if activate:
            self._write_pointer(version, sha, reason)
            self._checked = 0.0
        return version

    def activate(self, version: int, reason: str) -> ActiveCalibration:
        """Point at an existing version (rollback); refuses one that fails validation."""
        with self.locked():
            raw = self._path(version).read_bytes() if self._path(version).is_file() else None
            if raw is None:
                raise KeyError(f"calibration version {version} does not exist")
            sha = hashlib.sha256(raw).hexdigest()
            got = self.read_version(version, sha)
            self._write_pointer(version, sha, reason)
        self._checked = 0.0
        self._refresh()
        return got
