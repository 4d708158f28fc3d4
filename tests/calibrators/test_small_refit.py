"""Small-n refits (the paper's 1 %): Platt / beta / centred isotonic scores, the shift-and-scale regressor
maps, smoothed and shrunk PIT maps, on simulated data of a shifted domain with known truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.special import expit, logit, ndtr

from calibrators import CalibrationSamples, CalibratorSet, RegressorCalibrator
from calibrators.methods import METHODS, SHRINK, auto_candidates
from calibrators.regression import shift_scale_fit, smoothed_ecdf_knots
from calibrators.score import (
    BetaScoreCalibrator,
    CentredIsotonicScoreCalibrator,
    IsotonicScoreCalibrator,
    PlattScoreCalibrator,
    score_calibrator_from_dict,
)
from calibrators.validation import CalibratorFormatError
from detector.codec import N_REG

# per regressor: the new domain's shift and spread of the standardised residual, like nuscenes32's
# (benchmarks/one_percent.py: log_w +1.9 sd, log_l +1.5, dx +1.1; spreads 0.7 to 1.3)
SHIFT = np.array([0.1, 0.3, 1.1, 0.05, 1.9, 1.5])
SPREAD = np.array([0.8, 1.1, 1.3, 1.25, 0.7, 0.95])


def _shifted_domain(n_cls: int, n_reg: int, seed: int) -> CalibrationSamples:
    """Overconfident scores (true P(correct) = sigmoid(2.7 logit(s) - 3.3), nuscenes32's Platt fit) and
    regressors whose standardised residual is N(SHIFT, SPREAD^2) with 3 % wild outliers."""
    rng = np.random.default_rng(seed)
    s = rng.beta(2.0, 2.0, n_cls)
    correct = rng.random(n_cls) < expit(2.7 * logit(s) - 3.3)
    mean = rng.normal(0, 1, (n_reg, N_REG))
    sigma = rng.uniform(0.05, 0.5, (n_reg, N_REG))
    z = SHIFT + SPREAD * rng.standard_normal((n_reg, N_REG))
    wild = rng.random((n_reg, N_REG)) < 0.03
    z[wild] = rng.normal(0, 8, wild.sum())
    dist = rng.uniform(0, 70, n_reg)
    return CalibrationSamples(
        s, correct, rng.uniform(0, 70, n_cls), mean, sigma**2, mean + z * sigma, dist, np.zeros((n_reg, 2))
    )


def _table(method: str, fit: CalibrationSamples, held: CalibrationSamples) -> dict[str, float]:
    return CalibratorSet(method).fit(fit).evaluate(held)["table"]


def test_a_one_percent_sized_refit_of_a_shifted_domain_reaches_ece_002():
    """240 matched boxes and 600 scored detections, as in a 20-frame nuscenes32 draw: the shift-and-scale
    maps, then a smoothed PIT map shrunk towards them, stay under 0.02 avg ECE on held-out data; plain
    isotonic pays the sampling noise of a step map, temperature scaling cannot move the bias at all."""
    held = _shifted_domain(20000, 20000, 999)
    got: dict[str, list[float]] = {m: [] for m in ("affine+smoothed-isotonic", "isotonic", "temperature")}
    cls: dict[str, list[float]] = {m: [] for m in got}
    for seed in range(6):
        fit = _shifted_domain(600, 240, seed)
        for m in got:
            t = _table(m, fit, held)
            got[m].append(t["avg"])
            cls[m].append(t["cls"])
    mean = {m: float(np.mean(v)) for m, v in got.items()}
    assert mean["affine+smoothed-isotonic"] <= 0.02, mean
    assert mean["affine+smoothed-isotonic"] < mean["isotonic"] - 0.002, mean
    assert mean["temperature"] > 0.1, mean  # a scale alone leaves the shift in place
    assert np.mean(cls["affine+smoothed-isotonic"]) < np.mean(cls["isotonic"])  # Platt vs isotonic score


def test_shift_scale_fit_recovers_location_and_spread_despite_wild_residuals():
    rng = np.random.default_rng(0)
    z = 1.9 + 0.7 * rng.standard_normal(4000)
    z[:120] = rng.normal(0, 30, 120)  # 3 % wild: the mean and sd would be far off
    b, s = shift_scale_fit(z)
    assert b == pytest.approx(1.9, abs=0.05) and s == pytest.approx(0.7, abs=0.05)
    assert abs(z.mean() - 1.9) > 0.1 or abs(z.std() - 0.7) > 1.0
    b2, s2 = shift_scale_fit(np.array([1.0, 3.0]))  # two points: the CDF passes through both positions
    assert ndtr((1.0 - b2) / s2) == pytest.approx(0.25, abs=1e-6)
    assert ndtr((3.0 - b2) / s2) == pytest.approx(0.75, abs=1e-6)


@pytest.mark.parametrize(
    "method", ["affine", "affine+isotonic", "smoothed-isotonic", "affine+smoothed-isotonic"]
)
def test_shifted_maps_round_trip_and_are_not_centred_gaussians(method):
    rng = np.random.default_rng(1)
    m, v = rng.normal(0, 1, 300), rng.uniform(0.01, 0.3, 300)
    y = m + np.sqrt(v) * (1.5 + 0.8 * rng.standard_normal(300))
    cal = RegressorCalibrator(method).fit(m, v, y)
    assert cal.shift_ == pytest.approx(1.5, abs=0.2) and not cal.gaussian
    again = RegressorCalibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_allclose(again.cdf(m, v, y), cal.cdf(m, v, y))
    for level in (0.1, 0.5, 0.9):
        q = cal.ppf(m[:20], v[:20], level)
        np.testing.assert_allclose(cal.cdf(m[:20], v[:20], q), level, atol=2e-3)
    u = cal.cdf(m, v, y)
    assert abs(np.mean(u <= 0.5) - 0.5) < 0.06  # the calibrated median follows the shift
    d = cal.to_dict()
    d.pop("shift")
    with pytest.raises(CalibratorFormatError, match="shift"):
        RegressorCalibrator.from_dict(d)


def test_shrunk_pit_map_lies_between_the_raw_map_and_the_identity():
    rng = np.random.default_rng(2)
    m, v = np.zeros(120), np.ones(120)
    y = 0.9 * rng.standard_normal(120) + 0.2
    raw = RegressorCalibrator("temperature+isotonic").fit(m, v, y)
    shrunk = RegressorCalibrator("temperature+shrunk-isotonic").fit(m, v, y)
    assert shrunk.scale_ == raw.scale_
    u = np.linspace(0.01, 0.99, 99)
    w = 120 / (120 + SHRINK)
    np.testing.assert_allclose(shrunk._g(u), w * raw._g(u) + (1 - w) * u, atol=1e-12)


def test_smoothed_ecdf_is_a_monotone_map_close_to_the_ecdf():
    rng = np.random.default_rng(3)
    t = rng.standard_normal(500)
    u, g = smoothed_ecdf_knots(t)
    assert u[0] == g[0] == 0 and u[-1] == g[-1] == 1 and np.all(np.diff(u) > 0) and np.all(np.diff(g) >= 0)
    at = ndtr(np.sort(t))
    ecdf = (np.arange(500) + 1) / 500
    assert np.max(np.abs(np.interp(at, u, g) - ecdf)) < 0.05


def test_logistic_score_maps_recover_their_parameters_and_stay_monotone():
    rng = np.random.default_rng(4)
    s = rng.uniform(0.01, 0.99, 20000)
    c = rng.random(20000) < expit(2.7 * logit(s) - 3.3)
    platt = PlattScoreCalibrator().fit(s, c)
    assert platt.a_ == pytest.approx(2.7, rel=0.06) and platt.c_ == pytest.approx(-3.3, rel=0.06)
    c2 = rng.random(20000) < expit(2.0 * np.log(s) + 0.5 * np.log1p(-s) * -1 + 0.3)
    beta = BetaScoreCalibrator().fit(s, c2)
    assert beta.a_ == pytest.approx(2.0, rel=0.1) and beta.b_ == pytest.approx(0.5, abs=0.1)
    # an anti-correlated fit set: the slope is held at 0, never negative (the map stays monotone)
    anti = PlattScoreCalibrator().fit(s[:500], s[:500] < 0.3)
    grid = np.linspace(0, 1, 101)
    assert anti.a_ == 0 and np.all(np.diff(anti.transform(grid)) >= 0)
    for cal in (platt, beta, anti):
        again = score_calibrator_from_dict(json.loads(json.dumps(cal.to_dict())))
        np.testing.assert_allclose(again.transform(grid), cal.transform(grid))
    with pytest.raises(CalibratorFormatError, match="non-negative"):
        score_calibrator_from_dict({"method": "beta", "a": -1.0, "b": 0.5, "c": 0.0})


def test_centred_isotonic_interpolates_between_run_centres():
    s = np.array([0.1, 0.2, 0.3, 0.4, 0.6, 0.7, 0.8, 0.9])
    c = np.array([0, 0, 1, 0, 1, 0, 1, 1], dtype=float)
    iso = IsotonicScoreCalibrator().fit(s, c)
    cir = CentredIsotonicScoreCalibrator().fit(s, c)
    grid = np.linspace(0, 1, 201)
    assert np.all(np.diff(cir.transform(grid)) >= 0)
    # runs of the isotonic fit: {0.1, 0.2} -> 0, {0.3 ... 0.7} -> 0.5, {0.8, 0.9} -> 1; centres 0.15, 0.5, 0.85
    assert cir.transform(np.array([0.15, 0.5, 0.85])) == pytest.approx([0.0, 0.5, 1.0])
    assert cir.transform(np.array([0.325]))[0] == pytest.approx(0.25)  # halfway between two run centres
    assert iso.transform(np.array([0.325]))[0] == pytest.approx(0.5)  # the step map is already at 0.5
    assert score_calibrator_from_dict(cir.to_dict()).method == "centred-isotonic"


def test_auto_compares_the_new_methods_and_every_one_fits_a_small_batch():
    assert {"affine", "beta", "smoothed-isotonic"} <= set(auto_candidates("score"))
    assert {"affine", "affine+isotonic", "affine+smoothed-isotonic"} <= set(auto_candidates("regressor"))
    fit = _shifted_domain(300, 120, 7)
    for name, spec in METHODS.items():
        cs = CalibratorSet(name).fit(fit)
        assert cs.score_.method == spec.score.method
        again = CalibratorSet.from_json(cs.to_json())
        assert again.chosen_ == cs.chosen_  # the registry names the fit chose, as the fit reported them
        assert again.score_.method == spec.score.method  # the score's map still names itself
        np.testing.assert_allclose(
            again.pit(fit.mean, fit.variance, fit.target), cs.pit(fit.mean, fit.variance, fit.target)
        )


def test_auto_chooses_by_proper_scores_and_reaches_ece_002_at_one_percent():
    """``auto`` cross-validates on the batch by log-loss (score) and CRPS (regressors). By the binned ECE
    of a fold's ~120 scores it took the step map of isotonic regression for the score (fewer bins
    filled, a small-sample ECE biased low); by log-loss it takes a two-parameter map for this Platt-type
    shift, and its held-out avg ECE is that of the recommended method, within 0.02."""
    held = _shifted_domain(20000, 20000, 999)
    auto, best, score_choice = [], [], []
    for seed in range(6):
        fit = _shifted_domain(600, 240, seed)
        cs = CalibratorSet("auto").fit(fit)
        score_choice.append(cs.chosen_["score"])
        auto.append(cs.evaluate(held)["table"]["avg"])
        best.append(_table("affine+smoothed-isotonic", fit, held)["avg"])
    assert sum(c in ("affine", "beta") for c in score_choice) >= 5, score_choice
    assert np.mean(auto) <= 0.02, auto
    assert np.mean(auto) < np.mean(best) + 0.001, (auto, best)


def test_log_loss_and_quantile_crps_are_the_proper_rules_they_claim():
    from scipy.stats import norm

    from calibrators.metrics import CRPS_LEVELS, LOG_LOSS_EPS, log_loss, quantile_crps

    np.testing.assert_allclose(log_loss(np.array([0.8, 0.8]), np.array([1, 0])), -np.log([0.8, 0.2]))
    assert log_loss(np.array([0.0]), np.array([1]))[0] == pytest.approx(-np.log(LOG_LOSS_EPS))
    # a standard normal's CRPS in closed form (Gneiting & Raftery 2007) against the quantile form
    y = np.array([-2.5, -0.3, 0.0, 1.0, 4.0])
    exact = y * (2 * ndtr(y) - 1) + 2 * norm.pdf(y) - 1 / np.sqrt(np.pi)
    q = np.broadcast_to(norm.ppf(CRPS_LEVELS)[:, None], (len(CRPS_LEVELS), len(y)))
    np.testing.assert_allclose(quantile_crps(y, q), exact, atol=3e-3)
    # proper: the true distribution scores best in expectation, a too-narrow or shifted one worse
    z = np.random.default_rng(4).standard_normal(4000)
    base = norm.ppf(CRPS_LEVELS)[:, None]
    right = quantile_crps(z, np.broadcast_to(base, (len(CRPS_LEVELS), len(z)))).mean()
    for wrong in (0.5 * base, base + 0.5, 2.0 * base):
        assert quantile_crps(z, np.broadcast_to(wrong, (len(CRPS_LEVELS), len(z)))).mean() > right + 0.01
    with pytest.raises(ValueError, match="shape"):
        quantile_crps(y, q[:10])


def test_each_fitted_map_names_its_distribution():
    """What /v1/detect serves as ``distribution``: a pure shift-and-scale map is a Gaussian moved off the
    mean (its intervals are centred on mean + shift sd), not an isotonic reshape; a scale alone is the
    plain Gaussian; a PIT map (smoothed or not) reshapes it; conformal is its own table."""
    from calibrators.calset import _regressor_for
    from calibrators.regression import DISTRIBUTIONS

    rng = np.random.default_rng(5)
    m, v = rng.normal(0, 1, 400), rng.uniform(0.01, 0.3, 400)
    y = m + np.sqrt(v) * (1.5 + 0.8 * rng.standard_normal(400))
    want = {
        "identity": "gaussian",
        "temperature": "gaussian",
        "affine": "gaussian (shifted)",
        "isotonic": "non-gaussian (isotonic)",
        "smoothed-isotonic": "non-gaussian (isotonic)",
        "affine+smoothed-isotonic": "non-gaussian (isotonic)",
        "conformal": "non-gaussian (conformal)",
    }
    for name, label in want.items():
        cal = _regressor_for(name).fit(m, v, y)
        assert cal.distribution == label and label in DISTRIBUTIONS, (name, cal.distribution)
        assert cal.gaussian == (label == "gaussian")
    aff = RegressorCalibrator("affine").fit(m, v, y)
    lo, hi = aff.interval(m, v, 0.9)
    np.testing.assert_allclose((lo + hi) / 2, m + aff.shift_ * np.sqrt(v), atol=1e-9)
    np.testing.assert_allclose(aff.calibrated_variance(v), v * aff.scale_**2)
    assert RegressorCalibrator.from_dict(aff.to_dict()).distribution == "gaussian (shifted)"


# --- the conformal guard on the 95 % interval ----------------------------------------------------------

GUARDED = "affine+smoothed-isotonic+conformal"


def _heavy_tailed(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predictions N(0, 1) of a target whose residual is 0.8 t(3) + 0.2: shifted and heavy-tailed."""
    y = 0.8 * rng.standard_t(3, n) + 0.2
    return np.zeros(n), np.ones(n), y


def test_the_guard_leaves_pit_values_within_005_095_and_so_the_ece_unchanged():
    from calibrators.metrics import pit_ece

    rng = np.random.default_rng(5)
    m, v, y = _heavy_tailed(60, rng)
    mh, vh, yh = _heavy_tailed(4000, rng)
    plain = RegressorCalibrator("affine+smoothed-isotonic").fit(m, v, y)
    guarded = RegressorCalibrator(GUARDED).fit(m, v, y)
    assert guarded.guard_level_ > 0.95  # this batch's map is too narrow in the tails
    p0, p1 = plain.cdf(mh, vh, yh), guarded.cdf(mh, vh, yh)
    body = (p0 >= 0.05) & (p0 <= 0.95)
    np.testing.assert_allclose(p1[body], p0[body], atol=1e-12)
    assert pit_ece(p1) == pytest.approx(pit_ece(p0), abs=1e-12)
    lo0, hi0 = plain.interval(mh[:1], vh[:1], 0.95)
    lo1, hi1 = guarded.interval(mh[:1], vh[:1], 0.95)
    assert lo1[0] < lo0[0] and hi1[0] > hi0[0]
    # the guarded 95 % interval is the plain map's central guard_level_ interval
    lo_w, hi_w = plain.interval(mh[:1], vh[:1], guarded.guard_level_)
    assert (lo1[0], hi1[0]) == pytest.approx((lo_w[0], hi_w[0]), rel=1e-6)
    # from GUARD_TOP up the map is its own again: a larger batch's 99 % interval is the unguarded one
    m3, v3, y3 = _heavy_tailed(300, rng)
    plain3 = RegressorCalibrator("affine+smoothed-isotonic").fit(m3, v3, y3)
    guarded3 = RegressorCalibrator(GUARDED).fit(m3, v3, y3)
    assert 0.95 < guarded3.guard_level_ < 0.99
    np.testing.assert_allclose(guarded3.interval(mh[:1], vh[:1], 0.99), plain3.interval(mh[:1], vh[:1], 0.99))
    lo3, hi3 = guarded3.interval(mh[:1], vh[:1], 0.95)
    assert hi3[0] - lo3[0] > np.subtract(*plain3.interval(mh[:1], vh[:1], 0.95)[::-1])[0]
    doc = json.loads(json.dumps(guarded.to_dict()))
    again = RegressorCalibrator.from_dict(doc)
    np.testing.assert_allclose(again.cdf(mh, vh, yh), p1)
    assert again.guard_level_ == doc["guard_level"] == guarded.guard_level_
    for bad in (0.5, 1.0, "x", None):  # the stored level is checked like every other field
        with pytest.raises(CalibratorFormatError, match="guard_level"):
            RegressorCalibrator.from_dict({**doc, "guard_level": bad})
    with pytest.raises(CalibratorFormatError, match="guard_level"):
        RegressorCalibrator.from_dict({**plain.to_dict(), "guard_level": 0.97})


def test_the_guard_brings_95_coverage_back_on_small_heavy_tailed_batches():
    """Unguarded, a 40-sample map under-covers t(3) residuals (~0.89); split conformal's level gives at
    least 0.95 on average over batches, and not the 0.99+ of an interval that says nothing."""
    rng = np.random.default_rng(11)
    cover: dict[str, list[float]] = {"affine+smoothed-isotonic": [], GUARDED: []}
    for _ in range(60):
        m, v, y = _heavy_tailed(40, rng)
        mh, vh, yh = _heavy_tailed(2000, rng)
        for name, out in cover.items():
            lo, hi = RegressorCalibrator(name).fit(m, v, y).interval(mh, vh, 0.95)
            out.append(float(np.mean((yh >= lo) & (yh <= hi))))
    assert np.mean(cover["affine+smoothed-isotonic"]) < 0.92, cover
    assert 0.95 <= np.mean(cover[GUARDED]) <= 0.985, cover


def test_auto_takes_the_guarded_map_for_heavy_tails_from_100_samples():
    """From 100 samples ``auto`` compares every map by CRPS, the guarded one too: on t(3) residuals it
    takes the guarded map for most regressors, and its 95 % intervals cover held-out residuals better
    than the unguarded map of the same batch, without reaching an interval that says nothing."""
    rng = np.random.default_rng(12)
    chosen, cover_auto, cover_plain = [], [], []
    for _ in range(2):
        n = 300
        mean, var = np.zeros((n, N_REG)), np.ones((n, N_REG))
        target = 0.8 * rng.standard_t(3, (n, N_REG)) + 0.2
        s = rng.uniform(0, 1, n)
        fit = CalibrationSamples(
            s,
            rng.random(n) < s,
            rng.uniform(0, 70, n),
            mean,
            var,
            target,
            rng.uniform(0, 70, n),
            np.zeros((n, 2)),
        )
        cs = CalibratorSet("auto").fit(fit)
        chosen += [cs.chosen_[name] for name in cs.regressors_]
        mh, vh, yh = _heavy_tailed(4000, rng)
        for k, reg in enumerate(cs.regressors_.values()):  # each against the plain map of its column
            plain = RegressorCalibrator("affine+smoothed-isotonic").fit(mean[:, k], var[:, k], target[:, k])
            for cal, out in ((reg, cover_auto), (plain, cover_plain)):
                lo, hi = cal.interval(mh, vh, 0.95)
                out.append(float(np.mean((yh >= lo) & (yh <= hi))))
    assert chosen.count(GUARDED) >= 8, chosen  # of 12
    assert np.mean(cover_auto) > np.mean(cover_plain) + 0.01, (cover_auto, cover_plain)
    assert 0.94 <= np.mean(cover_auto) <= 0.98, cover_auto


def test_the_guard_takes_the_widest_score_when_no_rank_bounds_the_level():
    """12 samples: ceil(13 x 0.95) = 13 > 12, so no order statistic bounds a 95 % interval; the guard
    takes the widest cross-fitted score (on average 12 / 13 coverage), not an interval that says nothing
    (the map's 1 - 1e-6 one, which covered 0.99 of these batches): over 60 heavy-tailed batches the
    held-out coverage averages 0.92-0.975 (0.947 here), and every interval is finite."""

    rng = np.random.default_rng(2)
    cover = []
    for _ in range(60):
        m, v, y = _heavy_tailed(12, rng)
        mh, vh, yh = _heavy_tailed(2000, rng)
        c = RegressorCalibrator(GUARDED).fit(m, v, y)
        assert 0.95 <= c.guard_level_ <= 1.0 - 1e-6
        lo, hi = c.interval(mh, vh, 0.95)
        assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
        cover.append(float(np.mean((yh >= lo) & (yh <= hi))))
    assert 0.92 <= np.mean(cover) <= 0.975, np.mean(cover)


def test_the_guard_is_finite_from_two_samples_per_fold():
    from calibrators.regression import GUARD_EDGE

    rng = np.random.default_rng(4)
    y = 0.5 * rng.standard_normal(10)  # light tails: the widest cross-fitted score stays off the edge
    c = RegressorCalibrator(GUARDED).fit(np.zeros(10), np.ones(10), y)
    assert 0.95 <= c.guard_level_ < 1.0 - GUARD_EDGE


def test_the_guard_widens_to_its_edge_below_two_samples_per_fold():
    from calibrators.regression import GUARD_EDGE

    rng = np.random.default_rng(2)
    m, v, y = _heavy_tailed(9, rng)  # 9 < 2 x 5 folds: no cross-fitted scores
    c = RegressorCalibrator(GUARDED).fit(m, v, y)
    assert c.guard_level_ == 1.0 - GUARD_EDGE
    lo, hi = c.interval(m[:1], v[:1], 0.95)
    lo0, hi0 = RegressorCalibrator("affine+smoothed-isotonic").fit(m, v, y).interval(m[:1], v[:1], 0.95)
    assert np.isfinite(lo[0]) and np.isfinite(hi[0]) and hi[0] - lo[0] > 2.0 * (hi0[0] - lo0[0])
    assert np.isfinite(c.calibrated_variance(v[:1])[0])


def test_widen_central_level_is_the_composition_of_the_two_maps():
    from calibrators.regression import GUARD_KNEE, GUARD_TOP, widen_central_level

    rng = np.random.default_rng(4)
    u = np.r_[0.0, np.sort(rng.random(30)), 1.0]
    g = np.r_[0.0, np.sort(rng.random(30)), 1.0]
    wide, level = 0.985, 0.95
    u2, g2 = widen_central_level(u, g, wide, level)
    assert np.all(np.diff(u2) >= 0) and np.all(np.diff(g2) >= 0) and g2[0] == 0 and g2[-1] == 1
    grid = np.linspace(0, 1, 5001)
    a = np.abs(2 * np.interp(grid, u, g) - 1)
    top = max(GUARD_TOP, (1 + wide) / 2)
    c = np.interp(a, [0, GUARD_KNEE, wide, top, 1], [0, GUARD_KNEE, level, top, 1])
    expect = 0.5 + 0.5 * np.sign(np.interp(grid, u, g) - 0.5) * c
    np.testing.assert_allclose(np.interp(grid, u2, g2), expect, atol=1e-12)
    with pytest.raises(ValueError, match="guard"):
        widen_central_level(u, g, 0.9, 0.95)  # narrower than the level: not a guard


def test_auto_does_not_depend_on_the_order_of_its_samples():
    """The same samples in another order (frames posted in another order, or the service's shuffle)
    give auto the same cross-validated scores, so the same choices: its folds are drawn over the samples
    sorted by value, not over their positions."""
    from calibrators.calset import _cv_reg_crps, _cv_score_logloss

    rng = np.random.default_rng(21)
    n_cls, n_reg = 400, 150
    s = rng.uniform(0, 1, n_cls)
    correct = rng.random(n_cls) < s**1.5
    mean = rng.normal(0, 0.3, (n_reg, N_REG))
    var = rng.uniform(0.05, 0.5, (n_reg, N_REG))
    target = mean + 0.9 * rng.standard_t(4, (n_reg, N_REG)) * np.sqrt(var) + 0.1
    dist = rng.uniform(0, 70, n_reg)
    a = CalibrationSamples(
        s, correct, rng.uniform(0, 70, n_cls), mean, var, target, dist, np.zeros((n_reg, 2))
    )
    pc, pr = rng.permutation(n_cls), rng.permutation(n_reg)
    b = CalibrationSamples(
        a.scores[pc],
        a.correct[pc],
        a.cls_distance[pc],
        a.mean[pr],
        a.variance[pr],
        a.target[pr],
        a.reg_distance[pr],
        a.reg_pixel[pr],
    )
    c = a.correct.astype(np.float64)
    for meth in ("affine", "isotonic"):
        assert _cv_score_logloss(a.scores, c, meth, 5, 0) == pytest.approx(
            _cv_score_logloss(b.scores, c[pc], meth, 5, 0), rel=1e-12
        )
    for meth in ("temperature", "affine+smoothed-isotonic"):
        k = 2
        got = _cv_reg_crps(b.mean[:, k], b.variance[:, k], b.target[:, k], b.reg_distance, meth, 5, 0)
        want = _cv_reg_crps(a.mean[:, k], a.variance[:, k], a.target[:, k], a.reg_distance, meth, 5, 0)
        assert got == pytest.approx(want, rel=1e-12)
    fa, fb = CalibratorSet("auto").fit(a), CalibratorSet("auto").fit(b)
    assert fa.chosen_ == fb.chosen_
    held = CalibrationSamples(
        s, correct, a.cls_distance, mean + 0.01, var, target, dist, np.zeros((n_reg, 2))
    )
    ta, tb = fa.evaluate(held)["table"], fb.evaluate(held)["table"]
    assert ta == pytest.approx(tb, rel=1e-9, abs=1e-12)
