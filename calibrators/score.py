"""Score recalibrators (scikit-learn style): isotonic regression, centred isotonic regression, temperature
scaling on the logit, Platt scaling (an affine map of the logit) and beta calibration (Kull et al. 2017).

Every map is monotone non-decreasing in the raw score (``CalibratorSet.raw_score_cutoff`` relies on it):
the logistic maps keep their slopes non-negative."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.optimize import minimize, minimize_scalar
from scipy.special import expit, logit

from .validation import CalibratorFormatError, finite_array, monotone_knots, scale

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


class CentredIsotonicScoreCalibrator(IsotonicScoreCalibrator):
    """Centred isotonic regression (Oron & Flournoy 2017): isotonic regression, then each flat run of the
    step map replaced by one knot at the run's mean score, linear in between. A smoothed isotonic map: it
    keeps the pooled fractions but not the steps, which a small fit set places by chance."""

    method = "centred-isotonic"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> CentredIsotonicScoreCalibrator:
        super().fit(scores, correct)
        s = _check_scores(scores)
        level = np.interp(s, self.x_, self.y_)
        values, run = np.unique(level, return_inverse=True)  # one run per distinct fitted value
        centre = np.bincount(run, weights=s) / np.bincount(run)
        x, y = np.r_[0.0, centre, 1.0], np.r_[values[0], values, values[-1]]
        self.x_, self.y_ = x, y
        return self


def _logistic_fit(features: np.ndarray, correct: np.ndarray, ridge: float = 1e-3) -> np.ndarray:
    """Coefficients ``(w_1..w_k, c)`` of ``sigmoid(features @ w + c)`` by maximum likelihood with every
    ``w_j >= 0`` (so the map stays monotone) and a weak ridge on ``w``, which keeps separable fit sets
    finite."""
    x = np.column_stack([features, np.ones(len(features))])
    k = features.shape[1]

    def loss(beta: np.ndarray) -> tuple[float, np.ndarray]:
        z = x @ beta
        # -log-likelihood with log(1 + e^z) computed stably
        nll = np.sum(np.logaddexp(0.0, z) - correct * z)
        grad = x.T @ (expit(z) - correct)
        grad[:k] += ridge * beta[:k]
        return float(nll + 0.5 * ridge * beta[:k] @ beta[:k]), grad

    rate = float(np.clip(np.mean(correct), _EPS, 1 - _EPS))
    start = np.r_[np.ones(k), np.log(rate / (1 - rate))]
    bounds = [(0.0, None)] * k + [(None, None)]
    res = minimize(loss, start, jac=True, method="L-BFGS-B", bounds=bounds)
    return np.asarray(res.x, dtype=np.float64)


def _logistic_pairs(scores: np.ndarray, correct: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    s = _check_scores(scores)
    c = np.asarray(correct, dtype=np.float64).ravel()
    if len(s) != len(c) or len(s) < 2:
        raise ValueError(f"{name} score calibration needs at least 2 (score, correct) pairs of equal length")
    return np.clip(s, _EPS, 1 - _EPS), c


class PlattScoreCalibrator:
    """Platt scaling on the logit: ``sigmoid(a logit(s) + c)`` with ``a >= 0`` (Platt 1999). Unlike
    temperature scaling (``c = 0``) it can move every score down or up, which a domain shift needs."""

    method = "platt"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> PlattScoreCalibrator:
        s, c = _logistic_pairs(scores, correct, "Platt")
        self.a_, self.c_ = (float(v) for v in _logistic_fit(logit(s)[:, None], c))
        self.n_samples_ = len(s)
        return self

    def transform(self, scores: np.ndarray) -> np.ndarray:
        s = np.clip(_check_scores(scores), _EPS, 1 - _EPS)
        return expit(self.a_ * logit(s) + self.c_).reshape(np.shape(scores))

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "a": self.a_, "c": self.c_}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlattScoreCalibrator:
        self = cls()
        self.a_, self.c_ = _coefficients(d, ("a", "c"), "score platt")
        return self


class BetaScoreCalibrator:
    """Beta calibration: ``sigmoid(a ln(s) - b ln(1 - s) + c)`` with ``a, b >= 0`` (Kull, Silva Filho &
    Flach 2017); Platt scaling on the logit is its special case ``a = b``."""

    method = "beta"

    def fit(self, scores: np.ndarray, correct: np.ndarray) -> BetaScoreCalibrator:
        s, c = _logistic_pairs(scores, correct, "beta")
        self.a_, self.b_, self.c_ = (float(v) for v in _logistic_fit(_beta_features(s), c))
        self.n_samples_ = len(s)
        return self

    def transform(self, scores: np.ndarray) -> np.ndarray:
        s = np.clip(_check_scores(scores), _EPS, 1 - _EPS)
        z = _beta_features(s) @ np.array([self.a_, self.b_]) + self.c_
        return expit(z).reshape(np.shape(scores))

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "a": self.a_, "b": self.b_, "c": self.c_}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BetaScoreCalibrator:
        self = cls()
        self.a_, self.b_, self.c_ = _coefficients(d, ("a", "b", "c"), "score beta")
        return self


def _beta_features(s: np.ndarray) -> np.ndarray:
    return np.column_stack([np.log(s), -np.log1p(-s)])


def _coefficients(d: dict[str, Any], keys: tuple[str, ...], name: str) -> tuple[float, ...]:
    """Finite stored coefficients; every one but the last (the intercept) a non-negative slope."""
    if not isinstance(d, dict):
        raise CalibratorFormatError(f"{name}: expected an object")
    v = finite_array([d.get(k) for k in keys], f"{name} {'/'.join(keys)}", len(keys))
    if np.any(v[:-1] < 0):
        raise CalibratorFormatError(f"{name}: slopes must be non-negative (the map must be monotone)")
    return tuple(float(x) for x in v)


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
    c.method: c
    for c in (
        IdentityScoreCalibrator,
        IsotonicScoreCalibrator,
        CentredIsotonicScoreCalibrator,
        TemperatureScoreCalibrator,
        PlattScoreCalibrator,
        BetaScoreCalibrator,
    )
}


def score_calibrator_from_dict(d: dict[str, Any]):
    method = d.get("method") if isinstance(d, dict) else None
    if not isinstance(method, str) or method not in SCORE_CALIBRATORS:
        raise CalibratorFormatError(f"score calibrator: unknown method {method!r}")
    return SCORE_CALIBRATORS[method].from_dict(d)
