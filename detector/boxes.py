"""Box geometry in the LiDAR frame: corners, points-in-box, rotated BEV IoU.

A box is ``[x, y, z, l, w, h, yaw]``: centre at the gravity centre, ``l`` along the heading,
``yaw`` counter-clockwise from +x. All functions are pure and vectorised over boxes or pairs.
"""

from __future__ import annotations

import numpy as np

BOX_DIM = 7
_EPS = 1e-9
_CORNER_SIGNS = np.array([[1.0, 1.0, -1.0, -1.0], [-1.0, 1.0, 1.0, -1.0]])  # (l, w) signs, ccw
_NEXT4 = np.array([1, 2, 3, 0])  # each corner's successor: np.roll(x, -1, axis=1), without its overhead
_NEXT24 = np.r_[1:24, 0]  # the same over an intersection's 24 candidate vertices


def as_boxes(boxes: np.ndarray) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] < BOX_DIM:
        raise ValueError(f"boxes must have shape (N, 7), got {arr.shape}")
    return arr


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Counter-clockwise BEV corners, shape ``(N, 4, 2)``."""
    b = as_boxes(boxes)
    half_l, half_w = b[:, 3:4] / 2, b[:, 4:5] / 2  # (N, 1)
    lx, ly = half_l * _CORNER_SIGNS[0], half_w * _CORNER_SIGNS[1]  # (N, 4): the corners in the box frame
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    out = np.empty((len(b), 4, 2))
    out[:, :, 0] = c * lx - s * ly + b[:, 0:1]
    out[:, :, 1] = s * lx + c * ly + b[:, 1:2]
    return out


def corners_3d(boxes: np.ndarray) -> np.ndarray:
    """The eight corners, shape ``(N, 8, 3)``: bottom four then top four."""
    b = as_boxes(boxes)
    bev = bev_corners(b)
    zb = (b[:, 2] - b[:, 5] / 2)[:, None, None].repeat(4, 1)
    zt = (b[:, 2] + b[:, 5] / 2)[:, None, None].repeat(4, 1)
    return np.concatenate([np.concatenate([bev, zb], -1), np.concatenate([bev, zt], -1)], axis=1)


def points_in_box_mask(points: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Boolean mask of points inside one box (closed bounds), optionally grown by ``margin``."""
    b = as_boxes(box)[0]
    d = points[:, :3].astype(np.float64) - b[:3]
    c, s = np.cos(b[6]), np.sin(b[6])
    lx = d[:, 0] * c + d[:, 1] * s
    ly = -d[:, 0] * s + d[:, 1] * c
    return (
        (np.abs(lx) <= b[3] / 2 + margin)
        & (np.abs(ly) <= b[4] / 2 + margin)
        & (np.abs(d[:, 2]) <= b[5] / 2 + margin)
    )


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Number of points inside each box (closed bounds), shape ``(N,)``."""
    b = as_boxes(boxes) if len(boxes) else np.zeros((0, BOX_DIM))
    return np.array([int(points_in_box_mask(points, bx).sum()) for bx in b], dtype=np.int64)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_convex(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Which of ``pts`` (P, K, 2) lie inside the ccw convex quadrilateral ``poly`` (P, 4, 2); shape (P, K)."""
    edge = poly[:, _NEXT4] - poly  # (P, 4, 2)
    rel = pts[:, :, None, :] - poly[:, None, :, :]  # (P, K, 4, 2)
    return np.all(_cross(edge[:, None], rel) >= -1e-9, axis=-1)


def _intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection area of paired ccw convex quadrilaterals ``a``, ``b`` of shape (P, 4, 2) (quadrilaterals
    only: the successor tables ``_NEXT4`` / ``_NEXT24`` assume 4 corners and 4 + 4 + 16 candidate vertices)."""
    p_count = a.shape[0]
    if p_count == 0:
        return np.zeros(0)
    r = a[:, _NEXT4] - a
    s = b[:, _NEXT4] - b
    rxs = _cross(r[:, :, None, :], s[:, None, :, :])  # (P, 4, 4)
    qp = b[:, None, :, :] - a[:, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(qp, s[:, None, :, :]) / rxs
        u = _cross(qp, r[:, :, None, :]) / rxs
    ok = (np.abs(rxs) > _EPS) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, 0.0)
    cross_pts = a[:, :, None, :] + t[..., None] * r[:, :, None, :]
    cand = np.concatenate([a, b, cross_pts.reshape(p_count, 16, 2)], axis=1)  # (P, 24, 2)
    mask = np.concatenate([_inside_convex(a, b), _inside_convex(b, a), ok.reshape(p_count, 16)], axis=1)
    count = mask.sum(1)
    centre = (cand * mask[..., None]).sum(1) / np.maximum(count, 1)[:, None]
    ang = np.arctan2(cand[..., 1] - centre[:, None, 1], cand[..., 0] - centre[:, None, 0])
    ang = np.where(mask, ang, np.inf)
    order = np.argsort(ang, axis=1)
    pts = np.take_along_axis(cand, order[..., None], axis=1)
    last = pts[np.arange(p_count), np.maximum(count - 1, 0)]
    pad = np.arange(cand.shape[1])[None, :] >= count[:, None]
    pts = np.where(pad[..., None], last[:, None, :], pts)
    area = 0.5 * np.abs(_cross(pts, pts[:, _NEXT24]).sum(1))
    return np.where(count >= 3, area, 0.0)


def iou_from_corners(
    corners_a: np.ndarray, corners_b: np.ndarray, area_a: np.ndarray, area_b: np.ndarray
) -> np.ndarray:
    """Rotated BEV IoU of paired boxes given as ccw corners (P, 4, 2) and areas, for callers that
    compute corners once and reuse them (NMS)."""
    inter = _intersection_area(corners_a, corners_b)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.maximum(union, _EPS), 0.0)


def bev_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of paired boxes ``a[i]``, ``b[i]``."""
    a, b = as_boxes(a), as_boxes(b)
    return iou_from_corners(bev_corners(a), bev_corners(b), a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def bev_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of every box of ``a`` with every box of ``b``, shape ``(len(a), len(b))``.

    Pairs whose circumscribed circles do not touch are skipped, so the cost follows the overlaps.
    """
    na, nb = len(a), len(b)
    out = np.zeros((na, nb))
    if na == 0 or nb == 0:
        return out
    a, b = as_boxes(a), as_boxes(b)
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    ii, jj = np.nonzero(dist < ra[:, None] + rb[None, :])
    if len(ii):
        out[ii, jj] = bev_iou_pairs(a[ii], b[jj])
    return out
