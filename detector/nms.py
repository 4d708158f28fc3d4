"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import as_boxes, bev_iou_pairs


def rotated_nms(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.1, max_keep: int = 100
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold.

    The rotated IoU is computed in one vectorised call, only for the pairs whose circumscribed circles
    touch; the greedy pass then only walks a sparse "suppresses" list.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = as_boxes(boxes)[order]
    rad = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1])
    i, j = np.nonzero(np.triu(dist < rad[:, None] + rad[None, :], 1))  # row-major: i ascending
    if len(i):
        over = bev_iou_pairs(b[i], b[j]) > iou_threshold
        i, j = i[over], j[over]
    starts = np.searchsorted(i, np.arange(n + 1))
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    for k in range(n):
        if not alive[k]:
            continue
        keep.append(k)
        if len(keep) >= max_keep:
            break
        alive[j[starts[k] : starts[k + 1]]] = False
    return order[np.array(keep, dtype=np.int64)]
