"""Calibration samples: (score, correct) pairs and per-regressor (mean, variance, target) triples,
built from detections and ground truth with the one matcher of the core."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from detector.boxes import bev_iou_matrix
from detector.codec import N_REG, REGRESSORS, encode_boxes
from detector.matching import match_detections


@dataclass
class CalibrationSamples:
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    correct: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    cls_distance: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mean: np.ndarray = field(default_factory=lambda: np.zeros((0, N_REG)))
    variance: np.ndarray = field(default_factory=lambda: np.ones((0, N_REG)))
    target: np.ndarray = field(default_factory=lambda: np.zeros((0, N_REG)))
    reg_distance: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # BEV pixel centre (x, y) of each matched detection: with ``mean`` / ``target`` it gives metric boxes
    # (metric-space interval coverage, error correlations). NaN where unknown (older sample files).
    reg_pixel: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.reg_pixel is None:
            self.reg_pixel = np.full((len(self.mean), 2), np.nan)
        self.validate()

    def validate(self) -> None:
        n, m = len(self.scores), len(self.mean)
        if not (len(self.correct) == len(self.cls_distance) == n):
            raise ValueError("samples: scores, correct and cls_distance differ in length")
        for name in ("mean", "variance", "target"):
            a = getattr(self, name)
            if a.shape != (m, N_REG):
                raise ValueError(f"samples: {name} must have shape ({m}, {N_REG}), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"samples: {name} holds NaN or infinite values")
        if len(self.reg_distance) != m:
            raise ValueError("samples: reg_distance length differs from mean")
        if self.reg_pixel.shape != (m, 2):
            raise ValueError(f"samples: reg_pixel must have shape ({m}, 2), got {self.reg_pixel.shape}")
        if np.any(self.variance <= 0):
            raise ValueError("samples: variances must be positive")
        if not np.all(np.isfinite(self.scores)) or np.any((self.scores < 0) | (self.scores > 1)):
            raise ValueError("samples: scores must lie in [0, 1]")

    @property
    def n_cls(self) -> int:
        return len(self.scores)

    @property
    def n_reg(self) -> int:
        return len(self.mean)

    def subset(self, cls_idx: np.ndarray, reg_idx: np.ndarray) -> CalibrationSamples:
        return CalibrationSamples(
            self.scores[cls_idx],
            self.correct[cls_idx],
            self.cls_distance[cls_idx],
            self.mean[reg_idx],
            self.variance[reg_idx],
            self.target[reg_idx],
            self.reg_distance[reg_idx],
            self.reg_pixel[reg_idx],
        )

    def split(self, holdout: float, seed: int = 0) -> tuple[CalibrationSamples, CalibrationSamples]:
        """A random (fit, holdout) split of both sample kinds."""
        rng = np.random.default_rng(seed)
        pc, pr = rng.permutation(self.n_cls), rng.permutation(self.n_reg)
        kc, kr = int(round(self.n_cls * (1 - holdout))), int(round(self.n_reg * (1 - holdout)))
        return self.subset(pc[:kc], pr[:kr]), self.subset(pc[kc:], pr[kr:])

    @staticmethod
    def concat(parts: list[CalibrationSamples]) -> CalibrationSamples:
        if not parts:
            return CalibrationSamples()
        return CalibrationSamples(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, regressors=np.array(REGRESSORS), **{f: getattr(self, f) for f in _FIELDS})

    @classmethod
    def load(cls, path: str | Path) -> CalibrationSamples:
        with np.load(path, allow_pickle=False) as z:
            missing = [f for f in _FIELDS if f not in z and f not in _OPTIONAL]
            if missing:
                raise ValueError(f"{path}: samples file misses {', '.join(missing)}")
            return cls(
                *(
                    np.asarray(z[f], dtype=bool if f == "correct" else np.float64) if f in z else None
                    for f in _FIELDS
                )
            )


_FIELDS = ("scores", "correct", "cls_distance", "mean", "variance", "target", "reg_distance", "reg_pixel")
_OPTIONAL = ("reg_pixel",)


def samples_from_frame(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    det_mean: np.ndarray,
    det_var: np.ndarray,
    det_pixel: np.ndarray,
    gt_boxes: np.ndarray,
    gt_ignore: np.ndarray | None = None,
    cls_iou: float = 0.7,
    reg_iou: float = 0.5,
    det_ignore: np.ndarray | None = None,
) -> CalibrationSamples:
    """Samples of one frame: classification at ``cls_iou``, regression for matches at ``reg_iou``.

    Regression targets are the matched GT boxes encoded relative to each detection's own pixel centre.
    ``det_ignore`` marks detections where nothing is labelled (outside the camera image of a real KITTI
    frame): one that overlaps no GT box there is neither right nor wrong, so it gives no classification
    sample; one on a labelled car (a truncated one beside the sensor) keeps its verdict.
    """
    m_cls = match_detections(det_boxes, det_scores, gt_boxes, gt_ignore, cls_iou)
    keep = ~m_cls.ignored
    if det_ignore is not None:
        unknown = np.asarray(det_ignore, dtype=bool).copy()
        if unknown.any() and len(gt_boxes):
            unknown[unknown] = bev_iou_matrix(det_boxes[unknown], gt_boxes).max(axis=1) <= 0
        keep &= ~unknown
    dist = np.hypot(det_boxes[:, 0], det_boxes[:, 1]) if len(det_boxes) else np.zeros(0)
    m_reg = match_detections(det_boxes, det_scores, gt_boxes, gt_ignore, reg_iou)
    tp = m_reg.gt_index >= 0
    target = encode_boxes(gt_boxes[m_reg.gt_index[tp]], det_pixel[tp]) if tp.any() else np.zeros((0, N_REG))
    return CalibrationSamples(
        np.asarray(det_scores, np.float64)[keep],
        m_cls.true_positive[keep],
        dist[keep],
        np.asarray(det_mean, np.float64)[tp].reshape(-1, N_REG),
        np.asarray(det_var, np.float64)[tp].reshape(-1, N_REG),
        target,
        dist[tp],
        np.asarray(det_pixel, np.float64)[tp].reshape(-1, 2),
    )


def samples_from_detections(
    det,
    gt_boxes: np.ndarray,
    gt_ignore: np.ndarray | None = None,
    cls_iou: float = 0.7,
    reg_iou: float = 0.5,
    det_ignore: np.ndarray | None = None,
) -> CalibrationSamples:
    """:func:`samples_from_frame` for a decoded :class:`detector.decode.Detections`."""
    return samples_from_frame(
        det.boxes,
        det.scores,
        det.mean,
        det.variance,
        det.pixel_xy,
        gt_boxes,
        gt_ignore,
        cls_iou,
        reg_iou,
        det_ignore,
    )
