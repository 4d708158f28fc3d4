"""The one matcher and the calibration samples built on it."""

from __future__ import annotations

import numpy as np

from calibrators import samples_from_frame
from detector.codec import decode_boxes, encode_boxes
from detector.matching import match_detections

GT = np.array([[10, 0, -1, 4, 1.8, 1.5, 0.1], [20, 5, -1, 4, 1.8, 1.5, -0.5], [30, -5, -1, 4, 1.8, 1.5, 0.0]])


def test_greedy_by_score_each_gt_once():
    det = np.array([GT[0], GT[0] + [0.1, 0, 0, 0, 0, 0, 0], GT[1] + [3, 0, 0, 0, 0, 0, 0]])
    m = match_detections(det, np.array([0.5, 0.9, 0.8]), GT, iou_threshold=0.7)
    assert m.gt_index.tolist() == [-1, 0, -1]  # the higher score takes GT 0; the shifted box misses
    assert not m.ignored.any()


def test_detection_on_ignored_gt_left_out():
    det = np.array([GT[2], GT[0]])
    m = match_detections(det, np.array([0.9, 0.4]), GT, gt_ignore=np.array([False, False, True]))
    assert m.ignored.tolist() == [True, False] and m.gt_index.tolist() == [-1, 0]
    s = samples_from_frame(
        det,
        np.array([0.9, 0.4]),
        np.zeros((2, 6)),
        np.ones((2, 6)),
        det[:, :2],
        GT,
        np.array([False, False, True]),
    )
    assert s.n_cls == 1 and s.correct.tolist() == [True] and s.scores.tolist() == [0.4]


def test_regression_targets_relative_to_own_pixel():
    det = GT[:2] + [[0.3, -0.2, 0, 0.2, 0.1, 0, 0.05], [0.0, 0.1, 0, 0, 0, 0, 0]]
    pix = np.array([[10.4, -0.4], [19.2, 5.2]])
    mean = encode_boxes(det, pix)
    np.testing.assert_allclose(
        decode_boxes(mean, pix)[:, [0, 1, 3, 4, 6]], det[:, [0, 1, 3, 4, 6]], atol=1e-12
    )
    s = samples_from_frame(det, np.array([0.9, 0.8]), mean, np.ones((2, 6)), pix, GT, reg_iou=0.5)
    assert s.n_reg == 2
    np.testing.assert_allclose(s.target, encode_boxes(GT[:2], pix))
    np.testing.assert_allclose(s.target[:, 2:4], GT[:2, :2] - pix)
