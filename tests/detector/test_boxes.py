"""Rotated BEV IoU and points-in-box."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes import bev_corners, bev_iou_matrix, bev_iou_pairs, points_in_box_mask


def test_iou_basic_cases():
    a = np.array([[0, 0, 0, 4, 2, 1.5, 0.0]])
    assert bev_iou_pairs(a, a)[0] == 1.0
    assert bev_iou_pairs(a, a + [[10, 0, 0, 0, 0, 0, 0]])[0] == 0.0
    shifted = a + [[2, 0, 0, 0, 0, 0, 0]]  # half overlap: 4 / (8 + 8 - 4)
    assert np.isclose(bev_iou_pairs(a, shifted)[0], 4 / 12)
    turned = a + [[0, 0, 0, 0, 0, 0, np.pi / 2]]  # a cross: 2x2 overlap
    assert np.isclose(bev_iou_pairs(a, turned)[0], 4 / 12)
    flipped = a + [[0, 0, 0, 0, 0, 0, np.pi]]
    assert np.isclose(bev_iou_pairs(a, flipped)[0], 1.0)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-3, 3),
    st.floats(-3, 3),
    st.floats(-np.pi, np.pi),
    st.floats(-np.pi, np.pi),
    st.floats(1, 5),
    st.floats(0.5, 3),
)
def test_iou_matches_monte_carlo(dx, dy, ya, yb, length, width):
    a = np.array([[0, 0, 0, 4.0, 1.8, 1.5, ya]])
    b = np.array([[dx, dy, 0, length, width, 1.5, yb]])
    iou = bev_iou_pairs(a, b)[0]
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-6, 6, 200_000), rng.uniform(-6, 6, 200_000), np.zeros(200_000)])
    ina, inb = points_in_box_mask(pts, a[0]), points_in_box_mask(pts, b[0])
    mc = (ina & inb).sum() / max((ina | inb).sum(), 1)
    assert abs(iou - mc) < 0.01
    assert np.isclose(bev_iou_pairs(b, a)[0], iou)


def test_matrix_equals_pairs():
    rng = np.random.default_rng(3)
    a = np.column_stack(
        [
            rng.uniform(0, 10, (6, 2)),
            np.zeros(6),
            rng.uniform(2, 5, 6),
            rng.uniform(1, 2, 6),
            np.ones(6),
            rng.uniform(-3, 3, 6),
        ]
    )
    b = a[::-1] + rng.normal(0, 0.5, a.shape) * [1, 1, 0, 0, 0, 0, 1]
    m = bev_iou_matrix(a, b)
    for i in range(6):
        for j in range(6):
            assert np.isclose(m[i, j], bev_iou_pairs(a[i : i + 1], b[j : j + 1])[0])


def test_corners_ccw_and_front_first():
    c = bev_corners(np.array([[1, 2, 0, 4, 2, 1, 0]]))[0]
    np.testing.assert_allclose(c[0], [3, 1])
    area = 0.5 * np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
    assert np.isclose(area, 8.0)  # positive: counter-clockwise
