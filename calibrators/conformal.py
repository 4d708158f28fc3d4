"""Split-conformal recalibration of a Gaussian regressor, Mondrian by distance band.

On the fit samples, the normalised residual ``z = (y - mu) / sigma`` is collected per distance band;
a central ``p`` interval is ``mu +- q_b(p) sigma`` with ``q_b(p)`` the ``ceil((n_b + 1) p)``-th smallest
``|z|`` of the detection's band ``b``. For exchangeable data that covers at least ``p`` of the cars of each
band (Vovk et al. 2005; Angelopoulos & Bates 2021), not only on average. The guarantee is one-sided: the
expected coverage of a band with ``n`` samples is ``ceil((n + 1) p) / (n + 1)``, up to ``1 / (n + 1)`` above
``p`` (3 % at n = 30). A band with fewer than ``min_band`` samples (50: at most 2 % above) is therefore
merged with its neighbour, the one with fewer samples, until every group of adjacent bands has
``min_band`` (or all are one group): a coarser Mondrian taxonomy, whose guarantee holds per group, and a
neighbour's residuals are closer to a band's own than the pooled ones. The calibrated distribution is the
symmetric one whose ``|z|`` has those quantiles, so PIT values, ECE and variances follow from the same
table.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .heading import _BIG, GRID, conformal_quantiles
from .metrics import DISTANCE_BANDS
from .regression import _arrays, interval_quantiles
from .validation import CalibratorFormatError, count

_VAR_FLOOR = 1e-12  # the smallest standardised variance served (a band of exact predictions)
MIN_BAND = 50  # a band's quantile over-covers by at most 1 / (n + 1): under 2 % from 50 samples


def band_groups(n_band: np.ndarray, min_band: int) -> np.ndarray:
    """A group id per band: runs of adjacent bands, each holding at least ``min_band`` samples unless all
    bands are one group. The smallest group below ``min_band`` is merged with its smaller neighbour
    first."""
    groups = [[b] for b in range(len(n_band))]
    size = [int(n_band[b]) for b in range(len(n_band))]
    while len(groups) > 1 and min(size) < min_band:
        i = int(np.argmin(size))
        if i == 0 or (i < len(groups) - 1 and size[i + 1] < size[i - 1]):
            j = i + 1
        else:
            j = i - 1
        lo, hi = min(i, j), max(i, j)
        groups[lo : hi + 1] = [groups[lo] + groups[hi]]
        size[lo : hi + 1] = [size[lo] + size[hi]]
    out = np.empty(len(n_band), dtype=int)
    for g, members in enumerate(groups):
        out[members] = g
    return out


class ConformalRegressorCalibrator:
    """``method = "conformal"``: per-band finite-sample quantiles of ``|z|`` (see the module)."""

    method = "conformal"

    def __init__(self, method: str = "conformal", min_band: int = MIN_BAND) -> None:
        if method != "conformal":
            raise ValueError(f"ConformalRegressorCalibrator fits method 'conformal', not {method!r}")
        self.min_band = min_band

    # -- fitting ------------------------------------------------------------------------------------
    def fit(self, mean, variance, target, distance=None) -> ConformalRegressorCalibrator:
        m, v, y = _arrays(mean, variance, target)
        if len(m) < 2:
            raise ValueError("conformal calibration needs at least 2 samples")
        a = np.abs(y - m) / np.sqrt(v)
        d = np.zeros(len(m)) if distance is None else np.asarray(distance, dtype=np.float64)
        self.band_edges_ = np.array([lo for lo, _ in DISTANCE_BANDS[1:]], dtype=np.float64)  # inner edges
        band = self._band(d)
        n_bands = len(self.band_edges_) + 1
        self.n_band_ = np.bincount(band, minlength=n_bands)
        self.group_ = band_groups(self.n_band_, self.min_band)
        self.quantiles_ = np.empty((n_bands, len(GRID)))
        for g in np.unique(self.group_):
            self.quantiles_[self.group_ == g] = np.minimum(
                conformal_quantiles(a[self.group_[band] == g]), _BIG
            )
        self.n_samples_ = len(m)
        self._moments()
        return self

    def _band(self, distance) -> np.ndarray:
        return np.searchsorted(self.band_edges_, np.asarray(distance, dtype=np.float64), side="right")

    def _moments(self) -> None:
        """Per band, the second moment of the calibrated standardised distribution about the prediction
        (variance_calibrated, and so the joint covariance): the mean squared |z| quantile over the levels
        0, 1/200, ..., 199/200, the levels past the last finite quantile (``ceil((n + 1) p) > n``, about
        1 / (n + 1) of them) counted at that last finite one, which the table vouches for. Counting them
        at |z| = 50 made the variances 13x too large at n = 100 (40x at n = 60) and the 2-D ellipses
        cover 0.997-1.000 (BENCHMARKS.md). The intervals do not use it."""
        q = self.quantiles_
        top = np.max(np.where(q < _BIG, q, 0.0), axis=1, keepdims=True)
        capped = np.minimum(q, top)
        z_var = (capped**2).sum(axis=1) / (q.shape[1] + 1)  # level 0 contributes |z| = 0
        self.z_var_ = np.maximum(z_var, _VAR_FLOOR)  # every residual zero: still a positive variance

    def _rows(self, n: int, distance) -> np.ndarray:
        return np.zeros(n, dtype=int) + (0 if distance is None else self._band(distance))

    # -- the calibrated distribution ---------------------------------------------------------------
    @property
    def gaussian(self) -> bool:
        return False

    @property
    def distribution(self) -> str:
        """The calibrated distribution's kind (``calibrators.regression.DISTRIBUTIONS``)."""
        return "non-gaussian (conformal)"

    def cdf(self, mean, variance, target, distance=None) -> np.ndarray:
        """Calibrated PIT values: ``1/2 + sign(z) G_b(|z|) / 2`` with ``G_b`` the band's |z| distribution."""
        m, v, y = _arrays(mean, variance, target)
        z = (y - m) / np.sqrt(v)
        rows = self._rows(len(z), None if distance is None else np.broadcast_to(distance, z.shape))
        q = np.minimum(self.quantiles_, _BIG)
        g = np.empty(len(z))
        for b in np.unique(rows):
            sel = rows == b
            g[sel] = np.interp(np.abs(z[sel]), np.r_[0.0, q[b]], np.r_[0.0, GRID], right=1.0)
        return 0.5 + 0.5 * np.sign(z) * g

    def ppf(self, mean, variance, level, distance=None) -> np.ndarray:
        m, v = _arrays(mean, variance)
        p = np.broadcast_to(np.asarray(level, dtype=np.float64), m.shape)
        if np.any((p <= 0) | (p >= 1)):
            raise ValueError("quantile levels must lie strictly between 0 and 1")
        rows = self._rows(len(m), None if distance is None else np.broadcast_to(distance, m.shape))
        central = np.abs(2.0 * p - 1.0)
        zq = np.empty(len(m))
        for b in np.unique(rows):
            sel = rows == b
            # below the grid's first level the |z| quantile shrinks linearly to 0 at level 0
            zq[sel] = np.interp(central[sel], np.r_[0.0, GRID], np.r_[0.0, self.quantiles_[b]])
        zq = np.minimum(zq, _BIG)
        return m + np.sign(p - 0.5) * zq * np.sqrt(v)

    def interval(self, mean, variance, level: float, distance=None) -> tuple[np.ndarray, np.ndarray]:
        return self.intervals(mean, variance, (level,), distance)[level]

    def intervals(
        self, mean, variance, levels: tuple[float, ...], distance=None
    ) -> dict[float, tuple[np.ndarray, np.ndarray]]:
        """Central intervals at several levels, ``{level: (lo, hi)}``: each end is :meth:`ppf` of its
        quantile level, with one check of the inputs and each band's |z| quantile looked up once per end."""
        m, v = _arrays(mean, variance)
        rows = self._rows(len(m), None if distance is None else np.broadcast_to(distance, m.shape))
        sd = np.sqrt(v)
        grid = np.r_[0.0, GRID]
        tables = [np.r_[0.0, q] for q in self.quantiles_]
        out = {}
        for level in levels:
            ends = []
            for p in interval_quantiles(level):
                central = abs(2.0 * p - 1.0)  # as ppf computes it, so the ends are ppf's to the bit
                zq_band = np.array([np.interp(central, grid, t) for t in tables])
                zq = np.minimum(zq_band[rows], _BIG)
                ends.append(m + np.sign(p - 0.5) * zq * sd)
            out[level] = (ends[0], ends[1])
        return out

    def calibrated_variance(self, variance, distance=None) -> np.ndarray:
        v = np.asarray(variance, dtype=np.float64)
        rows = self._rows(len(v), None if distance is None else np.broadcast_to(distance, v.shape))
        return v * self.z_var_[rows]

    # -- serialization -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "n_samples": self.n_samples_,
            "min_band": self.min_band,
            "band_edges": self.band_edges_.tolist(),
            "levels": GRID.tolist(),
            "quantiles": self.quantiles_.tolist(),
            "n_band": self.n_band_.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], name: str = "regressor") -> ConformalRegressorCalibrator:
        if not isinstance(d, dict) or d.get("method") != "conformal":
            raise CalibratorFormatError(f"{name}: not a conformal calibrator")
        self = cls(min_band=count(d.get("min_band", 30), f"{name} min_band"))
        self.n_samples_ = count(d.get("n_samples", 0), f"{name} n_samples")
        try:
            edges = np.asarray(d.get("band_edges"), dtype=np.float64).reshape(-1)
            levels = np.asarray(d.get("levels"), dtype=np.float64).reshape(-1)
            q = np.asarray(d.get("quantiles"), dtype=np.float64)
            n_band = np.asarray(d.get("n_band"), dtype=np.int64).reshape(-1)
        except (TypeError, ValueError):
            raise CalibratorFormatError(f"{name}: conformal tables must be numbers") from None
        if not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
            raise CalibratorFormatError(f"{name}: band_edges must be finite and increasing")
        if levels.shape != GRID.shape or not np.allclose(levels, GRID):
            raise CalibratorFormatError(f"{name}: levels must be the 199 levels k / 200")
        if q.shape != (len(edges) + 1, len(GRID)) or n_band.shape != (len(edges) + 1,):
            raise CalibratorFormatError(f"{name}: one row of quantiles and one count per band")
        if not np.all(np.isfinite(q)) or np.any(q < 0) or np.any(np.diff(q, axis=1) < 0):
            raise CalibratorFormatError(f"{name}: quantiles must be finite, non-negative and non-decreasing")
        self.band_edges_, self.quantiles_, self.n_band_ = edges, np.minimum(q, _BIG), n_band
        self._moments()
        return self
