"""Rotated non-maximum suppression in bird's-eye view."""

from __future__ import annotations

import numpy as np

from .boxes import as_boxes, bev_corners, iou_from_corners

_PAIR_CHUNK = 4096  # IoU pairs computed at once (memory: ~50 floats of temporaries per pair)


def rotated_nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float = 0.1,
    max_keep: int = 100,
) -> np.ndarray:
    """Indices of the boxes kept, in descending score order: greedy, suppressing BEV IoU > threshold.

    In waves rather than box by box: every alive box that no alive higher-ranked box touches (their
    axis-aligned bounding boxes overlap) is kept, as greedy NMS would keep it, and these are pairwise
    apart; then the IoU of each of them with the alive lower-ranked boxes it touches, in one vectorised
    call (higher-ranked box first, corners computed once), suppresses what it must. A wave keeps at
    least the best alive box, so there are as many waves as the longest chain of boxes waiting on one
    another, not as many as boxes; the IoUs computed are those of greedy NMS, kept rows only.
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
    touch = np.triu(touch, 1)  # touch[i, j]: i ranked above j
    corners = bev_corners(b)
    area = b[:, 3] * b[:, 4]
    alive = np.ones(n, dtype=bool)
    kept = np.zeros(n, dtype=bool)
    while alive.any():
        new = alive & ~(alive @ touch)  # no alive box above touches it: greedy keeps it
        kept |= new
        alive &= ~new
        rows = np.flatnonzero(new)
        ii, jj = np.nonzero(touch[rows][:, alive])
        if len(ii) == 0:
            continue
        ii, jj = rows[ii], np.flatnonzero(alive)[jj]
        for lo in range(0, len(ii), _PAIR_CHUNK):
            i, j = ii[lo : lo + _PAIR_CHUNK], jj[lo : lo + _PAIR_CHUNK]
            iou = iou_from_corners(corners[i], corners[j], area[i], area[j])
            alive[j[iou > iou_threshold]] = False
    return order[np.flatnonzero(kept)[:max_keep]]
