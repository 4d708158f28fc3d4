"""The calibrator store on PostgreSQL (psycopg 3), for replicas on different machines.

Tables (created when missing), keyed by the model's ONNX sha256 so that several models share a database::

    calidet_versions     (model_sha256, version) -> the record's bytes and their sha256, immutable
    calidet_active       model_sha256 -> the active version and its sha256
    calidet_activations  every activation, in order: where a restart falls back to

Writers serialise on a transaction-scoped advisory lock, so version numbers never collide across
replicas. An activation sends ``NOTIFY calidet_active``; every replica listens on its own connection and
switches at once, and also polls every ``reload_interval`` in case a notification is lost. ``active()``
never touches the database: a background thread keeps the active set in memory, so an unreachable
database leaves detection serving what it holds, while writes answer StoreUnwritable (503) and
``read_only_reason`` says why.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from calibrators import CalibratorFormatError, CalibratorSet

from . import records
from .base import MAX_VERSION, ActiveCalibration, StoreUnwritable, VersionNotFound

log = logging.getLogger("calidet.store")
CHANNEL = "calidet_active"
_LOCK_KEY = 0x63616C6964  # "calid": the advisory lock every writer takes
_SCHEMA = """
CREATE TABLE IF NOT EXISTS calidet_versions (
    model_sha256 text NOT NULL,
    version integer NOT NULL CHECK (version >= 0),
    sha256 text NOT NULL,
    record bytea NOT NULL,
    stored_at timestamptz NOT NULL DEFAULT now(),
    PRIMARY KEY (model_sha256, version)
);
CREATE TABLE IF NOT EXISTS calidet_active (
    model_sha256 text PRIMARY KEY,
    version integer NOT NULL,
    sha256 text NOT NULL,
    activated_at text NOT NULL,
    reason text NOT NULL
);
CREATE TABLE IF NOT EXISTS calidet_activations (
    id bigserial PRIMARY KEY,
    model_sha256 text NOT NULL,
    version integer NOT NULL,
    sha256 text NOT NULL,
    activated_at text NOT NULL,
    reason text NOT NULL
);
"""


def _psycopg():
    import psycopg  # the optional `postgres` extra

    return psycopg


class PostgresStore:
    """:class:`~service.store.base.CalibrationStore` on a PostgreSQL database."""

    def __init__(
        self,
        url: str,
        model_sha256: str,
        bundle_calibrators: Path,
        reload_interval: float = 0.25,
        connect_timeout: float = 3.0,
    ) -> None:
        self.url = url
        self.model_sha256 = model_sha256
        self.reload_interval = max(reload_interval, 0.05)
        self.connect_timeout = connect_timeout
        self._zero = records.version_zero(bundle_calibrators, model_sha256)
        self._loaded: dict[int, tuple[str, ActiveCalibration]] = {}  # version -> (sha256, set)
        self._lineage: dict[int, list[int]] = {}
        self._local = threading.local()  # the connection of the transaction this thread is in
        self._stop = threading.Event()
        self.read_only_reason: str | None = None
        self._active = records.from_memory(self._zero, model_sha256)
        self._pointer: tuple[int, str] | None = None
        self._ready = False  # the tables exist
        try:
            with self.transaction() as conn:
                conn.execute(_SCHEMA)
                self._init_version_zero(conn)
            self._ready = True
            self._refresh()
        except StoreUnwritable as exc:
            log.error("calibration store unreachable at start (%s); serving the bundle's calibrators", exc)
        self._thread = threading.Thread(target=self._watch, name="calidet-store-watch", daemon=True)
        self._thread.start()

    # -- connections --------------------------------------------------------------------------------
    def _connect(self, autocommit: bool = False):
        return _psycopg().connect(
            self.url, autocommit=autocommit, connect_timeout=int(self.connect_timeout) or 1
        )

    def _unreachable(self, exc: Exception) -> StoreUnwritable:
        self.read_only_reason = (
            f"the calibration database is unreachable: {type(exc).__name__}: {exc}".strip()
        )
        return StoreUnwritable(self.read_only_reason)

    @contextmanager
    def transaction(self) -> Iterator[Any]:
        """One database transaction holding the writers' advisory lock; commits when the block ends."""
        psycopg = _psycopg()
        try:
            conn = self._connect()
        except psycopg.Error as exc:
            raise self._unreachable(exc) from None
        try:
            with conn:
                with conn.transaction():
                    conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
                    if self._ready:  # under the lock: the version another replica just activated
                        self._refresh()
                    self._local.conn = conn
                    try:
                        yield conn
                    finally:
                        self._local.conn = None
        except psycopg.OperationalError as exc:
            raise self._unreachable(exc) from None
        self.read_only_reason = None
        if self._ready:  # this replica's own activation serves from the next request on
            try:
                self._refresh()
            except psycopg.Error as exc:
                log.warning("could not re-read the active version after a write: %s", exc)

    def _tx(self):
        conn = getattr(self._local, "conn", None)
        if conn is None:
            raise RuntimeError("add_version must run inside store.transaction()")
        return conn

    def _init_version_zero(self, conn) -> None:
        got = conn.execute(
            "SELECT 1 FROM calidet_versions WHERE model_sha256 = %s AND version = 0", (self.model_sha256,)
        ).fetchone()
        if got is None:
            data, sha = records.encode(self._zero)
            self._insert(conn, 0, data, sha)
        if (
            conn.execute(
                "SELECT 1 FROM calidet_active WHERE model_sha256 = %s", (self.model_sha256,)
            ).fetchone()
            is None
        ):
            row = conn.execute(
                "SELECT sha256 FROM calidet_versions WHERE model_sha256 = %s AND version = 0",
                (self.model_sha256,),
            ).fetchone()
            self._point_at(conn, 0, row[0], "bundle calibrators")

    def _insert(self, conn, version: int, data: bytes, sha: str) -> None:
        conn.execute(
            "INSERT INTO calidet_versions (model_sha256, version, sha256, record) VALUES (%s, %s, %s, %s)",
            (self.model_sha256, version, sha, data),
        )

    def _point_at(self, conn, version: int, sha: str, reason: str) -> None:
        at = records.now()
        conn.execute(
            "INSERT INTO calidet_active (model_sha256, version, sha256, activated_at, reason) "
            "VALUES (%s, %s, %s, %s, %s) ON CONFLICT (model_sha256) DO UPDATE SET version = EXCLUDED.version, "
            "sha256 = EXCLUDED.sha256, activated_at = EXCLUDED.activated_at, reason = EXCLUDED.reason",
            (self.model_sha256, version, sha, at, reason),
        )
        conn.execute(
            "INSERT INTO calidet_activations (model_sha256, version, sha256, activated_at, reason) "
            "VALUES (%s, %s, %s, %s, %s)",
            (self.model_sha256, version, sha, at, reason),
        )
        conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"{self.model_sha256}:{version}"))

    # -- reading ------------------------------------------------------------------------------------
    def _read(self, conn, version: int) -> tuple[str, ActiveCalibration]:
        row = conn.execute(
            "SELECT sha256, record FROM calidet_versions WHERE model_sha256 = %s AND version = %s",
            (self.model_sha256, version),
        ).fetchone()
        if row is None:
            raise VersionNotFound(version)
        sha, raw = row[0], bytes(row[1])
        if hashlib.sha256(raw).hexdigest() != sha:
            raise CalibratorFormatError(f"calibration version {version}: record fails its sha256 check")
        hit = self._loaded.get(version)
        if hit is not None and hit[0] == sha:
            return hit
        got = (sha, records.decode(raw, version, self.model_sha256))
        self._loaded[version] = got
        return got

    def get(self, version: int, expected_sha: str | None = None) -> ActiveCalibration:
        psycopg = _psycopg()
        try:
            with self._connect(autocommit=True) as conn:
                sha, got = self._read(conn, version)
        except psycopg.Error as exc:
            if version == self._active.version:
                return self._active  # what this replica serves, from memory
            raise self._unreachable(exc) from None
        if expected_sha is not None and sha != expected_sha:
            raise CalibratorFormatError(f"calibration version {version}: record fails the pointer's sha256")
        return got

    def active(self) -> ActiveCalibration:
        return self._active

    def _refresh(self) -> None:
        """Read the pointer; switch to a newly activated version that passes its checks."""
        with self._connect(autocommit=True) as conn:
            row = conn.execute(
                "SELECT version, sha256, activated_at, reason FROM calidet_active WHERE model_sha256 = %s",
                (self.model_sha256,),
            ).fetchone()
            if row is None or (row[0], row[1]) == self._pointer:
                return
            try:
                sha, got = self._read(conn, row[0])
                if sha != row[1]:
                    raise CalibratorFormatError(f"calibration version {row[0]}: fails the pointer's sha256")
            except (ValueError, VersionNotFound) as exc:
                if self._pointer is None:  # at start: the last activated version that passes
                    self._active = self._fallback(conn, str(exc))
                else:
                    log.error(
                        "activated calibration refused, keeping version %d: %s", self._active.version, exc
                    )
                self._pointer = (row[0], row[1])
                return
            pointer = {"version": row[0], "sha256": row[1], "activated_at": row[2], "reason": row[3]}
            self._active = ActiveCalibration(got.version, got.calibrators, {**got.record, "pointer": pointer})
            self._pointer = (row[0], row[1])

    def _fallback(self, conn, problem: str) -> ActiveCalibration:
        rows = conn.execute(
            "SELECT version, sha256 FROM calidet_activations WHERE model_sha256 = %s ORDER BY id DESC",
            (self.model_sha256,),
        ).fetchall()
        for version, sha in rows:
            try:
                got_sha, got = self._read(conn, version)
            except (ValueError, VersionNotFound):
                continue
            if got_sha == sha:
                log.error(
                    "active calibration unusable (%s); serving version %d, the last activated",
                    problem,
                    version,
                )
                return ActiveCalibration(got.version, got.calibrators, {**got.record, "fallback": problem})
        zero = records.from_memory(self._zero, self.model_sha256)
        return ActiveCalibration(0, zero.calibrators, {**zero.record, "fallback": problem})

    def _watch(self) -> None:
        """LISTEN for activations and poll every reload_interval; reconnect after any failure."""
        psycopg = _psycopg()
        while not self._stop.is_set():
            try:
                if not self._ready:  # the database was down at start: create the tables once it is up
                    with self.transaction() as conn:
                        conn.execute(_SCHEMA)
                        self._init_version_zero(conn)
                    self._ready = True
                with self._connect(autocommit=True) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.read_only_reason = None
                    while not self._stop.is_set():
                        self._refresh()
                        for _ in conn.notifies(timeout=self.reload_interval, stop_after=1):
                            pass  # a notification: refresh at once (the loop does)
            except (psycopg.Error, StoreUnwritable) as exc:
                if isinstance(exc, psycopg.Error):
                    self._unreachable(exc)
                log.warning(
                    "calibration database unreachable (%s); serving version %d", exc, self._active.version
                )
                self._stop.wait(min(1.0, 4 * self.reload_interval))

    def close(self) -> None:
        self._stop.set()

    # -- listing --------------------------------------------------------------------------------------
    def versions(self) -> list[dict[str, Any]]:
        psycopg = _psycopg()
        try:
            with self._connect(autocommit=True) as conn:
                numbers = [
                    r[0]
                    for r in conn.execute(
                        "SELECT version FROM calidet_versions WHERE model_sha256 = %s ORDER BY version",
                        (self.model_sha256,),
                    ).fetchall()
                ]
                out = []
                for v in numbers:
                    try:
                        rec = self._read(conn, v)[1].record
                        out.append({**rec, "active": v == self._active.version, "valid": True})
                    except ValueError as exc:
                        out.append(
                            {
                                "version": v,
                                "active": v == self._active.version,
                                "valid": False,
                                "problem": str(exc),
                            }
                        )
                return out
        except psycopg.Error as exc:
            raise self._unreachable(exc) from None

    def lineage(self, version: int) -> list[int]:
        hit = self._lineage.get(version)
        if hit is not None:
            return list(hit)
        out: list[int] = []
        parent = (self._active.record if version == self._active.version else self.get(version).record).get(
            "parent"
        )
        while isinstance(parent, int) and parent not in out and parent != version:
            out.append(parent)
            try:
                parent = self.get(parent).record.get("parent")
            except (ValueError, VersionNotFound, StoreUnwritable):
                break
        self._lineage[version] = out
        return list(out)

    # -- writing ------------------------------------------------------------------------------------
    def add_version(
        self,
        cs: CalibratorSet,
        parent: int,
        method: str,
        evaluation: dict[str, Any],
        activate: bool,
        reason: str,
    ) -> int:
        """Store a new version (and activate it) inside :meth:`transaction`; committed with it."""
        conn = self._tx()
        top = conn.execute(
            "SELECT coalesce(max(version), -1) FROM calidet_versions WHERE model_sha256 = %s",
            (self.model_sha256,),
        ).fetchone()[0]
        version = int(top) + 1
        if version > MAX_VERSION:
            raise StoreUnwritable(f"the store holds its maximum of {MAX_VERSION} versions")
        data, sha = records.encode(
            records.new_record(version, cs, parent, method, evaluation, activate, reason)
        )
        self._insert(conn, version, data, sha)
        if activate:
            self._point_at(conn, version, sha, reason)
        return version

    def activate(self, version: int, reason: str) -> ActiveCalibration:
        with self.transaction() as conn:
            sha, got = self._read(conn, version)
            self._point_at(conn, version, sha, reason)
        self._refresh()
        return got
