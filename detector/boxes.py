"""Box geometry in the LiDAR frame: corners, points-in-box, rotated BEV IoU.

A box is ``[x, y, z, l, w, h, yaw]``: centre at the gravity centre, ``l`` along the heading,
``yaw`` counter-clockwise from +x. All functions are pure and vectorised over boxes or pairs.
"""

from __future__ import annotations

import numpy as np

from .jit import kernel

BOX_DIM = 7
_EPS = 1e-9
QUAD_CLIP_VERTICES = 64  # the scratch of quad_intersection: 4 * 2**4, its bound whatever the rounding
_CORNER_SIGNS = np.array([[1.0, 1.0, -1.0, -1.0], [-1.0, 1.0, 1.0, -1.0]])  # (l, w) signs, ccw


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


@kernel
def quad_intersection(a, b, buf):  # noqa: ANN001, ANN201
    """Area of the intersection of the ccw convex quadrilaterals ``a`` and ``b`` (4, 2): ``a`` clipped
    by each of ``b``'s edges in turn (Sutherland-Hodgman), then the shoelace; 0 where ``b`` has an edge
    of no length (a box of zero length or width: no half-plane to clip by). ``buf``: (2, 64, 2) float64
    scratch: a clip emits at most two vertices per side, so four clips of four corners stay within 64
    however rounding goes (exactly, a half-plane adds at most one: 8)."""
    for e in range(4):
        if b[(e + 1) % 4, 0] == b[e, 0] and b[(e + 1) % 4, 1] == b[e, 1]:
            return 0.0
    src, dst = buf[0], buf[1]
    for k in range(4):
        src[k, 0], src[k, 1] = a[k, 0], a[k, 1]
    m = 4
    for e in range(4):
        ex, ey = b[e, 0], b[e, 1]
        dx, dy = b[(e + 1) % 4, 0] - ex, b[(e + 1) % 4, 1] - ey
        out = 0
        for k in range(m):
            px, py = src[k, 0], src[k, 1]
            qx, qy = src[(k + 1) % m, 0], src[(k + 1) % m, 1]
            dp = dx * (py - ey) - dy * (px - ex)  # >= 0: on the inner side of the edge (ccw)
            dq = dx * (qy - ey) - dy * (qx - ex)
            if dp >= 0:
                dst[out, 0], dst[out, 1] = px, py
                out += 1
            if (dp >= 0) != (dq >= 0):  # the side p -> q crosses the edge's line
                t = dp / (dp - dq)
                dst[out, 0], dst[out, 1] = px + t * (qx - px), py + t * (qy - py)
                out += 1
        if out < 3:
            return 0.0
        src, dst = dst, src
        m = out
    area = 0.0
    for k in range(m):
        j = (k + 1) % m
        area += src[k, 0] * src[j, 1] - src[k, 1] * src[j, 0]
    return 0.5 * abs(area)


@kernel
def _pair_intersections(a, b, out):  # noqa: ANN001, ANN202
    buf = np.empty((2, QUAD_CLIP_VERTICES, 2))
    for p in range(a.shape[0]):
        out[p] = quad_intersection(a[p], b[p], buf)


def _intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas of paired ccw convex quadrilaterals ``a``, ``b`` of shape (P, 4, 2)."""
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    if a.shape != b.shape or a.shape[1:] != (4, 2):
        raise ValueError(f"paired quadrilaterals must have shape (P, 4, 2), got {a.shape} and {b.shape}")
    out = np.zeros(len(a))
    if len(a):
        _pair_intersections(a, b, out)
    return out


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
