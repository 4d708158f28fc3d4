"""Detections to ground truth: greedy by score, each GT once, detections on ignored GT left out.

The one matcher used by AP evaluation, calibration samples and the service's recalibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .boxes import bev_iou_matrix


@dataclass(frozen=True)
class Matches:
    gt_index: np.ndarray  # (D,) matched GT index per detection, -1 when unmatched
    iou: np.ndarray  # (D,) IoU with the matched (or best ignored) GT
    ignored: np.ndarray  # (D,) True where the detection lies on an ignored GT and is left out

    @property
    def true_positive(self) -> np.ndarray:
        return self.gt_index >= 0


def match_detections(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    gt_boxes: np.ndarray,
    gt_ignore: np.ndarray | None = None,
    iou_threshold: float = 0.7,
) -> Matches:
    """Greedy matching in descending score order.

    A detection takes the unmatched, non-ignored GT of highest IoU >= threshold. Failing that, if it
    overlaps an ignored GT at >= threshold it is marked ``ignored`` (neither true nor false positive).
    """
    n_det, n_gt = len(det_boxes), len(gt_boxes)
    gt_index = np.full(n_det, -1, dtype=np.int64)
    best_iou = np.zeros(n_det)
    ignored = np.zeros(n_det, dtype=bool)
    if n_det == 0 or n_gt == 0:
        return Matches(gt_index, best_iou, ignored)
    ign = np.zeros(n_gt, dtype=bool) if gt_ignore is None else np.asarray(gt_ignore, dtype=bool)
    iou = bev_iou_matrix(det_boxes, gt_boxes)
    taken = np.zeros(n_gt, dtype=bool)
    for d in np.argsort(-np.asarray(det_scores), kind="stable"):
        cand = np.where(~ign & ~taken, iou[d], -1.0)
        g = int(np.argmax(cand))
        if cand[g] >= iou_threshold:
            gt_index[d] = g
            best_iou[d] = cand[g]
            taken[g] = True
            continue
        if ign.any():
            ig = np.where(ign, iou[d], -1.0)
            k = int(np.argmax(ig))
            if ig[k] >= iou_threshold:
                ignored[d] = True
                best_iou[d] = ig[k]
    return Matches(gt_index, best_iou, ignored)
