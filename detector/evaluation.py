"""BEV average precision with KITTI's conventions.

Per difficulty level, a Car counts when it meets that level's rules and lies in the detector's range;
harder or out-of-range cars and Vans are *ignored*: a detection on them is neither a true nor a false
positive. (DontCare regions are 2D image boxes with no BEV extent.) Matching is the core's greedy
matcher at BEV IoU 0.7.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .geometry import BEVGeometry
from .kitti import DIFFICULTY_NAMES, KittiObject
from .matching import match_detections

IGNORED_CLASSES = ("Van",)


@dataclass
class FrameGT:
    """Ground truth of one frame for one difficulty level."""

    boxes: np.ndarray  # (G, 7), counted and ignored together
    ignore: np.ndarray  # (G,) bool


def frame_gt(
    objects: list[KittiObject],
    boxes: np.ndarray,
    level: int,
    geom: BEVGeometry | None = None,
    target: str = "Car",
) -> FrameGT:
    """Counted and ignored GT of ``target`` class at difficulty ``level`` (0 easy, 1 moderate, 2 hard)."""
    keep, ignore = [], []
    for obj, box in zip(objects, boxes, strict=True):
        if obj.type == target:
            in_range = geom is None or (
                geom.x_min <= box[0] < geom.x_max and geom.y_min <= box[1] < geom.y_max
            )
            d = obj.difficulty()
            keep.append(box)
            ignore.append(not (in_range and 0 <= d <= level))
        elif obj.type in IGNORED_CLASSES:
            keep.append(box)
            ignore.append(True)
    return FrameGT(np.array(keep).reshape(-1, 7), np.array(ignore, dtype=bool))


@dataclass
class APResult:
    ap40: float
    ap11: float
    n_gt: int
    precision: np.ndarray
    recall: np.ndarray


def average_precision(
    frames: Iterable[tuple[np.ndarray, np.ndarray, FrameGT]], iou_threshold: float = 0.7
) -> APResult:
    """AP (in %) over frames of (det_boxes, det_scores, gt), with 40 and 11 recall points."""
    all_scores, all_tp = [], []
    n_gt = 0
    for boxes, scores, gt in frames:
        n_gt += int((~gt.ignore).sum())
        m = match_detections(boxes, scores, gt.boxes, gt.ignore, iou_threshold)
        keep = ~m.ignored
        all_scores.append(np.asarray(scores)[keep])
        all_tp.append(m.true_positive[keep])
    scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
    tp = np.concatenate(all_tp) if all_tp else np.zeros(0, dtype=bool)
    if n_gt == 0:
        return APResult(float("nan"), float("nan"), 0, np.zeros(0), np.zeros(0))
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    # interpolated precision: the best precision at any recall >= r
    interp = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision

    def ap_at(points: np.ndarray) -> float:
        if len(recall) == 0:
            return 0.0
        idx = np.searchsorted(recall, points, side="left")
        vals = np.where(idx < len(interp), interp[np.minimum(idx, len(interp) - 1)], 0.0)
        return float(100.0 * vals.mean())

    return APResult(ap_at(np.linspace(1 / 40, 1, 40)), ap_at(np.linspace(0, 1, 11)), n_gt, precision, recall)


def kitti_bev_ap(
    results: list[tuple[np.ndarray, np.ndarray, list[KittiObject], np.ndarray]],
    geom: BEVGeometry | None = None,
    iou_threshold: float = 0.7,
) -> dict[str, dict[str, float]]:
    """Car BEV AP for easy / moderate / hard from (det_boxes, det_scores, objects, gt_boxes) per frame."""
    out = {}
    for level, name in enumerate(DIFFICULTY_NAMES):
        res = average_precision(
            ((b, s, frame_gt(objs, gtb, level, geom)) for b, s, objs, gtb in results), iou_threshold
        )
        out[name] = {"ap40": res.ap40, "ap11": res.ap11, "n_gt": res.n_gt}
    return out


def calibration_gt(
    objects: list[KittiObject], boxes: np.ndarray, target: str = "Car"
) -> tuple[np.ndarray, np.ndarray]:
    """GT for calibration samples: every ``target`` counts, Vans are ignored (DESIGN.md matching rules)."""
    keep = [i for i, o in enumerate(objects) if o.type == target or o.type in IGNORED_CLASSES]
    ign = np.array([objects[i].type != target for i in keep], dtype=bool)
    return (boxes[keep] if keep else np.zeros((0, 7))), ign
