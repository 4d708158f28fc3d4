"""?output= on /v1/detect against the real service: KITTI result lines (back through the calib they give
the /v1 boxes), the nuScenes submission document (LIDAR_TOP axes), ROS vision_msgs/Detection3DArray with
pose covariances from the calibrated variances; the default answer is unchanged."""

from __future__ import annotations

import json
import math

import httpx
import numpy as np
import pytest

from detector.kitti import camera_to_lidar_boxes, parse_labels
from detector.sim.camera import synthetic_calib
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess

from .helpers import pointcloud2_json


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(default_bundle, tmp_path_factory.mktemp("state"), max_points="300000") as svc:
        yield svc


@pytest.fixture(scope="module")
def points():
    return simulate_frame("kitti64", 123, 0).scan.points


def _detect(service, pts, **params):
    return httpx.post(
        service.url + "/v1/detect",
        content=pts.astype("<f4").tobytes(),
        params={"score_threshold": 0.2, **params},
        headers={"Content-Type": "application/octet-stream"},
        timeout=60,
    )


def _dets(service, pts, **params):
    return _detect(service, pts, **params).json()["frames"][0]["detections"]


def _boxes(dets):
    return np.array([[d["box"][k] for k in ("x", "y", "z", "l", "w", "h", "yaw")] for d in dets])


def _untimed(body: bytes) -> str:
    doc = json.loads(body)
    doc.pop("timing_ms")
    for f in doc["frames"]:
        f.pop("timing_ms")
    return json.dumps(doc)


def test_default_answer_is_unchanged(service, points):
    plain, named = _detect(service, points), _detect(service, points, output="calidet")
    assert plain.headers["content-type"] == named.headers["content-type"] == "application/json"
    assert _untimed(plain.content) == _untimed(named.content)
    assert plain.content.startswith(b'{"model":{"name":') and b" " not in plain.content[:200]


def test_kitti_lines_map_back_to_the_boxes(service, points):
    dets = _dets(service, points)
    r = _detect(service, points, output="kitti")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain"), r.text
    assert r.headers["x-calidet-calib"] == "synthetic"
    objs = parse_labels(r.text)
    assert len(objs) == len(dets) >= 3 and all(o.type == "Car" and o.score is not None for o in objs)
    back = camera_to_lidar_boxes(objs, synthetic_calib())
    want = _boxes(dets)
    np.testing.assert_allclose(back[:, :6], want[:, :6], atol=2e-3)
    np.testing.assert_allclose(np.cos(back[:, 6] - want[:, 6]), 1.0, atol=1e-6)
    np.testing.assert_allclose([o.score for o in objs], [d["score"] for d in dets], atol=1e-6)
    # several frames with their own calib files: one result text each
    files = [("file", ("a.bin", points.tobytes())), ("file", ("b.bin", points.tobytes()))]
    calib = synthetic_calib().to_text().encode()
    files += [("calib", ("a.txt", calib)), ("calib", ("b.txt", calib))]
    r = httpx.post(
        service.url + "/v1/detect", files=files, params={"output": "kitti", "score_threshold": 0.2}
    )
    assert r.status_code == 200 and r.headers["x-calidet-calib"] == "given", r.text
    body = r.json()
    assert [f["name"] for f in body["frames"]] == ["a.bin", "b.bin"]
    assert [o.to_line() for o in parse_labels(body["frames"][1]["kitti"])] == [o.to_line() for o in objs]
    r = httpx.post(service.url + "/v1/detect", files=files[:3], params={"output": "kitti"})
    assert r.status_code == 422 and r.json()["error"] == "invalid_calib", r.text
    zero = calib.replace(calib.split(b"\n")[2].split(b":")[1], b" 0" * 12)  # P2 all zeros
    for bad, needle in ((zero, "P2 is singular"), (b"\xff\xfe", "calib files must be UTF-8")):
        r = httpx.post(
            service.url + "/v1/detect",
            files=[files[0], ("calib", ("a.txt", bad))],
            params={"output": "kitti"},
        )
        assert r.status_code == 422 and r.json()["error"] == "invalid_calib", r.text
        assert needle in r.json()["detail"], r.text


def test_nuscenes_document_in_lidar_top_axes(service, points):
    nus = np.column_stack(
        [-points[:, 1], points[:, 0], points[:, 2], points[:, 3] * 255, np.zeros(len(points))]
    )
    nus = nus.astype("<f4")
    dets = _dets(service, nus, format="nuscenes")
    r = _detect(service, nus, format="nuscenes", output="nuscenes", sample_token="tok0")
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["meta"]["use_lidar"] is True and list(doc["results"]) == ["tok0"]
    boxes = doc["results"]["tok0"]
    assert len(boxes) == len(dets) >= 3
    for b, d in zip(boxes, dets, strict=True):
        assert (
            b["detection_name"] == "car"
            and b["detection_score"] == d["score"]
            and b["sample_token"] == "tok0"
        )
        np.testing.assert_allclose(
            b["translation"], [-d["box"]["y"], d["box"]["x"], d["box"]["z"]], atol=1e-4
        )
        assert b["size"] == [d["box"]["w"], d["box"]["l"], d["box"]["h"]]
        w, x, y, z = b["rotation"]
        assert x == y == 0 and abs(w * w + z * z - 1) < 1e-5
        yaw_n = 2 * math.atan2(z, w)  # the heading in LIDAR_TOP axes is the KITTI one plus pi / 2
        assert abs(math.remainder(yaw_n - d["box"]["yaw"] - math.pi / 2, 2 * math.pi)) < 1e-4
    r = _detect(service, nus, format="nuscenes", output="nuscenes", sample_token="a,b")
    assert r.status_code == 400 and "sample tokens" in r.json()["detail"]


def test_ros_detection_array_with_calibrated_covariances(service, points):
    msg = pointcloud2_json(points, "velodyne", frame_id="velodyne_top")
    r = httpx.post(
        service.url + "/v1/detect",
        json=msg,
        params={"format": "pointcloud2", "output": "ros", "score_threshold": 0.2},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    arr = r.json()
    dets = _dets(service, points)
    assert arr["header"] == {"stamp": {"sec": 1, "nanosec": 500}, "frame_id": "velodyne_top"}
    assert len(arr["detections"]) == len(dets) >= 3
    yaw_ratio = []
    for det, d in zip(arr["detections"], dets, strict=True):
        hyp = det["results"][0]
        assert hyp["hypothesis"] == {"class_id": "car", "score": d["score"]}
        pose = hyp["pose"]["pose"]
        assert pose["position"] == {"x": d["box"]["x"], "y": d["box"]["y"], "z": d["box"]["z"]}
        q = pose["orientation"]
        assert abs(2 * math.atan2(q["z"], q["w"]) - d["box"]["yaw"]) < 1e-4
        assert det["bbox"]["size"] == {"x": d["box"]["l"], "y": d["box"]["w"], "z": d["box"]["h"]}
        cov = np.array(hyp["pose"]["covariance"]).reshape(6, 6)
        enc = d["encoding"]
        assert cov[0, 0] >= enc["dx"]["variance_calibrated"] * (1 - 1e-6)  # plus any isotonic recentring
        assert cov[1, 1] >= enc["dy"]["variance_calibrated"] * (1 - 1e-6)
        c, s = enc["cos_yaw"]["mean"], enc["sin_yaw"]["mean"]
        vc, vs = enc["cos_yaw"]["variance_calibrated"], enc["sin_yaw"]["variance_calibrated"]
        # the delta-method yaw variance times the heading calibrator's scale squared, one for all
        yaw_ratio.append(cov[5, 5] / ((c * c * vs + s * s * vc) / (c * c + s * s) ** 2))
        # the (x, y, yaw) block of the joint covariance, correlations included
        joint = np.array(d["covariance"])[np.ix_([0, 1, 4], [0, 1, 4])]
        np.testing.assert_allclose(cov[np.ix_([0, 1, 5], [0, 1, 5])], joint, rtol=1e-6)
        assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 1e6
        assert np.linalg.eigvalsh(cov)[0] > 0
    assert max(yaw_ratio) == pytest.approx(min(yaw_ratio), rel=1e-3) and min(yaw_ratio) > 0
    r = _detect(service, points, output="ros", frame_id="base_link")
    assert r.json()["header"] == {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "base_link"}


def test_unknown_output_is_a_400(service, points):
    r = _detect(service, points, output="coco")
    assert r.status_code == 400 and "unknown output 'coco'" in r.json()["detail"]


@pytest.mark.parametrize(
    ("stamp", "kept"),
    [
        ({"sec": 12, "nanosec": 5}, True),
        ({"secs": 12, "nsecs": 5}, True),  # ROS 1 names
        ({"sec": True, "nanosec": 5}, False),  # a bool is not a time
        ({"sec": 12, "nanosec": 10**30}, False),  # uint32 nanosec below 1e9
        ({"sec": 2**31, "nanosec": 0}, False),  # int32 sec
        ({"sec": 1.5, "nanosec": 0}, False),
    ],
)
def test_a_ros_answer_keeps_the_pointcloud2_stamp_only_when_it_is_a_ros_time(stamp, kept):
    from service.outputs import ros_header

    got = ros_header({"stamp": stamp, "frame_id": "velo"}, None)
    want = {"sec": 12, "nanosec": 5} if kept else {"sec": 0, "nanosec": 0}
    assert got == {"stamp": want, "frame_id": "velo"}
