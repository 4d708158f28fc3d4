"""Calibrated quantiles and central intervals, in the encoding space and in metric space.

Metric space: ``x, y`` are the pixel centre plus the ``dx, dy`` intervals; ``l, w`` exponentiate the
log-space bounds (exact, as exp is monotone); ``yaw`` is ``center +- half_width`` around
``atan2(sin, cos)``, conditional on the heading not being flipped (``flip_probability``; see
calibrators.heading): the delta-method sd from the calibrated cos/sin variances times a fitted quantile.
``covariance`` is the (K, 5, 5) joint uncertainty of (x, y, l, w, yaw) about the served box
(calibrators.covariance, :meth:`CalibratorSet.covariance`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from detector.codec import REGRESSORS

from .calset import CalibratorSet
from .heading import heading_geometry

METRIC = ("x", "y", "l", "w", "yaw")


@dataclass
class Intervals:
    levels: tuple[float, ...]
    encoding: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]]  # regressor -> level -> (lo, hi)
    # x y l w -> level -> (lo, hi); yaw -> level -> (center - half, center + half), not wrapped
    metric: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]]
    estimate: dict[str, np.ndarray]  # metric point estimates
    variance: np.ndarray  # (K, 6) calibrated encoding-space variances
    gaussian: dict[str, bool]  # per regressor: is the calibrated distribution Gaussian
    yaw_half: dict[float, np.ndarray]  # level -> half width in radians, <= pi
    flip_probability: np.ndarray  # (K,) calibrated probability that the heading is off by more than pi/2
    covariance: np.ndarray  # (K, 5, 5) metric covariance of x, y, l, w, yaw errors (yaw given the heading)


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
    # the box centre's range: which band a conformal calibrator draws its quantiles from
    distance = np.hypot(pixel_xy[:, 0] + mean[:, 2], pixel_xy[:, 1] + mean[:, 3])
    enc: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {}
    for k, name in enumerate(REGRESSORS):
        cal = calset.regressors_[name]
        enc[name] = cal.intervals(mean[:, k], variance[:, k], lv, distance)
    cal_var = calset.calibrated_variance(variance, distance)
    yaw, yaw_sd, _ = heading_geometry(mean, cal_var)
    heading = calset.heading_
    yaw_half = {p: heading.half_width(yaw_sd, p) for p in lv}
    metric: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {m: {} for m in METRIC}
    # a size's log-interval can reach past float64's exp (a junk detection's variance is vast): its
    # bound is then infinite, which the answer writes as null, and not worth a warning each time
    for p in lv:
        metric["x"][p] = (pixel_xy[:, 0] + enc["dx"][p][0], pixel_xy[:, 0] + enc["dx"][p][1])
        metric["y"][p] = (pixel_xy[:, 1] + enc["dy"][p][0], pixel_xy[:, 1] + enc["dy"][p][1])
        with np.errstate(over="ignore"):
            metric["l"][p] = (np.exp(enc["log_l"][p][0]), np.exp(enc["log_l"][p][1]))
            metric["w"][p] = (np.exp(enc["log_w"][p][0]), np.exp(enc["log_w"][p][1]))
        metric["yaw"][p] = (yaw - yaw_half[p], yaw + yaw_half[p])
    estimate = {
        "x": pixel_xy[:, 0] + mean[:, 2],
        "y": pixel_xy[:, 1] + mean[:, 3],
        "l": np.exp(mean[:, 5]),
        "w": np.exp(mean[:, 4]),
        "yaw": yaw,
    }
    gaussian = {n: calset.regressors_[n].gaussian for n in REGRESSORS}
    flip = heading.flip_probability(mean, cal_var)
    msd = calset.second_moment(variance, distance, calibrated=cal_var)
    cov = calset.correlation_.covariance(mean, msd, heading.scale_)
    return Intervals(lv, enc, metric, estimate, cal_var, gaussian, yaw_half, flip, cov)
