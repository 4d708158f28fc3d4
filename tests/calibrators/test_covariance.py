"""The joint uncertainty of (x, y, l, w, yaw): fitted correlations, PSD covariances, 2-D ellipse coverage,
serialization and old files (calibrators/covariance.py, CalibratorSet.covariance / evaluate)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrators import CalibrationSamples, CalibratorSet, compute_intervals
from calibrators.covariance import (
    EIG_FLOOR,
    SHRINKAGE,
    VARIABLES,
    ErrorCorrelation,
    chi2_2dof_quantile,
    clip_to_floor,
    ellipse_coverage,
    mahalanobis2,
    metric_errors,
    metric_sd,
    pairwise_correlation,
    shrink_to_zero,
    smallest_eigenvalue,
)

X, Y, L, W, YAW = range(5)


def correlated_samples(
    n: int,
    rho: np.ndarray,
    seed: int = 0,
    too_small: float = 1.6,
    l_bias: float = 0.0,
) -> CalibrationSamples:
    """Matched cars whose metric errors (x, y, l, w, yaw) are Gaussian with correlation ``rho`` (5 x 5)
    and per-car sds; the predicted sds are ``too_small`` times too small (a temperature must fix them);
    ``l_bias`` adds that many sds to every length error (a domain's longer cars)."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, n)
    mean = np.column_stack(
        [
            np.cos(yaw),
            np.sin(yaw),
            rng.uniform(-0.4, 0.4, n),
            rng.uniform(-0.4, 0.4, n),
            np.log(rng.uniform(1.6, 2.0, n)),
            np.log(rng.uniform(3.8, 4.8, n)),
        ]
    )
    l, w = np.exp(mean[:, 5]), np.exp(mean[:, 4])
    sd = np.column_stack(
        [rng.uniform(0.1, 0.4, n), rng.uniform(0.05, 0.3, n), rng.uniform(0.1, 0.4, n), rng.uniform(0.05, 0.15, n), rng.uniform(0.03, 0.1, n)]
    )  # fmt: skip
    z = rng.multivariate_normal(np.zeros(5), rho, n)
    z[:, L] += l_bias
    e = z * sd
    target = np.column_stack(
        [
            np.cos(yaw + e[:, YAW]),
            np.sin(yaw + e[:, YAW]),
            mean[:, 2] + e[:, X],
            mean[:, 3] + e[:, Y],
            np.log(w + e[:, W]),
            np.log(l + e[:, L]),
        ]
    )
    # predicted variances: the metric sds mapped back by the delta method, too small by ``too_small``
    var = np.column_stack(
        [sd[:, YAW] ** 2, sd[:, YAW] ** 2, sd[:, X] ** 2, sd[:, Y] ** 2, (sd[:, W] / w) ** 2, (sd[:, L] / l) ** 2]
    ) / too_small**2  # fmt: skip
    scores = rng.uniform(0, 1, n)
    dist = rng.uniform(5, 65, n)
    return CalibrationSamples(scores, rng.random(n) < scores, dist, mean, var, target, dist)


def _rho(xl: float = 0.7, xy: float = 0.3, lw: float = 0.4) -> np.ndarray:
    r = np.eye(5)
    r[X, L] = r[L, X] = xl
    r[X, Y] = r[Y, X] = xy
    r[L, W] = r[W, L] = lw
    return r


# -- fitting -------------------------------------------------------------------------------------------


def test_the_fitted_correlation_recovers_a_known_one():
    rho = _rho()
    s = correlated_samples(6000, rho, seed=1)
    cs = CalibratorSet("temperature").fit(s)
    got = cs.correlation_.matrix_
    assert cs.correlation_.fitted and cs.correlation_.n_samples_ == 6000
    shrink = 6000 / (6000 + SHRINKAGE)
    for i, j in ((X, L), (X, Y), (L, W), (Y, W), (X, YAW)):
        assert got[i, j] == pytest.approx(rho[i, j] * shrink, abs=0.04), (VARIABLES[i], VARIABLES[j])
    np.testing.assert_allclose(got, got.T)
    np.testing.assert_allclose(np.diag(got), 1.0)
    # an uncorrelated batch gives (near) zero
    flat = CalibratorSet("temperature").fit(correlated_samples(6000, np.eye(5), seed=2)).correlation_
    assert np.abs(flat.matrix_ - np.eye(5)).max() < 0.05


def test_few_samples_shrink_towards_zero():
    rho = _rho(xl=0.9, xy=0.0, lw=0.0)
    small = CalibratorSet("temperature").fit(correlated_samples(12, rho, seed=3)).correlation_
    assert small.n_pairs_[X, L] == 12
    assert abs(small.matrix_[X, L]) <= abs(small.raw_[X, L]) * 12 / (12 + SHRINKAGE) + 1e-12
    assert abs(small.matrix_[X, L]) < 0.45  # 0.9 observed on 12 cars is not believed whole
    r = np.array([[1.0, 0.8], [0.8, 1.0]])
    np.testing.assert_allclose(shrink_to_zero(r, np.full((2, 2), 20), 20.0), [[1.0, 0.4], [0.4, 1.0]])


def test_yaw_pairs_leave_flipped_headings_out():
    s = correlated_samples(400, _rho(), seed=4)
    t = s.target.copy()
    t[:50, :2] *= -1  # 50 cars pointed the wrong way round
    s = CalibrationSamples(s.scores, s.correct, s.cls_distance, s.mean, s.variance, t, s.reg_distance)
    err = metric_errors(s.mean, s.target)
    assert np.isnan(err[:50, YAW]).all() and np.isfinite(err[50:]).all()
    corr = CalibratorSet("temperature").fit(s).correlation_
    assert corr.n_pairs_[X, YAW] == 350 and corr.n_pairs_[X, L] == 400


def test_the_correlation_matrix_stays_positive_definite():
    rng = np.random.default_rng(5)
    for _ in range(300):
        a = rng.uniform(-1, 1, (5, 5))
        r = np.clip((a + a.T) / 1.2, -1, 1)
        np.fill_diagonal(r, 1.0)
        c = clip_to_floor(r)
        assert smallest_eigenvalue(c) >= EIG_FLOOR - 1e-12
        np.testing.assert_allclose(np.diag(c), 1.0)
        np.testing.assert_allclose(c, c.T)
        if smallest_eigenvalue(r) >= EIG_FLOOR:
            np.testing.assert_allclose(c, r)
    # three pairs that cannot all hold: x~y, x~l strongly positive, y~l strongly negative
    bad = np.eye(5)
    bad[X, Y] = bad[Y, X] = bad[X, L] = bad[L, X] = 0.95
    bad[Y, L] = bad[L, Y] = -0.95
    assert smallest_eigenvalue(bad) < 0
    assert smallest_eigenvalue(clip_to_floor(bad)) == pytest.approx(EIG_FLOOR)
    # and so is every served covariance of a fitted set
    cs = CalibratorSet("isotonic").fit(correlated_samples(800, _rho(xl=0.9, xy=0.0, lw=0.3), seed=6))
    s = correlated_samples(300, np.eye(5), seed=7)
    cov = cs.covariance(s.mean, s.variance, s.reg_distance)
    assert cov.shape == (300, 5, 5)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2))
    assert (smallest_eigenvalue(cov) > 0).all()


# -- ellipse coverage ---------------------------------------------------------------------------------


def test_mahalanobis_and_the_chi_square_quantile():
    rng = np.random.default_rng(8)
    a = rng.normal(0, 1, (200, 2, 2))
    cov = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    e = rng.normal(0, 1, (200, 2))
    want = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[:, :, None])[:, :, 0])
    np.testing.assert_allclose(mahalanobis2(e, cov), want, rtol=1e-9)
    assert chi2_2dof_quantile(0.95) == pytest.approx(5.991464547, rel=1e-8)
    assert chi2_2dof_quantile(0.68) == pytest.approx(2.278869, rel=1e-5)


def test_ellipses_of_gaussian_errors_hit_their_nominal_level():
    rng = np.random.default_rng(9)
    n = 40_000
    rho = _rho(xl=0.7, xy=-0.4)
    sd = rng.uniform(0.1, 2.0, (n, 5))
    err = rng.multivariate_normal(np.zeros(5), rho, n) * sd
    cov = sd[:, :, None] * rho[None] * sd[:, None, :]
    got = ellipse_coverage(err, cov, (0.5, 0.68, 0.95))
    for lvl in ("0.5", "0.68", "0.95"):
        for pair in ("x,y", "x,l"):
            assert got[lvl][pair] == pytest.approx(float(lvl), abs=0.01), (lvl, pair)
    # without the correlation the (x, l) ellipse is the wrong shape and misses its level
    diag = sd[:, :, None] ** 2 * np.eye(5)[None]
    assert abs(ellipse_coverage(err, diag, (0.68,))["0.68"]["x,l"] - 0.68) > 0.03


def test_a_fitted_set_covers_held_out_cars_with_its_ellipses():
    rho = _rho(xl=0.7)
    cs = CalibratorSet("temperature").fit(correlated_samples(3000, rho, seed=10))
    ev = cs.evaluate(correlated_samples(6000, rho, seed=11))
    for lvl in ("0.68", "0.95"):
        for pair in ("x,y", "x,l"):
            assert ev["ellipse_coverage"][lvl][pair] == pytest.approx(float(lvl), abs=0.025), (lvl, pair)
    assert ev["correlation"]["source"] == "fitted"
    assert ev["correlation"]["fitted"]["x,l"] == pytest.approx(0.7, abs=0.05)
    assert ev["correlation"]["observed"]["x,l"] == pytest.approx(0.7, abs=0.05)
    # the marginal coverages are still there, beside the ellipses
    assert ev["coverage"]["0.95"]["dx"] == pytest.approx(0.95, abs=0.02)
    ind = ev["ellipse_coverage_independent"]["0.68"]["x,l"]
    assert abs(ind - 0.68) > abs(ev["ellipse_coverage"]["0.68"]["x,l"] - 0.68)


def test_a_biased_domain_is_covered_about_the_served_box():
    """An isotonic map recentres a biased regressor (cars longer than predicted); the covariance is
    about the box the service serves, so it holds the bias too (CalibratorSet.second_moment)."""
    rho = _rho(xl=0.5)
    fit = correlated_samples(3000, rho, seed=12, l_bias=0.6)
    held = correlated_samples(6000, rho, seed=13, l_bias=0.6)
    cs = CalibratorSet("isotonic").fit(fit)
    off = cs.centre_offsets()
    assert off[5] > 0.5 and abs(off[2]) < 0.1  # log_l recentred, dx not
    ev = cs.evaluate(held)
    for lvl in ("0.68", "0.95"):
        # a shifted Gaussian is not an ellipse about the box: close to the level, not on it
        assert ev["ellipse_coverage"][lvl]["x,l"] == pytest.approx(float(lvl), abs=0.025), lvl
    # the centred variance alone would not cover the biased lengths
    cal = cs.calibrated_variance(held.variance, held.reg_distance)
    sd = metric_sd(held.mean, cal, cs.heading_.scale_)
    only_var = sd[:, :, None] * cs.correlation_.matrix_[None] * sd[:, None, :]
    err = metric_errors(held.mean, held.target)
    short = ellipse_coverage(err, only_var)
    assert short["0.68"]["x,l"] < 0.63 and short["0.95"]["x,l"] < 0.93


# -- serving, serialization, old files ---------------------------------------------------------------------


def test_the_covariance_is_the_calibrated_variances_by_the_delta_method():
    s = correlated_samples(500, _rho(), seed=14)
    cs = CalibratorSet("temperature").fit(s)
    iv = compute_intervals(s.mean[:20], s.variance[:20], np.zeros((20, 2)), cs)
    cov = iv.covariance
    v = iv.variance
    np.testing.assert_allclose(cov[:, X, X], v[:, 2])
    np.testing.assert_allclose(cov[:, Y, Y], v[:, 3])
    np.testing.assert_allclose(cov[:, L, L], np.exp(s.mean[:20, 5]) ** 2 * v[:, 5])
    np.testing.assert_allclose(cov[:, W, W], np.exp(s.mean[:20, 4]) ** 2 * v[:, 4])
    c, sn = s.mean[:20, 0], s.mean[:20, 1]
    r2 = c * c + sn * sn
    yaw_var = (c * c * v[:, 1] + sn * sn * v[:, 0]) / r2**2 * cs.heading_.scale_**2
    np.testing.assert_allclose(cov[:, YAW, YAW], yaw_var)
    rho = cs.correlation_.matrix_[X, L]
    np.testing.assert_allclose(cov[:, X, L], rho * np.sqrt(cov[:, X, X] * cov[:, L, L]))
    np.testing.assert_allclose(cs.covariance(s.mean[:20], s.variance[:20]), cov)


def test_correlations_round_trip_through_the_calibrator_file():
    cs = CalibratorSet("auto").fit(correlated_samples(600, _rho(), seed=15))
    doc = json.loads(cs.to_json())
    assert doc["correlation"]["variables"] == list(VARIABLES)
    back = CalibratorSet.from_json(cs.to_json())
    np.testing.assert_array_equal(back.correlation_.matrix_, cs.correlation_.matrix_)
    np.testing.assert_array_equal(back.correlation_.n_pairs_, cs.correlation_.n_pairs_)
    assert back.correlation_.source_ == "fitted"
    s = correlated_samples(50, np.eye(5), seed=16)
    np.testing.assert_array_equal(back.covariance(s.mean, s.variance), cs.covariance(s.mean, s.variance))


def _zero_check(cs: CalibratorSet, why: str) -> None:
    corr = cs.correlation_
    assert not corr.fitted and corr.source_.startswith("zero:") and why in corr.source_
    np.testing.assert_array_equal(corr.matrix_, np.eye(5))
    s = correlated_samples(30, np.eye(5), seed=17)
    cov = cs.covariance(s.mean, s.variance)
    off = cov * (1 - np.eye(5))[None]
    assert np.all(off == 0) and np.all(np.diagonal(cov, axis1=1, axis2=2) > 0)


def test_old_and_malformed_files_load_with_zero_correlation():
    cs = CalibratorSet("temperature").fit(correlated_samples(300, _rho(), seed=18))
    doc = cs.to_dict()
    old = {k: v for k, v in doc.items() if k != "correlation"}
    _zero_check(CalibratorSet.from_dict(old), "written before")
    bad_blocks = {
        "not an object": [1, 2],
        "variables": {**doc["correlation"], "variables": ["x", "y"]},
        "5 x 5": {**doc["correlation"], "matrix": [[1.0, 0.0], [0.0, 1.0]]},
        "symmetric": {
            **doc["correlation"],
            "matrix": (np.eye(5) + np.triu(np.full((5, 5), 0.3), 1)).tolist(),
        },
        "numbers": {**doc["correlation"], "matrix": "identity"},
        "positive definite": {**doc["correlation"], "matrix": clip_to_floor(np.eye(5), 0.0).tolist()},
        "[-1, 1]": {**doc["correlation"], "matrix": (np.eye(5) + 1.5 * (1 - np.eye(5))).tolist()},
    }
    not_pd = np.eye(5)
    not_pd[X, Y] = not_pd[Y, X] = not_pd[X, L] = not_pd[L, X] = 0.95
    not_pd[Y, L] = not_pd[L, Y] = -0.95
    bad_blocks["positive definite"] = {**doc["correlation"], "matrix": not_pd.tolist()}
    for why, block in bad_blocks.items():
        got = CalibratorSet.from_dict({**doc, "correlation": block})
        _zero_check(got, "ignored")
        assert why in got.correlation_.source_ or why == "not an object", (why, got.correlation_.source_)
    # a zero block read back stays zero and says why
    again = CalibratorSet.from_json(CalibratorSet.from_dict(old).to_json())
    _zero_check(again, "written before")


def test_identity_and_combined_sets():
    _zero_check(CalibratorSet.identity(), "uncalibrated")
    s = correlated_samples(300, _rho(), seed=19)
    _zero_check(CalibratorSet("identity").fit(s), "identity")
    cur = CalibratorSet("temperature").fit(correlated_samples(300, np.eye(5), seed=20))
    new = CalibratorSet("temperature").fit(s)
    parts = ("score", "cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l")
    only_score = CalibratorSet.combine(cur, new, {p: p == "score" for p in parts})
    np.testing.assert_array_equal(only_score.correlation_.matrix_, cur.correlation_.matrix_)
    with_dx = CalibratorSet.combine(cur, new, {p: p in ("score", "dx") for p in parts})
    np.testing.assert_array_equal(with_dx.correlation_.matrix_, new.correlation_.matrix_)


def test_pairwise_correlation_is_about_zero_and_skips_missing_rows():
    z = np.array([[1.0, 1.0], [2.0, 2.0], [np.nan, -5.0], [1.0, 1.0]])
    r, n = pairwise_correlation(z)
    assert r[0, 1] == pytest.approx(1.0) and n[0, 1] == 3 and n[1, 1] == 4
    r, _ = pairwise_correlation(np.array([[1.0, 1.0], [1.0, -1.0]]))
    assert r[0, 1] == pytest.approx(0.0)
    assert ErrorCorrelation.load(None).source_.startswith("zero:")


def test_a_heading_with_no_direction_is_skipped_by_the_correlations_without_a_warning():
    """Both yaw regressors' means at zero give the yaw no standard deviation: its normalised errors are
    NaN (not inf, and no divide-by-zero warning), so the fitted correlations leave that column out."""
    import warnings

    from calibrators.covariance import ErrorCorrelation, normalised_errors

    np.testing.assert_array_equal(
        normalised_errors(np.array([[1.0, 2.0, 3.0]]), np.array([[2.0, 0.0, np.inf]])),
        np.array([[0.5, np.nan, np.nan]]),
    )
    rng = np.random.default_rng(3)
    n = 200
    mean = rng.normal(0, 0.1, (n, 6))
    mean[:, :2] = 0.0  # cos and sin of the heading: no direction
    target = mean + rng.normal(0, 0.2, (n, 6))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        corr = ErrorCorrelation().fit(mean, np.full((n, 6), 0.04), target)
    assert np.all(np.isfinite(corr.matrix_))
    assert corr.n_pairs_[0, 4] == 0 and corr.n_pairs_[0, 1] == n  # yaw pairs got no samples
