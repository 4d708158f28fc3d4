"""Split-conformal recalibration, Mondrian by distance band: coverage per band, not only on average."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrators import CalibrationSamples, CalibratorFormatError, CalibratorSet
from calibrators.conformal import ConformalRegressorCalibrator
from detector.codec import N_REG


def _drifting(n: int, seed: int) -> CalibrationSamples:
    """Regressors whose sigma is right near the sensor and 2.5x too small far away (heavy tails there)."""
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0, 70, n)
    sigma = rng.uniform(0.05, 0.4, (n, N_REG))
    factor = np.where(dist < 20, 1.0, np.where(dist < 40, 1.6, 2.5))[:, None]
    noise = rng.standard_t(5, (n, N_REG)) / np.sqrt(5 / 3) * sigma * factor
    mean = rng.normal(0, 1, (n, N_REG))
    scores = rng.uniform(0, 1, n)
    return CalibrationSamples(scores, rng.random(n) < scores, dist, mean, sigma**2, mean + noise, dist)


@pytest.mark.parametrize("level", ["0.68", "0.95"])
def test_conformal_covers_each_distance_band_where_pooled_methods_drift(level):
    fit, held = _drifting(20000, 0), _drifting(20000, 1)
    conf = CalibratorSet("conformal").fit(fit).evaluate(held)["coverage_by_distance"][level]
    temp = CalibratorSet("temperature").fit(fit).evaluate(held)["coverage_by_distance"][level]
    target = float(level)
    for name, bands in conf.items():
        for band, cov in bands.items():
            assert abs(cov - target) <= 0.02, (name, band, cov)
    worst = max(abs(c - target) for bands in temp.values() for c in bands.values())
    assert worst > 0.05  # one scale for all distances is wrong near or far


def test_conformal_intervals_are_the_finite_sample_quantiles():
    rng = np.random.default_rng(3)
    z = rng.normal(0, 1, 39)  # one band, n = 39: the 95 % interval is the 38th smallest |z|
    cal = ConformalRegressorCalibrator(min_band=10).fit(np.zeros(39), np.ones(39), z, np.full(39, 5.0))
    lo, hi = cal.interval(np.zeros(1), np.ones(1), 0.95, np.array([5.0]))
    assert hi[0] == pytest.approx(np.sort(np.abs(z))[37]) and lo[0] == pytest.approx(-hi[0])
    assert np.mean(np.abs(z) <= hi[0]) >= 0.95
    u = cal.cdf(np.zeros(39), np.ones(39), z, np.full(39, 5.0))
    assert np.all((u >= 0) & (u <= 1)) and np.all(np.diff(u[np.argsort(z)]) >= -1e-12)  # monotone in z


def test_conformal_sets_round_trip_and_bad_tables_are_refused():
    cs = CalibratorSet("conformal").fit(_drifting(1500, 4))
    doc = json.loads(cs.to_json())
    again = CalibratorSet.from_dict(doc)
    s = _drifting(50, 5)
    a = again.pit(s.mean, s.variance, s.target, s.reg_distance)
    assert np.allclose(a, cs.pit(s.mean, s.variance, s.target, s.reg_distance))
    assert again.chosen_["dx"] == "conformal" and again.score_.method == "isotonic"
    doc["regressors"]["dx"]["quantiles"][1][7] = -1.0
    with pytest.raises(CalibratorFormatError, match="non-decreasing"):
        CalibratorSet.from_dict(doc)
