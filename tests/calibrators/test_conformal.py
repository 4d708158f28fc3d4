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


def test_small_bands_merge_with_their_smaller_neighbour():
    from calibrators.conformal import band_groups

    assert band_groups(np.array([80, 120, 60]), 50).tolist() == [0, 1, 2]  # all large enough: kept apart
    assert band_groups(np.array([80, 120, 30]), 50).tolist() == [0, 1, 1]  # the far band joins 20-40 m
    assert band_groups(np.array([20, 120, 60]), 50).tolist() == [0, 0, 1]
    assert band_groups(np.array([20, 120, 30]), 50).tolist() == [0, 0, 0]  # neither edge band stands alone
    assert band_groups(np.array([200, 10, 90]), 50).tolist() == [0, 1, 1]  # the middle: its smaller side
    assert band_groups(np.array([10, 10, 10]), 50).tolist() == [0, 0, 0]  # too few anywhere: one group
    assert band_groups(np.array([0, 0, 0]), 1).tolist() == [0, 0, 0]


def test_a_small_far_band_borrows_its_neighbour_not_the_pool():
    """Near residuals are tight and the far ones wide; 30 far samples are too few for a quantile within 2 %
    (it over-covers by up to 1/31), so the far band uses the 20-40 m band with it, which is as wide."""
    rng = np.random.default_rng(6)
    dist = np.r_[rng.uniform(0, 20, 400), rng.uniform(20, 40, 400), rng.uniform(40, 70, 30)]
    sd = np.where(dist < 20, 0.5, 2.0)
    z = rng.standard_normal(len(dist)) * sd
    cal = ConformalRegressorCalibrator().fit(np.zeros(len(z)), np.ones(len(z)), z, dist)
    assert cal.n_band_.tolist() == [400, 400, 30] and cal.group_.tolist() == [0, 1, 1]
    np.testing.assert_array_equal(cal.quantiles_[2], cal.quantiles_[1])
    mid_far = np.abs(z[dist >= 20])
    assert cal.ppf(np.zeros(1), np.ones(1), 0.975, np.array([50.0]))[0] == pytest.approx(
        np.sort(mid_far)[int(np.ceil((len(mid_far) + 1) * 0.95)) - 1]
    )
    # held-out far cars: the merged quantile covers them about as asked; the pooled one would not
    far = rng.standard_normal(20000) * 2.0
    lo, hi = cal.interval(np.zeros(len(far)), np.ones(len(far)), 0.95, np.full(len(far), 50.0))
    assert abs(np.mean((far >= lo) & (far <= hi)) - 0.95) < 0.02
    pooled = np.sort(np.abs(z))[int(np.ceil((len(z) + 1) * 0.95)) - 1]
    assert np.mean(np.abs(far) <= pooled) < 0.93


def test_conformal_variance_is_finite_and_its_ellipses_cover_what_they_say():
    """variance_calibrated of a conformal band is the table's second moment with the levels past the last
    finite quantile counted at that quantile: about the residuals' own (1 for well-specified Gaussians), not
    inflated by counting the tail at |z| = 50 (which gave ~13x at n = 100 and ellipses covering ~1.0).
    The intervals stay the finite-sample quantiles."""
    rng = np.random.default_rng(6)
    n = 100
    z = rng.standard_normal(n)
    cal = ConformalRegressorCalibrator(min_band=10).fit(np.zeros(n), np.ones(n), z, np.full(n, 5.0))
    v = cal.calibrated_variance(np.array([2.0]), np.array([5.0]))[0]
    assert v == pytest.approx(2.0 * np.mean(z**2), rel=0.15) and v < 2.0 * 1.5
    lo, hi = cal.interval(np.zeros(1), np.ones(1), 0.95, np.array([5.0]))
    assert hi[0] == pytest.approx(np.sort(np.abs(z))[int(np.ceil((n + 1) * 0.95)) - 1])
    again = ConformalRegressorCalibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_allclose(again.z_var_, cal.z_var_)
    zero = ConformalRegressorCalibrator(min_band=10).fit(
        np.zeros(5), np.ones(5), np.zeros(5), np.full(5, 5.0)
    )
    assert np.all(zero.calibrated_variance(np.ones(3), np.full(3, 5.0)) > 0)
    # the joint covariance inherits it: with Gaussian residuals whose sd is off by a factor per band, the
    # 2-D ellipses of a conformal fit cover their level (they covered about 1.0 before)
    fit, held = _gaussian_bands(3000, 7), _gaussian_bands(20000, 8)
    ev = CalibratorSet("conformal").fit(fit).evaluate(held)
    for level, cov in ev["ellipse_coverage"].items():
        for c in cov.values():
            assert abs(c - float(level)) < 0.03, ev["ellipse_coverage"]


def _gaussian_bands(n: int, seed: int) -> CalibrationSamples:
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0, 70, n)
    sigma = rng.uniform(0.05, 0.4, (n, N_REG))
    factor = np.where(dist < 20, 1.0, np.where(dist < 40, 1.6, 2.5))[:, None]
    mean = rng.normal(0, 1, (n, N_REG))
    target = mean + rng.standard_normal((n, N_REG)) * sigma * factor
    scores = rng.uniform(0, 1, n)
    return CalibrationSamples(
        scores, rng.random(n) < scores, dist, mean, sigma**2, target, dist, np.zeros((n, 2))
    )


def test_a_fitted_set_equals_its_stored_copy_even_with_tiny_variances():
    """Quantiles past the storable cap (``_BIG``: tiny variances give z in the 1e100s) are capped at fit
    time as on load, so a set serves the same intervals before and after a save (review finding)."""
    rng = np.random.default_rng(0)
    m, y = np.zeros(300), rng.normal(size=300)
    c = ConformalRegressorCalibrator().fit(m, np.full(300, 1e-200), y, np.full(300, 10.0))
    back = ConformalRegressorCalibrator.from_dict(json.loads(json.dumps(c.to_dict())))
    np.testing.assert_array_equal(c.quantiles_, back.quantiles_)


def test_temperature_on_all_zero_residuals_shrinks_the_variance_instead_of_failing():
    from calibrators.regression import SCALE_RANGE, RegressorCalibrator

    c = RegressorCalibrator("temperature").fit(np.zeros(50), np.ones(50), np.zeros(50))
    assert c.scale_ == SCALE_RANGE[0]
