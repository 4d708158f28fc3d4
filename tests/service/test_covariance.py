"""/v1/detect's joint covariance over HTTP (a real uvicorn process): every detection carries a 5 x 5
PSD covariance of (x, y, l, w, yaw) that is its calibration version's, before and after a /v1/recalibrate,
and a calibrator file without correlations serves a diagonal one that says so."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from calibrators import CalibratorSet
from calibrators.covariance import VARIABLES
from detector.codec import REGRESSORS
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.schemas import DetectResponse

from .helpers import recalibrate


@pytest.fixture(scope="module")
def frames():
    return [simulate_frame("nuscenes32", 91, i) for i in range(18)]


def _detect(svc, frame, **params):
    r = httpx.post(
        svc.url + "/v1/detect",
        content=frame.scan.points.tobytes(),
        params={"format": "kitti", "score_threshold": 0.2, **params},
        headers={"Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    DetectResponse.model_validate(r.json())
    return r.json()


def _version_set(svc, version: int) -> CalibratorSet:
    doc = httpx.get(svc.url + f"/v1/calibration/versions/{version}/calibrators", timeout=30).json()
    return CalibratorSet.from_dict(doc)


def _check_against(body: dict, cs: CalibratorSet) -> int:
    """Every detection's covariance is symmetric, PSD and what ``cs`` computes from the detection's own
    encoding means and raw variances (as served, rounded); returns the number of detections."""
    info = body["covariance"]
    assert info["variables"] == list(VARIABLES)
    np.testing.assert_allclose(info["correlation"], cs.correlation_.matrix_, atol=1e-6)
    assert info["source"] == cs.correlation_.source_
    dets = [d for f in body["frames"] for d in f["detections"]]
    for d in dets:
        cov = np.array(d["covariance"], dtype=np.float64)
        assert cov.shape == (5, 5)
        np.testing.assert_array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov)[0] > 0
        mean = np.array([[d["encoding"][r]["mean"] for r in REGRESSORS]])
        var = np.array([[d["encoding"][r]["variance_raw"] for r in REGRESSORS]])
        dist = np.hypot(d["box"]["x"], d["box"]["y"])
        want = cs.covariance(mean, var, np.array([dist]))[0]
        np.testing.assert_allclose(cov, want, rtol=2e-3, atol=2e-7)
        # the x and y entries are the served calibrated dx, dy variances plus any recentring
        assert cov[0, 0] >= d["encoding"]["dx"]["variance_calibrated"] - 1e-8
    return len(dets)


def test_the_covariance_is_served_and_round_trips_through_a_recalibration(default_bundle, tmp_path, frames):
    with ServiceProcess(default_bundle, tmp_path / "state") as svc:
        body = _detect(svc, frames[-1])
        v0 = _version_set(svc, 0)
        assert _check_against(body, v0) > 0
        r = recalibrate(svc, frames[:14], {"method": "temperature", "force": "true", "holdout": "0.25"})
        assert r.status_code == 200, r.text
        version = r.json()["version"]
        v1 = _version_set(svc, version)
        assert v1.correlation_.fitted and v1.correlation_.n_samples_ == r.json()["n_fit"]["reg"]
        assert not np.allclose(v1.correlation_.matrix_, np.eye(5))  # real errors correlate
        doc = httpx.get(svc.url + f"/v1/calibration/versions/{version}/calibrators").json()
        assert doc["correlation"]["variables"] == list(VARIABLES) and doc["correlation"]["source"] == "fitted"
        after = _detect(svc, frames[-1])
        assert after["calibration_version"] == version and after["covariance"]["source"] == "fitted"
        assert _check_against(after, v1) > 0
        off = [np.array(d["covariance"])[0, 2] for f in after["frames"] for d in f["detections"]]
        assert any(abs(v) > 0 for v in off)  # the x-l entry is served, not left at zero
        # uncalibrated answers: raw variances, zero correlation, and they say so
        raw = _detect(svc, frames[-1], calibrated="false")
        assert raw["covariance"]["source"] == "zero: uncalibrated"
        assert _check_against(raw, CalibratorSet.identity()) > 0
        # a rollback to version 0 serves its covariance again
        assert httpx.post(svc.url + "/v1/calibration/activate/0", headers={"Authorization": "Bearer test-token"}).status_code == 200  # fmt: skip
        again = _detect(svc, frames[-1])
        assert again["calibration_version"] == 0 and _check_against(again, v0) > 0


def test_a_calibrator_file_without_correlations_serves_a_diagonal_covariance(
    tmp_path, default_bundle, frames
):
    """The bundle's calibrators with their ``correlation`` block removed (a file written before it)."""
    import json
    import shutil

    bundle = tmp_path / "bundle"
    shutil.copytree(default_bundle, bundle)
    path = bundle / "calibrators.json"
    doc = json.loads(path.read_text())
    doc.pop("correlation", None)
    path.write_text(json.dumps(doc))
    with ServiceProcess(bundle, tmp_path / "state") as svc:
        body = _detect(svc, frames[-1])
    assert body["covariance"]["source"].startswith("zero: the calibrator file has no correlations")
    assert body["covariance"]["correlation"] == np.eye(5).tolist()
    dets = [d for f in body["frames"] for d in f["detections"]]
    assert dets
    for d in dets:
        cov = np.array(d["covariance"])
        assert np.all(cov[~np.eye(5, dtype=bool)] == 0) and np.all(np.diag(cov) > 0)
