"""calidet detect --bag: a ROS 1 and a ROS 2 bag written by rosbags itself, 3 PointCloud2 messages each,
give 3 JSON lines whose detections equal those of the same scans sent to /v1/detect as .bin, through a
running service (--url, calidet.client) and in-process (--bundle)."""

from __future__ import annotations

import json
import tempfile
import time

import httpx
import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from calidet.cli import main  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402

from .helpers import pointcloud2_record, silent_peer  # noqa: E402

TOPIC = "/velodyne_points"
LAYOUTS = ("velodyne", "reversed64", "xyz")  # one message each: any field order, float64, no intensity


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(default_bundle, tmp_path_factory.mktemp("state"), max_points="300000") as svc:
        yield svc


@pytest.fixture(scope="module")
def scans():
    return [simulate_frame("kitti64", 321, i).scan.points for i in range(3)]


def _messages(store_name: Stores, scans):
    ts = get_typestore(store_name)
    t = ts.types
    for i, (pts, layout) in enumerate(zip(scans, LAYOUTS[: len(scans)], strict=True)):
        fields, data, step, big = pointcloud2_record(pts, layout)
        stamp = t["builtin_interfaces/msg/Time"](sec=100 + i, nanosec=250_000_000)
        header_type = t["std_msgs/msg/Header"]
        header = (
            header_type(seq=i, stamp=stamp, frame_id="velodyne")
            if "seq" in header_type.__dataclass_fields__
            else header_type(stamp=stamp, frame_id="velodyne")
        )
        msg = t["sensor_msgs/msg/PointCloud2"](
            header=header,
            height=1,
            width=len(pts),
            fields=[t["sensor_msgs/msg/PointField"](**f) for f in fields],
            is_bigendian=big,
            point_step=step,
            row_step=step * len(pts),
            data=np.frombuffer(data, np.uint8),
            is_dense=True,
        )
        yield ts, (100 + i) * 10**9 + 250_000_000, msg


def write_ros2(path, scans):
    with Writer2(path, version=9) as w:
        conn = None
        for ts, when, msg in _messages(Stores.ROS2_HUMBLE, scans):
            conn = conn or w.add_connection(TOPIC, msg.__msgtype__, typestore=ts)
            w.write(conn, when, ts.serialize_cdr(msg, msg.__msgtype__))


def write_ros1(path, scans):
    with Writer1(path) as w:
        conn = None
        for ts, when, msg in _messages(Stores.ROS1_NOETIC, scans):
            conn = conn or w.add_connection(TOPIC, msg.__msgtype__, typestore=ts)
            w.write(conn, when, ts.serialize_ros1(msg, msg.__msgtype__))


def _bin(service, pts):
    r = httpx.post(
        service.url + "/v1/detect",
        files={"file": ("a.bin", pts.astype("<f4").tobytes())},
        params={"score_threshold": 0.2},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    return r.json()["frames"][0]["detections"]


def _expected(service, scans):
    out = []
    for pts, layout in zip(scans, LAYOUTS, strict=True):
        p = pts.copy()
        if layout == "xyz":
            p[:, 3] = 0
        out.append(_bin(service, p))
    return out


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_bag_lines_equal_the_bin_detections(service, scans, tmp_path, version):
    bag = tmp_path / ("drive.bag" if version == "ros1" else "drive")
    (write_ros1 if version == "ros1" else write_ros2)(bag, scans)
    want = _expected(service, scans)
    assert sum(len(w) for w in want) >= 3
    out = tmp_path / "det.jsonl"
    args = ["detect", "--bag", str(bag), "--topic", TOPIC, "--url", service.url, "--out", str(out)]
    assert main([*args, "--score-threshold", "0.2", "--quiet"]) == 0
    lines = [json.loads(ln) for ln in out.read_text().splitlines()]
    assert len(lines) == 3
    for i, (line, dets) in enumerate(zip(lines, want, strict=True)):
        assert line["stamp"] == {"sec": 100 + i, "nanosec": 250_000_000} and line["frame_id"] == "velodyne"
        assert line["topic"] == TOPIC and line["points"] == len(scans[i])
        assert line["detections"] == dets, i


def test_bag_detected_in_process_with_the_bundle(service, scans, default_bundle, tmp_path, monkeypatch):
    bag = tmp_path / "drive"
    write_ros2(bag, scans)
    out = tmp_path / "local.jsonl"
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where its fresh calibrator store goes
    argv = ["detect", "--bag", str(bag), "--topic", TOPIC, "--bundle", str(default_bundle), "--out", str(out)]
    assert main([*argv, "--score-threshold", "0.2", "--quiet"]) == 0
    lines = [json.loads(ln) for ln in out.read_text().splitlines()]
    assert [ln["detections"] for ln in lines] == _expected(service, scans)
    assert list(scratch.iterdir()) == []  # and it is gone


def test_bag_errors_are_named(service, scans, tmp_path, capsys):
    bag = tmp_path / "drive"
    write_ros2(bag, scans[:1])
    out = tmp_path / "x.jsonl"
    base = ["detect", "--bag", str(bag), "--url", service.url, "--out", str(out), "--quiet"]
    assert main([*base, "--topic", "/points_raw"]) == 2
    assert "no topic '/points_raw'" in capsys.readouterr().err
    assert main([*base, "--topic", TOPIC, "--max-points", "10"]) == 2
    assert "the limit is 10" in capsys.readouterr().err


def test_bag_sent_to_a_peer_that_never_answers_fails_on_its_timeout(scans, tmp_path, capsys):
    bag = tmp_path / "drive"
    write_ros2(bag, scans[:1])
    out = tmp_path / "x.jsonl"
    with silent_peer() as url:
        args = ["detect", "--bag", str(bag), "--topic", TOPIC, "--url", url, "--out", str(out), "--quiet"]
        t = time.perf_counter()
        assert main([*args, "--timeout", "1"]) == 2
        assert time.perf_counter() - t < 15  # 120 s before --timeout
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "timed out" in err[0], err
    assert not out.exists()  # nothing half-written in its place
