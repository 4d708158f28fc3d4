"""Heading: the pi ambiguity of the (cos, sin) regressors, and yaw intervals given the chosen heading.

A BEV detector often points a car the wrong way round: the predicted heading is off by about pi while
its box fits. A Gaussian on (cos, sin) says little about that, so the heading is served as two parts:

- ``flip_probability``: the chance that the true heading lies more than pi/2 from the predicted one. Its
  raw value is the Gaussian's mass on the far side of the origin along the predicted direction,
  ``Phi(-r / sd_along)``; a score calibrator (fitted on matched boxes, label = flipped) makes it true.
- a yaw interval ``center +- half_width`` conditional on the heading being right: the half width is the
  delta-method yaw sd times a finite-sample quantile of ``|yaw error| / sd`` among unflipped matches
  (split conformal), so that a ``p`` interval covers at least ``p`` of the unflipped cars it was fitted
  on; ``half_width <= pi`` always.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from .score import IdentityScoreCalibrator, score_calibrator_from_dict
from .validation import CalibratorFormatError, count, number, scale

GRID = np.arange(1, 200) / 200.0  # levels at which the quantiles of |error| / sd are kept
_BIG = 1e6  # "no finite quantile at this level": the half width is then pi


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def heading_geometry(mean: np.ndarray, variance: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw, yaw sd by the delta method, raw flip probability) from (cos, sin) means and variances,
    each ``(N, >=2)`` with cos in column 0 and sin in column 1."""
    mean = np.asarray(mean, dtype=np.float64).reshape(len(mean), -1)
    variance = np.asarray(variance, dtype=np.float64).reshape(len(variance), -1)
    c, s, vc, vs = mean[:, 0], mean[:, 1], variance[:, 0], variance[:, 1]
    r2 = np.maximum(c * c + s * s, 1e-9)
    yaw = np.arctan2(s, c)
    yaw_sd = np.sqrt((c * c * vs + s * s * vc) / (r2 * r2))
    along_sd = np.sqrt(np.maximum((c * c * vc + s * s * vs) / r2, 1e-18))
    flip = ndtr(-np.sqrt(r2) / along_sd)
    return yaw, yaw_sd, flip


def heading_errors(mean: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(true minus predicted yaw in [-pi, pi), flipped = |error| > pi/2) of matched boxes."""
    mean, target = np.asarray(mean, np.float64), np.asarray(target, np.float64)
    err = wrap(np.arctan2(target[:, 1], target[:, 0]) - np.arctan2(mean[:, 1], mean[:, 0]))
    return err, np.abs(err) > np.pi / 2


def conformal_rank(n: int, levels) -> np.ndarray:
    """``ceil((n + 1) p)`` per level, the product's float rounding taken off first: 25 * 0.28 is
    7.000000000000001 in float64 and took the 8th smallest for the 7th (review: 355 of 398k (n, level)
    pairs of the 1/200 grid one rank high)."""
    return np.ceil((n + 1) * np.asarray(levels, dtype=np.float64) - 1e-9).astype(int)


def conformal_quantiles(z: np.ndarray, levels: np.ndarray = GRID) -> np.ndarray:
    """The finite-sample ``ceil((n + 1) p)``-th smallest of ``z`` per level (``_BIG`` past the n-th)."""
    z = np.sort(np.asarray(z, dtype=np.float64))
    n = len(z)
    k = conformal_rank(n, levels)
    out = np.full(len(k), _BIG)
    ok = k <= n
    out[ok] = z[k[ok] - 1]
    return out


class HeadingCalibrator:
    """Flip probability and conditional yaw half widths; ``flip`` is a score calibrator class."""

    def __init__(self, flip: type | None = None) -> None:
        self.flip = flip or IdentityScoreCalibrator

    def fit(self, mean: np.ndarray, variance: np.ndarray, target: np.ndarray) -> HeadingCalibrator:
        """``variance``: the calibrated (cos, sin) variances the service will serve with."""
        yaw, sd, p_raw = heading_geometry(mean, variance)
        err, flipped = heading_errors(mean, target)
        if len(err) < 2:
            raise ValueError("heading calibration needs at least 2 matched boxes")
        self.flip_ = self.flip().fit(p_raw, flipped.astype(np.float64))
        z = np.abs(err[~flipped]) / np.maximum(sd[~flipped], 1e-12)
        self.z_quantiles_ = np.minimum(conformal_quantiles(z), _BIG) if len(z) >= 2 else None  # as loaded
        self.scale_ = float(np.clip(np.sqrt(np.mean(z * z)), 1e-3, 1e3)) if len(z) else 1.0
        self.n_samples_ = int(len(err))
        self.flip_rate_ = float(flipped.mean())
        return self

    @classmethod
    def identity(cls) -> HeadingCalibrator:
        """The uncalibrated heading: raw flip probability, Gaussian delta-method yaw intervals."""
        self = cls()
        self.flip_ = IdentityScoreCalibrator().fit(np.zeros(1), np.zeros(1))
        self.z_quantiles_, self.scale_, self.n_samples_, self.flip_rate_ = None, 1.0, 0, float("nan")
        return self

    # -- applying -----------------------------------------------------------------------------------
    def flip_probability(self, mean: np.ndarray, variance: np.ndarray) -> np.ndarray:
        return self.flip_.transform(heading_geometry(mean, variance)[2])

    def z(self, level: float) -> float:
        """The multiple of the yaw sd that a central ``level`` interval spans on each side."""
        if self.z_quantiles_ is not None and GRID[0] <= level <= GRID[-1]:
            return float(np.interp(level, GRID, self.z_quantiles_))
        return float(ndtri((1.0 + level) / 2.0) * self.scale_)

    def half_width(self, yaw_sd: np.ndarray, level: float) -> np.ndarray:
        return np.minimum(self.z(level) * np.asarray(yaw_sd, dtype=np.float64), np.pi)

    # -- serialization -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "flip": self.flip_.to_dict(),
            "scale": self.scale_,
            "n_samples": self.n_samples_,
            "flip_rate": self.flip_rate_ if math.isfinite(self.flip_rate_) else None,
        }
        if self.z_quantiles_ is not None:
            d["z_levels"] = GRID.tolist()
            d["z_quantiles"] = self.z_quantiles_.tolist()
        return d

    @classmethod
    def from_dict(cls, d: Any) -> HeadingCalibrator:
        if not isinstance(d, dict):
            raise CalibratorFormatError("heading: expected an object")
        self = cls()
        self.flip_ = score_calibrator_from_dict(d.get("flip"))
        self.flip = type(self.flip_)
        self.scale_ = scale(d.get("scale"), "heading scale")
        self.n_samples_ = count(d.get("n_samples", 0), "heading n_samples")
        rate = d.get("flip_rate")
        self.flip_rate_ = float("nan")  # informational: a missing or unreadable rate is unknown
        if isinstance(rate, int | float) and not isinstance(rate, bool):
            self.flip_rate_ = number(rate, "heading flip_rate")
        self.z_quantiles_ = None
        if "z_quantiles" in d:
            try:
                levels = np.asarray(d.get("z_levels"), dtype=np.float64)
                arr = np.asarray(d.get("z_quantiles"), dtype=np.float64)
            except (TypeError, ValueError):
                raise CalibratorFormatError(
                    "heading: z_levels and z_quantiles must be lists of numbers"
                ) from None
            if levels.shape != GRID.shape or not np.allclose(levels, GRID):
                raise CalibratorFormatError("heading: z_levels must be the 199 levels k / 200")
            if (
                arr.shape != GRID.shape
                or not np.all(np.isfinite(arr))
                or np.any(arr < 0)
                or np.any(np.diff(arr) < 0)
            ):
                raise CalibratorFormatError(
                    "heading: z_quantiles must be 199 finite, non-negative, non-decreasing"
                )
            self.z_quantiles_ = np.minimum(arr, _BIG)
        return self
