"""The real KITTI and nuScenes sample files read correctly: the README's reference counts come out exactly."""

from __future__ import annotations

import numpy as np
import pytest

from detector.boxes import count_points_in_boxes
from detector.kitti import KittiDataset
from detector.pointio import read_kitti_bin, read_nuscenes_bin, read_points

REFERENCE = {
    "000000": [("Pedestrian", [8.731, -1.856, -0.655, 1.200, 0.480, 1.890, -1.581], 377)],
    "000001": [
        ("Truck", [69.725, -0.448, 0.584, 12.340, 2.630, 2.850, -0.011], 71),
        ("Car", [58.781, 16.560, -0.841, 3.690, 1.870, 1.670, -3.141], 9),
        ("Cyclist", [46.125, -4.572, -0.032, 2.020, 0.600, 1.860, -0.021], 18),
    ],
    "000002": [
        ("Misc", [8.840, -3.214, -0.792, 2.370, 1.480, 1.630, -0.101], 1349),
        ("Car", [34.675, -3.154, -1.311, 4.360, 1.580, 1.410, 0.009], 67),
    ],
}
POINTS = {"000000": 115384, "000001": 120268, "000002": 126891}


@pytest.mark.parametrize("frame_id", sorted(REFERENCE))
def test_kitti_reference_counts(real_data, frame_id):
    frame = KittiDataset(real_data / "kitti").read(frame_id)
    assert frame.points.shape == (POINTS[frame_id], 4)
    objs = [(o, b) for o, b in zip(frame.objects, frame.boxes, strict=True) if not o.is_dontcare]
    assert [o.type for o, _ in objs] == [r[0] for r in REFERENCE[frame_id]]
    counts = count_points_in_boxes(frame.points, np.array([b for _, b in objs]))
    for (obj, box), (_, ref_box, ref_count), n in zip(objs, REFERENCE[frame_id], counts, strict=True):
        np.testing.assert_allclose(box, ref_box, atol=1.5e-3)
        assert n == ref_count, obj.type


def test_kitti_dontcare_kept_as_ignore_regions(real_data):
    frame = KittiDataset(real_data / "kitti").read("000001")
    assert sum(o.is_dontcare for o in frame.objects) == 4
    assert frame.objects[1].difficulty() == -1  # the far car: 2D box too small for any level


def test_nuscenes_lands_in_kitti_frame(real_data):
    path = next((real_data / "nuscenes" / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 5)
    pts = read_nuscenes_bin(path)
    assert pts.shape == (400, 4)
    np.testing.assert_array_equal(pts[:, 0], raw[:, 1])  # x_kitti = y_nus (forward)
    np.testing.assert_array_equal(pts[:, 1], -raw[:, 0])  # y_kitti = -x_nus (left)
    np.testing.assert_array_equal(pts[:, 2], raw[:, 2])
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    np.testing.assert_allclose(pts[:, 3], raw[:, 3] / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(read_points(path), pts)


def test_kitti_bin_via_generic_reader(real_data):
    path = real_data / "kitti" / "training" / "velodyne" / "000000.bin"
    np.testing.assert_array_equal(read_points(path), read_kitti_bin(path))


def test_inspect_prints_dontcare_regions_without_placeholder_boxes(real_data, capsys):
    import json

    from calidet.cli import main

    root = real_data / "kitti"
    assert main(["inspect", "--kitti-root", str(root), "--frame", "000001", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["objects"]
    dontcare = [r for r in rows if r["class"] == "DontCare"]
    assert dontcare and all(r["box"] is None and len(r["bbox_2d"]) == 4 for r in dontcare)
    assert all(abs(v) < 200 for r in rows if r["box"] for v in r["box"])  # no -1000 placeholders
