"""Decoding: network output maps -> calibratable detections. Training evaluation and the service call
:func:`decode_output`, so there is one way from maps to boxes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .codec import N_REG, decode_boxes
from .geometry import BEVGeometry
from .nms import rotated_nms

# The range of a predicted log-variance (normalised targets) that training's loss sees and serving
# decodes: the loss clamps to it, so outside it the network's output was never trained (serving clipped
# at +-30, e^-14 served where training saw e^-12 at most)
LOGVAR_RANGE = (-12.0, 8.0)


@dataclass(frozen=True)
class DecodeConfig:
    """How maps become boxes; lives in the bundle manifest."""

    score_floor: float = 0.05  # keep low scores: calibration needs the whole score range
    pre_nms_top: int = 400
    nms_iou: float = 0.1
    max_detections: int = 100
    box_z: float = -0.98  # BEV detector: fixed centre height and box height, from training statistics
    box_h: float = 1.52

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> DecodeConfig:
        return cls(**d)


@dataclass(frozen=True)
class Normalisation:
    """Regression targets are ``(t - mean) / std`` per regressor; variances scale by ``std**2``."""

    mean: tuple[float, ...] = (0.0,) * N_REG
    std: tuple[float, ...] = (1.0,) * N_REG

    def to_dict(self) -> dict:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        mean, std = tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["std"])
        if len(mean) != N_REG or len(std) != N_REG or min(std) <= 0:
            raise ValueError("normalisation: needs six means and six positive stds")
        return cls(mean, std)


@dataclass
class Detections:
    """Detections of one frame, all arrays indexed alike."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # LiDAR frame
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mean: np.ndarray = field(default_factory=lambda: np.zeros((0, N_REG)))  # encoding space
    variance: np.ndarray = field(default_factory=lambda: np.ones((0, N_REG)))
    pixel_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # metric pixel centre
    pixel_index: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))

    def __len__(self) -> int:
        return len(self.scores)

    def above(self, threshold: float) -> Detections:
        k = self.scores >= threshold
        return Detections(
            self.boxes[k],
            self.scores[k],
            self.mean[k],
            self.variance[k],
            self.pixel_xy[k],
            self.pixel_index[k],
        )


def decode_output(
    score: np.ndarray,
    reg: np.ndarray,
    logvar: np.ndarray,
    geom: BEVGeometry,
    norm: Normalisation,
    cfg: DecodeConfig = DecodeConfig(),
    min_score: float = 0.0,
) -> Detections:
    """One frame's maps -> detections. ``score`` (H, W) probabilities, ``reg`` and ``logvar`` (6, H, W)
    in normalised target space.

    ``min_score`` drops candidates below it before NMS. Greedy NMS only suppresses downwards in score,
    so the detections at or above ``min_score`` are exactly those of a full decode; a caller that
    filters by score anyway (the service) saves the NMS rows of everything below.
    """
    # the score map is compared in float64 (as the threshold is); the regression maps stay in the model's
    # dtype and only the candidates' cells are converted (exactly: float32 -> float64 is lossless)
    flat = np.asarray(score, dtype=np.float64).reshape(geom.output_shape).ravel()
    cand = np.flatnonzero(flat >= max(cfg.score_floor, min_score))
    if len(cand) > cfg.pre_nms_top:
        part = np.argpartition(-flat[cand], cfg.pre_nms_top)[: cfg.pre_nms_top]
        cand = cand[part]
    if len(cand) == 0:
        return Detections()
    ix, iy = np.unravel_index(cand, geom.output_shape)
    pix = geom.pixel_centres(ix, iy)
    mu, sd = np.asarray(norm.mean), np.asarray(norm.std)
    reg_c = np.asarray(reg).reshape(N_REG, -1)[:, cand].T.astype(np.float64)
    lv_c = np.asarray(logvar).reshape(N_REG, -1)[:, cand].T.astype(np.float64)
    mean = mu + sd * reg_c
    var = sd**2 * np.exp(np.clip(lv_c, *LOGVAR_RANGE))
    boxes = decode_boxes(mean, pix, cfg.box_z, cfg.box_h)
    scores = flat[cand]
    keep = rotated_nms(boxes, scores, cfg.nms_iou, cfg.max_detections)
    return Detections(
        boxes[keep],
        scores[keep],
        mean[keep],
        var[keep],
        pix[keep],
        np.column_stack([ix, iy])[keep].astype(np.int64),
    )
