"""Hypothesis fuzzing of every parser a client can reach: point buffers (raw, .npy, PCD), label JSON,
KITTI label and calib text, calibrator JSON. Each either returns well-formed data or raises its own
documented error (DataFormatError, APIError with a 4xx, CalibratorFormatError), nothing else."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.synthetic import miscalibrated_samples
from detector.errors import DataFormatError
from detector.kitti import parse_calib, parse_label_line, parse_labels
from detector.pointio import parse_npy, parse_pcd, parse_points_file, parse_raw
from service.errors import APIError
from service.parsing import labels_from_json, labels_from_kitti

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _is_cloud(pts: np.ndarray) -> bool:
    return (
        pts.ndim == 2
        and pts.shape[1] == 4
        and len(pts) > 0
        and pts.dtype == np.float32
        and np.isfinite(pts).all()
    )


@FUZZ
@given(st.binary(max_size=600), st.sampled_from(["kitti", "nuscenes", "xyz", "bogus"]))
def test_raw_buffers(data, fmt):
    try:
        pts = parse_raw(data, fmt)
    except DataFormatError as exc:
        assert str(exc)
    else:
        assert _is_cloud(pts)
        k = {"kitti": 4, "nuscenes": 5, "xyz": 3}[fmt]
        assert len(data) == 4 * k * len(pts)


@FUZZ
@given(st.lists(st.lists(FLOATS, min_size=4, max_size=4), max_size=30))
def test_raw_kitti_rows_keep_finite_values_and_refuse_the_rest(rows):
    data = b"".join(struct.pack("<4f", *r) for r in rows)
    arr = np.array(rows, dtype=np.float32).reshape(-1, 4)
    try:
        pts = parse_raw(data, "kitti")
    except DataFormatError as exc:
        assert len(rows) == 0 or not np.isfinite(arr).all()
        assert "empty" in str(exc) or "NaN" in str(exc)
    else:
        np.testing.assert_array_equal(pts, arr)


@st.composite
def pcd_documents(draw):
    """PCD headers mutated from a valid one: fields dropped, sizes or types swapped, counts wrong, junk."""
    n = draw(st.integers(0, 6))
    fields = draw(st.permutations(["x", "y", "z", "intensity"]))
    fields = fields[: draw(st.integers(1, 4))]
    size = [draw(st.sampled_from(["4", "8", "2", "x"])) for _ in fields]
    typ = [draw(st.sampled_from(["F", "U", "I", "Q"])) for _ in fields]
    data_kind = draw(st.sampled_from(["ascii", "binary", "binary_compressed", ""]))
    points = draw(st.sampled_from([str(n), str(n + 1), "-1", "many"]))
    lines = [
        "# .PCD v0.7",
        "VERSION 0.7",
        "FIELDS " + " ".join(fields),
        "SIZE " + " ".join(size),
        "TYPE " + " ".join(typ),
        "COUNT " + " ".join(draw(st.sampled_from(["1", "1", "2"])) for _ in fields),
        f"WIDTH {n}",
        "HEIGHT 1",
        f"POINTS {points}",
        f"DATA {data_kind}",
    ]
    drop = draw(st.sets(st.integers(0, len(lines) - 1), max_size=2))
    header = "\n".join(ln for i, ln in enumerate(lines) if i not in drop) + "\n"
    if data_kind == "ascii":
        body = "\n".join(
            " ".join(draw(st.sampled_from(["1.5", "-2", "nan", "inf", "abc", "0"])) for _ in fields)
            for _ in range(n)
        ).encode()
    else:
        body = draw(st.binary(max_size=120))
    return header.encode() + body


@FUZZ
@given(pcd_documents())
def test_pcd_headers(doc):
    try:
        pts = parse_pcd(doc)
    except DataFormatError as exc:
        assert str(exc)
    else:
        assert _is_cloud(pts)


@FUZZ
@given(st.binary(max_size=300))
def test_pcd_random_bytes(doc):
    try:
        pts = parse_pcd(b"# .PCD v0.7\nFIELDS x y z\n" + doc)
    except DataFormatError:
        pass
    else:
        assert _is_cloud(pts)


@FUZZ
@given(
    st.sampled_from(["<f4", "<f8", "<i4", ">f4", "|u1", "O"]),
    st.tuples(st.integers(0, 5), st.integers(0, 6)),
    st.booleans(),
    st.integers(0, 40),
)
def test_npy_files(dtype, shape, fortran, cut):
    buf = io.BytesIO()
    if dtype == "O":
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)  # must be refused, never loaded
    else:
        a = np.ones(shape, dtype=dtype)
        np.save(buf, np.asfortranarray(a) if fortran else a)
    data = buf.getvalue()
    data = data[: len(data) - cut] if cut else data
    try:
        pts = parse_npy(data)
    except DataFormatError as exc:
        assert str(exc)
    else:
        assert dtype != "O" and _is_cloud(pts)


@FUZZ
@given(st.binary(max_size=200), st.sampled_from(["a.bin", "a.pcd.bin", "a.pcd", "a.npy", "a.las", "noext"]))
def test_point_files_by_name(data, name):
    try:
        pts = parse_points_file(data, name)
    except DataFormatError:
        pass
    else:
        assert _is_cloud(pts)


LABEL_VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**20), 10**20),
    st.text(max_size=5),
    st.none(),
    st.lists(st.floats(-100, 100), max_size=8),
)


@st.composite
def label_documents(draw):
    box = st.fixed_dictionaries(
        {
            "class": st.sampled_from(["Car", "Van", "Pedestrian", "", 3]),
            "box": st.one_of(st.lists(LABEL_VALUE, min_size=0, max_size=9), LABEL_VALUE),
        }
    )
    frame = st.one_of(st.fixed_dictionaries({"boxes": st.lists(box, max_size=4)}), LABEL_VALUE)
    doc = draw(st.one_of(st.fixed_dictionaries({"frames": st.lists(frame, max_size=3)}), LABEL_VALUE))
    text = json.dumps(doc, allow_nan=True)
    if draw(st.booleans()):
        text = text[: draw(st.integers(0, len(text)))]
    return text


@FUZZ
@given(label_documents(), st.integers(1, 3))
def test_label_json(text, n_frames):
    try:
        out = labels_from_json(text, n_frames)
    except APIError as exc:
        assert exc.status == 422 and exc.detail
    else:
        assert len(out) == n_frames
        for boxes, ignore, calib in out:
            assert boxes.shape[1] == 7 and len(ignore) == len(boxes) and calib is None
            assert np.isfinite(boxes).all() and (boxes[:, 3:6] > 0).all()


KITTI_TOKEN = st.sampled_from(
    ["Car", "Van", "DontCare", "0", "1.5", "-1", "nan", "inf", "1e40", "x", "", "3", "0.00"]
)


@FUZZ
@given(st.lists(KITTI_TOKEN, max_size=18))
def test_kitti_label_lines(tokens):
    line = " ".join(tokens)
    try:
        obj = parse_label_line(line)
    except DataFormatError as exc:
        assert str(exc)
    else:
        assert obj.type in tokens


@FUZZ
@given(st.text(max_size=300))
def test_kitti_label_and_calib_text(text):
    for parser in (parse_labels, parse_calib):
        try:
            parser(text)
        except DataFormatError:
            pass


@FUZZ
@given(st.lists(st.text(max_size=80), max_size=2), st.lists(st.text(max_size=80), max_size=2))
def test_kitti_uploads(labels, calibs):
    try:
        out = labels_from_kitti(labels, calibs, 1)
    except APIError as exc:
        assert exc.status == 422 and exc.detail
    else:
        assert len(out) == 1


_GOOD = CalibratorSet("temperature").fit(miscalibrated_samples(800, seed=1)).to_dict()


def _mutate(doc, path: list, value):
    if not path:
        return value
    if isinstance(doc, dict) and doc:
        key = sorted(doc)[path[0] % len(doc)]
        return {**doc, key: _mutate(doc[key], path[1:], value)}
    if isinstance(doc, list) and doc:
        i = path[0] % len(doc)
        return [*doc[:i], _mutate(doc[i], path[1:], value), *doc[i + 1 :]]
    return value


@FUZZ
@given(st.lists(st.integers(0, 50), min_size=1, max_size=4), LABEL_VALUE)
def test_calibrator_json(path, value):
    text = json.dumps(_mutate(_GOOD, path, value), allow_nan=True)
    try:
        cs = CalibratorSet.from_json(text)
    except CalibratorFormatError as exc:
        assert str(exc)
    else:  # what loads must calibrate: finite, in range, monotone scores
        s = np.linspace(0, 1, 11)
        out = cs.calibrate_scores(s)
        assert np.isfinite(out).all() and (out >= 0).all() and (out <= 1).all()
        assert np.all(np.diff(out) >= -1e-12)
        var = cs.calibrated_variance(np.full((3, 6), 0.1))
        assert np.isfinite(var).all() and (var > 0).all()


@FUZZ
@given(st.binary(max_size=200))
def test_calibrator_bytes(data):
    try:
        CalibratorSet.from_json(data)
    except CalibratorFormatError:
        pass
