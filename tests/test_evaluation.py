"""BEV AP on hand-built cases (KITTI conventions)."""

from __future__ import annotations

import numpy as np
import pytest

from detector.evaluation import average_precision, frame_gt, kitti_bev_ap
from detector.kitti import KittiObject


def _obj(cls="Car", height=60.0, occ=0, trunc=0.0):
    return KittiObject(cls, trunc, occ, 0.0, (0, 0, 50, height), (1.5, 1.7, 4.0), (0, 0, 10), 0.0)


CARS = np.array(
    [[10, 0, -1, 4, 1.7, 1.5, 0.0], [20, 5, -1, 4, 1.7, 1.5, 0.5], [30, -5, -1, 4, 1.7, 1.5, -0.3]]
)


def test_perfect_detections_give_100():
    objs = [_obj(), _obj(), _obj()]
    ap = kitti_bev_ap([(CARS, np.array([0.9, 0.8, 0.7]), objs, CARS)])
    for level in ("easy", "moderate", "hard"):
        assert ap[level]["ap40"] == pytest.approx(100.0) and ap[level]["ap11"] == pytest.approx(100.0)


def test_shifted_box_is_a_false_positive_and_a_miss():
    objs = [_obj(), _obj(), _obj()]
    det = CARS.copy()
    det[0, 0] += 1.0  # IoU 3/5 = 0.6 < 0.7
    res = average_precision([(det, np.array([0.9, 0.8, 0.7]), frame_gt(objs, CARS, 2))])
    assert res.recall[-1] == pytest.approx(2 / 3)
    assert res.precision[0] == 0.0  # the highest-scored detection is the false positive
    assert res.ap40 < 67.0
    det_low = det.copy()
    res_low = average_precision([(det_low, np.array([0.1, 0.8, 0.7]), frame_gt(objs, CARS, 2))])
    assert res_low.ap40 == pytest.approx(100 * 26 / 40)  # recall reaches 2/3: 26 of 40 points at precision 1


def test_detection_on_ignored_gt_neither_helps_nor_hurts():
    objs = [_obj(), _obj(), _obj(height=10.0)]  # the third is too small for any level: ignored
    base = kitti_bev_ap([(CARS[:2], np.array([0.9, 0.8]), objs, CARS)])
    with_ignored = kitti_bev_ap([(CARS, np.array([0.9, 0.8, 0.95]), objs, CARS)])
    assert base["moderate"]["n_gt"] == 2
    assert base["moderate"]["ap40"] == pytest.approx(100.0) == with_ignored["moderate"]["ap40"]
    van = [_obj(), _obj(), _obj("Van")]
    assert kitti_bev_ap([(CARS, np.array([0.9, 0.8, 0.99]), van, CARS)])["hard"]["ap40"] == pytest.approx(
        100.0
    )


def test_difficulty_levels_count_different_cars():
    objs = [_obj(), _obj(occ=1), _obj(occ=2, height=30)]
    ap = kitti_bev_ap([(CARS, np.array([0.9, 0.8, 0.7]), objs, CARS)])
    assert [ap[k]["n_gt"] for k in ("easy", "moderate", "hard")] == [1, 2, 3]
