"""Score recalibrators: isotonic regression and temperature scaling on the logit (scikit-learn style)."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import expit, logit

from .validation import CalibratorFormatError, monotone_knots, scale

_EPS = 1e-6


def _check_scores(scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64).ravel()
    if not np.all(np.isfinite(s)) or np.any((s < 0) | (s > 1)):
        raise ValueError("scores must be finite and within [0, 1]")
    return s


class IdentityScoreCalibrator:
    """Leaves scores as they are (the uncalibrated baseline)."""

    method = "identity"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> IdentityScoreCalibrator:
        self.n_samples_ = len(np.asarray(scores).ravel())
        return self

    def transform(self, scores: np.ndarray) -> np.ndarray:
        return _check_scores(scores).reshape(np.shape(scores))

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IdentityScoreCalibrator:
        return cls()


class IsotonicScoreCalibrator:
    """Monotone map score -> probability of being correct, clipped to [0, 1] (Zadrozny & Elkan)."""

    method = "isotonic"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> IsotonicScoreCalibrator:
        from sklearn.isotonic import IsotonicRegression

        s = _check_scores(scores)
        c = np.asarray(correct, dtype=np.float64).ravel()
        if len(s) != len(c) or len(s) < 2:
            raise ValueError(
                "isotonic score calibration needs at least 2 (score, correct) pairs of equal length"
            )
        iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip", increasing=True).fit(s, c)
        x, y = np.asarray(iso.X_thresholds_, float), np.asarray(iso.y_thresholds_, float)
        # extend to the whole [0, 1] domain so the map is defined everywhere
        if x[0] > 0:
            x, y = np.r_[0.0, x], np.r_[y[0], y]
        if x[-1] < 1:
            x, y = np.r_[x, 1.0], np.r_[y, y[-1]]
        self.x_, self.y_ = x, y
        self.n_samples_ = len(s)
        return self

    def transform(self, scores: np.ndarray) -> np.ndarray:
        s = _check_scores(scores)
        return np.interp(s, self.x_, self.y_).reshape(np.shape(scores))

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "x": self.x_.tolist(), "y": self.y_.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IsotonicScoreCalibrator:
        self = cls()
        self.x_, self.y_ = monotone_knots(d, "x", "y", "score isotonic")
        if self.x_[0] > 0 or self.x_[-1] < 1 or self.y_.min() < 0 or self.y_.max() > 1:
            raise CalibratorFormatError("score isotonic: knots must span [0, 1] with values in [0, 1]")
        return self


class TemperatureScoreCalibrator:
    """``sigmoid(logit(s) / T)`` with T minimising the negative log-likelihood (Guo et al. 2017)."""

    method = "temperature"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> TemperatureScoreCalibrator:
        s = np.clip(_check_scores(scores), _EPS, 1 - _EPS)
        c = np.asarray(correct, dtype=np.float64).ravel()
        if len(s) != len(c) or len(s) < 1:
            raise ValueError("temperature score calibration needs (score, correct) pairs of equal length")
        z = logit(s)

        def nll(log_t: float) -> float:
            p = np.clip(expit(z / np.exp(log_t)), _EPS, 1 - _EPS)
            return float(-np.mean(c * np.log(p) + (1 - c) * np.log(1 - p)))

        res = minimize_scalar(nll, bounds=(-5.0, 5.0), method="bounded", options={"xatol": 1e-6})
        self.temperature_ = float(np.exp(res.x))
        self.n_samples_ = len(s)
        return self

    def transform(self, scores: np.ndarray) -> np.ndarray:
        s = np.clip(_check_scores(scores), _EPS, 1 - _EPS)
        return expit(logit(s) / self.temperature_).reshape(np.shape(scores))

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "temperature": self.temperature_}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemperatureScoreCalibrator:
        self = cls()
        self.temperature_ = scale(d.get("temperature"), "score temperature")
        return self


SCORE_CALIBRATORS = {
    c.method: c for c in (IdentityScoreCalibrator, IsotonicScoreCalibrator, TemperatureScoreCalibrator)
}


def score_calibrator_from_dict(d: dict[str, Any]):
    method = d.get("method") if isinstance(d, dict) else None
    if not isinstance(method, str) or method not in SCORE_CALIBRATORS:
        raise CalibratorFormatError(f"score calibrator: unknown method {method!r}")
    return SCORE_CALIBRATORS[method].from_dict(d)
