"""Calibration metrics: pure functions over arrays (paper Eq. 2-3, Sec. IV-B; DESIGN.md definitions).

Classification: equal-width bins ``[a, b)`` (the last closed), weights ``N_m / N``.
Regression: PIT values ``u = F(y)``; ECE is the mean over levels ``p`` of ``|p - mean(u <= p)|``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

DEFAULT_LEVELS = np.round(np.arange(1, 20) * 0.05, 10)  # 0.05, 0.10, ..., 0.95
DISTANCE_BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 70.0))
LOG_LOSS_EPS = 1e-4  # log_loss clips probabilities to [eps, 1 - eps]: a map's 0 or 1 costs -ln(eps) = 9.2
CRPS_LEVELS = (np.arange(200) + 0.5) / 200  # quantile levels of quantile_crps (midpoints of 200 bins)


def _check_pair(a: np.ndarray, b: np.ndarray, name: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name}: shapes {a.shape} and {b.shape} differ")


def _probabilities(values, name: str) -> np.ndarray:
    """``values`` as float64, refused unless every one is a probability: a NaN counted as above every
    level, and a score of 1.3 went silently into the last bin (review)."""
    a = np.asarray(values, dtype=np.float64)
    if not np.all((a >= 0.0) & (a <= 1.0)):  # NaN fails too
        raise ValueError(f"{name} must lie in [0, 1] (NaN refused)")
    return a


def bin_index(scores: np.ndarray, bins: int = 10) -> np.ndarray:
    """Bin of each score among ``bins`` equal-width bins ``[a, b)``; 1.0 falls in the last bin."""
    s = _probabilities(scores, "scores")
    return np.minimum(np.floor(s * bins).astype(np.int64), bins - 1)


@dataclass(frozen=True)
class ReliabilityCurve:
    mean_score: np.ndarray  # (bins,) NaN where empty
    fraction_correct: np.ndarray  # (bins,) NaN where empty
    count: np.ndarray  # (bins,)


def reliability_curve(scores: np.ndarray, correct: np.ndarray, bins: int = 10) -> ReliabilityCurve:
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(correct, dtype=np.float64)
    _check_pair(s, c, "reliability_curve")
    idx = bin_index(s, bins)
    count = np.bincount(idx, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(idx, weights=s, minlength=bins) / count
        frac = np.bincount(idx, weights=c, minlength=bins) / count
    return ReliabilityCurve(mean, frac, count)


def classification_ece(scores: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error of scores against 0/1 correctness (NaN for no samples)."""
    curve = reliability_curve(scores, correct, bins)
    n = curve.count.sum()
    if n == 0:
        return float("nan")
    ok = curve.count > 0
    gap = np.abs(curve.mean_score[ok] - curve.fraction_correct[ok])
    return float((curve.count[ok] / n * gap).sum())


def classification_mce(scores: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """Maximum calibration error: the largest gap of any non-empty bin."""
    curve = reliability_curve(scores, correct, bins)
    ok = curve.count > 0
    if not ok.any():
        return float("nan")
    return float(np.abs(curve.mean_score[ok] - curve.fraction_correct[ok]).max())


def gaussian_pit(mean: np.ndarray, variance: np.ndarray, target: np.ndarray) -> np.ndarray:
    """PIT values ``Phi((y - mu) / sigma)`` of Gaussian predictions."""
    m, v, y = (np.asarray(a, dtype=np.float64) for a in (mean, variance, target))
    _check_pair(m, v, "gaussian_pit")
    _check_pair(m, y, "gaussian_pit")
    if not (np.all(v > 0) and np.all(np.isfinite(v))):  # NaN fails too
        raise ValueError("gaussian_pit: variances must be finite and positive")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(y))):
        raise ValueError("gaussian_pit: means and targets must be finite")
    return ndtr((y - m) / np.sqrt(v))


def regression_calibration_curve(
    pit: np.ndarray, levels: Sequence[float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Observed fraction of ``u <= p`` at each level ``p`` (one-sided, paper Eq. 3): ``(L,)`` for PIT
    values ``(N,)``, ``(L, K)`` for ``(N, K)``, one column per regressor as :func:`pit_ece` takes them
    (the last axis was read as the samples, so ``(N, K)`` gave a curve per sample; review)."""
    p = DEFAULT_LEVELS if levels is None else np.asarray(levels, dtype=np.float64)
    u = _probabilities(pit, "PIT values")
    if u.ndim not in (1, 2):
        raise ValueError(f"PIT values must be (N,) or (N, K), got shape {u.shape}")
    if u.shape[0] == 0:
        return p, np.full(p.shape + u.shape[1:], np.nan)
    observed = (u[None] <= p.reshape((-1,) + (1,) * u.ndim)).mean(axis=1)
    return p, observed


def pit_ece(pit: np.ndarray, levels: Sequence[float] | None = None) -> float | np.ndarray:
    """Regression ECE from PIT values; for 2-D input ``(N, K)`` one value per column."""
    u = np.asarray(pit, dtype=np.float64)
    if u.ndim == 2:
        return np.array([pit_ece(u[:, k], levels) for k in range(u.shape[1])])
    if u.size == 0:
        return float("nan")
    p, observed = regression_calibration_curve(u, levels)
    return float(np.abs(p - observed).mean())


def regression_ece(
    mean: np.ndarray, variance: np.ndarray, target: np.ndarray, levels: Sequence[float] | None = None
) -> float | np.ndarray:
    """Regression ECE of Gaussian predictions (scalar for 1-D input, per column for 2-D)."""
    return pit_ece(gaussian_pit(mean, variance, target), levels)


def log_loss(probability: np.ndarray, correct: np.ndarray, eps: float = LOG_LOSS_EPS) -> np.ndarray:
    """Per-sample log-loss ``-ln p`` of the outcome (a proper scoring rule), with ``p`` clipped to
    ``[eps, 1 - eps]`` so that a map answering exactly 0 or 1 is penalised, not infinite."""
    p = np.clip(np.asarray(probability, dtype=np.float64), eps, 1.0 - eps)
    c = np.asarray(correct, dtype=np.float64)
    _check_pair(p, c, "log_loss")
    return -(c * np.log(p) + (1.0 - c) * np.log1p(-p))


def quantile_crps(target: np.ndarray, quantiles: np.ndarray, levels: np.ndarray | None = None) -> np.ndarray:
    """Per-sample CRPS of a predictive distribution given by its quantiles ``(L, N)`` at ``levels``
    (default :data:`CRPS_LEVELS`): twice the mean pinball loss over the levels, the quantile form of
    ``CRPS = integral of (F(t) - 1[t >= y])^2 dt`` (Gneiting & Raftery 2007), a proper scoring rule."""
    tau = CRPS_LEVELS if levels is None else np.asarray(levels, dtype=np.float64)
    q = np.asarray(quantiles, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if q.shape != (len(tau), len(y)):
        raise ValueError(f"quantile_crps: quantiles must have shape ({len(tau)}, {len(y)}), got {q.shape}")
    e = y[None, :] - q
    return 2.0 * np.mean(np.maximum(tau[:, None] * e, (tau[:, None] - 1.0) * e), axis=0)


def gaussian_nll(mean: np.ndarray, variance: np.ndarray, target: np.ndarray) -> float:
    m, v, y = (np.asarray(a, dtype=np.float64) for a in (mean, variance, target))
    return float(np.mean(0.5 * np.log(2 * np.pi * v) + (y - m) ** 2 / (2 * v)))


def interval_coverage(pit: np.ndarray, level: float) -> float:
    """Fraction of truths inside the central ``level`` interval, from PIT values."""
    u = np.asarray(pit, dtype=np.float64)
    return float(np.mean(np.abs(u - 0.5) <= level / 2)) if u.size else float("nan")


def sharpness(variance: np.ndarray) -> float:
    """Mean predicted standard deviation: smaller is sharper (only meaningful once calibrated)."""
    return float(np.mean(np.sqrt(np.asarray(variance, dtype=np.float64))))


def ece_by_distance(
    values: np.ndarray, distance: np.ndarray, metric, bands: Sequence[tuple[float, float]] = DISTANCE_BANDS
) -> dict[str, float]:
    """A metric per distance band; ``values`` is a tuple of arrays indexed alike by sample."""
    d = np.asarray(distance, dtype=np.float64)
    out = {}
    for lo, hi in bands:
        sel = (d >= lo) & (d < hi)
        out[f"{lo:g}-{hi:g}m"] = metric(*(np.asarray(v)[sel] for v in values)) if sel.any() else float("nan")
    return out


def calibration_table(
    scores: np.ndarray,
    correct: np.ndarray,
    reg_pit: np.ndarray,
    names: Sequence[str],
    bins: int = 10,
    levels: Sequence[float] | None = None,
) -> dict[str, float]:
    """The paper's Table II row: cls, one ECE per regressor, and avg (mean of all columns; NaN when a
    column is: with no matched box, an average of the score's ECE alone read as the seven's)."""
    row = {"cls": classification_ece(scores, correct, bins)}
    per = pit_ece(np.asarray(reg_pit).reshape(-1, len(names)), levels)
    row.update({n: float(v) for n, v in zip(names, per, strict=True)})
    row["avg"] = float(np.mean(list(row.values())))
    return row
