"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import _EPS, QUAD_CLIP_VERTICES, as_boxes, bev_corners, quad_intersection
from .jit import kernel


@kernel
def _greedy(corners, area, cx, cy, hx, hy, iou_threshold, max_keep, keep):  # noqa: ANN001, ANN202
    """Greedy NMS over boxes in descending score order: the kept rows into ``keep``, their count
    returned. The IoU of a pair is computed only when their axis-aligned bounding boxes overlap."""
    n = corners.shape[0]
    alive = np.ones(n, np.bool_)
    buf = np.empty((2, QUAD_CLIP_VERTICES, 2))
    kept = 0
    for i in range(n):
        if not alive[i]:
            continue
        keep[kept] = i
        kept += 1
        if kept >= max_keep:
            break
        for j in range(i + 1, n):
            if alive[j] and abs(cx[i] - cx[j]) < hx[i] + hx[j] and abs(cy[i] - cy[j]) < hy[i] + hy[j]:
                inter = quad_intersection(corners[i], corners[j], buf)
                union = area[i] + area[j] - inter
                iou = inter / max(union, _EPS) if union > 0 else 0.0
                if iou > iou_threshold:
                    alive[j] = False
    return kept


def rotated_nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float = 0.1,
    max_keep: int = 100,
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold
    (ties in score keep their input order). One compiled loop (numba): a handful of candidates costs
    microseconds, not the fixed cost of a few dozen array calls."""
    n = len(boxes)
    if n == 0 or max_keep <= 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = as_boxes(boxes)[order]
    c, s = np.abs(np.cos(b[:, 6])), np.abs(np.sin(b[:, 6]))
    hx = 0.5 * (b[:, 3] * c + b[:, 4] * s)  # half extents of each box's axis-aligned bounding box
    hy = 0.5 * (b[:, 3] * s + b[:, 4] * c)
    keep = np.empty(n, np.int64)
    kept = _greedy(
        bev_corners(b), b[:, 3] * b[:, 4], np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1]),
        hx, hy, float(iou_threshold), int(max_keep), keep,
    )  # fmt: skip
    return order[keep[:kept]]
