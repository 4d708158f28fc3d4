"""PCD read by pypcd4 (ascii, binary, binary_compressed) and ROS PointCloud2 bodies (?format=pointcloud2,
any field order, float32 / float64, with or without intensity, big-endian) against the real service:
the same detections as the same scan sent as .bin; limits and bad layouts are clear 4xx."""

from __future__ import annotations

import base64
import json
import struct

import httpx
import lzf
import numpy as np
import pytest

from detector.pointio import write_pcd
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess

from .helpers import pointcloud2_json

MAX_POINTS = 300_000
MAX_BODY_MB = 16


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(
        default_bundle,
        tmp_path_factory.mktemp("state"),
        max_body_mb=str(MAX_BODY_MB),
        max_points=str(MAX_POINTS),
    ) as svc:
        yield svc


@pytest.fixture(scope="module")
def points():
    return simulate_frame("kitti64", 123, 0).scan.points


def _bin(service, pts: np.ndarray) -> list[dict]:
    r = httpx.post(
        service.url + "/v1/detect",
        files={"file": ("a.bin", pts.astype("<f4").tobytes())},
        params={"score_threshold": 0.2},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    return r.json()["frames"][0]["detections"]


def _pc2(service, msg: dict) -> httpx.Response:
    return httpx.post(
        service.url + "/v1/detect",
        json=msg,
        params={"format": "pointcloud2", "score_threshold": 0.2},
        timeout=60,
    )


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_encodings_give_the_bin_detections(service, points, tmp_path, mode):
    pts = np.round(points, 3) if mode == "binary_compressed" else points  # something LZF can shrink
    if mode == "ascii":
        pts = np.round(points, 5)  # what survives the text
    write_pcd(tmp_path / "a.pcd", pts, binary=mode != "ascii", compressed=mode == "binary_compressed")
    data = (tmp_path / "a.pcd").read_bytes()
    assert f"DATA {mode}\n".encode() in data[:400]
    r = httpx.post(
        service.url + "/v1/detect", files={"file": ("a.pcd", data)}, params={"score_threshold": 0.2}
    )
    assert r.status_code == 200, r.text
    assert r.json()["frames"][0]["detections"] == _bin(service, pts.astype(np.float32))


def test_compressed_pcd_cannot_expand_past_the_body_limit(service):
    n = 250_000  # under the point limit, but 250 k points of 80 bytes decode to 20 MB > 16 MB
    fields = " ".join(["x", "y", "z", *[f"f{i}" for i in range(17)]])
    head = (
        f"VERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * 20)}\nTYPE {' '.join(['F'] * 20)}\n"
        f"COUNT {' '.join(['1'] * 20)}\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n"
    ).encode()
    raw = bytes(n * 80)
    packed = lzf.compress(raw)
    body = head + struct.pack("<II", len(packed), len(raw)) + packed
    assert len(body) < 1_000_000  # a small upload
    r = httpx.post(service.url + "/v1/detect", files={"file": ("bomb.pcd", body)}, timeout=30)
    assert r.status_code == 413 and r.json()["error"] == "too_many_points", r.text
    assert "decompressed" in r.json()["detail"]
    r = httpx.post(service.url + "/v1/detect", files={"file": ("b.pcd", head + b"\0" * 8 + b"x")}, timeout=30)
    assert r.status_code == 422 and r.json()["error"] == "invalid_point_cloud", r.text


@pytest.mark.parametrize("layout", ["velodyne", "reversed64", "bigendian"])
def test_pointcloud2_layouts_give_the_bin_detections(service, points, layout):
    r = _pc2(service, pointcloud2_json(points, layout))
    assert r.status_code == 200, r.text
    assert r.json()["frames"][0]["detections"] == _bin(service, points)


def test_pointcloud2_without_intensity_is_zero_reflectance(service, points):
    r = _pc2(service, pointcloud2_json(points, "xyz"))
    assert r.status_code == 200, r.text
    zero = points.copy()
    zero[:, 3] = 0
    assert r.json()["frames"][0]["detections"] == _bin(service, zero)


def test_organised_pointcloud2_with_row_padding_and_no_return_points(service, points):
    msg = pointcloud2_json(points[: (len(points) // 64) * 64], "velodyne")
    step, n = msg["point_step"], msg["width"]
    data = base64.b64decode(msg["data"])
    rows, width = 64, n // 64
    pad = 16
    organised = b"".join(data[i * width * step : (i + 1) * width * step] + b"\xff" * pad for i in range(rows))
    nan_point = struct.pack("<fff", np.nan, np.nan, np.nan) + bytes(step - 12)
    organised += nan_point * width + b"\0" * pad  # a row of "no return" points
    msg.update(
        height=rows + 1, width=width, row_step=width * step + pad, data=base64.b64encode(organised).decode()
    )
    r = _pc2(service, msg)
    assert r.status_code == 200, r.text
    assert r.json()["frames"][0]["points"] == rows * width
    assert r.json()["frames"][0]["detections"] == _bin(service, points[: rows * width])


def test_bad_pointcloud2_bodies_are_named(service, points):
    good = pointcloud2_json(points[:100], "velodyne")
    cases = [
        ({**good, "fields": good["fields"][1:]}, 422, "no field 'x'"),
        ({**good, "point_step": 12}, 422, "outside the 12-byte point"),
        ({**good, "row_step": 10}, 422, "row_step 10 is less than"),
        ({**good, "data": good["data"][:-8]}, 422, "need 3200"),
        ({**good, "data": "***"}, 422, "not base64"),
        ({**good, "data": "AAAA\n***"}, 422, "not base64"),
        ({**good, "data": "AAAA\u00e9AAA"}, 422, "not base64"),  # non-ASCII: was a 500 (ValueError)
        ({**good, "is_bigendian": "yes"}, 422, "is_bigendian"),  # was read as true
        ({**good, "width": MAX_POINTS + 1}, 413, "the limit is"),
        ({**good, "fields": [{**good["fields"][0], "datatype": 9}, *good["fields"][1:]]}, 422, "datatype"),
        ({"width": 3}, 422, "not a PointCloud2 envelope"),
    ]
    for msg, status, text in cases:
        r = _pc2(service, msg)
        assert r.status_code == status, (text, r.text)
        assert text in r.json()["detail"], r.text
    huge = 10**30  # numpy refuses such a stride (it was a 500); one row never takes it
    assert _pc2(service, {**good, "row_step": huge}).status_code == 200
    r = _pc2(service, {**good, "width": 50, "height": 2, "row_step": huge})
    assert r.status_code == 422 and "data holds 3200 bytes" in r.json()["detail"], r.text
    r = httpx.post(service.url + "/v1/detect", json=good)  # JSON without ?format=pointcloud2
    assert r.status_code == 415 and "format=pointcloud2" in r.json()["detail"]
    r = httpx.post(
        service.url + "/v1/detect?format=pointcloud2", content=b"{}", headers={"Content-Type": "text/plain"}
    )
    assert r.status_code == 415
    r = httpx.post(
        service.url + "/v1/detect?format=pointcloud2",
        content=b"{",
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 422 and r.json()["error"] == "invalid_point_cloud"


def test_pointcloud2_data_as_a_byte_list_and_the_json_value_bound(service, points):
    msg = pointcloud2_json(points, "velodyne")
    as_list = {**msg, "data": list(base64.b64decode(msg["data"]))}
    assert len(as_list["data"]) > 2_000_000  # a whole scan's bytes, inside the bound
    r_list, r_b64 = _pc2(service, as_list), _pc2(service, msg)
    assert r_list.status_code == 200, r_list.text[:300]
    assert r_list.json()["frames"][0]["detections"] == r_b64.json()["frames"][0]["detections"]
    # 5 M empty arrays in the header (15 MB, under the body limit): refused on the bytes, unparsed
    body = b'{"header": {"x": [%s]}, "width": 1}' % b",".join([b"[]"] * 5_000_000)
    r = httpx.post(
        service.url + "/v1/detect?format=pointcloud2",
        content=body,
        headers={"Content-Type": "application/json"},
        timeout=60,
    )
    assert r.status_code == 413 and r.json()["error"] == "json_too_large", r.text
    assert "arrays and objects" in r.json()["detail"] and "send data as a base64 string" in r.json()["detail"]


def test_pointcloud2_data_list_past_the_value_bound_is_refused_unparsed():
    from service.errors import APIError
    from service.parsing import PC2_LIST_BYTES_PER_POINT, parse_pointcloud2_json

    msg = pointcloud2_json(np.zeros((10, 4), np.float32), "velodyne")
    limit = 100 * PC2_LIST_BYTES_PER_POINT + 4096  # 100 points' worth of bytes, and the envelope
    for n, refused in ((limit - 100, False), (limit + 10, True)):
        body = json.dumps({**msg, "data": [0] * n}).encode()
        if refused:
            with pytest.raises(APIError) as err:
                parse_pointcloud2_json(body, "body", 100)
            assert err.value.status == 413 and "values, more than the" in err.value.detail
        else:  # read (the list is longer than the 10 points need: only their bytes are taken)
            assert len(parse_pointcloud2_json(body, "body", 100)[0]) == 10


def test_json_values_bound_holds_for_every_document():
    import json as _json

    from service.jsonbudget import json_values_bound

    def count(v) -> int:
        if isinstance(v, list):
            return 1 + sum(count(x) for x in v)
        if isinstance(v, dict):
            return 1 + sum(count(x) for x in v.values())
        return 1

    docs = [0, [], {}, [[]], [1, [2, [3, {}]]], {"a": {"b": [1, 2, {"c": []}]}, "d": "x,[{"}, [[]] * 5]
    for d in docs:
        for text in (_json.dumps(d), _json.dumps(d, separators=(",", ":")), _json.dumps(d, indent=2)):
            assert json_values_bound(text.encode()) >= count(d), text


def test_pointcloud2_base64_in_mime_lines(service, points):
    msg = pointcloud2_json(points[:5000], "velodyne")
    lines = base64.encodebytes(base64.b64decode(msg["data"])).decode()  # 76-column lines, as MIME writes
    assert "\n" in lines
    r_lines, r_one = _pc2(service, {**msg, "data": lines}), _pc2(service, msg)
    assert r_lines.status_code == 200, r_lines.text
    assert r_lines.json()["frames"][0]["detections"] == r_one.json()["frames"][0]["detections"]
    assert r_lines.json()["frames"][0]["points"] == 5000
