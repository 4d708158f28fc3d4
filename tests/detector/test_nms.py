"""Rotated NMS keeps the best box of each cluster, in score order, and matches the brute-force rule."""

from __future__ import annotations

import numpy as np

from detector.boxes import bev_iou_matrix
from detector.nms import rotated_nms


def _brute(boxes, scores, thr, max_keep):
    order = np.argsort(-scores, kind="stable")
    iou = bev_iou_matrix(boxes[order], boxes[order])
    alive = np.ones(len(boxes), bool)
    keep = []
    for i in range(len(boxes)):
        if alive[i]:
            keep.append(i)
            if len(keep) >= max_keep:
                break
            alive &= iou[i] <= thr
    return order[keep]


def test_nms_equals_brute_force_on_random_clusters():
    rng = np.random.default_rng(0)
    for _ in range(5):
        centres = rng.uniform(0, 60, (15, 2))
        pick = rng.integers(0, 15, 300)
        xy = centres[pick] + rng.normal(0, 0.4, (300, 2))
        boxes = np.column_stack(
            [
                xy,
                np.full(300, -1.0),
                rng.uniform(3.5, 4.5, 300),
                rng.uniform(1.5, 1.9, 300),
                np.full(300, 1.5),
                rng.normal(0, 0.2, 300),
            ]
        )
        scores = rng.random(300)
        for thr in (0.1, 0.5):
            np.testing.assert_array_equal(
                rotated_nms(boxes, scores, thr, 100), _brute(boxes, scores, thr, 100)
            )
    assert len(rotated_nms(boxes, scores, 0.1, 3)) == 3
    assert rotated_nms(np.zeros((0, 7)), np.zeros(0)).shape == (0,)


def test_decode_with_min_score_equals_the_full_decode_above_it():
    """Dropping candidates under min_score before NMS changes nothing at or above it (the service's
    shortcut for its score threshold)."""
    from detector.decode import DecodeConfig, Normalisation, decode_output
    from detector.geometry import BEVGeometry

    geom = BEVGeometry(0.0, 25.6, -12.8, 12.8, -2.5, 1.0, 0.2, 0.5, 4)
    h, w = geom.output_shape
    rng = np.random.default_rng(4)
    norm = Normalisation(mean=[0, 0, 0, 0, 0.5, 1.4], std=[1, 1, 0.3, 0.3, 0.1, 0.1])
    for seed in range(4):
        rng = np.random.default_rng(seed)
        score = rng.random((h, w)) ** 6  # mostly low, a few high: like a real score map
        reg = rng.normal(0, 1, (6, h, w))
        logvar = rng.normal(-2, 0.5, (6, h, w))
        full = decode_output(score, reg, logvar, geom, norm, DecodeConfig(max_detections=60))
        for t in (0.1, 0.3, 0.6):
            part = decode_output(score, reg, logvar, geom, norm, DecodeConfig(max_detections=60), min_score=t)
            keep = full.scores >= t
            np.testing.assert_array_equal(part.boxes, full.boxes[keep])
            np.testing.assert_array_equal(part.scores, full.scores[keep])
        assert len(part) < len(full)  # at t = 0.6 some boxes are gone


def test_decoded_variances_stay_in_the_log_variance_range_training_saw():
    """Training's loss clamps the log-variance to [-12, 8]: outside it the network's output was never
    trained, and serving clipped at +-30 instead (review). Decoding clips to the same range."""
    from detector.decode import DecodeConfig, Normalisation, decode_output
    from detector.geometry import BEVGeometry

    geom = BEVGeometry(0.0, 25.6, -12.8, 12.8, -2.5, 1.0, 0.2, 0.5, 4)
    h, w = geom.output_shape
    sd = np.array([1, 1, 0.3, 0.3, 0.1, 0.1])
    norm = Normalisation(mean=[0, 0, 0, 0, 0.5, 1.4], std=sd.tolist())
    score = np.zeros((h, w))
    score[10, 10], score[30, 30] = 0.9, 0.8
    logvar = np.zeros((6, h, w))
    logvar[:, 10, 10], logvar[:, 30, 30] = -20.0, 15.0
    det = decode_output(score, np.zeros((6, h, w)), logvar, geom, norm, DecodeConfig())
    assert len(det) == 2
    np.testing.assert_allclose(det.variance[0], sd**2 * np.exp(-12.0))
    np.testing.assert_allclose(det.variance[1], sd**2 * np.exp(8.0))
