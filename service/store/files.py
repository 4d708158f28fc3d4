"""The calibrator store on a (shared) directory: immutable version files, an atomically replaced active
pointer, an append-only activation log, a file lock.

Layout under ``state_dir/calibration/``::

    versions/v000000.json    the bundle's calibrators (version 0), then one file per recalibration
    versions/v000000.sha256  that file's sha256, written before it: a version that fails it is refused
    active.json              {"version": n, "sha256": <of that version file>, "activated_at": ..., "reason": ...}
    activations.jsonl        every activation, oldest first: where a restart falls back to
    lock                     flock target: recalibrations and activations of all workers are serialised

Every worker re-reads ``active.json`` when it changes (checked at most every ``reload_interval``), so a
new version reaches all workers and replicas sharing the directory within a second. A pointer or version
that fails its checks is refused: a running worker keeps the version it serves, a starting one takes the
most recently *activated* version that passes (never a newer, unactivated one), and both retry the pointer
until it is repaired. A directory the worker cannot write is served read-only: writes raise
:class:`StoreUnwritable` (answered 503) and are retried once the directory is writable again.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.calset import atomic_write

from . import records
from .base import MAX_VERSION, ActiveCalibration, StoreUnwritable, VersionNotFound

log = logging.getLogger("calidet.store")
_NAME = re.compile(r"^v(\d{6})\.json$")
_SHA = re.compile(r"^[0-9a-f]{64}$")
_TEMP = re.compile(r"^\.(active\.json|v\d{6}\.(json|sha256|pending))\.\w+$")  # atomic_write's, mid-write
_PENDING = re.compile(r"^v(\d{6})\.pending$")  # an add-and-activate under way (or cut short)
_LOADED = 4  # calibrator sets kept parsed (the active one is held apart)
# free space a write needs: a version file (~40 KB), its checksum, the pointer and a log line, with room
MIN_FREE_BYTES = 1 << 20


def parse_pointer(raw: bytes) -> tuple[int, str | None, dict[str, Any]]:
    """``active.json`` as (version, sha256, the whole pointer); CalibratorFormatError when malformed."""
    try:
        ptr = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise CalibratorFormatError(f"active.json is not valid JSON ({exc})") from None
    if not isinstance(ptr, dict):
        raise CalibratorFormatError("active.json must hold a JSON object")
    version, sha = ptr.get("version"), ptr.get("sha256")
    if type(version) is not int or not 0 <= version <= MAX_VERSION:
        raise CalibratorFormatError(f"active.json: version must be an integer in [0, {MAX_VERSION}]")
    if sha is not None and not (isinstance(sha, str) and _SHA.match(sha)):
        raise CalibratorFormatError("active.json: sha256 must be 64 lowercase hex digits")
    return version, sha, ptr


def _strerror(exc: OSError) -> str:
    return f"{exc.strerror or exc}" + (f" ({exc.filename})" if exc.filename else "")


def _put_back(pointer: Path, previous: bytes) -> None:
    """The pointer's previous bytes again: atomically when a new file can be made; on a full disk (the
    log append failed for want of space, and the temp file would too) written over the new pointer in
    place, within the block it already holds. A crash there tears the pointer, and a restart then falls
    back to the log, which names the previous version."""
    try:
        atomic_write(pointer, previous)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        fd = os.open(pointer, os.O_WRONLY)
        try:
            os.pwrite(fd, previous, 0)
            os.ftruncate(fd, len(previous))
            os.fsync(fd)
        finally:
            os.close(fd)


class FileStore:
    """:class:`~service.store.base.CalibrationStore` on a local or shared directory."""

    def __init__(
        self,
        state_dir: Path,
        model_sha256: str,
        bundle_calibrators: Path,
        reload_interval: float = 0.25,
        probe_interval: float = 5.0,
    ) -> None:
        self.root = Path(state_dir) / "calibration"
        self.versions_dir = self.root / "versions"
        self.model_sha256 = model_sha256
        self.reload_interval = reload_interval
        self.probe_interval = probe_interval  # how stale read_only_reason may be when read (/readyz)
        self._probed = 0.0
        self._reason: str | None = None
        self._mutex = threading.Lock()
        self._checked = 0.0
        self._ready = False  # _active is loaded
        self._pointer_raw: bytes | None = None
        self._failed: tuple | None = (
            None  # the pointer (and file state) last refused: retried when it changes
        )
        self._records: dict[int, tuple[tuple, dict[str, Any] | str]] = {}  # metadata, by file state
        self._lineage: dict[int, list[int]] = {}
        self._loaded: dict[int, tuple[tuple, str | None, ActiveCalibration]] = {}  # recently read sets
        self._cache_lock = threading.Lock()
        # one refresh at a time: a reader that read the old pointer could otherwise install it after a
        # thread that had installed the new one (review: a worker served the version before an activation
        # that had answered, and a recalibrate then built on it)
        self._refresh_lock = threading.Lock()
        self._zero = records.version_zero(bundle_calibrators, self.model_sha256)
        self._initialised = False  # version 0, the pointer and recovery done; retried by a transaction
        self._init_error: str | None = None  # why the last initialisation failed, while it has
        self.read_only_reason: str | None = self._probe()
        if self.read_only_reason is None:
            try:
                with self.transaction():
                    pass  # the transaction initialises the store
            except StoreUnwritable as exc:
                self.read_only_reason = str(exc)
            except OSError as exc:
                self.read_only_reason = f"cannot initialise the calibration store: {_strerror(exc)}"
        if self.read_only_reason is not None:
            log.error("calibration store is read-only: %s", self.read_only_reason)
        self._active = self._load_active_or_fallback()
        self._ready = True

    # -- writability and locking ------------------------------------------------------------------
    @property
    def read_only_reason(self) -> str | None:
        """None while a new version can be written; else why not. Probed again when older than
        ``probe_interval`` (a disk that fills up after the last write shows here, not at the next one)."""
        if time.monotonic() - self._probed >= self.probe_interval:
            # a directory that takes files but whose initialisation failed still refuses every write
            self.read_only_reason = self._probe() or self._init_error
        return self._reason

    @read_only_reason.setter
    def read_only_reason(self, reason: str | None) -> None:
        self._reason, self._probed = reason, time.monotonic()

    def _probe(self) -> str | None:
        """None when new files with data can be created in the store's directories; else why not."""
        try:
            self.versions_dir.mkdir(parents=True, exist_ok=True)
            for d in (self.root, self.versions_dir):
                fd, tmp = tempfile.mkstemp(prefix=".probe.", dir=d)
                try:
                    os.write(fd, b"\0")  # an empty file takes an inode and no block: a full disk allows it
                finally:
                    os.close(fd)
                    os.unlink(tmp)
            st = os.statvfs(self.root)
        except OSError as exc:
            return f"state directory {self.root} is not writable: {_strerror(exc)}"
        free = st.f_bavail * st.f_frsize
        if free < MIN_FREE_BYTES:
            return (
                f"state directory {self.root} has {free // 1024} KiB free; a new version needs "
                f"{MIN_FREE_BYTES // 1024} KiB"
            )
        return None

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Serialise writers across threads and processes; StoreUnwritable while the directory cannot
        take new files (probed on every attempt: a repaired directory takes writes again)."""
        reason = self._probe()  # the directory's own answer: an initialisation that failed is retried below
        self.read_only_reason = reason
        if reason is not None:
            raise StoreUnwritable(reason)
        with self._mutex:
            try:
                fh = open(self.root / "lock", "a+")  # noqa: SIM115 (held for the whole block)
            except OSError as exc:
                raise StoreUnwritable(f"cannot open the store's lock file: {_strerror(exc)}") from None
            with fh:
                fcntl.flock(fh, fcntl.LOCK_EX)
                try:
                    if not self._initialised:  # at start, or after a start that could not write
                        try:
                            self._init_version_zero()
                        except OSError as exc:
                            self._init_error = f"cannot initialise the calibration store: {_strerror(exc)}"
                            self.read_only_reason = self._init_error
                            raise StoreUnwritable(self._init_error) from None
                        self._initialised, self._init_error = True, None
                    if self._ready:  # under the lock: the version another worker just activated
                        self._checked = time.monotonic()
                        self._refresh()
                    yield
                finally:
                    fcntl.flock(fh, fcntl.LOCK_UN)

    # -- files ------------------------------------------------------------------------------------
    def _path(self, version: int) -> Path:
        return self.versions_dir / f"v{version:06d}.json"

    def _sidecar(self, version: int) -> Path:
        return self.versions_dir / f"v{version:06d}.sha256"

    def _init_version_zero(self) -> None:
        """Version 0 on disk, the pointer where there is none, and no temp files of writers that died;
        called under the lock, so no writer is half-way."""
        self._remove_stale_temp_files()
        if not self._path(0).is_file():
            data = json.dumps(self._zero, indent=1, allow_nan=False).encode()
            sha = hashlib.sha256(data).hexdigest()
            atomic_write(self._sidecar(0), sha.encode())
            atomic_write(self._path(0), data)
        if not (self.root / "active.json").is_file():
            # a store with activations behind it lost its pointer: the last activated version that still
            # verifies is pointed at again (it was version 0, silently, and the log said so)
            for version, sha in reversed(self._activation_log()):
                try:
                    self.get(version, sha)
                except (OSError, ValueError, VersionNotFound):
                    continue
                log.error(
                    "active.json was missing: pointing at version %d again, the last activated", version
                )
                self._point_at(version, sha or self._sha_of(version), "restored: active.json was missing")
                return
            self._point_at(0, self._sha_of(0), "bundle calibrators")
            return
        try:
            _, _, ptr = parse_pointer((self.root / "active.json").read_bytes())
        except (OSError, ValueError):
            return  # an unusable pointer is the fallback's business; markers wait for a usable one
        entries = self._log_entries()
        self._log_unlogged_pointer(ptr, entries)
        self._finish_pending(ptr["version"], {e["version"] for e in entries})

    def _pending(self, version: int) -> Path:
        return self.versions_dir / f"v{version:06d}.pending"

    def _finish_pending(self, pointed: int, logged: set[int]) -> None:
        """An add that activates leaves ``vNNNNNN.pending`` from before its version file until its pointer
        and log line are written. One found at start (under the lock: no writer is half-way) belongs to a
        writer that was killed. If the pointer or the log names its version, the activation happened (a
        missing log line was just written); otherwise the version never served, though its record says
        ``activated_on_creation``: an unanswered request, rolled back like a failed write, its files
        renamed ``*.interrupted`` (kept for inspection, never listed) and its number free again.
        ``logged``: the versions the log names (a marker whose removal failed is finished)."""
        for marker in sorted(self.versions_dir.iterdir()):
            m = _PENDING.match(marker.name)
            if m is None:
                continue
            v = int(m.group(1))
            if v != pointed and v not in logged:
                log.error("calibration version %d was never activated (its writer stopped): set aside", v)
                stamp = records.now().replace(":", "")
                for p in (self._path(v), self._sidecar(v)):
                    if p.exists():
                        os.replace(p, p.with_name(f"{p.name}.{stamp}.interrupted"))
            marker.unlink()

    def _log_unlogged_pointer(self, ptr: dict[str, Any], entries: list[dict[str, Any]]) -> None:
        """A writer killed between the pointer's rename and its log line left an activation the log
        (``entries``) does not name: the pointer ``ptr`` (the truth) is logged now, saying so."""
        last = entries[-1] if entries else None
        if last is None or {k: v for k, v in last.items() if k != "logged"} != ptr:
            log.error("activation of version %d was not in the log: logged at start", ptr["version"])
            self._append_log({**ptr, "logged": "at start: its writer stopped before logging it"})

    def _sha_of(self, version: int) -> str:
        return hashlib.sha256(self._path(version).read_bytes()).hexdigest()

    def _remove_stale_temp_files(self) -> None:
        """atomic_write's temp files (``.<name>.<random>``) left by a writer killed mid-write."""
        for d in (self.root, self.versions_dir):
            for p in d.iterdir():
                if _TEMP.match(p.name) and p.is_file():
                    p.unlink(missing_ok=True)

    def _point_at(self, version: int, sha: str, reason: str) -> None:
        """Replace the pointer, then log the activation; a failed log write puts the old pointer back, so
        the log never names a version that was not activated."""
        entry = {"version": version, "sha256": sha, "activated_at": records.now(), "reason": reason}
        pointer = self.root / "active.json"
        try:
            previous: bytes | None = pointer.read_bytes()
        except FileNotFoundError:
            previous = None
        atomic_write(pointer, json.dumps(entry).encode())
        try:
            self._append_log(entry)
        except OSError:
            try:
                if previous is None:
                    pointer.unlink(missing_ok=True)
                else:
                    _put_back(pointer, previous)
            except OSError:
                log.error("activation of version %d could not be logged nor undone", version)
            raise

    def _append_log(self, entry: dict[str, Any]) -> None:
        """One line on the activation log, on a line of its own after a torn one, synced."""
        fd = os.open(self.root / "activations.jsonl", os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size
            torn = size > 0 and os.pread(fd, 1, size - 1) != b"\n"  # a writer killed mid-line
            os.write(fd, (("\n" if torn else "") + json.dumps(entry) + "\n").encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def _state_key(self, version: int) -> tuple:
        """What identifies the bytes of a version on disk without reading them."""
        out: list[Any] = [version]
        for p in (self._path(version), self._sidecar(version)):
            try:
                st = p.stat()
                # ctime too: an edit in place that keeps the size and puts the mtime back (touch -r)
                # still moves it, and no call can set it
                out.append((st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size))
            except OSError:
                out.append(None)
        return tuple(out)

    def get(self, version: int, expected_sha: str | None = None) -> ActiveCalibration:
        """A stored version, verified; the last few are kept while their files stay unchanged."""
        sha, got = self._verified(version)
        if expected_sha is not None and sha != expected_sha:
            raise CalibratorFormatError(f"calibration version {version}: file fails the pointer's sha256")
        return got

    def _verified(self, version: int) -> tuple[str | None, ActiveCalibration]:
        """A stored version and its file's sha256 (None: version 0 from memory), read at most once
        while the file stays unchanged."""
        key = self._state_key(version)
        hit = self._loaded.get(version)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
        sha, got = self._read(version)
        with self._cache_lock:
            self._loaded.pop(version, None)
            self._loaded[version] = (key, sha, got)
            while len(self._loaded) > _LOADED:
                self._loaded.pop(next(iter(self._loaded)))
        return sha, got

    def _version_bytes(self, version: int) -> bytes:
        """A version file's bytes: VersionNotFound when there is none, CalibratorFormatError when it
        cannot be read (a directory in its place, no permission)."""
        try:
            return self._path(version).read_bytes()
        except FileNotFoundError:
            raise VersionNotFound(version) from None
        except OSError as exc:
            raise CalibratorFormatError(
                f"calibration version {version}: cannot be read ({_strerror(exc)})"
            ) from None

    def _read(self, version: int) -> tuple[str | None, ActiveCalibration]:
        try:
            raw = self._version_bytes(version)
        except VersionNotFound:
            if version == 0:  # a read-only store that was never initialised: the bundle's, from memory
                return None, records.from_memory(self._zero, self.model_sha256)
            raise
        sha = hashlib.sha256(raw).hexdigest()
        try:
            recorded: str | None = self._sidecar(version).read_text().strip()
        except FileNotFoundError:
            recorded = None  # written before checksums were kept
        if recorded is not None and recorded != sha:
            raise CalibratorFormatError(f"calibration version {version}: file fails its sha256 check")
        return sha, records.decode(raw, version, self.model_sha256)

    def version_numbers(self) -> list[int]:
        try:
            found = {int(m.group(1)) for p in self.versions_dir.iterdir() if (m := _NAME.match(p.name))}
        except OSError:
            found = set()
        return sorted(found | {0})

    def _record(self, version: int) -> dict[str, Any] | str:
        """A version's record without calibrators, or why it is refused; cached by the file's state."""
        key = self._state_key(version)
        hit = self._records.get(version)
        if hit is not None and hit[0] == key:
            return hit[1]
        try:
            value: dict[str, Any] | str = self.get(version).record
        except (ValueError, OSError, VersionNotFound) as exc:  # a missing ancestor ends a lineage
            value = str(exc)
        self._records[version] = (key, value)
        return value

    # -- the active version -----------------------------------------------------------------------
    def _log_entries(self) -> list[dict[str, Any]]:
        """The activation log's entries, oldest first; a torn line is left out."""
        try:
            lines = (self.root / "activations.jsonl").read_bytes().splitlines()
        except OSError:
            return []
        out = []
        for line in lines:
            try:
                out.append(parse_pointer(line)[2])
            except ValueError:
                continue  # a torn last line
        return out

    def _activation_log(self) -> list[tuple[int, str | None]]:
        return [(e["version"], e.get("sha256")) for e in self._log_entries()]

    def _load_active_or_fallback(self) -> ActiveCalibration:
        raw = b""
        try:
            raw = (self.root / "active.json").read_bytes()
            version, sha, ptr = parse_pointer(raw)
            got = self.get(version, sha)
            self._pointer_raw = raw
            return ActiveCalibration(got.version, got.calibrators, {**got.record, "pointer": ptr})
        except (OSError, ValueError, VersionNotFound) as exc:
            problem = str(exc)
        self._pointer_raw = raw
        self._failed = (raw,)
        for version, sha in reversed(self._activation_log()):
            try:
                got = self.get(version, sha)
            except (OSError, ValueError, VersionNotFound) as exc:
                log.error("previously activated calibration version %d refused: %s", version, exc)
                continue
            log.error(
                "active calibration unusable (%s); serving version %d, the last activated", problem, version
            )
            return ActiveCalibration(got.version, got.calibrators, {**got.record, "fallback": problem})
        log.error("active calibration unusable (%s); serving the bundle's calibrators (version 0)", problem)
        got = records.from_memory(self._zero, self.model_sha256)
        return ActiveCalibration(0, got.calibrators, {**got.record, "fallback": problem})

    def active(self) -> ActiveCalibration:
        """The active set; picks up a version activated by another worker or replica."""
        now = time.monotonic()
        if now - self._checked >= self.reload_interval:
            self._checked = now
            self._refresh(wait=False)  # another thread refreshing now: its answer is as fresh
        return self._active

    def _refresh(self, wait: bool = True) -> None:
        """Read the pointer and install what it names; ``wait=False`` passes when another thread is at
        it (a request), ``True`` waits for it and reads again (a transaction, an activation)."""
        if not self._refresh_lock.acquire(blocking=wait):
            return
        try:
            self._refresh_locked()
        finally:
            self._refresh_lock.release()

    def _refresh_locked(self) -> None:
        try:
            raw = (self.root / "active.json").read_bytes()
        except OSError as exc:
            log.error("cannot read active.json: %s", exc)
            return
        if raw == self._pointer_raw and self._failed is None:
            return
        key: tuple = (raw,)
        try:
            version, sha, ptr = parse_pointer(raw)
            key = (raw, self._state_key(version))
            if key == self._failed:
                return  # refused before and nothing changed since
            new = self.get(version, sha)
        except (OSError, ValueError, VersionNotFound) as exc:
            if self._failed is None or self._failed[0] != raw:
                log.error("activated calibration refused, keeping version %d: %s", self._active.version, exc)
            self._pointer_raw, self._failed = raw, key
            return
        self._active = ActiveCalibration(new.version, new.calibrators, {**new.record, "pointer": ptr})
        self._pointer_raw, self._failed = raw, None

    # -- listing ----------------------------------------------------------------------------------
    def versions(self) -> list[dict[str, Any]]:
        active = self.active().version
        out = []
        for v in self.version_numbers():
            rec = self._record(v)
            if isinstance(rec, dict):
                out.append({**rec, "active": v == active, "valid": True})
            else:
                out.append({"version": v, "active": v == active, "valid": False, "problem": rec})
        return out

    def lineage(self, version: int) -> list[int]:
        hit = self._lineage.get(version)
        if hit is not None:
            return list(hit)
        out: list[int] = []
        rec = self._active.record if version == self._active.version else self._record(version)
        parent = rec.get("parent") if isinstance(rec, dict) else None
        while isinstance(parent, int) and parent not in out and parent != version:
            out.append(parent)
            rec = self._record(parent)
            parent = rec.get("parent") if isinstance(rec, dict) else None
        self._lineage[version] = out  # versions are immutable: their ancestry never changes
        return list(out)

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
        """Store a new immutable version (and activate it); call inside :meth:`transaction`. A failed
        write (disk full, read-only) removes what it wrote and raises StoreUnwritable."""
        version = max(self.version_numbers()) + 1
        if version > MAX_VERSION:
            raise StoreUnwritable(f"the store holds its maximum of {MAX_VERSION} versions")
        record = records.new_record(version, cs, parent, method, evaluation, activate, reason)
        data, sha = records.encode(record)
        try:
            if activate:  # until the pointer moves, a record claiming activation is only an intent
                atomic_write(self._pending(version), b"")
            atomic_write(self._sidecar(version), sha.encode())
            atomic_write(self._path(version), data)
            if activate:
                self._point_at(version, sha, reason)
        except OSError as exc:
            for p in (self._path(version), self._sidecar(version), self._pending(version)):
                try:
                    p.unlink(missing_ok=True)
                except OSError:
                    pass
            raise StoreUnwritable(f"could not store calibration version {version}: {_strerror(exc)}") from exc
        if activate:
            try:  # done: activated and logged (a marker left here is finished at the next start)
                self._pending(version).unlink()
            except OSError as exc:
                log.error("version %d is active; its marker stays: %s", version, _strerror(exc))
            self._refresh()  # this worker serves it from now on (a signal to active() could be missed)
        return version

    def activate(self, version: int, reason: str) -> ActiveCalibration:
        """Point at an existing version (rollback); refuses one that fails its checks."""
        with self.transaction():
            sha, got = self._verified(version)
            if sha is None:  # version 0 held in memory only (its file is gone): no file to point at
                raise VersionNotFound(version)
            try:
                self._point_at(version, sha, reason)
            except OSError as exc:
                raise StoreUnwritable(f"could not activate version {version}: {_strerror(exc)}") from exc
        self._refresh()
        return got
