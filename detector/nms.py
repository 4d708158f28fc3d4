"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import bev_iou_matrix


def rotated_nms(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.1, max_keep: int = 100
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold."""
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    iou = bev_iou_matrix(boxes[order], boxes[order])
    alive = np.ones(n, dtype=bool)
    keep = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) >= max_keep:
            break
        alive &= iou[i] <= iou_threshold
        alive[i] = False
    return order[np.array(keep, dtype=np.int64)]
