"""The PostgreSQL calibrator store against a real server: the store contract, replicas, an outage."""

from __future__ import annotations

import threading
import time

import httpx
import psycopg
import pytest

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.synthetic import miscalibrated_samples
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.store import PostgresStore, StoreUnwritable, VersionNotFound

from .helpers import AUTH, recalibrate

SHA = "cd" * 32


@pytest.fixture
def bundle_calibrators(tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    return tmp_path / "bundle_calibrators.json"


def _open(url, path, interval=0.05) -> PostgresStore:
    return PostgresStore(url, SHA, path, reload_interval=interval)


def _new(store, seed=1, activate=True) -> int:
    cs = CalibratorSet("isotonic").fit(miscalibrated_samples(800, seed), model_sha256=SHA)
    with store.transaction():
        return store.add_version(cs, store.active().version, "isotonic", {}, activate, "test")


def _until(cond, timeout=2.0) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_version_zero_add_activate_and_a_second_replica(pg_database, bundle_calibrators):
    a = _open(pg_database, bundle_calibrators)
    assert a.active().version == 0 and a.active().calibrators.chosen_["dx"] == "temperature"
    b = _open(pg_database, bundle_calibrators)  # another replica: the same version 0, not a second one
    assert [v["version"] for v in b.versions()] == [0]
    assert _new(a, 1) == 1
    t0 = time.time()
    assert _until(lambda: b.active().version == 1, 1.0), "the other replica did not switch within 1 s"
    print(f"switched after {time.time() - t0:.3f} s")
    assert _new(b, 2, activate=False) == 2 and a.active().version == 1
    a.activate(0, "rollback")
    assert _until(lambda: b.active().version == 0)
    assert b.lineage(2) == [1, 0]
    with pytest.raises(VersionNotFound):
        a.activate(9, "nope")
    a.close()
    b.close()


def test_concurrent_writers_get_distinct_versions(pg_database, bundle_calibrators):
    stores = [_open(pg_database, bundle_calibrators) for _ in range(3)]
    got: list[int] = []

    def write(store, seed):
        for k in range(3):
            got.append(_new(store, seed * 10 + k))

    threads = [threading.Thread(target=write, args=(s, i)) for i, s in enumerate(stores)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == list(range(1, 10))
    assert [v["version"] for v in stores[0].versions()] == list(range(10))
    for s in stores:
        s.close()


def test_a_tampered_row_is_refused_and_a_restart_takes_the_last_activated(pg_database, bundle_calibrators):
    a = _open(pg_database, bundle_calibrators)
    _new(a, 1)
    _new(a, 2, activate=False)
    with psycopg.connect(pg_database, autocommit=True) as conn:  # version 1's bytes change under it
        conn.execute(
            "UPDATE calidet_versions SET record = overlay(record placing 'X'::bytea from 40) WHERE version = 1"
        )
    listing = {v["version"]: v["valid"] for v in a.versions()}
    assert listing == {0: True, 1: False, 2: True}
    with pytest.raises(CalibratorFormatError):
        a.activate(1, "tampered")
    restarted = _open(pg_database, bundle_calibrators)  # the active version fails: never the newer 2
    assert restarted.active().version == 0 and "fallback" in restarted.active().record
    a.close()
    restarted.close()


def test_an_unreachable_database_keeps_serving_and_refuses_writes(bundle_calibrators):
    store = _open("postgresql://calidet@127.0.0.1:1/none", bundle_calibrators)
    assert store.active().version == 0 and "unreachable" in store.read_only_reason
    with pytest.raises(StoreUnwritable, match="unreachable"):
        with store.transaction():
            pass
    store.close()


def test_two_service_replicas_share_one_database(default_bundle, tmp_path, pg_database):
    frames = [simulate_frame("nuscenes32", 31, i) for i in range(12)]
    env = {"store_url": pg_database, "reload_interval_s": "0.2"}
    with (
        ServiceProcess(default_bundle, tmp_path / "a", **env) as a,
        ServiceProcess(default_bundle, tmp_path / "b", **env) as b,
    ):
        assert httpx.get(a.url + "/readyz").json()["store"]["writable"] is True
        r = recalibrate(a, frames, {"method": "temperature", "force": "true"})
        assert r.status_code == 200 and r.json()["version"] == 1, r.text
        t0 = time.time()
        assert _until(lambda: httpx.get(b.url + "/v1/calibration").json()["version"] == 1, 1.0)
        print(f"replica b served version 1 {time.time() - t0:.3f} s after a's answer")
        results = []
        threads = [
            threading.Thread(
                target=lambda s=s: results.append(
                    recalibrate(s, frames[:8], {"method": "isotonic", "force": "true"})
                )
            )
            for s in (a, b)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(r.json()["version"] for r in results) == [2, 3]
        assert httpx.post(b.url + "/v1/calibration/activate/1", headers=AUTH).status_code == 200
        assert _until(lambda: httpx.get(a.url + "/v1/calibration").json()["version"] == 1, 1.0)


def test_the_database_stopped_mid_recalibration_loses_no_version(default_bundle, tmp_path, pg_server):
    frames = [simulate_frame("nuscenes32", 33, i) for i in range(12)]
    with ServiceProcess(
        default_bundle, tmp_path / "s", store_url=pg_server.url, reload_interval_s="0.2"
    ) as svc:
        assert recalibrate(svc, frames, {"method": "temperature", "force": "true"}).json()["version"] == 1
        got: list = []
        t = threading.Thread(
            target=lambda: got.append(recalibrate(svc, frames, {"method": "isotonic", "force": "true"}))
        )
        t.start()
        time.sleep(0.3)  # the refit is fitting: its transaction is open or about to be
        pg_server.stop()
        t.join()
        r = got[0]
        assert r.status_code in (200, 503), r.text  # either it committed before the stop, or it is refused
        committed = r.status_code == 200
        for _ in range(3):  # detection keeps serving the version in memory
            d = httpx.post(
                svc.url + "/v1/detect",
                content=frames[0].scan.points.tobytes(),
                headers={"Content-Type": "application/octet-stream"},
            )
            assert d.status_code == 200 and d.json()["calibration_version"] == (2 if committed else 1)
        assert _until(lambda: httpx.get(svc.url + "/readyz").json()["store"]["writable"] is False, 3.0)
        assert recalibrate(svc, frames, {"method": "temperature"}).status_code == 503
        pg_server.start()
        assert _until(lambda: httpx.get(svc.url + "/readyz").json()["store"]["writable"] is True, 5.0)
        with psycopg.connect(pg_server.url) as conn:
            rows = conn.execute(
                "SELECT version, sha256, record FROM calidet_versions ORDER BY version"
            ).fetchall()
        import hashlib

        assert [v for v, _, _ in rows] == ([0, 1, 2] if committed else [0, 1])  # nothing half-written
        assert all(hashlib.sha256(bytes(rec)).hexdigest() == sha for _, sha, rec in rows)
        r = recalibrate(svc, frames, {"method": "temperature", "force": "true"})
        assert r.status_code == 200 and r.json()["version"] == len(rows)
