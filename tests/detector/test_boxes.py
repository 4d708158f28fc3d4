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
    union = max(int((ina | inb).sum()), 1)
    mc = (ina & inb).sum() / union
    # within 5 standard errors of the Monte Carlo estimate (a fixed 0.01 failed for small unions, where
    # ~10 k points estimate it: a clean clone's fresh hypothesis database found one at 0.0114)
    assert abs(iou - mc) < 5 * np.sqrt(mc * (1 - mc) / union) + 2e-3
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


# -- the intersection area against the vectorised numpy version it replaced --------------------------

_NEXT4 = np.array([1, 2, 3, 0])
_NEXT24 = np.r_[1:24, 0]


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_convex(pts, poly):
    edge = poly[:, _NEXT4] - poly
    rel = pts[:, :, None, :] - poly[:, None, :, :]
    return np.all(_cross(edge[:, None], rel) >= -1e-9, axis=-1)


def intersection_reference(a, b):
    """The candidate-vertex intersection (corners inside the other box + edge crossings, sorted by
    angle, shoelace) that boxes.py computed with whole-array numpy before the compiled clipping."""
    p = a.shape[0]
    r, s = a[:, _NEXT4] - a, b[:, _NEXT4] - b
    rxs = _cross(r[:, :, None, :], s[:, None, :, :])
    qp = b[:, None, :, :] - a[:, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(qp, s[:, None, :, :]) / rxs
        u = _cross(qp, r[:, :, None, :]) / rxs
    ok = (np.abs(rxs) > 1e-9) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, 0.0)
    cross_pts = a[:, :, None, :] + t[..., None] * r[:, :, None, :]
    cand = np.concatenate([a, b, cross_pts.reshape(p, 16, 2)], axis=1)
    mask = np.concatenate([_inside_convex(a, b), _inside_convex(b, a), ok.reshape(p, 16)], axis=1)
    count = mask.sum(1)
    centre = (cand * mask[..., None]).sum(1) / np.maximum(count, 1)[:, None]
    ang = np.where(
        mask, np.arctan2(cand[..., 1] - centre[:, None, 1], cand[..., 0] - centre[:, None, 0]), np.inf
    )
    pts = np.take_along_axis(cand, np.argsort(ang, axis=1)[..., None], axis=1)
    last = pts[np.arange(p), np.maximum(count - 1, 0)]
    pts = np.where((np.arange(24)[None, :] >= count[:, None])[..., None], last[:, None, :], pts)
    return np.where(count >= 3, 0.5 * np.abs(_cross(pts, pts[:, _NEXT24]).sum(1)), 0.0)


def test_compiled_intersection_equals_the_numpy_reference():
    from detector.boxes import _intersection_area

    rng = np.random.default_rng(11)
    n = 4000
    a = np.column_stack(
        [
            rng.uniform(-2, 2, (n, 2)),
            np.zeros(n),
            rng.uniform(0.5, 5, (n, 2)),
            np.ones(n),
            rng.uniform(-4, 4, n),
        ]
    )
    b = a + rng.normal(0, 1.0, a.shape) * [1, 1, 0, 0.3, 0.3, 0, 1]
    b[:, 3:5] = np.abs(b[:, 3:5]) + 0.1
    # exact corner cases: the same box, a box inside another, a shared edge, a quarter turn, far apart
    a[:5] = [0, 0, 0, 4, 2, 1, 0]
    b[:5] = [[0, 0, 0, 4, 2, 1, 0], [0.5, 0, 0, 1, 1, 1, 0.3], [4, 0, 0, 4, 2, 1, 0], [0, 0, 0, 4, 2, 1, np.pi / 2],
             [50, 0, 0, 4, 2, 1, 0]]  # fmt: skip
    ca, cb = bev_corners(a), bev_corners(b)
    got = _intersection_area(ca, cb)
    np.testing.assert_allclose(got, intersection_reference(ca, cb), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got[:5], [8.0, 1.0, 0.0, 4.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(_intersection_area(cb, ca), got, rtol=1e-9, atol=1e-9)  # symmetric
    assert (got > 0).mean() > 0.5  # the cloud of pairs really overlaps


def test_a_box_of_no_length_or_width_overlaps_nothing():
    """A zero-size box has no edge to clip by: its intersection with anything is 0, either way round
    (the clipping used to give the other box's whole area: an IoU of 8e9)."""
    a = np.array([[0.0, 0, 0, 4, 2, 1, 0.3]])
    for size in ([0.0, 0.0], [0.0, 2.0], [4.0, 0.0]):
        b = a.copy()
        b[0, 3:5] = size
        assert bev_iou_pairs(a, b)[0] == 0.0 and bev_iou_pairs(b, a)[0] == 0.0
        assert bev_iou_matrix(np.r_[a, b], np.r_[a, b])[0, 1] == 0.0
