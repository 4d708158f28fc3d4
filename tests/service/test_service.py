"""The real service (uvicorn subprocess on a loopback port) through httpx: detect in every format,
intervals, bad inputs, admin auth, recalibrate -> version -> rollback, restart, two workers."""

from __future__ import annotations

import io
import json
import math
import re

import httpx
import numpy as np
import pytest

from detector.pointio import write_pcd
from detector.sim.generate import simulate_frame
from service.launch import ServiceProcess
from service.schemas import DetectResponse

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(
        default_bundle, tmp_path_factory.mktemp("state"), max_body_mb="8", max_points="300000", max_frames="4"
    ) as svc:
        yield svc


@pytest.fixture(scope="module")
def frame():
    # a street with several cars (7 Car labels, 6 in the camera's view), so that the checks below have
    # detections to look at; frame 0 of this seed holds 4 cars and the shipped model keeps 2 of them at 0.3
    return simulate_frame("kitti64", 123, 3)


def _detect(svc, content: bytes, params=None, **kw) -> httpx.Response:
    return httpx.post(
        svc.url + "/v1/detect",
        content=content,
        params=params or {},
        headers={"Content-Type": "application/octet-stream"},
        timeout=60,
        **kw,
    )


def test_detect_simulated_frame(service, frame, default_bundle):
    r = _detect(service, frame.scan.points.tobytes(), {"format": "kitti", "score_threshold": 0.3})
    assert r.status_code == 200, r.text
    body = r.json()
    manifest = json.loads((default_bundle / "manifest.json").read_text())
    assert body["model"]["sha256"] == manifest["onnx_sha256"]
    fr = body["frames"][0]
    assert fr["points"] == len(frame.scan.points) and 0 < fr["points_in_range"] < fr["points"]
    assert set(fr["timing_ms"]) == {"bev", "session_wait", "inference", "decode_nms", "calibration"}
    timing = dict(part.split(";dur=") for part in r.headers["server-timing"].split(", "))
    assert set(timing) == {"parse", "pipeline", "build", "serialize"} and all(
        float(v) >= 0 for v in timing.values()
    )
    dets = fr["detections"]
    assert len(dets) >= 3
    DetectResponse.model_validate(body)  # the body the OpenAPI document describes
    cars = frame.boxes[[o.type == "Car" for o in frame.labels]]
    near = [d for d in dets if np.min(np.hypot(cars[:, 0] - d["box"]["x"], cars[:, 1] - d["box"]["y"])) < 1.0]
    assert len(near) >= 0.7 * len(dets)  # confident detections sit on cars
    for d in dets:
        assert d["class"] == "Car" and 0 <= d["score"] <= 1 and 0 <= d["raw_score"] <= 1
        for name, enc in d["encoding"].items():
            assert enc["variance_raw"] > 0 and enc["variance_calibrated"] > 0, name
        for m in ("x", "y", "l", "w"):
            lo68, hi68 = d["intervals"]["0.68"][m]
            lo95, hi95 = d["intervals"]["0.95"][m]
            assert lo95 <= lo68 <= hi68 <= hi95 and (hi95 - lo95) > (hi68 - lo68)
        for m in ("x", "y"):
            assert d["intervals"]["0.95"][m][0] <= d["box"][m] <= d["intervals"]["0.95"][m][1]
        y68, y95 = d["intervals"]["0.68"]["yaw"], d["intervals"]["0.95"]["yaw"]
        assert y68["center"] == y95["center"] == d["box"]["yaw"]  # the interval sits on the chosen heading
        assert 0 < y68["half_width"] < y95["half_width"] <= math.pi
        assert 0 <= d["flip_probability"] <= 1


def test_detect_real_kitti_frame(service, real_data):
    data = (real_data / "kitti" / "training" / "velodyne" / "000002.bin").read_bytes()
    r = httpx.post(
        service.url + "/v1/detect",
        files={"file": ("000002.bin", data)},
        params={"score_threshold": 0.0},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    fr = r.json()["frames"][0]
    assert fr["points"] == 126891 and fr["name"] == "000002.bin"
    assert all(math.isfinite(d["box"]["x"]) for d in fr["detections"])


def test_every_upload_format_gives_the_same_detections(service, frame, tmp_path):
    pts = frame.scan.points
    ref = _detect(service, pts.tobytes(), {"format": "kitti", "score_threshold": 0.2}).json()["frames"][0][
        "detections"
    ]
    nus = np.column_stack([-pts[:, 1], pts[:, 0], pts[:, 2], pts[:, 3] * 255.0, np.zeros(len(pts))]).astype(
        "<f4"
    )
    npy = io.BytesIO()
    np.save(npy, pts)
    write_pcd(tmp_path / "a.pcd", pts, binary=True)
    uploads = {
        "a.bin": pts.tobytes(),
        "a.pcd.bin": nus.tobytes(),
        "a.npy": npy.getvalue(),
        "a.pcd": (tmp_path / "a.pcd").read_bytes(),
    }
    for name, data in uploads.items():
        r = httpx.post(
            service.url + "/v1/detect",
            files={"file": (name, data)},
            params={"score_threshold": 0.2},
            timeout=60,
        )
        assert r.status_code == 200, (name, r.text)
        got = r.json()["frames"][0]["detections"]
        assert len(got) == len(ref), name
        np.testing.assert_allclose([d["box"]["x"] for d in got], [d["box"]["x"] for d in ref], atol=1e-3)
    r = _detect(service, nus.tobytes(), {"format": "nuscenes", "score_threshold": 0.2})
    assert len(r.json()["frames"][0]["detections"]) == len(ref)
    r = _detect(service, pts[:, :3].copy().tobytes(), {"format": "xyz"})
    assert r.status_code == 200


def test_several_frames_in_one_request(service, frame):
    other = simulate_frame("kitti64", 123, 1).scan.points
    files = [("file", ("a.bin", frame.scan.points.tobytes())), ("file", ("b.bin", other.tobytes()))]
    r = httpx.post(service.url + "/v1/detect", files=files, timeout=60)
    assert r.status_code == 200
    assert [f["name"] for f in r.json()["frames"]] == ["a.bin", "b.bin"]


def test_a_level_whose_quantile_rounds_to_one_is_a_400_not_a_500(service, frame):
    # (1 + 0.9999999999999999) / 2 == 1.0 in float64: no quantile exists, whatever the detections
    r = _detect(service, frame.scan.points.tobytes(), {"levels": "0.68,0.9999999999999999"})
    assert r.status_code == 400, r.text
    assert "levels" in r.json()["detail"] and "0.9999999999999999" in r.json()["detail"]


def test_uncalibrated_and_levels(service, frame):
    r = _detect(
        service,
        frame.scan.points.tobytes(),
        {"calibrated": "false", "levels": "0.5,0.9", "score_threshold": 0.3},
    )
    d = r.json()["frames"][0]["detections"][0]
    assert d["score"] == d["raw_score"] and set(d["intervals"]) == {"0.5", "0.9"}
    assert all(e["variance_calibrated"] == pytest.approx(e["variance_raw"]) for e in d["encoding"].values())


@pytest.mark.parametrize(
    ("content", "headers", "params", "status", "needle"),
    [
        (b"\0" * 20, None, None, 422, "not a multiple of 16"),
        (np.array([[1, 2, np.nan, 0]], np.float32).tobytes(), None, None, 422, "NaN"),
        (b"", None, None, 422, "empty"),
        (b"abcd", {"Content-Type": "text/plain"}, None, 415, "text/plain"),
        (b"\0" * 16, {"Content-Type": "application/json"}, None, 415, "application/json"),
        (b"\0" * 16, None, {"format": "velodyne"}, 400, "unknown format"),
        (b"\0" * 16, None, {"format": "velodyne"}, 400, "or pointcloud2 with Content-Type application/json"),
        (b"\0" * 16, None, {"levels": "0.5,1.5"}, 400, "levels"),
        # answers name intervals by 6 significant digits: two such levels would share one name
        (b"\0" * 16, None, {"levels": "0.1234561,0.1234562"}, 400, "within 6 significant digits"),
        (b"\0" * 16, None, {"levels": "0.68,0.9999999"}, 400, "from 0 and 1"),
        (b"\0" * 16, None, {"score_threshold": "2"}, 422, "score_threshold"),
        (np.zeros((300_001, 4), np.float32).tobytes(), None, None, 413, "300000"),
    ],
)
def test_bad_inputs_get_4xx_naming_the_problem(service, content, headers, params, status, needle):
    h = {"Content-Type": "application/octet-stream", **(headers or {})}
    r = httpx.post(service.url + "/v1/detect", content=content, headers=h, params=params or {}, timeout=30)
    assert r.status_code == status, r.text
    assert needle in json.dumps(r.json())


def test_oversized_body_is_413(service):
    r = _detect(service, b"\0" * (9 * 1024 * 1024))
    assert r.status_code == 413 and r.json()["error"] == "body_too_large"

    def chunks():  # no Content-Length: the limit holds while streaming too
        for _ in range(10):
            yield b"\0" * (1024 * 1024)

    r = httpx.post(
        service.url + "/v1/detect",
        content=chunks(),
        headers={"Content-Type": "application/octet-stream"},
        timeout=30,
    )
    assert r.status_code == 413


def test_bad_upload_and_too_many_frames(service):
    r = httpx.post(service.url + "/v1/detect", files={"file": ("x.las", b"1234")}, timeout=30)
    assert r.status_code == 422 and "unknown point file type" in r.text
    r = httpx.post(service.url + "/v1/detect", files={"other": ("x.bin", b"\0" * 16)}, timeout=30)
    assert r.status_code == 400 and "no point file" in r.text
    files = [("file", (f"{i}.bin", b"\0" * 16)) for i in range(5)]
    r = httpx.post(service.url + "/v1/detect", files=files, timeout=30)
    assert r.status_code == 413 and "frames" in r.text
    # far past the limit the multipart parser itself stops: still too many frames, not a malformed body
    files = [("file", (f"{i}.bin", b"\0" * 16)) for i in range(100)]
    r = httpx.post(service.url + "/v1/detect", files=files, timeout=30)
    assert r.status_code == 413 and r.json()["error"] == "too_many_frames", r.text


def test_admin_needs_the_token(service):
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic dGVzdDp0ZXN0"}):
        r = httpx.post(service.url + "/v1/calibration/activate/0", headers=headers, timeout=30)
        assert r.status_code == 401, headers
        r = httpx.post(
            service.url + "/v1/recalibrate", headers=headers, files={"frames": ("a.bin", b"\0" * 16)}
        )
        assert r.status_code == 401


def test_health_model_metrics_openapi(service):
    assert httpx.get(service.url + "/healthz").json() == {"status": "ok"}
    model = httpx.get(service.url + "/v1/model").json()
    assert {"geometry", "normalisation", "onnx_sha256", "decode"} <= set(model)
    m = httpx.get(service.url + "/metrics").text
    assert httpx.head(service.url + "/metrics").status_code == 200  # a probe's HEAD, as on /healthz
    assert (
        "calidet_requests_total" in m
        and "calidet_calibration_version" in m
        and "calidet_request_seconds_bucket" in m
    )
    spec = httpx.get(service.url + "/openapi.json").json()
    assert {"/v1/detect", "/v1/recalibrate", "/v1/calibration", "/readyz"} <= set(spec["paths"])
    # the detect answer is typed for client generators: calidet's JSON, or output=nuscenes / ros documents
    ok = spec["paths"]["/v1/detect"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]
    refs = {alt.get("$ref") for alt in ok["anyOf"]}
    assert refs == {"#/components/schemas/DetectResponse", "#/components/schemas/FormattedDocument"}
    assert "frames" in spec["components"]["schemas"]["DetectResponse"]["properties"]
    assert httpx.get(service.url + "/docs").status_code == 200


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_api_docs_need_no_network(service, page):
    html = httpx.get(service.url + page).text
    assert "cdn." not in html and "https://" not in html.replace("https://fastapi.tiangolo.com", "")
    assets = re.findall(r'(?:src|href)="(/[^"]+\.(?:js|css))"', html)
    assert assets, html  # the page's scripts and styles, each served by the service itself
    for url in assets:
        r = httpx.get(service.url + url)
        assert r.status_code == 200 and len(r.content) > 1000, url


def test_service_process_has_no_torch(service):
    pids = [service.proc.pid]
    for pid in pids:
        maps = open(f"/proc/{pid}/maps").read()
        assert "libtorch" not in maps and "torch/lib" not in maps


def test_default_split_is_two_workers_sharing_the_cores(monkeypatch):
    import os

    from service.settings import Settings

    for k in ("CALIDET_WORKERS", "CALIDET_THREADS"):
        monkeypatch.delenv(k, raising=False)
    s = Settings()
    assert s.workers == 2 and s.onnx_threads == max(1, (os.cpu_count() or 1) // 2)
    assert Settings(workers=1).onnx_threads == (os.cpu_count() or 1)
    assert Settings(threads=3, workers=2).onnx_threads == 3
