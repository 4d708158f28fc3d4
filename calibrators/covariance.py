"""Joint uncertainty: the covariance of (x, y, l, w, yaw) in metric space, with calibrated correlations.

The diagonal is the calibrated per-variable variance mapped to metric space by the delta method through
the decoding (detector/codec.py): ``x = px + dx`` and ``y = py + dy`` keep the ``dx, dy`` variances;
``l = exp(log_l)`` and ``w = exp(log_w)`` give ``l^2 var(log_l)`` and ``w^2 var(log_w)``; ``yaw =
atan2(sin, cos)`` gives the delta-method yaw variance of calibrators.heading times the heading
calibrator's RMS scale of ``|yaw error| / sd`` among unflipped matches, so the yaw entries are conditional
on the chosen heading (``flip_probability`` is the chance it is wrong).

The off-diagonal is one correlation coefficient per pair (:class:`ErrorCorrelation`), fitted on matched
boxes as the correlation of their normalised metric errors ``z = error / sd`` about zero (the ellipse is
centred on the served box, so the second moment about it is what counts), shrunk towards 0 with few
samples (``r n / (n + shrinkage)``), and shrunk further towards the identity until the smallest eigenvalue
of the 5 x 5 correlation matrix is at least ``eig_floor``; every served covariance ``D R D`` is then
positive definite. Pairs with yaw use only unflipped matches.

Coverage of 2-D ellipses: ``e^T S^-1 e <= chi2_2(p) = -2 log(1 - p)`` for the matched error ``e`` of a
pair and that pair's 2 x 2 block ``S`` (:func:`ellipse_coverage`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .heading import heading_errors, heading_geometry
from .validation import CalibratorFormatError, count

VARIABLES = ("x", "y", "l", "w", "yaw")
N_VAR = len(VARIABLES)
ELLIPSE_PAIRS = (("x", "y"), ("x", "l"))  # the pairs whose 2-D ellipse coverage evaluations report
SHRINKAGE = 20.0  # pseudo-samples of zero correlation added to each pair's count
EIG_FLOOR = 0.01  # smallest eigenvalue the fitted correlation matrix may have
_ENC = {"dx": 2, "dy": 3, "log_w": 4, "log_l": 5}  # columns of the encoding (detector.codec.REGRESSORS)


def pair_key(a: str, b: str) -> str:
    return f"{a},{b}"


def metric_sd(mean: np.ndarray, cal_var: np.ndarray, yaw_scale: float = 1.0) -> np.ndarray:
    """(N, 5) standard deviations of x, y, l, w, yaw from encoding means and calibrated variances (N, 6)."""
    mean = np.asarray(mean, dtype=np.float64).reshape(-1, 6)
    v = np.asarray(cal_var, dtype=np.float64).reshape(-1, 6)
    yaw_sd = heading_geometry(mean, v)[1]
    return np.column_stack(
        [
            np.sqrt(v[:, _ENC["dx"]]),
            np.sqrt(v[:, _ENC["dy"]]),
            np.exp(mean[:, _ENC["log_l"]]) * np.sqrt(v[:, _ENC["log_l"]]),
            np.exp(mean[:, _ENC["log_w"]]) * np.sqrt(v[:, _ENC["log_w"]]),
            yaw_sd * float(yaw_scale),
        ]
    )


def normalised_errors(errors: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """``errors / sd``, NaN where a standard deviation is not a positive finite number (a heading with
    no direction: both yaw regressors' means at zero) so that correlations skip those values."""
    errors, sd = np.asarray(errors, dtype=np.float64), np.asarray(sd, dtype=np.float64)
    ok = (sd > 0) & np.isfinite(sd)
    return np.divide(errors, sd, out=np.full(np.broadcast_shapes(errors.shape, sd.shape), np.nan), where=ok)


def metric_errors(mean: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 5) true minus predicted x, y, l, w, yaw of matched boxes (encoding means and targets, (N, 6));
    the yaw error is NaN where the heading is flipped (more than pi/2 off): it is conditional on it."""
    m = np.asarray(mean, dtype=np.float64).reshape(-1, 6)
    t = np.asarray(target, dtype=np.float64).reshape(-1, 6)
    yaw_err, flipped = heading_errors(m, t)
    return np.column_stack(
        [
            t[:, _ENC["dx"]] - m[:, _ENC["dx"]],
            t[:, _ENC["dy"]] - m[:, _ENC["dy"]],
            np.exp(t[:, _ENC["log_l"]]) - np.exp(m[:, _ENC["log_l"]]),
            np.exp(t[:, _ENC["log_w"]]) - np.exp(m[:, _ENC["log_w"]]),
            np.where(flipped, np.nan, yaw_err),
        ]
    )


def pairwise_correlation(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(correlation about zero, sample count) per pair of columns of ``z`` (N, K), each pair over the rows
    where both are finite: ``sum(z_i z_j) / sqrt(sum(z_i^2) sum(z_j^2))``; 0 where a pair has no spread."""
    z = np.asarray(z, dtype=np.float64)
    ok = np.isfinite(z)
    z0 = np.where(ok, z, 0.0)
    okf = ok.astype(np.float64)
    cross = z0.T @ z0
    sq = (z0 * z0).T @ okf  # [i, j]: sum of z_i^2 over the rows where z_j is finite too
    n = (okf.T @ okf).astype(np.int64)
    denom = np.sqrt(sq * sq.T)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(denom > 0, cross / denom, 0.0)
    r = np.clip(r, -1.0, 1.0)
    np.fill_diagonal(r, 1.0)
    return r, n


def shrink_to_zero(r: np.ndarray, n: np.ndarray, strength: float = SHRINKAGE) -> np.ndarray:
    """Off-diagonal ``r n / (n + strength)``: few samples, little correlation."""
    r = np.asarray(r, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    out = r * (n / (n + strength)) if strength > 0 else r.copy()
    np.fill_diagonal(out, 1.0)
    return out


def clip_to_floor(r: np.ndarray, floor: float = EIG_FLOOR) -> np.ndarray:
    """``(1 - a) I + a r`` with the largest ``a <= 1`` whose smallest eigenvalue is ``>= floor``: the
    off-diagonal shrunk uniformly towards 0, the unit diagonal kept."""
    if not 0 <= floor < 1:
        raise ValueError(f"eigenvalue floor must lie in [0, 1), got {floor!r}")
    r = 0.5 * (np.asarray(r, dtype=np.float64) + np.asarray(r, dtype=np.float64).T)
    low = float(np.linalg.eigvalsh(r)[0])
    if low >= floor:
        return r
    a = (1.0 - floor) / (1.0 - low)  # eigenvalues of (1 - a) I + a r are 1 - a + a lambda
    out = (1.0 - a) * np.eye(len(r)) + a * r
    np.fill_diagonal(out, 1.0)
    return out


def smallest_eigenvalue(matrix: np.ndarray) -> np.ndarray:
    """The smallest eigenvalue of a symmetric matrix, or of each of a stack ``(..., K, K)``."""
    return np.linalg.eigvalsh(np.asarray(matrix, dtype=np.float64))[..., 0]


def covariance(sd: np.ndarray, correlation: np.ndarray) -> np.ndarray:
    """(N, K, K) covariances ``D R D`` from standard deviations (N, K) and one correlation matrix (K, K)."""
    sd = np.asarray(sd, dtype=np.float64)
    return sd[:, :, None] * np.asarray(correlation, dtype=np.float64)[None] * sd[:, None, :]


def chi2_2dof_quantile(level: float) -> float:
    """The ``level`` quantile of the chi-square distribution with 2 degrees of freedom."""
    if not 0 < level < 1:
        raise ValueError(f"level must lie strictly between 0 and 1, got {level!r}")
    return float(-2.0 * np.log1p(-level))


def mahalanobis2(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of 2-D errors (N, 2) under covariances (N, 2, 2), in closed form."""
    e = np.asarray(err, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(cov, dtype=np.float64).reshape(-1, 2, 2)
    a, b, d = c[:, 0, 0], 0.5 * (c[:, 0, 1] + c[:, 1, 0]), c[:, 1, 1]
    det = a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        q = (d * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / det
    return np.where(det > 0, q, np.inf)


def ellipse_coverage(
    errors: np.ndarray,
    cov: np.ndarray,
    levels: Sequence[float] = (0.68, 0.95),
    pairs: Sequence[tuple[str, str]] = ELLIPSE_PAIRS,
) -> dict[str, dict[str, float]]:
    """Per level and pair, the fraction of matched errors (N, 5) inside the central ``level`` ellipse of
    the covariances (N, 5, 5): ``{"0.95": {"x,l": 0.94, ...}}`` (NaN without samples)."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, N_VAR)
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, N_VAR, N_VAR)
    out: dict[str, dict[str, float]] = {f"{p:g}": {} for p in levels}
    for a, b in pairs:
        i, j = VARIABLES.index(a), VARIABLES.index(b)
        e = errors[:, [i, j]]
        ok = np.all(np.isfinite(e), axis=1)
        d2 = mahalanobis2(e[ok], cov[ok][:, [i, j]][:, :, [i, j]])
        for p in levels:
            out[f"{p:g}"][pair_key(a, b)] = (
                float(np.mean(d2 <= chi2_2dof_quantile(p))) if ok.any() else np.nan
            )
    return out


def pair_values(matrix: np.ndarray) -> dict[str, float]:
    """The upper triangle of a 5 x 5 matrix as ``{"x,y": ..., "x,l": ..., ...}``."""
    m = np.asarray(matrix, dtype=np.float64)
    return {
        pair_key(VARIABLES[i], VARIABLES[j]): float(m[i, j])
        for i in range(N_VAR)
        for j in range(i + 1, N_VAR)
    }


class ErrorCorrelation:
    """One correlation coefficient per pair of (x, y, l, w, yaw) errors (see the module)."""

    def __init__(self, shrinkage: float = SHRINKAGE, eig_floor: float = EIG_FLOOR) -> None:
        self.shrinkage = shrinkage
        self.eig_floor = eig_floor

    def fit(
        self, mean: np.ndarray, cal_var: np.ndarray, target: np.ndarray, yaw_scale: float = 1.0
    ) -> ErrorCorrelation:
        """``cal_var``: the calibrated encoding-space variances the service serves with; ``yaw_scale``:
        the heading calibrator's ``scale_``."""
        errors = metric_errors(mean, target)
        z = normalised_errors(errors, metric_sd(mean, cal_var, yaw_scale))
        self.raw_, n = pairwise_correlation(z)
        self.n_pairs_ = n
        self.matrix_ = clip_to_floor(shrink_to_zero(self.raw_, n, self.shrinkage), self.eig_floor)
        self.n_samples_ = int(len(z))
        self.source_ = "fitted"
        return self

    @classmethod
    def zero(cls, source: str = "zero") -> ErrorCorrelation:
        """No correlation (the identity matrix); ``source`` says why."""
        self = cls()
        self.raw_ = np.eye(N_VAR)
        self.n_pairs_ = np.zeros((N_VAR, N_VAR), dtype=np.int64)
        self.matrix_ = np.eye(N_VAR)
        self.n_samples_ = 0
        self.source_ = source
        return self

    @property
    def fitted(self) -> bool:
        return self.source_ == "fitted"

    def covariance(self, mean: np.ndarray, cal_var: np.ndarray, yaw_scale: float = 1.0) -> np.ndarray:
        """(N, 5, 5) metric covariances of detections (encoding means and calibrated variances)."""
        return covariance(metric_sd(mean, cal_var, yaw_scale), self.matrix_)

    # -- serialization -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "variables": list(VARIABLES),
            "source": self.source_,
            "matrix": self.matrix_.tolist(),
            "raw": self.raw_.tolist(),
            "n_pairs": self.n_pairs_.tolist(),
            "n_samples": self.n_samples_,
            "shrinkage": float(self.shrinkage),
            "eig_floor": float(self.eig_floor),
        }

    @classmethod
    def from_dict(cls, d: Any) -> ErrorCorrelation:
        """A stored correlation block; CalibratorFormatError naming what is wrong (see :func:`load`)."""
        if not isinstance(d, dict):
            raise CalibratorFormatError("correlation: expected an object")
        if d.get("variables") != list(VARIABLES):
            raise CalibratorFormatError(f"correlation: variables must be {', '.join(VARIABLES)}")
        try:
            m = np.asarray(d.get("matrix"), dtype=np.float64)
            raw = np.asarray(d.get("raw", d.get("matrix")), dtype=np.float64)
            n = np.asarray(d.get("n_pairs", np.zeros((N_VAR, N_VAR))), dtype=np.float64)
            shrinkage = float(d.get("shrinkage", SHRINKAGE))
            floor = float(d.get("eig_floor", EIG_FLOOR))
        except (TypeError, ValueError):
            raise CalibratorFormatError(
                "correlation: matrix, raw and n_pairs must be 5 x 5 numbers"
            ) from None
        for name, a in (("matrix", m), ("raw", raw), ("n_pairs", n)):
            if a.shape != (N_VAR, N_VAR) or not np.all(np.isfinite(a)):
                raise CalibratorFormatError(f"correlation: {name} must be 5 x 5 finite numbers")
        if not np.allclose(m, m.T, atol=1e-12) or not np.allclose(np.diag(m), 1.0, atol=1e-12):
            raise CalibratorFormatError("correlation: matrix must be symmetric with a unit diagonal")
        if np.any(np.abs(m) > 1):
            raise CalibratorFormatError("correlation: coefficients must lie in [-1, 1]")
        if not (0 <= floor < 1 and np.isfinite(shrinkage) and shrinkage >= 0):
            raise CalibratorFormatError("correlation: eig_floor must lie in [0, 1), shrinkage >= 0")
        low = float(smallest_eigenvalue(m))
        if low < min(floor, EIG_FLOOR) - 1e-9:
            raise CalibratorFormatError(
                f"correlation: matrix is not positive definite enough (smallest eigenvalue {low:.3g})"
            )
        if np.any(n < 0) or np.any(n != np.round(n)):
            raise CalibratorFormatError("correlation: n_pairs must be non-negative integers")
        self = cls(shrinkage, floor)
        self.matrix_, self.raw_, self.n_pairs_ = m, raw, n.astype(np.int64)
        self.n_samples_ = count(d.get("n_samples", 0), "correlation n_samples")
        source = d.get("source", "fitted")
        self.source_ = source if isinstance(source, str) and len(source) <= 200 else "fitted"
        return self

    @classmethod
    def load(cls, d: Any) -> ErrorCorrelation:
        """A calibrator file's ``correlation`` block as it loads: absent (files written before the joint
        model) or malformed, the set still loads, with zero correlation and ``source_`` saying why."""
        if d is None:
            return cls.zero("zero: the calibrator file has no correlations (written before them)")
        try:
            return cls.from_dict(d)
        except CalibratorFormatError as exc:
            return cls.zero(f"zero: the calibrator file's correlations were ignored ({exc})")
