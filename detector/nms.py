"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import as_boxes, bev_corners, iou_from_corners


def rotated_nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float = 0.1,
    max_keep: int = 100,
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold.

    Only the rows of kept boxes are computed, and only against alive boxes whose axis-aligned bounding
    boxes overlap theirs (one vectorised test up front); corners are computed once.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = as_boxes(boxes)[order]
    c, s = np.abs(np.cos(b[:, 6])), np.abs(np.sin(b[:, 6]))
    hx = 0.5 * (b[:, 3] * c + b[:, 4] * s)  # half extents of each box's axis-aligned bounding box
    hy = 0.5 * (b[:, 3] * s + b[:, 4] * c)
    touch = (np.abs(b[:, None, 0] - b[None, :, 0]) < hx[:, None] + hx[None, :]) & (
        np.abs(b[:, None, 1] - b[None, :, 1]) < hy[:, None] + hy[None, :]
    )
    corners = bev_corners(b)
    area = b[:, 3] * b[:, 4]
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) >= max_keep:
            break
        alive[i] = False
        near = np.flatnonzero(touch[i] & alive)
        if len(near):
            iou = iou_from_corners(
                np.broadcast_to(corners[i], (len(near), 4, 2)), corners[near], area[i], area[near]
            )
            alive[near[iou > iou_threshold]] = False
    return order[np.array(keep, dtype=np.int64)]
