"""KITTI label and calib parsing, writing, the camera <-> LiDAR transform and difficulty."""

from __future__ import annotations

import numpy as np
import pytest

from detector.errors import DataFormatError
from detector.kitti import (
    KittiObject,
    camera_to_lidar_boxes,
    lidar_to_camera_box,
    parse_calib,
    parse_label_line,
    parse_labels,
)
from detector.sim.camera import synthetic_calib

LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def test_label_line_all_fields():
    o = parse_label_line(LINE)
    assert o.type == "Car" and o.occluded == 0 and o.bbox == (587.01, 173.33, 614.12, 200.12)
    assert o.dimensions == (1.65, 1.67, 3.64) and o.location == (-0.65, 1.71, 46.70)
    assert parse_label_line(o.to_line()).rotation_y == pytest.approx(-1.59)
    assert parse_label_line(LINE + " 0.93").score == pytest.approx(0.93)


def test_label_with_14_fields_is_refused():
    with pytest.raises(DataFormatError, match="line 2: expected 15 or 16 fields, got 14"):
        parse_labels(LINE + "\n" + " ".join(LINE.split()[:14]) + "\n", "lbl")


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (LINE.replace("Car", "Spaceship"), "unknown object type"),
        (LINE.replace("587.01", "abc"), "non-numeric"),
        (LINE.replace("587.01", "nan"), "non-finite"),
        (LINE.replace(" 0 -1.58", " 7 -1.58"), "occlusion"),
    ],
)
def test_bad_label_lines(line, message):
    with pytest.raises(DataFormatError, match=message):
        parse_label_line(line)


def test_calib_missing_and_short_rows():
    text = synthetic_calib().to_text()
    assert np.allclose(parse_calib(text).velo_to_rect, synthetic_calib().velo_to_rect)
    with pytest.raises(DataFormatError, match="missing R0_rect"):
        parse_calib("\n".join(ln for ln in text.splitlines() if not ln.startswith("R0_rect")))
    with pytest.raises(DataFormatError, match="Tr_velo_to_cam needs 12 values"):
        parse_calib(text.replace("Tr_velo_to_cam:", "Tr_velo_to_cam: 1 2 3\nX:"))
    # a translation of 1e308 passed, and answers came back with 300-digit numbers (or inf)
    huge = [
        ln if not ln.startswith("Tr_velo_to_cam:") else ln.rsplit(" ", 1)[0] + " 1e308"
        for ln in text.splitlines()
    ]
    with pytest.raises(DataFormatError, match="Tr_velo_to_cam holds a value beyond"):
        parse_calib("\n".join(huge))


@pytest.mark.parametrize("key", ["R0_rect", "Tr_velo_to_cam", "P2"])
def test_a_singular_calib_transform_is_refused(key):
    calib = synthetic_calib()
    zero = " ".join(["0"] * (9 if key == "R0_rect" else 12))
    lines = [f"{key}: {zero}" if ln.startswith(f"{key}:") else ln for ln in calib.to_text().splitlines()]
    with pytest.raises(DataFormatError, match=f"{key} is singular"):
        parse_calib("\n".join(lines))


def test_box_transform_roundtrip():
    calib = synthetic_calib()
    rng = np.random.default_rng(0)
    for _ in range(20):
        box = np.array([*rng.uniform([0, -30, -2], [70, 30, 0]), 4.0, 1.7, 1.5, rng.uniform(-np.pi, np.pi)])
        loc, ry = lidar_to_camera_box(box, calib)
        obj = KittiObject("Car", 0, 0, 0, (0, 0, 10, 50), (box[5], box[4], box[3]), loc, ry)
        back = camera_to_lidar_boxes([obj], calib)[0]
        np.testing.assert_allclose(back[:6], box[:6], atol=1e-9)
        assert abs(np.angle(np.exp(1j * (back[6] - box[6])))) < 1e-9


@pytest.mark.parametrize(
    ("height", "occ", "trunc", "level"),
    [
        (45, 0, 0.1, 0),
        (45, 1, 0.1, 1),
        (30, 0, 0.0, 1),
        (30, 2, 0.4, 2),
        (20, 0, 0.0, -1),
        (45, 3, 0.0, -1),
        (45, 0, 0.6, -1),
        (40, 0, 0.15, 0),
        (25, 1, 0.3, 1),
    ],
)
def test_difficulty_rules(height, occ, trunc, level):
    o = KittiObject("Car", trunc, occ, 0, (0, 0, 10, height), (1.5, 1.6, 4), (0, 1.6, 20), 0)
    assert o.difficulty() == level


def test_a_dataset_file_that_is_not_utf8_is_named(tmp_path):
    from detector.kitti import read_calib, read_labels

    bad = tmp_path / "000000.txt"
    bad.write_bytes(b"Car \xd3\xff 0 0\n")
    for reader in (read_labels, read_calib):
        with pytest.raises(DataFormatError, match=r"000000\.txt: not UTF-8 text"):
            reader(bad)
