"""The calibrator store on disk: version 0, activation, corruption refused, restart, no torch in service."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.calset import PARTS
from calibrators.synthetic import miscalibrated_samples
from service.store import FileStore, StoreUnwritable, VersionNotFound

SHA = "ab" * 32


@pytest.fixture
def store(tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    return FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=0.0)


def _new(store, seed=1, activate=True):
    cs = CalibratorSet("isotonic").fit(miscalibrated_samples(800, seed), model_sha256=SHA)
    with store.transaction():
        return store.add_version(cs, store.active().version, "isotonic", {}, activate, "test")


def test_version_zero_is_the_bundle(store):
    assert store.active().version == 0 and store.active().calibrators.chosen_["dx"] == "temperature"


def test_add_activate_and_restart(store, tmp_path):
    v = _new(store)
    assert v == 1 and store.active().version == 1
    _new(store, 2, activate=False)
    assert store.active().version == 1 and store.version_numbers() == [0, 1, 2]
    store.activate(0, "rollback")
    again = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json")
    assert again.active().version == 0
    with pytest.raises(VersionNotFound):
        store.activate(7, "nope")


def test_corrupted_version_is_refused_and_the_last_good_keeps_serving(store, tmp_path):
    v = _new(store)
    path = store.versions_dir / f"v{v:06d}.json"
    store.activate(0, "back")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # torn / corrupted file
    with pytest.raises(CalibratorFormatError):
        store.activate(v, "broken")
    assert store.active().version == 0
    # a pointer naming a file whose checksum no longer matches is refused too
    path.write_bytes(data.replace(b'"test"', b'"tamp"'))
    ptr = json.loads((store.root / "active.json").read_text())
    ptr.update(version=v, sha256="0" * 64)
    (store.root / "active.json").write_text(json.dumps(ptr))
    assert store.active().version == 0
    listing = {e["version"]: e["valid"] for e in store.versions()}
    assert listing[0] is True
    # a restart with a bad pointer falls back to a valid version instead of failing
    again = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json")
    assert again.active().version in (0, v)


def _part(cs: CalibratorSet, p: str) -> dict:
    return cs.score_.to_dict() if p == "score" else cs.regressors_[p].to_dict()


def test_a_combined_set_is_stored_and_read_back_bound_to_the_model(store):
    current = store.active().calibrators
    new = CalibratorSet("isotonic").fit(miscalibrated_samples(800, 4), model_sha256=SHA)
    take = {p: p in ("dx", "log_l") for p in PARTS}
    both = CalibratorSet.combine(current, new, take)
    evaluation = {"per_variable": {"dx": {"ece_current": 0.2, "ece_new": 0.1, "taken": "new"}}}
    with store.transaction():
        v = store.add_version(both, 0, "isotonic", evaluation, True, "mixed")
    got = store.active()
    assert got.version == v and got.record["evaluation"] == evaluation
    for p in PARTS:
        src = new if take[p] else current
        assert _part(got.calibrators, p) == _part(src, p), p
        assert got.calibrators.chosen_[p] == src.chosen_[p]
    assert got.calibrators.model_sha256_ == SHA


def test_calibrators_of_another_model_are_refused(store, tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(300, 3), model_sha256="cd" * 32)
    record = {"version": 5, "parent": 0, "calibrators": cs.to_dict()}
    (store.versions_dir / "v000005.json").write_text(json.dumps(record))
    with pytest.raises(CalibratorFormatError, match="not for this model"):
        store.get(5)


def test_importing_the_service_leaves_torch_out():
    code = "import sys, service.app, calidet.cli; service.app.create_app(); calidet.cli.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _reopen(tmp_path) -> FileStore:
    return FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=0.0)


@pytest.mark.parametrize(
    "pointer",
    [b'{"version": 1e999, "sha256": null}', b'{"version": true}', b'{"version": -1}', b"[1]", b"\xff{"],
)
def test_a_malformed_pointer_falls_back_to_the_last_activated_never_a_newer_version(store, tmp_path, pointer):
    assert _new(store, 1) == 1  # activated
    assert _new(store, 2, activate=False) == 2  # newer, valid, never activated
    (store.root / "active.json").write_bytes(pointer)
    assert store.active().version == 1  # a running worker keeps what it serves
    again = _reopen(tmp_path)  # a restarting one takes the last activated version, not version 2
    assert again.active().version == 1 and "fallback" in again.active().record
    store.activate(1, "repaired")  # a repaired pointer reaches both
    assert again.active().version == 1 and "fallback" not in again.active().record


def test_rollback_then_a_bad_pointer_restarts_on_the_rollback(store, tmp_path):
    _new(store, 1)
    _new(store, 2)
    store.activate(1, "rollback")
    (store.root / "active.json").write_text("{not json")
    assert _reopen(tmp_path).active().version == 1


def test_a_version_failing_its_checksum_is_listed_invalid_and_a_repair_is_picked_up(store, tmp_path):
    v = _new(store, 1)
    path = store.versions_dir / f"v{v:06d}.json"
    good = path.read_bytes()
    path.write_bytes(good.replace(b'"test"', b'"tamp"'))  # still valid JSON and calibrators
    listing = {e["version"]: e for e in store.versions()}
    assert listing[0]["valid"] and not listing[v]["valid"] and "sha256" in listing[v]["problem"]
    again = _reopen(tmp_path)  # the active version fails: serve the last activated one that passes
    assert again.active().version == 0
    path.write_bytes(good)  # repaired in place: the pointer did not change, the store still retries
    assert again.active().version == v
    assert {e["version"]: e["valid"] for e in again.versions()} == {0: True, 1: True}


def test_versions_and_lineage_read_each_file_once(store, tmp_path, monkeypatch):
    _new(store, 1)
    _new(store, 2)
    _new(store, 3)
    reads = []
    real = FileStore._read
    monkeypatch.setattr(FileStore, "_read", lambda self, v: (reads.append(v), real(self, v))[1])
    store = _reopen(tmp_path)
    assert reads == [3]
    for _ in range(3):
        assert [e["version"] for e in store.versions()] == [0, 1, 2, 3]
        assert store.lineage(3) == [2, 1, 0]
    assert sorted(reads) == [0, 1, 2, 3]  # each file read once, the active one at start


def test_an_unwritable_state_dir_serves_read_only_and_takes_writes_once_repaired(store, tmp_path, unwritable):
    v = _new(store, 1)
    with unwritable(tmp_path / "state"):
        ro = _reopen(tmp_path)
        assert ro.active().version == v and ro.read_only_reason and "not writable" in ro.read_only_reason
        with pytest.raises(StoreUnwritable, match="not writable"):
            with ro.transaction():
                pass
        with pytest.raises(StoreUnwritable):
            ro.activate(0, "rollback")
        assert ro.active().version == v
    assert _new(ro, 2) == 2 and ro.read_only_reason is None  # probed again on the next write


def test_an_unwritable_empty_state_dir_serves_the_bundle_from_memory(tmp_path, unwritable):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    (tmp_path / "state").mkdir()
    with unwritable(tmp_path / "state"):
        ro = _reopen(tmp_path)
        assert ro.active().version == 0 and ro.active().calibrators.chosen_["dx"] == "temperature"
        assert [e["version"] for e in ro.versions() if e["valid"]] == [0]
        assert not (tmp_path / "state" / "calibration").exists()


def test_a_failed_pointer_write_leaves_no_version_claiming_activation(store, monkeypatch):
    import errno

    def full(*_args, **_kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(FileStore, "_point_at", full)
    with pytest.raises(StoreUnwritable, match="No space left"):
        _new(store, 1)
    assert store.version_numbers() == [0] and store.active().version == 0
    assert sorted(p.name for p in store.versions_dir.iterdir()) == ["v000000.json", "v000000.sha256"]


def test_a_failed_activation_is_not_logged_as_one(store, tmp_path, monkeypatch):
    import errno

    import service.store.files as files

    v = _new(store, 1)
    log_before = (store.root / "activations.jsonl").read_bytes()
    real = files.atomic_write

    def failing(path, data):
        if path.name == "active.json":
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real(path, data)

    monkeypatch.setattr(files, "atomic_write", failing)
    with pytest.raises(StoreUnwritable, match="Read-only"):
        store.activate(0, "rollback")
    assert (store.root / "activations.jsonl").read_bytes() == log_before
    assert store.active().version == v and _reopen(tmp_path).active().version == v


def test_an_activation_the_full_disk_cannot_log_is_undone_in_place(store, tmp_path, monkeypatch):
    """No space for the log line means none for the undo's temp file either: the old pointer went back
    through a new file and failed, leaving the version activated behind a 503 "could not activate"."""
    import errno

    import service.store.files as files

    v = _new(store, 1)
    real_write, real_atomic = os.write, files.atomic_write
    full = OSError(errno.ENOSPC, "No space left on device")

    def write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("activations.jsonl"):
            raise full
        return real_write(fd, data)

    def atomic(path, data):
        if path.name == "active.json" and b'"version": 1' in data:  # the undo: no room for a temp file
            raise full
        return real_atomic(path, data)

    monkeypatch.setattr(files.os, "write", write)
    monkeypatch.setattr(files, "atomic_write", atomic)
    with pytest.raises(StoreUnwritable, match="No space"):
        store.activate(0, "rollback")
    monkeypatch.undo()
    assert json.loads((store.root / "active.json").read_text())["version"] == v
    assert store.active().version == v and _reopen(tmp_path).active().version == v


def test_a_transaction_builds_on_the_version_another_worker_just_activated(tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")

    def worker():  # each worker caches the active set for 60 s between reads
        return FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=60.0)

    a, b = worker(), worker()
    assert b.active().version == 0  # b's cache is fresh
    first = _new(a, 1)  # a recalibration on worker a activates version 1
    assert first == 1 and b.active().version == 0  # b's reads may lag by up to the interval ...
    second = _new(b, 2)  # ... but under the writers' lock b builds on version 1, not on its cached 0
    assert second == 2 and b.lineage(2) == [1, 0] and b.active().version == 2


def _rewrite(store, v: int, edit) -> None:
    """Rewrite version ``v``'s file through ``edit(record)`` with a matching checksum sidecar: a file
    that passes the checksum but holds what no fit writes."""
    import hashlib

    path = store.versions_dir / f"v{v:06d}.json"
    text = edit(json.loads(path.read_text()))
    path.write_text(text)
    (store.versions_dir / f"v{v:06d}.sha256").write_text(hashlib.sha256(text.encode()).hexdigest())


@pytest.mark.parametrize(
    "edit",
    [
        # an integer too large for a float (OverflowError, not ValueError, in the readers)
        lambda r: json.dumps(r).replace('"scale": ', '"scale": 1' + "0" * 400 + ', "was": ', 1),
        lambda r: json.dumps(r).replace('"flip_rate": ', '"flip_rate": 1' + "0" * 400 + ', "was": ', 1),
        lambda r: json.dumps({**r, "calibrators": {**r["calibrators"], "fit_metrics": {"cls": "0.1"}}}),
        lambda r: json.dumps(r).replace('"version": ', '"version": NaN, "v": ', 1),
        lambda r: "[" * 100_000 + "]" * 100_000,  # RecursionError in the JSON reader: a 500, a failed start
    ],
    ids=["huge-scale", "huge-flip-rate", "string-metric", "nan-constant", "nested-deep"],
)
def test_a_version_file_no_fit_writes_is_refused_not_a_crash(store, tmp_path, edit):
    v = _new(store)
    store.activate(0, "back")
    _rewrite(store, v, edit)
    with pytest.raises(CalibratorFormatError):
        store.activate(v, "tampered")
    assert store.active().version == 0
    store.activate(0, "again")  # the store still works
    assert [x for x in store.version_numbers() if x == v] == [v]


def test_a_null_fit_metric_survives_a_round_trip():
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(300, 0), model_sha256=SHA)
    doc = json.loads(cs.to_json())
    doc["fit_metrics"]["cls"] = None  # what to_json writes for a metric that was not finite
    again = CalibratorSet.from_dict(doc, SHA)
    assert again.fit_metrics_["cls"] != again.fit_metrics_["cls"]  # NaN
    assert json.loads(again.to_json())["fit_metrics"]["cls"] is None


def test_a_deeply_nested_active_version_is_passed_over_at_start(store, tmp_path):
    v = _new(store, 1)
    _new(store, 2)
    _rewrite(store, 2, lambda r: "[" * 100_000 + "]" * 100_000)  # sidecar matched: only its reader sees it
    again = _reopen(tmp_path)  # refused (was: RecursionError, the server did not start)
    assert again.active().version == v and "fallback" in again.active().record
    listed = {x["version"]: x for x in again.versions()}
    assert listed[2]["valid"] is False and listed[v]["valid"] is True


def test_a_lost_pointer_is_restored_from_the_activation_log_not_reset_to_zero(store, tmp_path):
    _new(store, 1)
    v = _new(store, 2)
    (store.root / "active.json").unlink()
    again = _reopen(tmp_path)
    assert again.active().version == v  # was version 0, logged as a fresh activation
    assert json.loads((store.root / "active.json").read_text())["version"] == v
    last = json.loads((store.root / "activations.jsonl").read_text().splitlines()[-1])
    assert last["version"] == v and "restored" in last["reason"]


def test_an_activation_after_a_torn_log_line_is_logged_whole(store, tmp_path):
    _new(store, 1)
    with open(store.root / "activations.jsonl", "a") as f:
        f.write('{"version": 1, "sha256": "ab')  # a writer killed mid-line
    store.activate(0, "back")
    lines = (store.root / "activations.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["version"] == 0  # its own line, not glued to the torn one
    (store.root / "active.json").write_text("{not json")
    assert _reopen(tmp_path).active().version == 0  # the fallback reads that activation


def test_temp_files_of_killed_writers_are_removed_at_start(store, tmp_path):
    stale = [store.root / ".active.json.k2j3h4", store.versions_dir / ".v000001.json.a1b2c3"]
    stale.append(store.versions_dir / ".v000001.sha256.zz_9")
    for p in stale:
        p.write_bytes(b"half")
    keep = store.versions_dir / ".notes"
    keep.write_text("not ours")
    _reopen(tmp_path)
    assert not any(p.exists() for p in stale) and keep.exists()


def test_a_missing_ancestor_ends_the_lineage(store, tmp_path):
    _new(store, 1)
    _new(store, 2)
    v = _new(store, 3)
    (store.versions_dir / "v000001.json").unlink()
    assert _reopen(tmp_path).lineage(v) == [2, 1]  # was VersionNotFound: a 404 for a healthy version


def test_a_version_path_that_is_a_directory_is_refused_not_a_crash(store):
    _new(store, 1)
    store.activate(0, "back")
    path = store.versions_dir / "v000001.json"
    path.unlink()
    path.mkdir()
    with pytest.raises(CalibratorFormatError, match="cannot be read"):
        store.activate(1, "a directory")
    assert store.active().version == 0


def test_an_activation_whose_writer_died_before_logging_it_is_logged_at_start(store, tmp_path, monkeypatch):
    v1 = _new(store, 1)
    v2 = _new(store, 2, activate=False)

    def killed(entry):  # kill -9 between the pointer's rename and the log line
        raise SystemExit("killed")

    monkeypatch.setattr(store, "_append_log", killed)
    with pytest.raises(SystemExit):
        store.activate(v2, "dies before logging")
    assert json.loads((store.root / "active.json").read_text())["version"] == v2  # the pointer moved
    assert json.loads((store.root / "activations.jsonl").read_text().splitlines()[-1])["version"] == v1
    assert _reopen(tmp_path).active().version == v2
    last = json.loads((store.root / "activations.jsonl").read_text().splitlines()[-1])
    assert last["version"] == v2 and last["reason"] == "dies before logging" and "logged" in last
    lines = (store.root / "activations.jsonl").read_text().splitlines()
    _reopen(tmp_path)
    assert (store.root / "activations.jsonl").read_text().splitlines() == lines  # logged once
    # a later loss of the pointer restores v2, the version that served, not v1
    (store.root / "active.json").unlink()
    assert _reopen(tmp_path).active().version == v2


def test_a_disk_that_fills_up_after_the_last_write_shows_as_read_only(tmp_path, monkeypatch):
    import os as _os

    from service.store import files

    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    store = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", 0.0, probe_interval=0.0)
    assert store.read_only_reason is None
    real = _os.statvfs

    class Full:  # what statvfs says of a disk with 8 KiB left
        def __init__(self, st):
            self.f_frsize, self.f_bavail = st.f_frsize, 8192 // st.f_frsize

    monkeypatch.setattr(files.os, "statvfs", lambda p: Full(real(p)))
    reason = store.read_only_reason  # what /readyz reads: probed again, not the start's answer
    assert reason and "8 KiB free" in reason
    with pytest.raises(StoreUnwritable, match="KiB free"):
        _new(store, 1)
    assert store.version_numbers() == [0] and store.active().version == 0
    monkeypatch.setattr(files.os, "statvfs", real)
    assert store.read_only_reason is None and _new(store, 1) == 1
    # a disk whose statvfs still shows room but refuses the first data block (a quota, a reservation):
    # the probe writes a byte, so an empty file's inode alone does not pass for writable
    import errno

    write = _os.write

    def refuse_probe(fd, data):
        if _os.readlink(f"/proc/self/fd/{fd}").rsplit("/", 1)[-1].startswith(".probe."):
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(fd, data)

    monkeypatch.setattr(files.os, "write", refuse_probe)
    reason = store.read_only_reason
    monkeypatch.setattr(files.os, "write", write)
    assert reason and "No space left" in reason


def test_a_reader_that_read_the_old_pointer_cannot_undo_an_activation(tmp_path, monkeypatch):
    """A request's refresh that read active.json just before an activation installed what it read after
    the activation's own refresh: the worker served the superseded version, and a recalibrate starting
    then built on it (stress review). Refreshes are serialised: the activation's reads after the reader."""
    import threading
    from pathlib import Path

    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    store = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=60.0)
    v1, v2 = _new(store, 1, activate=False), _new(store, 2, activate=False)
    store.activate(v1, "v1")
    read, go = threading.Event(), threading.Event()
    real = Path.read_bytes

    def paused_read(self):
        data = real(self)
        if self.name == "active.json" and threading.current_thread().name == "reader":
            read.set()
            go.wait(10)  # descheduled right after reading the old pointer
        return data

    monkeypatch.setattr(Path, "read_bytes", paused_read)
    store._checked = 0.0  # the reader's active() is due a refresh
    reader = threading.Thread(target=store.active, name="reader")
    reader.start()
    assert read.wait(10)
    admin = threading.Thread(target=store.activate, args=(v2, "v2"))
    admin.start()
    admin.join(0.5)  # its pointer is written; its refresh waits for the reader's
    go.set()
    reader.join(10)
    admin.join(10)
    assert json.loads((store.root / "active.json").read_text())["version"] == v2
    store._checked = time.monotonic()  # a request inside the reload interval: no refresh of its own
    assert store.active().version == v2  # was v1, the reader's, until the next reload


def test_a_version_whose_writer_died_before_activating_it_is_set_aside_at_start(store, tmp_path, monkeypatch):
    """kill -9 after a version's file and before its pointer: its record said activated_on_creation
    though it never served, and no request was answered (stress review). Set aside at the next start,
    its number reused."""
    v1 = _new(store, 1)

    def killed(*_a, **_k):
        raise SystemExit("killed")

    monkeypatch.setattr(store, "_point_at", killed)
    with pytest.raises(SystemExit):
        _new(store, 2)
    assert store.version_numbers() == [0, v1, v1 + 1]  # on disk, claiming an activation
    assert json.loads(store._path(v1 + 1).read_text())["activated_on_creation"] is True
    monkeypatch.undo()
    again = _reopen(tmp_path)
    assert again.version_numbers() == [0, v1] and again.active().version == v1
    assert all(not e.get("activated_on_creation") or e["version"] != v1 + 1 for e in again.versions())
    assert len(list(again.versions_dir.glob(f"v{v1 + 1:06d}.json.*.interrupted"))) == 1
    assert _new(again, 3) == v1 + 1  # the number of the request that was never answered
    # a version stored without activation is a finished request: kept
    v3 = _new(again, 4, activate=False)
    assert v3 in _reopen(tmp_path).version_numbers()


def test_an_edit_in_place_that_keeps_size_and_mtime_is_still_seen(store):
    """The listing caches each record by its file's state: inode, size and mtime missed an edit that kept
    the size and put the mtime back (``touch -r``); the ctime, which no call can set, moves."""
    v = _new(store, 1)
    path = store.versions_dir / f"v{v:06d}.json"
    assert {e["version"]: e["valid"] for e in store.versions()}[v]  # listed, and cached
    st = path.stat()
    good = path.read_bytes()
    time.sleep(0.05)  # file times tick with the kernel's coarse clock (a few ms)
    with open(path, "r+b") as f:  # same inode, same size
        f.write(good.replace(b'"test"', b'"tamp"'))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    listing = {e["version"]: e for e in store.versions()}
    assert not listing[v]["valid"] and "sha256" in listing[v]["problem"]


@pytest.mark.parametrize("log", ["lost", "restored from a backup"])
def test_versions_a_rollback_superseded_are_never_set_aside(store, tmp_path, log):
    """The set-aside must not take a version that served: after a rollback, with the log lost (a store
    older than the log) or restored from an older backup, v2 and v3 are newer than the pointer and than
    every logged version, yet they were activated and answered (review)."""
    v1 = _new(store, 1)
    backup = (store.root / "activations.jsonl").read_bytes()
    v2, v3 = _new(store, 2), _new(store, 3)
    time.sleep(0.01)  # the rollback's time after v3's creation, as any later request's is
    store.activate(v1, "rollback")
    if log == "lost":
        (store.root / "activations.jsonl").unlink()
    else:
        (store.root / "activations.jsonl").write_bytes(backup)
    again = _reopen(tmp_path)
    assert again.version_numbers() == [0, v1, v2, v3] and again.active().version == v1
    assert not list(again.versions_dir.glob("*.interrupted"))
    assert _new(again, 4, activate=False) == v3 + 1  # no number reused


def test_a_rollback_by_a_replica_with_a_slow_clock_hides_nothing_under_a_restored_log(
    store, tmp_path, monkeypatch
):
    """Only a marker written before an add-and-activate's files says a version may never have served,
    so clocks play no part: a rollback stamped 2 s before v2's creation (another host's clock), with the
    log restored from before v2, once set v2 aside (review)."""
    from datetime import UTC, datetime, timedelta

    from service.store import records

    v1 = _new(store, 1)
    backup = (store.root / "activations.jsonl").read_bytes()
    v2 = _new(store, 2)
    slow = (datetime.now(UTC) - timedelta(seconds=2)).isoformat(timespec="milliseconds")
    monkeypatch.setattr(records, "now", lambda: slow)
    store.activate(v1, "rollback")
    monkeypatch.undo()
    (store.root / "activations.jsonl").write_bytes(backup)
    again = _reopen(tmp_path)
    assert again.version_numbers() == [0, v1, v2] and not list(again.versions_dir.glob("*.interrupted"))


def test_an_add_killed_after_its_pointer_moved_keeps_its_version(store, tmp_path, monkeypatch):
    v1 = _new(store, 1)

    def killed(entry):  # kill -9 between the pointer's rename and the log line, inside an add
        raise SystemExit("killed")

    monkeypatch.setattr(store, "_append_log", killed)
    with pytest.raises(SystemExit):
        _new(store, 2)
    monkeypatch.undo()
    again = _reopen(tmp_path)
    assert again.version_numbers() == [0, v1, v1 + 1] and again.active().version == v1 + 1
    assert not list(again.versions_dir.glob("*.pending")) and not list(
        again.versions_dir.glob("*.interrupted")
    )
    last = json.loads((store.root / "activations.jsonl").read_text().splitlines()[-1])
    assert last["version"] == v1 + 1 and "logged" in last


def test_an_add_that_activates_is_served_at_once_whatever_the_reload_interval(tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    store = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=3600.0)
    store.active()
    v = _new(store, 1)
    with store._refresh_lock:  # another request refreshing at that moment: this one does not wait
        assert store.active().version == v  # the add refreshed this worker itself (a signal was missed)


def test_a_start_that_could_not_initialise_says_so_and_the_next_write_initialises(tmp_path, monkeypatch):
    import errno

    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    real = FileStore._init_version_zero
    calls = []

    def fails_once(self):
        calls.append(1)
        if len(calls) == 1:
            raise OSError(errno.EPERM, "Operation not permitted")
        return real(self)

    monkeypatch.setattr(FileStore, "_init_version_zero", fails_once)
    store = FileStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", 0.0, probe_interval=0.0)
    reason = store.read_only_reason  # the directory takes files, yet the store is not initialised
    assert reason == "cannot initialise the calibration store: Operation not permitted"
    assert store.active().version == 0
    assert _new(store, 1) == 1  # the write's transaction initialises it first
    assert store.read_only_reason is None and (store.versions_dir / "v000000.json").is_file()
