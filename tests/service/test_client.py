"""calidet.client against the real service: detect (an array, raw bytes, several files) gives the
service's own JSON as dataclasses, sync and async; recalibrate, calibration, versions and activate
(rollback) with the admin token; errors are CalidetError with the service's code."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from calidet.client import AsyncClient, CalidetError, Client, DetectResult
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess

from .helpers import TOKEN


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(default_bundle, tmp_path_factory.mktemp("state"), max_points="300000") as svc:
        yield svc


@pytest.fixture(scope="module")
def frames():
    return [simulate_frame("nuscenes32", 55, i) for i in range(6)]


def _raw(service, pts):
    r = httpx.post(
        service.url + "/v1/detect",
        content=pts.tobytes(),
        params={"score_threshold": 0.2},
        headers={"Content-Type": "application/octet-stream"},
        timeout=60,
    )
    return r.json()["frames"][0]["detections"]


def test_detect_as_dataclasses(service, frames, tmp_path):
    pts = frames[0].scan.points
    want = _raw(service, pts)
    with Client(service.url) as c:
        res = c.detect(pts, score_threshold=0.2)
        assert isinstance(res, DetectResult) and res.calibration_version == 0 and res.levels == [0.68, 0.95]
        got = res.frames[0].detections
        assert [d.box.x for d in got] == [d["box"]["x"] for d in want] and len(got) >= 1
        d0, w0 = got[0], want[0]
        assert d0.class_name == "Car" and d0.score == w0["score"] and d0.raw_score == w0["raw_score"]
        assert d0.intervals["0.95"].x == tuple(w0["intervals"]["0.95"]["x"])
        assert d0.intervals["0.95"].yaw_half_width == w0["intervals"]["0.95"]["yaw"]["half_width"]
        assert d0.variances["dx"] == w0["encoding"]["dx"]["variance_calibrated"]
        assert res.frames[0].raw["detections"] == want
        assert c.detect(pts.tobytes(), score_threshold=0.2).frames[0].raw["detections"] == want
        (tmp_path / "a.bin").write_bytes(pts.tobytes())
        many = c.detect([tmp_path / "a.bin", frames[1].scan.points], score_threshold=0.2)
        assert [f.name for f in many.frames] == ["a.bin", "000001.bin"]
        assert many.frames[0].raw["detections"] == want
        with pytest.raises(CalidetError) as err:
            c.detect(b"\0" * 5)
        assert err.value.status == 422 and err.value.error == "invalid_point_cloud"
        with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
            c.detect(np.zeros((3, 3), np.float32))


def test_async_client_detects_the_same(service, frames):
    pts = frames[0].scan.points

    async def run():
        async with AsyncClient(service.url) as c:
            results = await asyncio.gather(*(c.detect(pts, score_threshold=0.2) for _ in range(3)))
            cal = await c.calibration()
        return results, cal

    results, cal = asyncio.run(run())
    want = _raw(service, pts)
    assert all(r.frames[0].raw["detections"] == want for r in results)
    assert cal.version == 0 and cal.lineage == []


def test_recalibrate_calibration_versions_and_rollback(service, frames):
    labels = {
        "frames": [
            {"boxes": [{"class": o.type, "box": b.tolist()} for o, b in zip(f.labels, f.boxes, strict=True)]}
            for f in frames
        ]
    }
    clouds = [f.scan.points for f in frames]
    with Client(service.url) as anon:
        with pytest.raises(CalidetError) as err:
            anon.recalibrate(clouds, labels=labels)
        assert err.value.status == 401 and err.value.error == "unauthorized"
    with Client(service.url, token=TOKEN) as c:
        res = c.recalibrate(clouds, labels=labels, method="temperature", force=True, holdout=0.5)
        assert res.version == 1 and res.parent == 0 and res.activated and res.decision == "forced"
        cal = c.calibration()
        assert cal.version == 1 and cal.parent == 0 and cal.lineage == [0] and cal.read_only is None
        assert [v["version"] for v in c.versions()["versions"]] == [0, 1]
        assert c.activate(0) == 0 and c.calibration().version == 0
        with pytest.raises(CalidetError) as err:
            c.activate(99)
        assert err.value.status == 404
        with pytest.raises(ValueError, match="labels"):
            c.recalibrate(clouds)
