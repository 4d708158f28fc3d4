"""The Open Inference Protocol (KServe v2 REST) against the real service, through a client nobody here
wrote: ``tritonclient[http]``. Its infer returns the boxes /v1/detect returns for the same scan, with the
binary tensor extension (the client's default) and with JSON tensors; errors are ``{"error": ...}`` 4xx."""

from __future__ import annotations

import json
import re

import httpx
import numpy as np
import pytest

tritonhttp = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402

MAX_POINTS = 300_000
OUTPUTS = (
    "boxes",
    "scores",
    "raw_scores",
    "variances",
    "raw_variances",
    "flip_probability",
    "intervals",
    "covariance",
)


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(
        default_bundle, tmp_path_factory.mktemp("state"), max_body_mb="24", max_points=str(MAX_POINTS)
    ) as svc:
        yield svc


@pytest.fixture(scope="module")
def client(service):
    c = tritonhttp.InferenceServerClient(service.url.removeprefix("http://"), network_timeout=120)
    yield c
    c.close()


@pytest.fixture(scope="module")
def points():
    return simulate_frame("kitti64", 123, 0).scan.points


def _v1(service, pts: np.ndarray, **params) -> list[dict]:
    r = httpx.post(
        service.url + "/v1/detect",
        content=pts.astype("<f4").tobytes(),
        params={"score_threshold": 0.2, **params},
        headers={"Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    return r.json()["frames"][0]["detections"]


def _v1_tensors(dets: list[dict]) -> dict[str, np.ndarray]:
    regs = ("cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l")
    f = np.float32
    return {
        "boxes": np.array([[d["box"][c] for c in ("x", "y", "z", "l", "w", "h", "yaw")] for d in dets], f),
        "scores": np.array([d["score"] for d in dets], f),
        "raw_scores": np.array([d["raw_score"] for d in dets], f),
        "variances": np.array([[d["encoding"][r]["variance_calibrated"] for r in regs] for d in dets], f),
        "raw_variances": np.array([[d["encoding"][r]["variance_raw"] for r in regs] for d in dets], f),
        "flip_probability": np.array([d["flip_probability"] for d in dets], f),
        "intervals": np.array(
            [[[d["intervals"][p][m] for m in ("x", "y", "l", "w")] for p in ("0.68", "0.95")] for d in dets],
            f,
        ),
        "covariance": np.array([d["covariance"] for d in dets], f).reshape(len(dets), 5, 5),
    }


def _infer(client, pts: np.ndarray, binary: bool, outputs=None, **kw):
    inp = tritonhttp.InferInput("points", list(pts.shape), "FP32")
    inp.set_data_from_numpy(pts.astype(np.float32), binary_data=binary)
    return client.infer("calidet", [inp], outputs=outputs, parameters={"score_threshold": 0.2}, **kw)


def test_health_and_metadata_through_tritonclient(client):
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("calidet")
    meta = client.get_model_metadata("calidet")
    assert meta["name"] == "calidet" and meta["inputs"] == [
        {"name": "points", "datatype": "FP32", "shape": [-1, -1]}
    ]
    assert {o["name"] for o in meta["outputs"]} >= set(OUTPUTS) | {"yaw_half_width", "levels"}
    with pytest.raises(InferenceServerException, match="unknown model"):
        client.get_model_metadata("resnet50")


def test_tritonclient_binary_infer_returns_the_v1_boxes(service, client, points):
    want = _v1_tensors(_v1(service, points))
    assert len(want["boxes"]) >= 3
    res = _infer(client, points, binary=True)  # the client's defaults: binary in, binary out
    for name, arr in want.items():
        np.testing.assert_array_equal(res.as_numpy(name), arr, err_msg=name)
    dets = _v1(service, points)
    half = res.as_numpy("yaw_half_width")
    assert half.shape == (len(dets), 2)
    np.testing.assert_array_equal(
        half[:, 1], np.array([d["intervals"]["0.95"]["yaw"]["half_width"] for d in dets], np.float32)
    )
    np.testing.assert_array_equal(res.as_numpy("levels"), np.array([0.68, 0.95], np.float32))
    params = res.get_response()["parameters"]
    assert params["points"] == len(points) and params["calibrated"] is True


def test_tritonclient_json_tensors_and_requested_outputs(service, client, points):
    want = _v1_tensors(_v1(service, points))
    outs = [tritonhttp.InferRequestedOutput(n, binary_data=False) for n in ("boxes", "scores")]
    res = _infer(client, points, binary=False, outputs=outs)
    assert [o["name"] for o in res.get_response()["outputs"]] == ["boxes", "scores"]
    assert all("data" in o for o in res.get_response()["outputs"])
    np.testing.assert_array_equal(res.as_numpy("boxes"), want["boxes"])
    np.testing.assert_array_equal(res.as_numpy("scores"), want["scores"])
    gz = _infer(client, points, binary=True, request_compression_algorithm="gzip")
    np.testing.assert_array_equal(gz.as_numpy("boxes"), want["boxes"])


def test_json_data_flat_or_nested_as_its_shape(service, points):
    """The protocol's JSON data may come flat or nested row by row as the shape says: the same boxes."""
    pts = points[:2000]
    doc = {"inputs": [{"name": "points", "datatype": "FP32", "shape": list(pts.shape)}]}
    answers = []
    for data in (pts.ravel().tolist(), pts.tolist()):
        doc["inputs"][0]["data"] = data
        r = _post(service, doc)
        assert r.status_code == 200, r.text
        answers.append({o["name"]: o["data"] for o in r.json()["outputs"]})
    assert answers[0] == answers[1]


def test_nuscenes_tensor_equals_kitti(service, client, points):
    nus = np.column_stack(
        [-points[:, 1], points[:, 0], points[:, 2], points[:, 3] * 255.0, np.zeros(len(points))]
    )
    res = _infer(client, nus.astype(np.float32), binary=True)
    want = _v1_tensors(_v1(service, nus.astype("<f4"), format="nuscenes"))
    np.testing.assert_array_equal(res.as_numpy("boxes"), want["boxes"])


def test_no_detection_gives_empty_tensors(client):
    pts = np.array([[5.0, 0.0, -1.0, 0.3]], np.float32)
    res = _infer(client, pts, binary=True)
    assert res.as_numpy("boxes").shape == (0, 7) and res.as_numpy("intervals").shape == (0, 2, 4, 2)
    assert res.as_numpy("covariance").shape == (0, 5, 5)


def _post(service, doc=None, raw: bytes | None = None, headers=None, path="/v2/models/calidet/infer"):
    body = raw if raw is not None else json.dumps(doc).encode()
    return httpx.post(service.url + path, content=body, headers=headers or {}, timeout=30)


@pytest.mark.parametrize(
    ("doc", "status", "message"),
    [
        ({"inputs": [{"name": "points", "datatype": "FP64", "shape": [1, 4], "data": [1, 2, 3, 4]}]}, 400, "FP32"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 3], "data": [1, 2, 3]}]}, 400, r"\[N, 4\]"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [2, 4], "data": [1, 2, 3, 4]}]}, 400, "needs 8"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": ["a", 2, 3, 4]}]}, 400, "numbers"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [None, 2, 3, 4]}]}, 422, "NaN"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [0, 4], "data": []}]}, 422, "empty"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [MAX_POINTS + 1, 4], "data": []}]}, 413, "limit"),
        ({"inputs": []}, 400, "inputs"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "outputs": [{"name": "masks"}]}, 400, "unknown output"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "parameters": {"levels": "2"}}, 400, "levels"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "parameters": {"score_threshold": 3}}, 400, "score_threshold"),
        # integers too large for a float (each was a 500)
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [10**400, 0, -1, 0.5]}]}, 400, "numbers"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "parameters": {"levels": [10**400]}}, 400, "levels"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "outputs": [{"name": []}]}, 400, "unknown output"),
        # each of these was answered 200: booleans, numeric strings, nesting not the shape's, an empty
        # level list (the default levels), the string "false" read as true
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [True, True, False, True]}]}, 400, "numbers"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": ["1", "2", "3", "4"]}]}, 400, "numbers"),
        # booleans beside numbers (numpy reads true as 1.0), flat and nested
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1.5, True, 3, 4]}]}, 400, "not booleans"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [2, 4], "data": [[1, 2, 3, 4], [1, 2, False, 4]]}]}, 400, "not booleans"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [[[[1, 2, 3, 4]]]]}]}, 400, r"nested as \[1, 1, 1, 4\]"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "parameters": {"levels": []}}, 400, "1 to 8"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "parameters": {"binary_data_output": "false"}}, 400, "true or false"),
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [1, 2, 3, 4]}], "outputs": [{"name": "boxes", "parameters": {"binary_data": 1}}]}, 400, "true or false"),
    ],
)  # fmt: skip
def test_bad_infer_requests_get_v2_errors(service, doc, status, message):
    r = _post(service, doc)
    assert r.status_code == status, r.text
    body = r.json()
    assert list(body) == ["error"], body
    assert re.search(message, body["error"]), body


def test_malformed_bodies_and_paths_get_v2_errors(service):
    cases = [
        (_post(service, raw=b"{not json"), 400),
        (_post(service, raw=b""), 400),
        (_post(service, raw=b'{"inputs": 1}', headers={"Inference-Header-Content-Length": "500"}), 400),
        (_post(service, raw=b'{"inputs": 1}', headers={"Inference-Header-Content-Length": "x"}), 400),
        (_post(service, raw=b"\x1f\x8b junk", headers={"Content-Encoding": "gzip"}), 400),
        (_post(service, raw=b"{}", headers={"Content-Encoding": "br"}), 415),
        (_post(service, raw=b"\0" * (25 * 1024 * 1024)), 413),  # over the 24 MB body limit
        (_post(service, {"inputs": []}, path="/v2/models/other/infer"), 404),
        (_post(service, {"inputs": []}, path="/v2/models/calidet/versions/7/infer"), 404),
    ]
    for r, status in cases:
        assert r.status_code == status, r.text
        assert list(r.json()) == ["error"] and r.json()["error"], r.text
    head = json.dumps(
        {
            "inputs": [
                {
                    "name": "points",
                    "datatype": "FP32",
                    "shape": [2, 4],
                    "parameters": {"binary_data_size": 16},
                }
            ]
        }
    ).encode()
    r = _post(service, raw=head + b"\0" * 16, headers={"Inference-Header-Content-Length": str(len(head))})
    assert r.status_code == 400 and "needs 32" in r.json()["error"], r.text
    r = _post(service, raw=head + b"\0" * 20, headers={"Inference-Header-Content-Length": str(len(head))})
    assert r.status_code == 400 and "add up to 16" in r.json()["error"], r.text
    assert httpx.get(service.url + "/v2/health/live").json() == {"live": True}
    assert httpx.get(service.url + "/v2/health/ready").json() == {"ready": True}
    assert httpx.get(service.url + "/v2").json()["extensions"] == ["binary_tensor_data"]


def test_json_of_more_values_than_any_tensor_needs_is_refused_before_it_is_parsed(service):
    """A gzip of a few hundred KB holding millions of empty arrays: parsed, it held the worker's GIL past
    uvicorn's health ping, which killed the worker. The bound is read off the bytes, so nothing is
    parsed, and the worker goes on serving."""
    import gzip

    doc = b'{"inputs":[{"name":"points","datatype":"FP32","shape":[1,4],"data":[%s]}]}'
    body = gzip.compress(doc % b",".join([b"[]"] * 6_000_000), 6)
    assert len(body) < 1_000_000
    r = _post(service, raw=body, headers={"Content-Type": "application/json", "Content-Encoding": "gzip"})
    assert r.status_code == 413, r.text
    assert list(r.json()) == ["error"] and "arrays and objects, more than the 304096" in r.json()["error"]
    # a tensor as large as the point limit allows still fits the bounds, flat or nested by rows, with
    # nuScenes' five values a point
    n = MAX_POINTS
    flat = b",".join([b"0.5"] * (n * 4))
    r = _post(service, raw=doc.replace(b"[1,4]", b"[%d,4]" % n) % flat)
    assert r.status_code == 200, r.text[:300]
    nested = b",".join([b"[0.5,0.5,0.5,0.5,1]"] * n)
    r = _post(service, raw=doc.replace(b"[1,4]", b"[%d,5]" % n) % nested)
    assert r.status_code == 200, r.text[:300]
    assert httpx.get(service.url + "/v2/health/ready").json() == {"ready": True}


def test_gzip_members_in_turn_and_nothing_after_the_last(service, points):
    import gzip
    import zlib

    pts = points[:2000]
    doc = {
        "inputs": [
            {"name": "points", "datatype": "FP32", "shape": list(pts.shape), "data": pts.ravel().tolist()}
        ]
    }
    raw = json.dumps(doc).encode()
    gz = {"Content-Type": "application/json", "Content-Encoding": "gzip"}
    want = _post(service, raw=raw).json()["outputs"]
    half = len(raw) // 2
    two_members = gzip.compress(raw[:half]) + gzip.compress(raw[half:])  # RFC 1952: one file, two members
    assert _post(service, raw=two_members, headers=gz).json()["outputs"] == want
    for body, needle in [
        (gzip.compress(raw) + b"junk", "cannot be decompressed"),  # was read as the first member alone
        (gzip.compress(raw)[:-12], "ends inside"),  # a member cut short
    ]:
        r = _post(service, raw=body, headers=gz)
        assert r.status_code == 400 and needle in r.json()["error"], r.text
    r = _post(service, raw=zlib.compress(raw) + b"x", headers={**gz, "Content-Encoding": "deflate"})
    assert r.status_code == 400 and "follow the deflate stream" in r.json()["error"], r.text
    assert _post(service, raw=gzip.compress(raw) + b"\0" * 8, headers=gz).json()["outputs"] == want  # padding
    # members are counted: 100 k empty ones (2 MB) took 4 s to read one after another, 64 MB hours
    r = _post(service, raw=gzip.compress(b"") * 100_000 + gzip.compress(raw), headers=gz)
    assert r.status_code == 400 and "more than 64 members" in r.json()["error"], r.text
