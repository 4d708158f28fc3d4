"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import as_boxes, bev_iou_pairs


def rotated_nms(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.1, max_keep: int = 100
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold.

    Only the rows of kept boxes are computed, and only against alive boxes whose circumscribed circles
    touch, so the cost follows the number of kept boxes and their neighbours, not n^2.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = as_boxes(boxes)[order]
    rad = 0.5 * np.hypot(b[:, 3], b[:, 4])
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) >= max_keep:
            break
        rest = np.flatnonzero(alive[i + 1 :]) + i + 1
        if len(rest) == 0:
            break
        near = rest[np.hypot(b[rest, 0] - b[i, 0], b[rest, 1] - b[i, 1]) < rad[rest] + rad[i]]
        if len(near):
            iou = bev_iou_pairs(np.repeat(b[i : i + 1], len(near), axis=0), b[near])
            alive[near[iou > iou_threshold]] = False
    return order[np.array(keep, dtype=np.int64)]
