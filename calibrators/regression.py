"""Per-regressor recalibration of Gaussian predictions (paper Sec. V-A/B, Kuleshov et al. 2018).

Every method is a location-scale map on the standardised residual ``z = (y - mu) / sigma``: the
calibrated CDF is ``F'(y) = g(Phi((z - b) / s))`` with a scale ``s = 1 / sqrt(T)`` (temperature scaling,
sigma^2 <- sigma^2 / T) or a shift and scale ``(b, s)`` fitted together, and an optional monotone map
``g`` on the PIT value: isotonic regression, or its kernel-smoothed version, optionally shrunk towards
the identity, ``g <- w g + (1 - w) u`` with ``w = n / (n + n0)``. With ``g`` or a shift present the
calibrated distribution is no longer the Gaussian ``N(mu, variance)``. A guarded method then widens
its central 95 % interval where split conformal prediction on the fit samples says it is too narrow
(:func:`widen_central_level`), leaving the map between the PIT values 0.05 and 0.95 as it was.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr, ndtri

from .heading import conformal_rank
from .methods import METHODS, Method, method
from .validation import SCALE_RANGE, CalibratorFormatError, count, finite_array, monotone_knots, scale

_U_EPS = 1e-15  # PIT values this close to 0 or 1 are clipped: quantiles reach 7.9 pre-mapped sigmas
# a PIT map with no fitted scale before it (plain isotonic) sees z / c, c = max(1, q / this), q the largest
# |z| once the wildest 2 + n / 1000 are left out: the PIT values of the others stay within Phi(+-6), where
# float64 still tells them from 0 and 1 (a model 10x overconfident put a fifth of its residuals at u = 1.0
# exactly, and its 95 % intervals at 7.9 raw sigmas). Not the largest |z| itself, nor a quantile (which
# interpolates towards it under 1000 samples): one bad match at 500 sigmas would stretch the map's top
# levels and multiply its calibrated variance (review: 0.99 -> 1.93 at n = 5000, 27 at n = 500)
_PIT_RANGE = 6.0
_GRID = (np.arange(4000) + 0.5) / 4000
_CENTRAL = 0.05  # the shift and scale fit the empirical CDF of z between its 5 % and 95 % points
_Z_KNOTS = np.linspace(-8.0, 8.0, 321)  # where a smoothed PIT map is tabulated (standardised units)
GUARD_FOLDS = 5  # cross-fitted conformity scores of a guarded method (Method.guard_level)
GUARD_KNEE = 0.9  # the guard reshapes central levels above this only: PIT values outside [0.05, 0.95]
GUARD_TOP = 0.99  # ... and below this (or halfway from the widened level to 1, if that is higher)
GUARD_EDGE = 1e-6  # fewer than 2 samples per fold: the guard takes the map's 1 - 1e-6 interval
# What a calibrated distribution is, as served (``distribution`` of /v1/detect's encoding entries):
# N(mean, variance_calibrated); a Gaussian whose centre is moved off the predicted mean (a shift, the
# centre is then the midpoint of every central interval); reshaped by a (possibly smoothed) isotonic
# PIT map; or a conformal table (calibrators.conformal).
DISTRIBUTIONS = ("gaussian", "gaussian (shifted)", "non-gaussian (isotonic)", "non-gaussian (conformal)")


def _arrays(mean, variance, target=None):
    m = np.asarray(mean, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    if m.shape != v.shape:
        raise ValueError(f"mean and variance shapes differ: {m.shape} vs {v.shape}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(v))) or np.any(v <= 0):
        raise ValueError("means must be finite and variances finite and positive")
    if target is None:
        return m, v
    y = np.asarray(target, dtype=np.float64)
    if y.shape != m.shape or not np.all(np.isfinite(y)):
        raise ValueError("targets must be finite and shaped like the means")
    return m, v, y


def temperature_closed_form(mean, variance, target) -> float:
    """NLL-optimal T for sigma^2 <- sigma^2 / T: ``T = N / sum(r^2 / sigma^2)``; inf when every residual
    is zero (a fit then shrinks the variance to the smallest a calibrator holds, ``SCALE_RANGE``)."""
    m, v, y = _arrays(mean, variance, target)
    return _temperature((y - m) / np.sqrt(v))


def _temperature(z: np.ndarray) -> float:
    """``T = N / sum(z^2)`` of standardised residuals ``z`` (inf when all are zero)."""
    z2 = float(np.sum(z**2))
    return len(z) / z2 if z2 > 0 else math.inf


def shift_scale_fit(z: np.ndarray) -> tuple[float, float]:
    """``(b, s)`` with ``Phi((z - b) / s)`` closest, in least squares, to the empirical CDF of ``z`` at
    its sample points between the 5 % and 95 % plotting positions (a minimum-distance fit): the central
    part that the ECE levels 0.05 ... 0.95 judge, untouched by a few wild residuals."""
    zs = np.sort(np.asarray(z, dtype=np.float64))
    n = len(zs)
    pos = (np.arange(n) + 0.5) / n
    keep = (pos >= _CENTRAL) & (pos <= 1 - _CENTRAL)
    b0 = float(np.median(zs))
    s0 = float(np.median(np.abs(zs - b0))) * 1.4826 or float(zs.std()) or 1.0

    def resid(theta: np.ndarray) -> np.ndarray:
        return ndtr((zs[keep] - theta[0]) * np.exp(-theta[1])) - pos[keep]

    theta = least_squares(resid, np.array([b0, np.log(s0)]), method="lm" if keep.sum() >= 2 else "trf").x
    b, s = float(theta[0]), float(np.exp(theta[1]))
    if not (np.isfinite(b) and np.isfinite(s)):
        b, s = b0, s0
    return b, float(np.clip(s, *SCALE_RANGE))


def smoothed_ecdf_knots(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel-smoothed empirical CDF of standardised residuals ``t`` as a PIT map: knots
    ``(Phi(z_k), mean_i Phi((z_k - t_i) / h))`` on a fixed grid of ``z``, with (0, 0) and (1, 1) added;
    ``h`` is Silverman's rule, ``0.9 min(sd, IQR / 1.349) n^(-1/5)``."""
    t = np.asarray(t, dtype=np.float64)
    q1, q3 = np.quantile(t, [0.25, 0.75])
    spread = min(float(t.std()), float(q3 - q1) / 1.349) or float(t.std()) or 1.0
    h = 0.9 * spread * len(t) ** -0.2
    g = np.empty(len(_Z_KNOTS))
    for lo in range(0, len(_Z_KNOTS), 32):  # (32, n) at a time: bounded memory for large fit sets
        zk = _Z_KNOTS[lo : lo + 32]
        g[lo : lo + 32] = ndtr((zk[:, None] - t[None, :]) / h).mean(axis=1)
    return np.r_[0.0, ndtr(_Z_KNOTS), 1.0], np.maximum.accumulate(np.clip(np.r_[0.0, g, 1.0], 0, 1))


def empirical_cdf(u: np.ndarray) -> np.ndarray:
    """Fraction of samples <= each value (ties share the largest rank)."""
    s = np.sort(u)
    return np.searchsorted(s, u, side="right") / len(u)


def interval_quantiles(level: float) -> tuple[float, float]:
    """The lower and upper quantile levels of a central ``level`` interval; ValueError where float64
    cannot tell them from 0 or 1 (``level = 0.9999999999999999`` gives an upper level of exactly 1)."""
    lo, hi = (1.0 - level) / 2.0, (1.0 + level) / 2.0
    if not (math.isfinite(level) and 0.0 < lo < hi < 1.0):
        raise ValueError(
            f"interval level {level!r}: its quantiles {lo!r}, {hi!r} must lie strictly between 0 and 1"
        )
    return lo, hi


def location_scale_map(
    spec: Method, z: np.ndarray
) -> tuple[float, float, np.ndarray | None, np.ndarray | None]:
    """``(shift, scale, u_knots, g_knots)`` of ``spec``'s map fitted to standardised residuals ``z`` (the
    knots are None without a PIT map); the guard of :func:`widen_central_level` is not applied here."""
    shift, s = 0.0, 1.0
    if spec.scale and spec.shift:
        shift, s = shift_scale_fit(z)
    elif spec.scale:
        # clipped to what a stored calibrator may hold, so every fit can be read back
        s = float(np.clip(1.0 / np.sqrt(_temperature(z)), *SCALE_RANGE))
    if not spec.pit_map:
        return shift, s, None, None
    if not spec.scale and not spec.shrink:
        # isotonic regression depends on the order of its inputs alone: at the fit samples the map of
        # z / c is the map of z, and c keeps it out of float64's saturated tails
        a = np.sort(np.abs(z))
        q = float(a[max(0, len(a) - 1 - (2 + len(a) // 1000))])
        s = float(np.clip(max(1.0, q / _PIT_RANGE), *SCALE_RANGE))
    t = (z - shift) / s
    if spec.smooth:
        x, g = smoothed_ecdf_knots(t)
    else:
        from sklearn.isotonic import IsotonicRegression

        u = ndtr(t)
        iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(u, empirical_cdf(u))
        x = np.r_[0.0, np.asarray(iso.X_thresholds_, float), 1.0]
        g = np.r_[0.0, np.asarray(iso.y_thresholds_, float), 1.0]
    if spec.shrink > 0:  # towards the identity: the pre-map alone, trusted more at small n
        w = len(z) / (len(z) + spec.shrink)
        g = w * g + (1.0 - w) * x
    return shift, s, x, np.maximum.accumulate(np.clip(g, 0, 1))


def conformal_central_level(spec: Method, z: np.ndarray) -> float:
    """The central level whose interval, under ``spec``'s map, split conformal prediction takes for a
    ``spec.guard_level`` interval: the ``ceil((n + 1) level)``-th smallest conformity score ``|2 F(z) - 1|``,
    each score from the map fitted without its fold (:data:`GUARD_FOLDS`, interleaved), never below the
    level itself. Where that rank exceeds ``n`` (under 19 samples at 0.95) no score bounds the level and
    the widest is taken: it covers ``n / (n + 1)`` on average (0.92 at 12), where an unbounded interval
    would say nothing. ``1 - GUARD_EDGE`` below two samples per fold."""
    n, level = len(z), spec.guard_level
    k = int(conformal_rank(n, level))
    if n < 2 * GUARD_FOLDS:
        return 1.0 - GUARD_EDGE
    k = min(k, n)  # under ceil(1 / (1 - level)) - 1 samples: the widest score, on average n / (n + 1)
    fold = np.arange(n) % GUARD_FOLDS
    p = np.empty(n)
    for f in range(GUARD_FOLDS):
        out = fold == f
        shift, s, x, g = location_scale_map(spec, z[~out])
        u = ndtr((z[out] - shift) / s)
        p[out] = u if x is None else np.interp(u, x, g)
    score = np.sort(np.abs(2.0 * p - 1.0))
    return float(np.clip(score[k - 1], level, 1.0 - GUARD_EDGE))


def widen_central_level(
    u_knots: np.ndarray | None, g_knots: np.ndarray | None, wide: float, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """The PIT map whose central ``level`` interval is the map's central ``wide`` interval (``wide >=
    level``): central levels ``c = |2 g - 1|`` are remapped piecewise linearly through ``(GUARD_KNEE,
    GUARD_KNEE)``, ``(wide, level)`` and ``(top, top)``, ``top = max(GUARD_TOP, (1 + wide) / 2)``. PIT
    values between ``(1 - GUARD_KNEE) / 2`` and ``(1 + GUARD_KNEE) / 2`` (so every ECE level, 0.05 ...
    0.95) keep their values, and so do central levels from ``top`` up: only the intervals between the
    two move. Knots are added where the remap bends, so the result is exactly the composition."""
    if u_knots is None or g_knots is None:
        u_knots, g_knots = np.array([0.0, 1.0]), np.array([0.0, 1.0])
    if not GUARD_KNEE < level <= wide < 1.0:
        raise ValueError(f"guard: need {GUARD_KNEE} < level <= wide < 1, got level {level}, wide {wide}")
    if wide == level:
        return u_knots, g_knots
    top = max(GUARD_TOP, (1.0 + wide) / 2.0)
    central = np.array([GUARD_KNEE, wide, top])
    bends = np.r_[(1 - central) / 2, (1 + central) / 2]
    j = np.searchsorted(g_knots, bends, side="left")  # g[j - 1] < p <= g[j]
    missing = g_knots[j] != bends  # a bend that is already a knot's value needs no knot
    new, j = bends[missing], j[missing]
    g0, g1, u0, u1 = g_knots[j - 1], g_knots[j], u_knots[j - 1], u_knots[j]
    u_new = u0 + (new - g0) / (g1 - g0) * (u1 - u0)
    u_all, g_all = np.r_[u_knots, u_new], np.r_[g_knots, new]
    order = np.lexsort((g_all, u_all))  # by u, then by g where a step map jumps at one u
    u, g = u_all[order], g_all[order]
    c = np.interp(
        np.abs(2.0 * g - 1.0), [0.0, GUARD_KNEE, wide, top, 1.0], [0.0, GUARD_KNEE, level, top, 1.0]
    )
    return u, np.maximum.accumulate(np.clip(0.5 + 0.5 * np.sign(g - 0.5) * c, 0.0, 1.0))


class RegressorCalibrator:
    """Recalibrates one Gaussian regressor; ``method`` names an entry of ``calibrators.methods.METHODS``."""

    def __init__(self, method: str = "temperature") -> None:
        self.method = method

    # -- fitting ------------------------------------------------------------------------------------
    def fit(self, mean, variance, target, distance=None) -> RegressorCalibrator:
        """``distance`` is accepted for the common interface and unused: the map is the same everywhere."""
        spec = method(self.method)
        if spec.kind != "location-scale":
            raise ValueError(
                f"method {self.method!r} is not a location-scale map (see calibrators.conformal)"
            )
        m, v, y = _arrays(mean, variance, target)
        if len(m) < 2:
            raise ValueError("regression calibration needs at least 2 samples")
        z = (y - m) / np.sqrt(v)
        self.shift_, self.scale_, self.u_knots_, self.g_knots_ = location_scale_map(spec, z)
        if spec.guard_level:
            self.guard_level_ = conformal_central_level(spec, z)
            self.u_knots_, self.g_knots_ = widen_central_level(
                self.u_knots_, self.g_knots_, self.guard_level_, spec.guard_level
            )
        self.n_samples_ = len(m)
        self._moments()
        return self

    def _moments(self) -> None:
        """Cache the inverse map and the moments of the standardised calibrated distribution (and clear
        :meth:`intervals`' quantiles of the map before)."""
        self._standard_quantiles: dict[tuple[float, ...], np.ndarray] = {}
        if self.u_knots_ is not None:
            # g is piecewise linear and non-decreasing: between two distinct values it has one linear
            # piece, from the last knot of the lower value to the first knot of the higher one
            g, first = np.unique(self.g_knots_, return_index=True)
            _, rev = np.unique(self.g_knots_[::-1], return_index=True)
            last = len(self.g_knots_) - 1 - rev
            self._inv = (g, self.u_knots_[first], self.u_knots_[last])
        z = ndtri(np.clip(self._g_inverse(_GRID), _U_EPS, 1 - _U_EPS))
        self.z_var_ = float(z.var()) if self.u_knots_ is not None else 1.0

    # -- the calibrated distribution ---------------------------------------------------------------
    @property
    def gaussian(self) -> bool:
        """True when the calibrated distribution is the Gaussian ``N(mean, calibrated variance)``: no
        isotonic map and no shift (a shifted Gaussian is not centred on the served mean)."""
        return self.u_knots_ is None and self.shift_ == 0.0

    @property
    def distribution(self) -> str:
        """The calibrated distribution's kind, one of :data:`DISTRIBUTIONS`."""
        if self.u_knots_ is not None:
            return "non-gaussian (isotonic)"
        return "gaussian" if self.shift_ == 0.0 else "gaussian (shifted)"

    def _g(self, u: np.ndarray) -> np.ndarray:
        return u if self.u_knots_ is None else np.interp(u, self.u_knots_, self.g_knots_)

    def _g_inverse(self, p: np.ndarray) -> np.ndarray:
        """u with g(u) = p; a value g holds on a flat run maps back to the run's midpoint."""
        if self.u_knots_ is None:
            return p
        g, u_lo, u_hi = self._inv
        p = np.clip(np.asarray(p, dtype=np.float64), g[0], g[-1])
        j = np.searchsorted(g, p, side="left")  # p is clipped into [g[0], g[-1]], so g[j] >= p exists
        k = np.maximum(j, 1)  # g[k-1] < p <= g[k]
        g0, g1, a, b = g[k - 1], g[k], u_hi[k - 1], u_lo[k]
        u = a + (p - g0) / (g1 - g0) * (b - a)
        return np.where(g[j] == p, 0.5 * (u_lo[j] + u_hi[j]), u)

    def cdf(self, mean, variance, target, distance=None) -> np.ndarray:
        """Calibrated PIT values ``F'(y)``."""
        m, v, y = _arrays(mean, variance, target)
        return self._g(ndtr(((y - m) / np.sqrt(v) - self.shift_) / self.scale_))

    def ppf(self, mean, variance, level, distance=None) -> np.ndarray:
        """Calibrated quantiles ``F^-1(g^-1(p))``; ``level`` broadcasts against ``mean``."""
        m, v = _arrays(mean, variance)
        p = np.asarray(level, dtype=np.float64)
        if np.any((p <= 0) | (p >= 1)):
            raise ValueError("quantile levels must lie strictly between 0 and 1")
        z = ndtri(np.clip(self._g_inverse(p), _U_EPS, 1 - _U_EPS))
        return m + np.sqrt(v) * (self.shift_ + self.scale_ * z)

    def interval(self, mean, variance, level: float, distance=None) -> tuple[np.ndarray, np.ndarray]:
        """Central ``level`` interval."""
        return self.intervals(mean, variance, (level,), distance)[level]

    def intervals(
        self, mean, variance, levels: tuple[float, ...], distance=None
    ) -> dict[float, tuple[np.ndarray, np.ndarray]]:
        """Central intervals at several levels, ``{level: (lo, hi)}``: the quantiles of every level's two
        ends in one broadcast :meth:`ppf` pass (the served path asks for two levels of six regressors)."""
        qs = tuple(q for level in levels for q in interval_quantiles(level))
        m, v = _arrays(mean, variance)
        k = self._standard_quantiles.get(qs)
        if k is None:  # the levels' standardised quantiles, shift + scale * z: the same for every call
            if len(self._standard_quantiles) >= 64:  # levels come from requests: a bounded memo
                self._standard_quantiles.clear()
            z = ndtri(np.clip(self._g_inverse(np.array(qs)), _U_EPS, 1 - _U_EPS))
            k = self._standard_quantiles[qs] = self.shift_ + self.scale_ * z
        q = m + np.sqrt(v) * k.reshape((len(qs),) + (1,) * m.ndim)  # as ppf computes them, bit for bit
        return {level: (q[2 * i], q[2 * i + 1]) for i, level in enumerate(levels)}

    def calibrated_variance(self, variance, distance=None) -> np.ndarray:
        """Variance of the calibrated distribution (exact for Gaussians, by quantiles otherwise)."""
        return np.asarray(variance, dtype=np.float64) * self.scale_**2 * self.z_var_

    # -- serialization -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"method": self.method, "scale": self.scale_, "n_samples": self.n_samples_}
        if METHODS[self.method].shift:
            d["shift"] = self.shift_
        if self.u_knots_ is not None:
            d["u_knots"] = self.u_knots_.tolist()
            d["g_knots"] = self.g_knots_.tolist()
        if METHODS[self.method].guard_level:
            d["guard_level"] = self.guard_level_  # what the knots already hold: for a reader of the file
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], name: str = "regressor") -> RegressorCalibrator:
        if (
            not isinstance(d, dict)
            or not isinstance(d.get("method"), str)
            or d["method"] not in METHODS
            or METHODS[d["method"]].kind != "location-scale"
        ):
            raise CalibratorFormatError(
                f"{name}: unknown method {d.get('method') if isinstance(d, dict) else d!r}"
            )
        self = cls(d["method"])
        self.scale_ = scale(d.get("scale"), f"{name} scale")
        self.n_samples_ = count(d.get("n_samples", 0), f"{name} n_samples")
        self.u_knots_ = self.g_knots_ = None
        spec = METHODS[d["method"]]
        self.shift_ = 0.0
        if spec.shift:
            self.shift_ = float(finite_array([d.get("shift")], f"{name} shift")[0])
        elif "shift" in d:
            raise CalibratorFormatError(f"{name}: method {d['method']} carries no shift")
        if spec.pit_map:
            u, g = monotone_knots(d, "u_knots", "g_knots", name)
            if u[0] != 0 or u[-1] != 1 or g[0] != 0 or g[-1] != 1:
                raise CalibratorFormatError(f"{name}: isotonic knots must run from (0, 0) to (1, 1)")
            self.u_knots_, self.g_knots_ = u, g
        elif "u_knots" in d:
            raise CalibratorFormatError(f"{name}: method {d['method']} carries no isotonic knots")
        if spec.guard_level:
            level = d.get("guard_level")
            if not (
                isinstance(level, int | float)
                and not isinstance(level, bool)
                and spec.guard_level <= level < 1.0
            ):
                raise CalibratorFormatError(
                    f"{name}: guard_level must lie in [{spec.guard_level}, 1), got {level!r}"
                )
            self.guard_level_ = float(level)
        elif "guard_level" in d:
            raise CalibratorFormatError(f"{name}: method {d['method']} carries no guard_level")
        if not spec.scale and not spec.pit_map and self.scale_ != 1.0:
            raise CalibratorFormatError(f"{name}: method {d['method']} must have scale 1")
        if not spec.scale and self.scale_ < 1.0:  # a PIT map's pre-scale c >= 1 (location_scale_map)
            raise CalibratorFormatError(f"{name}: method {d['method']} needs a scale of at least 1")
        self._moments()
        return self
