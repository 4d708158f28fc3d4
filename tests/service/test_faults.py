"""Faults and load against the real service: kill -9 in the middle of a recalibration, a corrupted
version file on disk, recalibrations racing detections, and N clients for a bounded time."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest

from calibrators import CalibratorSet
from detector.bundle import load_bundle
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.loadgen import run_load
from service.store import FileStore

from .helpers import AUTH, recalibrate


@pytest.fixture(scope="module")
def nus_frames():
    return [simulate_frame("nuscenes32", 91, i) for i in range(40)]


@pytest.fixture(scope="module")
def kitti_body():
    return simulate_frame("kitti64", 5, 0).scan.points.tobytes()


def _store(bundle_dir, state) -> FileStore:
    b = load_bundle(bundle_dir)
    return FileStore(state, b.onnx_sha256, b.calibrators_path)


def _refit(svc: ServiceProcess, frames, method: str = "temperature") -> httpx.Response:
    return recalibrate(svc, frames, {"method": method, "force": "true"})


def _detect(url: str, body: bytes) -> httpx.Response:
    return httpx.post(
        url + "/v1/detect", content=body, headers={"Content-Type": "application/octet-stream"}, timeout=60
    )


def _post_recal(svc: ServiceProcess, frames, out: list) -> None:
    try:
        out.append(_refit(svc, frames, "isotonic").status_code)
    except httpx.HTTPError as exc:  # the server died under us: expected here
        out.append(type(exc).__name__)


@pytest.mark.parametrize("delay", [0.3, 1.0, 2.0])
def test_kill_9_during_recalibration_leaves_a_loadable_store(default_bundle, tmp_path, nus_frames, delay):
    state = tmp_path / "state"
    svc = ServiceProcess(default_bundle, state)
    # a killed server cannot remove the metrics directory it would make: give it one under tmp_path
    svc.env["PROMETHEUS_MULTIPROC_DIR"] = str(tmp_path / "metrics")
    svc.start()
    got: list = []
    t = threading.Thread(target=_post_recal, args=(svc, nus_frames, got))
    t.start()
    time.sleep(delay)
    os.killpg(svc.proc.pid, signal.SIGKILL)
    svc.proc.wait(10)
    t.join(30)
    # whatever moment the kill hit, the store opens on the old or the new version, never a torn one
    store = _store(default_bundle, state)
    active = store.active()
    assert active.version in (0, 1)
    listed = {v["version"]: v for v in store.versions()}
    assert listed[active.version]["valid"] and listed[active.version]["active"]
    if got and got[0] == 200:  # an answered refit was committed before the answer
        assert active.version == 1
    # and a restarted service serves it and can go on recalibrating with the next free number
    with ServiceProcess(default_bundle, state) as again:
        assert httpx.get(again.url + "/readyz").json()["calibration_version"] == active.version
        r = _refit(again, nus_frames[:12])
        assert r.status_code == 200, r.text
        assert r.json()["version"] == max(store.version_numbers()) and r.json()["version"] > active.version


def test_corrupted_version_is_refused_and_the_last_good_keeps_serving(
    default_bundle, tmp_path, nus_frames, kitti_body
):
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state) as svc:
        r = _refit(svc, nus_frames[:12])
        assert r.status_code == 200 and r.json()["version"] == 1
        assert httpx.post(svc.url + "/v1/calibration/activate/0", headers=AUTH).status_code == 200
    path = state / "calibration" / "versions" / "v000001.json"
    path.write_bytes(path.read_bytes()[:-40] + b"garbage")  # a torn or tampered file
    with ServiceProcess(default_bundle, state) as svc:
        r = httpx.post(svc.url + "/v1/calibration/activate/1", headers=AUTH)
        assert r.status_code == 409 and r.json()["error"] == "invalid_calibrator"
        assert httpx.get(svc.url + "/v1/calibration/versions/1/calibrators").status_code == 409
        d = _detect(svc.url, kitti_body)
        assert d.status_code == 200 and d.json()["calibration_version"] == 0
        vers = {
            v["version"]: v["valid"]
            for v in httpx.get(svc.url + "/v1/calibration/versions").json()["versions"]
        }
        assert vers == {0: True, 1: False}
    # the active version itself corrupted while the service is down: it starts on the last good one
    with ServiceProcess(default_bundle, state) as svc:
        r = _refit(svc, nus_frames[12:24])
        assert r.status_code == 200 and r.json()["version"] == 2
    (state / "calibration" / "versions" / "v000002.json").write_text("{not json")
    with ServiceProcess(default_bundle, state) as svc:
        ready = httpx.get(svc.url + "/readyz").json()
        assert ready["calibration_version"] == 0
        d = _detect(svc.url, kitti_body)
        assert d.status_code == 200 and d.json()["calibration_version"] == 0


def test_recalibrations_and_detections_together(default_bundle, tmp_path, nus_frames, kitti_body):
    with ServiceProcess(default_bundle, tmp_path / "state", max_queue="32") as svc:
        results: list = []
        done = threading.Event()

        def detector() -> None:
            last = -1
            with httpx.Client(timeout=120) as c:
                while not done.is_set():
                    r = c.post(
                        svc.url + "/v1/detect",
                        content=kitti_body,
                        headers={"Content-Type": "application/octet-stream"},
                    )
                    v = r.json().get("calibration_version") if r.status_code == 200 else None
                    results.append((r.status_code, v, v is None or v >= last))
                    last = v if v is not None else last

        threads = [threading.Thread(target=detector) for _ in range(3)]
        for th in threads:
            th.start()
        versions = []
        for i in range(3):
            r = _refit(svc, nus_frames[i * 10 : i * 10 + 10])
            assert r.status_code == 200, r.text
            versions.append(r.json()["version"])
        time.sleep(0.5)
        done.set()
        for th in threads:
            th.join()
        assert versions == [1, 2, 3]
        assert results and all(code == 200 for code, _, _ in results), {c for c, _, _ in results}
        assert {v for _, v, _ in results} <= {0, 1, 2, 3}
        assert all(monotone for _, _, monotone in results)  # a client never sees an older version again
        assert results[-1][1] == 3


def test_load_zero_errors_and_latency_bounded_by_the_limit(default_bundle, tmp_path, kitti_body):
    with ServiceProcess(default_bundle, tmp_path / "state", max_concurrency="1", max_queue="1") as svc:
        single = run_load(svc.url, kitti_body, clients=1, seconds=3).summary()
        res = run_load(svc.url, kitti_body, clients=8, seconds=8).summary()
    assert single["errors"] == 0 and single["ok"] > 5
    assert res["errors"] == 0, res["first_errors"]
    assert res["ok"] > 5 and res["shed_503"] > 0
    # at most 2 requests in flight, so an answered request waits for at most one other: about 2x
    assert res["p99_ms"] < 3 * single["p99_ms"] + 200, (single, res)
    assert res["shed_p50_ms"] < single["p50_ms"]  # shed requests are refused at once, not queued


def _workers(svc: ServiceProcess) -> list[int]:
    """The uvicorn worker processes under the supervisor started by ``calidet serve``."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == svc.proc.pid:
            kids.append(int(stat.parent.name))
    return kids


def test_an_unwritable_state_dir_keeps_serving_and_answers_writes_503(
    default_bundle, tmp_path, nus_frames, kitti_body, unwritable
):
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state, workers=2) as svc:
        assert _refit(svc, nus_frames[:12]).json()["version"] == 1
        with unwritable(state):  # the disk goes read-only under a running service
            r = _refit(svc, nus_frames[12:24])
            assert r.status_code == 503 and r.json()["error"] == "state_unwritable", r.text
            r = httpx.post(svc.url + "/v1/calibration/activate/0", headers=AUTH)
            assert r.status_code == 503 and r.json()["error"] == "state_unwritable"
            for pid in _workers(svc):  # workers restarting on it start and serve read-only
                os.kill(pid, signal.SIGKILL)
            deadline = time.time() + 60
            while time.time() < deadline and len(_workers(svc)) < 2:
                time.sleep(0.2)
            time.sleep(0.5)
            for _ in range(4):
                d = _detect(svc.url, kitti_body)
                assert d.status_code == 200 and d.json()["calibration_version"] == 1
            assert svc.proc.poll() is None
            assert httpx.get(svc.url + "/v1/calibration").json()["read_only"]
        versions = sorted(p.name for p in (state / "calibration" / "versions").glob("v*.json"))
        assert versions == ["v000000.json", "v000001.json"]  # nothing half-written
    with unwritable(state):  # and a whole service started on it
        with ServiceProcess(default_bundle, state, workers=2) as svc:
            assert _detect(svc.url, kitti_body).json()["calibration_version"] == 1
            assert _refit(svc, nus_frames[12:24]).status_code == 503


@pytest.mark.parametrize("pointer", ['{"version": 1e999}', '{"version": 2, "sha256": "' + "0" * 64 + '"}'])
def test_a_bad_pointer_restarts_on_the_last_activated_version_in_every_worker(
    default_bundle, tmp_path, nus_frames, kitti_body, pointer
):
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state) as svc:
        assert _refit(svc, nus_frames[:12]).json()["version"] == 1
        assert _refit(svc, nus_frames[12:24]).json()["version"] == 2
        assert httpx.post(svc.url + "/v1/calibration/activate/1", headers=AUTH).status_code == 200
    (state / "calibration" / "active.json").write_text(pointer)
    with ServiceProcess(default_bundle, state, workers=2) as svc:
        for path in ("/readyz", "/metrics", "/v1/calibration", "/v1/calibration/versions"):
            assert httpx.get(svc.url + path).status_code == 200, path
        for _ in range(6):  # whichever worker answers: the rollback target, never the newer version 2
            d = _detect(svc.url, kitti_body)
            assert d.status_code == 200 and d.json()["calibration_version"] == 1


def test_calibration_answers_from_memory(default_bundle, tmp_path, nus_frames):
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state) as svc:
        assert _refit(svc, nus_frames[:12]).json()["version"] == 1
        first = httpx.get(svc.url + "/v1/calibration").json()
        assert first["version"] == 1 and first["lineage"] == [0]
        (state / "calibration" / "versions" / "v000000.json").unlink()  # ancestors are not re-read
        for _ in range(3):
            assert httpx.get(svc.url + "/v1/calibration").json() == first
        png = httpx.get(svc.url + "/v1/calibration/plot.png")
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        assert httpx.get(svc.url + "/v1/calibration/plot.png").content == png.content
        r = httpx.get(svc.url + "/v1/calibration/versions/0/calibrators")  # version 0 is the bundle's
        assert (
            r.status_code == 200
            and r.json() == CalibratorSet.load(load_bundle(default_bundle).calibrators_path).to_dict()
        )
        r = httpx.get(svc.url + "/v1/calibration/versions/7/calibrators")
        assert r.status_code == 404 and r.json()["error"] == "not_found"


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_start_where_no_worker_loads_exits_non_zero(default_bundle, tmp_path, workers):
    """With several workers uvicorn's supervisor exited 0 when every worker failed its start, which a
    process manager reads as a clean stop; calidet serve exits 3, as uvicorn does with one worker."""
    import shutil
    import subprocess
    import sys

    bad = tmp_path / "bundle"
    shutil.copytree(default_bundle, bad)
    (bad / "manifest.json").write_text("{")
    env = {
        **os.environ,
        "CALIDET_BUNDLE": str(bad),
        "CALIDET_STATE_DIR": str(tmp_path / "state"),
        "CALIDET_WORKERS": workers,
        "CALIDET_THREADS": "1",
    }
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    cmd = [sys.executable, "-m", "calidet", "serve", "--host", "127.0.0.1", "--port", "0"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 3, done.stderr[-2000:]
    assert "startup failed" in done.stderr.lower() or "no worker started" in done.stderr


def test_a_pointer_read_that_hangs_stalls_neither_the_event_loop_nor_detection(
    default_bundle, tmp_path, kitti_body
):
    """A shared state directory that hangs (an NFS server gone): active.json becomes a FIFO, whose read
    blocks until a writer comes. The routes read the pointer off the event loop, and a refresh stuck
    holding the refresh lock makes the others pass with the set they hold: /healthz and /v1/detect
    answer; only what reads the pointer waits. (On the event loop, /readyz froze the whole worker.)"""
    state = tmp_path / "state"
    with ServiceProcess(default_bundle, state, workers="1") as svc:
        pointer = state / "calibration" / "active.json"
        raw = pointer.read_bytes()
        fifo = pointer.with_name("hang.fifo")
        os.mkfifo(fifo)
        os.replace(fifo, pointer)
        time.sleep(0.5)  # past the reload interval: the next refresh reads the FIFO and blocks
        stuck = threading.Thread(target=lambda: httpx.get(svc.url + "/readyz", timeout=30), daemon=True)
        stuck.start()
        time.sleep(0.5)
        try:
            t = time.perf_counter()
            assert httpx.get(svc.url + "/healthz", timeout=5).status_code == 200
            det = httpx.post(
                svc.url + "/v1/detect",
                content=kitti_body,
                headers={"Content-Type": "application/octet-stream"},
                timeout=30,
            )
            assert det.status_code == 200 and det.json()["calibration_version"] == 0
            assert time.perf_counter() - t < 15
            assert stuck.is_alive()  # the reader of the pointer is still waiting on the hung disk
        finally:
            fd = os.open(pointer, os.O_WRONLY)  # the disk comes back: the blocked read gets the pointer
            os.write(fd, raw)
            os.close(fd)
            stuck.join(30)
            tmp = pointer.with_name("active.tmp")
            tmp.write_bytes(raw)
            os.replace(tmp, pointer)
        assert httpx.get(svc.url + "/readyz", timeout=10).status_code == 200
