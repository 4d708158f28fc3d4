"""Calibrated quantiles and central intervals, in the encoding space and in metric space.

Metric space: ``x, y`` are the pixel centre plus the ``dx, dy`` intervals; ``l, w`` exponentiate the
log-space bounds (exact, as exp is monotone); ``yaw`` is ``atan2(sin, cos)`` with a delta-method width
from the calibrated cos/sin variances (yaw has no closed-form marginal).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from detector.codec import REGRESSORS

from .calset import CalibratorSet

METRIC = ("x", "y", "l", "w", "yaw")


@dataclass
class Intervals:
    levels: tuple[float, ...]
    encoding: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]]  # regressor -> level -> (lo, hi)
    metric: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]]  # x y l w yaw -> level -> (lo, hi)
    estimate: dict[str, np.ndarray]  # metric point estimates
    variance: np.ndarray  # (K, 6) calibrated encoding-space variances
    gaussian: dict[str, bool]  # per regressor: is the calibrated distribution Gaussian


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def compute_intervals(
    mean: np.ndarray,
    variance: np.ndarray,
    pixel_xy: np.ndarray,
    calset: CalibratorSet,
    levels: Sequence[float] = (0.68, 0.95),
) -> Intervals:
    mean = np.asarray(mean, np.float64).reshape(-1, 6)
    variance = np.asarray(variance, np.float64).reshape(-1, 6)
    pixel_xy = np.asarray(pixel_xy, np.float64).reshape(-1, 2)
    lv = tuple(float(p) for p in levels)
    if any(not 0 < p < 1 for p in lv):
        raise ValueError("interval levels must lie strictly between 0 and 1")
    enc: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {}
    for k, name in enumerate(REGRESSORS):
        cal = calset.regressors_[name]
        enc[name] = {p: cal.interval(mean[:, k], variance[:, k], p) for p in lv}
    cal_var = calset.calibrated_variance(variance)
    c, s = mean[:, 0], mean[:, 1]
    yaw = np.arctan2(s, c)
    r2 = np.maximum(c * c + s * s, 1e-9)
    yaw_sd = np.sqrt((c * c * cal_var[:, 1] + s * s * cal_var[:, 0]) / (r2 * r2))
    metric: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {m: {} for m in METRIC}
    for p in lv:
        metric["x"][p] = (pixel_xy[:, 0] + enc["dx"][p][0], pixel_xy[:, 0] + enc["dx"][p][1])
        metric["y"][p] = (pixel_xy[:, 1] + enc["dy"][p][0], pixel_xy[:, 1] + enc["dy"][p][1])
        metric["l"][p] = (np.exp(enc["log_l"][p][0]), np.exp(enc["log_l"][p][1]))
        metric["w"][p] = (np.exp(enc["log_w"][p][0]), np.exp(enc["log_w"][p][1]))
        half = np.minimum(ndtri((1 + p) / 2) * yaw_sd, np.pi)
        metric["yaw"][p] = (_wrap(yaw - half), _wrap(yaw + half))
    estimate = {
        "x": pixel_xy[:, 0] + mean[:, 2],
        "y": pixel_xy[:, 1] + mean[:, 3],
        "l": np.exp(mean[:, 5]),
        "w": np.exp(mean[:, 4]),
        "yaw": yaw,
    }
    gaussian = {n: calset.regressors_[n].gaussian for n in REGRESSORS}
    return Intervals(lv, enc, metric, estimate, cal_var, gaussian)
