"""calibrators/: metrics, recalibrators, intervals, serialization (property tests with hypothesis)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from calibrators import (
    CalibrationSamples,
    CalibratorFormatError,
    CalibratorSet,
    IsotonicScoreCalibrator,
    RegressorCalibrator,
    TemperatureScoreCalibrator,
    classification_ece,
    compute_intervals,
    gaussian_nll,
    gaussian_pit,
    interval_coverage,
    pit_ece,
    regression_ece,
    reliability_curve,
    temperature_closed_form,
)
from calibrators.calset import MIN_ISOTONIC, PARTS, TABLE_COLUMN
from calibrators.methods import AUTO_FALLBACK, RECOMMENDED, auto_candidates
from calibrators.regression import _U_EPS
from calibrators.synthetic import miscalibrated_samples
from detector.codec import REGRESSORS


def _gauss(n, seed, factor=1.0):
    rng = np.random.default_rng(seed)
    mean = rng.normal(0, 3, n)
    sigma = rng.uniform(0.1, 2.0, n)
    target = mean + sigma * rng.standard_normal(n)
    return mean, (sigma / factor) ** 2, target


# -- metrics -----------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_calibrated_gaussians_have_small_ece_and_nominal_coverage(seed):
    m, v, y = _gauss(4000, seed)
    assert regression_ece(m, v, y) < 0.03
    u = gaussian_pit(m, v, y)
    assert abs(interval_coverage(u, 0.9) - 0.9) < 0.03
    assert abs(interval_coverage(u, 0.5) - 0.5) < 0.04


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_sigma_too_small_by_two_is_found_as_variance_factor_four(seed):
    m, v, y = _gauss(5000, seed, factor=2.0)
    assert regression_ece(m, v, y) > 0.08  # theory: mean |p - Phi(2 Phi^-1(p))| = 0.100
    t = temperature_closed_form(m, v, y)
    assert 1 / t == pytest.approx(4.0, rel=0.1)
    cal = RegressorCalibrator("temperature").fit(m, v, y)
    assert cal.calibrated_variance(v) / v == pytest.approx(np.full(len(v), 1 / t))
    assert pit_ece(cal.cdf(m, v, y)) < 0.03


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.3, 3.0))
def test_closed_form_temperature_is_the_nll_minimum(seed, factor):
    m, v, y = _gauss(500, seed, factor)
    t_closed = temperature_closed_form(m, v, y)
    res = minimize_scalar(
        lambda lt: gaussian_nll(m, v / np.exp(lt), y),
        bounds=(-6, 6),
        method="bounded",
        options={"xatol": 1e-8},
    )
    assert np.exp(res.x) == pytest.approx(t_closed, rel=1e-4)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_isotonic_on_its_own_fit_set_is_near_zero(seed):
    s = miscalibrated_samples(3000, seed)
    for k in range(6):
        cal = RegressorCalibrator("isotonic").fit(s.mean[:, k], s.variance[:, k], s.target[:, k])
        assert pit_ece(cal.cdf(s.mean[:, k], s.variance[:, k], s.target[:, k])) < 0.01
    iso = IsotonicScoreCalibrator().fit(s.scores, s.correct)
    assert classification_ece(iso.transform(s.scores), s.correct) < 0.01


@settings(max_examples=30, deadline=None)
@given(
    st.integers(0, 10_000),
    st.sampled_from(["identity", "temperature", "isotonic", "temperature+isotonic"]),
    st.floats(0.02, 0.98),
)
def test_quantile_cdf_roundtrip_and_widths(seed, method, level):
    s = miscalibrated_samples(800, seed)
    cal = RegressorCalibrator(method).fit(s.mean[:, 3], s.variance[:, 3], s.target[:, 3])
    m, v = s.mean[:20, 3], s.variance[:20, 3]
    # quantiles are clipped at u = 1e-7 from either end (finite intervals): beyond that, an isotonic map
    # that put mass on residuals past 5 sigma has no representable quantile, so the round trip stops there
    lo_p, hi_p = cal._g(np.array([_U_EPS, 1 - _U_EPS]))
    assume(lo_p + 1e-3 < level < hi_p - 1e-3)
    q = cal.ppf(m, v, level)
    np.testing.assert_allclose(cal.cdf(m, v, q), level, atol=2e-3)
    lo1, hi1 = cal.interval(m, v, min(level, 0.9))
    lo2, hi2 = cal.interval(m, v, min(level, 0.9) + 0.05)
    assert np.all(lo2 <= lo1 + 1e-12) and np.all(hi1 <= hi2 + 1e-12) and np.all(lo1 < hi1)


def test_bin_edges():
    assert reliability_curve(np.array([1.0]), np.array([1])).count[9] == 1
    assert reliability_curve(np.array([0.1]), np.array([1])).count[1] == 1
    assert reliability_curve(np.array([0.0]), np.array([0])).count[0] == 1
    assert reliability_curve(np.array([0.3, 0.7]), np.array([1, 1])).count[[3, 7]].tolist() == [1, 1]
    # perfect in-bin agreement: 10 scores of 0.35 with 35 % ... per bin weights
    s = np.r_[np.full(100, 0.25), np.full(100, 0.95)]
    c = np.r_[np.arange(100) < 25, np.arange(100) < 95]
    assert classification_ece(s, c) == pytest.approx(0.0)
    assert classification_ece(np.full(10, 0.9), np.zeros(10)) == pytest.approx(0.9)


# -- recalibration on held-out data -------------------------------------------------------------------
def _avg(calset, samples):
    return calset.evaluate(samples)["table"]["avg"]


def test_every_method_lowers_avg_ece_on_held_out_half():
    s = miscalibrated_samples(8000, 1)
    fit, held = s.split(0.5, seed=0)
    base = _avg(CalibratorSet.identity(), held)
    results = {
        m: _avg(CalibratorSet(m).fit(fit), held)
        for m in ("temperature", "isotonic", "temperature+isotonic", "auto")
    }
    assert all(v < base for v in results.values()), (base, results)
    assert results["isotonic"] < results["temperature"]  # thousands of samples: isotonic wins
    assert results["auto"] <= min(results.values()) + 0.005


def test_temperature_is_more_robust_with_50_samples():
    iso, temp = [], []
    for seed in range(8):
        s = miscalibrated_samples(50, seed, distortion=((2.0, 0),) * 6)
        held = miscalibrated_samples(4000, 100 + seed, distortion=((2.0, 0),) * 6)
        iso.append(_avg(CalibratorSet("isotonic").fit(s), held))
        temp.append(_avg(CalibratorSet("temperature").fit(s), held))
    assert np.mean(temp) < np.mean(iso)


def _shifted(n: int, seed: int, shift: float):
    """Samples whose every regressor's standardised residual is moved by ``shift`` raw sds: a new
    domain's bias, which a temperature (a scale) cannot move."""
    s = miscalibrated_samples(n, seed, distortion=((1.0, 0),) * 6)
    sd = np.sqrt(s.variance)
    return CalibrationSamples(
        s.scores, s.correct, s.cls_distance, s.mean, s.variance, s.target + shift * sd, s.reg_distance
    )


def test_auto_on_a_small_shifted_batch_takes_the_shift_and_beats_temperature():
    """Below MIN_ISOTONIC samples ``auto`` still compares maps: with a location shift of 1.5 sd in 40
    cars it takes the shifted one for every regressor (temperature, the old fallback, cannot undo it),
    and its held-out ECE is lower than temperature's."""
    auto_ece, temp_ece = [], []
    for seed in range(4):
        fit, held = _shifted(40, seed, 1.5), _shifted(4000, 100 + seed, 1.5)
        cs = CalibratorSet("auto").fit(fit)
        assert fit.n_reg < MIN_ISOTONIC
        assert all(cs.chosen_[n] == RECOMMENDED for n in REGRESSORS), cs.chosen_
        assert cs.chosen_["score"] in auto_candidates("score", small=True)
        auto_ece.append(_avg(cs, held))
        temp_ece.append(_avg(CalibratorSet("temperature").fit(fit), held))
    assert np.mean(auto_ece) < np.mean(temp_ece) - 0.05, (auto_ece, temp_ece)


def test_auto_cross_validates_from_two_samples_per_fold_and_falls_back_below():
    """10 samples (2 per fold of 5): the shift is already found; 9: no cross-validation is possible, so
    every part takes the fallback. The fitted sets round-trip through their JSON, flip map included."""
    ten = CalibratorSet("auto").fit(_shifted(10, 0, 1.5))
    assert all(ten.chosen_[n] == RECOMMENDED for n in REGRESSORS), ten.chosen_
    nine = CalibratorSet("auto").fit(_shifted(9, 0, 1.5))
    assert set(nine.chosen_.values()) == {AUTO_FALLBACK}
    held = _shifted(500, 7, 1.5)
    for cs in (ten, nine):
        again = CalibratorSet.from_json(cs.to_json())
        assert again.chosen_ == cs.chosen_
        assert np.array_equal(again.calibrate_scores(held.scores), cs.calibrate_scores(held.scores))
        assert again.evaluate(held)["table"] == cs.evaluate(held)["table"]


def test_score_temperature_is_nll_optimal_and_monotone():
    s = miscalibrated_samples(3000, 2)
    cal = TemperatureScoreCalibrator().fit(s.scores, s.correct)
    out = cal.transform(np.linspace(0.01, 0.99, 50))
    assert np.all(np.diff(out) > 0)
    assert classification_ece(cal.transform(s.scores), s.correct) < classification_ece(s.scores, s.correct)


# -- combining two sets per variable --------------------------------------------------------------------
def _without_stamp(d):
    return {k: v for k, v in d.items() if k != "created_at"}


def test_combine_keeps_the_better_calibrator_per_variable():
    sha = "ab" * 32
    fit, held = miscalibrated_samples(4000, 8).split(0.5, seed=0)
    # current: a good score calibrator, regressors fitted on variances 100x too large (10x too narrow later)
    wide = dataclasses.replace(fit, variance=fit.variance * 100)
    current = CalibratorSet("isotonic").fit(wide, model_sha256=sha)
    # new: good regressors, a score calibrator fitted on labels that say nothing about the score
    noise = np.random.default_rng(1).random(fit.n_cls) < 0.5
    blind = dataclasses.replace(fit, correct=noise)
    new = CalibratorSet("temperature").fit(blind, model_sha256=sha)
    cur_t, new_t = current.evaluate(held)["table"], new.evaluate(held)["table"]
    assert new_t["cls"] > cur_t["cls"] and all(new_t[n] < cur_t[n] for n in REGRESSORS), (cur_t, new_t)

    take = {p: new_t[TABLE_COLUMN[p]] < cur_t[TABLE_COLUMN[p]] for p in PARTS}
    assert take == {"score": False, **{n: True for n in REGRESSORS}}
    both = CalibratorSet.combine(current, new, take)
    d, dc, dn = both.to_dict(), current.to_dict(), new.to_dict()
    assert d["score"] == dc["score"] and d["regressors"] == dn["regressors"]
    assert both.chosen_ == {"score": "isotonic", **{n: "temperature" for n in REGRESSORS}}
    assert both.model_sha256_ == sha and both.method == "auto"  # mixed fit methods
    assert both.n_samples_ == {"cls": current.n_samples_["cls"], "reg": new.n_samples_["reg"]}
    assert both.fit_metrics_["cls"] == current.fit_metrics_["cls"]
    assert all(both.fit_metrics_[n] == new.fit_metrics_[n] for n in REGRESSORS)
    assert both.score_ is not current.score_ and both.regressors_["dx"] is not new.regressors_["dx"]
    got = both.evaluate(held)["table"]
    assert got["cls"] == cur_t["cls"] and all(got[n] == new_t[n] for n in REGRESSORS)
    assert got["avg"] < min(cur_t["avg"], new_t["avg"])
    # a valid document, still bound to the model, reading back to the same outputs
    back = CalibratorSet.from_json(both.to_json(), expected_model_sha256=sha)
    assert _without_stamp(back.to_dict()) == _without_stamp(d)
    np.testing.assert_array_equal(
        back.pit(held.mean, held.variance, held.target), both.pit(held.mean, held.variance, held.target)
    )
    with pytest.raises(CalibratorFormatError, match="not for this model"):
        CalibratorSet.from_json(both.to_json(), expected_model_sha256="cd" * 32)
    # all current / all new are the inputs' calibrators
    assert (
        CalibratorSet.combine(current, new, dict.fromkeys(PARTS, False)).to_dict()["regressors"]
        == dc["regressors"]
    )
    all_new = CalibratorSet.combine(current, new, dict.fromkeys(PARTS, True))
    assert _without_stamp(all_new.to_dict()) == _without_stamp(dn)


def test_combine_refuses_other_models_and_incomplete_choices():
    s = miscalibrated_samples(400, 9)
    a = CalibratorSet("temperature").fit(s, model_sha256="ab" * 32)
    b = CalibratorSet("temperature").fit(s, model_sha256="cd" * 32)
    with pytest.raises(ValueError, match="model"):
        CalibratorSet.combine(a, b, dict.fromkeys(PARTS, True))
    with pytest.raises(ValueError, match="exactly"):
        CalibratorSet.combine(a, a, {"score": True})
    with pytest.raises(ValueError, match="exactly"):
        CalibratorSet.combine(a, a, {**dict.fromkeys(PARTS, True), "cls": True})
    ident = CalibratorSet.identity("ab" * 32)  # no fit metrics: the combined set has only the known columns
    mixed = CalibratorSet.combine(ident, a, {**dict.fromkeys(PARTS, False), "dx": True})
    assert mixed.fit_metrics_ == {"dx": a.fit_metrics_["dx"]} and mixed.chosen_["dx"] == "temperature"
    assert (
        mixed.chosen_["score"] == "identity"
        and json.loads(mixed.to_json())["fit_metrics"] == mixed.fit_metrics_
    )


# -- intervals ------------------------------------------------------------------------------------------
def test_metric_intervals_ordered_and_isotonic_says_non_gaussian():
    s = miscalibrated_samples(3000, 4)
    for method in ("temperature", "isotonic"):
        cs = CalibratorSet(method).fit(s)
        k = 25
        pix = np.random.default_rng(0).uniform(0, 50, (k, 2))
        mean = s.mean[:k].copy()
        mean[:, 0], mean[:, 1] = np.cos(0.3), np.sin(0.3)
        iv = compute_intervals(mean, s.variance[:k], pix, cs, levels=(0.68, 0.95))
        for name in ("x", "y", "l", "w"):
            lo68, hi68 = iv.metric[name][0.68]
            lo95, hi95 = iv.metric[name][0.95]
            assert np.all(lo95 <= lo68) and np.all(hi68 <= hi95) and np.all(hi68 - lo68 < hi95 - lo95)
            if name in ("x", "y", "l", "w") and method == "temperature":
                assert np.all(lo68 <= iv.estimate[name]) and np.all(iv.estimate[name] <= hi68)
        assert all(iv.gaussian.values()) == (method == "temperature")
        assert np.all(iv.variance > 0)


def test_a_vast_size_variance_gives_an_infinite_bound_without_a_warning():
    """A junk detection's raw log-variance can put its log-length interval past exp's range: that bound
    is infinite (null in an answer), the others stay finite, and numpy's overflow warning is not raised
    on every request."""
    import warnings

    s = miscalibrated_samples(2000, 4)
    cs = CalibratorSet("temperature").fit(s)
    mean, var = s.mean[:2].copy(), s.variance[:2].copy()
    var[0, 5] = 1e7  # log_l: sd ~3200, so the 95 % upper end is e^6000
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        iv = compute_intervals(mean, var, np.zeros((2, 2)), cs, levels=(0.95,))
    lo, hi = iv.metric["l"][0.95]
    assert np.isinf(hi[0]) and lo[0] == 0.0 and np.isfinite(hi[1]) and 0 < lo[1] < hi[1]


# -- serialization ------------------------------------------------------------------------------------
def test_json_roundtrip_identical_outputs(tmp_path):
    s = miscalibrated_samples(2000, 5)
    for method in ("auto", "temperature", "isotonic", "temperature+isotonic"):
        cs = CalibratorSet(method).fit(s, model_sha256="ab" * 32)
        sha = cs.save(tmp_path / "c.json")
        assert len(sha) == 64
        back = CalibratorSet.load(tmp_path / "c.json", expected_model_sha256="ab" * 32)
        np.testing.assert_array_equal(back.calibrate_scores(s.scores), cs.calibrate_scores(s.scores))
        np.testing.assert_array_equal(
            back.pit(s.mean, s.variance, s.target), cs.pit(s.mean, s.variance, s.target)
        )
        np.testing.assert_array_equal(
            back.calibrated_variance(s.variance), cs.calibrated_variance(s.variance)
        )


@pytest.mark.parametrize("method", ["affine", "affine+smoothed-isotonic", "smoothed-isotonic", "conformal"])
def test_the_chosen_registry_names_survive_a_reload(tmp_path, method):
    """A map may name itself otherwise (Platt for ``affine``): what /v1/calibration reports after a restart
    is still the method the fit chose."""
    cs = CalibratorSet(method).fit(miscalibrated_samples(1500, 8))
    cs.save(tmp_path / "c.json")
    back = CalibratorSet.load(tmp_path / "c.json")
    assert back.chosen_ == cs.chosen_ and back.chosen_["score"] == method
    d = json.loads((tmp_path / "c.json").read_text())
    d["chosen"]["score"] = "no-such-method"  # a bad record falls back to the maps' own names
    (tmp_path / "bad.json").write_text(json.dumps(d))
    assert CalibratorSet.load(tmp_path / "bad.json").chosen_["score"] == back.score_.method


def _valid_dict():
    return json.loads(
        CalibratorSet("temperature+isotonic").fit(miscalibrated_samples(1000, 6), "cd" * 32).to_json()
    )


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(schema_version=99), "schema_version"),
        (lambda d: d.update(schema="other"), "schema"),
        (lambda d: d["regressors"]["dx"].update(scale=-1.0), "positive"),
        (lambda d: d["regressors"]["dy"]["g_knots"].reverse(), "monotone|run from"),
        (lambda d: d["regressors"].pop("log_l"), "exactly"),
        (lambda d: d["score"].update(method="magic"), "unknown method"),
        (lambda d: d["regressors"]["dx"]["u_knots"].__setitem__(3, "x"), "non-number"),
    ],
)
def test_corrupted_files_are_refused(mutate, message):
    d = _valid_dict()
    mutate(d)
    with pytest.raises(CalibratorFormatError, match=message):
        CalibratorSet.from_dict(d)


def test_nan_truncated_and_wrong_model_refused():
    text = json.dumps(_valid_dict())
    with pytest.raises(CalibratorFormatError, match="not valid JSON"):
        CalibratorSet.from_json(text[: len(text) // 2])
    nan_text = text.replace('"scale": ', '"scale": NaN, "x": ', 1)
    with pytest.raises(CalibratorFormatError):
        CalibratorSet.from_json(nan_text)
    with pytest.raises(CalibratorFormatError, match="not for this model"):
        CalibratorSet.from_json(text, expected_model_sha256="ef" * 32)
    CalibratorSet.from_json(text, expected_model_sha256="cd" * 32)


def test_samples_roundtrip(tmp_path):
    s = miscalibrated_samples(300, 7)
    s.save(tmp_path / "s.npz")
    back = CalibrationSamples.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(back.target, s.target)
    np.testing.assert_array_equal(back.correct, s.correct)
    assert list(REGRESSORS) == ["cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l"]


def test_reliability_plot_and_offline_cli(tmp_path, capsys):
    from calibrators.plots import reliability_png
    from calidet.cli import main

    s = miscalibrated_samples(1500, 8)
    png = reliability_png(s.scores, s.correct, np.column_stack([np.linspace(0, 1, s.n_reg)] * 6))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    s.save(tmp_path / "fit.npz")
    miscalibrated_samples(1500, 9).save(tmp_path / "eval.npz")
    assert (
        main(["calibrate", "fit", "--samples", str(tmp_path / "fit.npz"), "--out", str(tmp_path / "c.json")])
        == 0
    )
    capsys.readouterr()
    assert (
        main(
            [
                "calibrate",
                "evaluate",
                "--calibrators",
                str(tmp_path / "c.json"),
                "--samples",
                str(tmp_path / "eval.npz"),
                "--plot",
                str(tmp_path / "r.png"),
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["avg_ece_calibrated"] < out["avg_ece_uncalibrated"]
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["temperature", "isotonic", "auto"]), st.floats(0.0, 1.0))
def test_raw_score_cutoff_never_drops_a_box_that_would_pass(seed, method, threshold):
    s = miscalibrated_samples(600, seed)
    cs = CalibratorSet(method).fit(s)
    cut = cs.raw_score_cutoff(threshold)
    raw = np.random.default_rng(seed).random(5000)
    passing = cs.calibrate_scores(raw) >= threshold
    assert np.all(raw[passing] >= cut)


def test_the_method_registry_feeds_fit_auto_and_validation():
    from calibrators.methods import FIT_METHODS, METHODS, auto_candidates, check_fit_method

    assert FIT_METHODS[0] == "auto" and set(FIT_METHODS[1:]) == set(METHODS)
    assert set(auto_candidates("score")) | set(auto_candidates("regressor")) <= set(METHODS)
    assert "identity" not in auto_candidates("regressor")
    for part in ("score", "regressor"):  # the small-batch candidates: registered, the fallback among them
        small = auto_candidates(part, small=True)
        assert AUTO_FALLBACK in small and set(small) <= set(METHODS) and "identity" not in small
    assert all(METHODS[m].kind == "location-scale" for m in auto_candidates("regressor", small=True))
    samples = miscalibrated_samples(600, 3)
    for name, spec in METHODS.items():  # every registered method fits, round-trips and says what it is
        cs = CalibratorSet(name).fit(samples)
        again = CalibratorSet.from_json(cs.to_json())
        # the file keeps the registry names the fit chose; the score's map names itself (platt, ...)
        assert again.chosen_ == cs.chosen_ == {p: name for p in again.chosen_}
        assert again.score_.method == spec.score.method
        reg = again.regressors_["dx"]
        if spec.kind == "conformal":
            assert reg.method == "conformal" and not reg.gaussian
        else:
            assert (reg.u_knots_ is not None) == spec.pit_map
            if spec.scale or not spec.pit_map:
                assert (reg.scale_ != 1.0) == spec.scale
            else:  # plain isotonic: a pre-scale that keeps PIT values off 0 and 1, never below 1
                assert reg.scale_ >= 1.0
    with pytest.raises(ValueError, match="expected one of auto"):
        check_fit_method("magic")


@pytest.mark.parametrize("k", [4, 10, 20])
def test_isotonic_intervals_cover_when_the_variance_is_many_times_too_small(k):
    """The isotonic map works on PIT values; its inverse was clipped at 1e-7 from 0 and 1, which capped
    every quantile at 5.2 raw sigmas: with sigma 4x too small the 95 % interval covered 0.81 (review).
    Then float64 itself: Phi(z) is exactly 1.0 from z = 8.3, so with sigma 10x too small a fifth of the
    fit residuals had u = 1.0 and the 95 % interval stopped at 7.9 raw sigmas, covering 0.58 while the
    held-out ECE looked calibrated (0.03; review). Every central level covers what it says."""
    from calibrators.regression import RegressorCalibrator

    rng = np.random.default_rng(3)
    m, v = np.zeros(22000), np.full(22000, 1 / k**2)  # true variance 1, claimed 1 / k^2
    y = rng.normal(size=22000)
    c = RegressorCalibrator("isotonic").fit(m[:2000], v[:2000], y[:2000])
    for level in (0.5, 0.68, 0.9, 0.95):
        lo, hi = c.interval(m[2000:], v[2000:], level)
        assert abs(np.mean((y[2000:] >= lo) & (y[2000:] <= hi)) - level) < 0.015, level
    again = RegressorCalibrator.from_dict(c.to_dict())  # the pre-scale is stored with the knots
    np.testing.assert_array_equal(again.interval(m[:5], v[:5], 0.95)[1], c.interval(m[:5], v[:5], 0.95)[1])


def test_intervals_are_the_ppf_quantiles_bit_for_bit_and_follow_a_refit():
    """intervals() keeps each level's standardised quantiles from one call to the next; they are ppf's
    own numbers, and a refit (or a read-back) of the calibrator replaces them."""
    rng = np.random.default_rng(5)
    m, v = rng.normal(0, 1, 500), rng.uniform(0.1, 2, 500)
    y = m + rng.normal(0.3, 1.7, 500) * np.sqrt(v)
    for name in ("temperature", "isotonic", "affine+smoothed-isotonic+conformal"):
        cal = RegressorCalibrator(name).fit(m, v, y)
        for _ in range(2):  # the second call from the kept quantiles
            got = cal.intervals(m[:7], v[:7], (0.68, 0.95))
            for level in (0.68, 0.95):
                lo, hi = cal.ppf(m[:7], v[:7], np.array([[(1 - level) / 2], [(1 + level) / 2]]))
                np.testing.assert_array_equal(got[level][0], lo)
                np.testing.assert_array_equal(got[level][1], hi)
        before = cal.intervals(m[:7], v[:7], (0.9,))[0.9]
        cal.fit(m, v, m + (y - m) * 3)  # wider residuals: wider intervals, not the kept ones
        after = cal.intervals(m[:7], v[:7], (0.9,))[0.9]
        assert np.all(after[1] - after[0] > before[1] - before[0])
        back = RegressorCalibrator.from_dict(cal.to_dict())
        np.testing.assert_array_equal(back.intervals(m[:7], v[:7], (0.9,))[0.9][0], after[0])


def test_the_kept_quantiles_stay_bounded_whatever_levels_requests_ask():
    """Levels come from requests: a client asking ever new ones does not grow a calibrator's memo."""
    rng = np.random.default_rng(6)
    m, v = rng.normal(0, 1, 200), rng.uniform(0.1, 2, 200)
    cal = RegressorCalibrator("isotonic").fit(m, v, m + rng.normal(0, 1.3, 200) * np.sqrt(v))
    for level in np.linspace(0.5, 0.99, 300):
        got = cal.intervals(m[:3], v[:3], (float(level),))[float(level)]
        lo, hi = cal.ppf(m[:3], v[:3], np.array([[(1 - level) / 2], [(1 + level) / 2]]))
        np.testing.assert_array_equal(got[0], lo)
        np.testing.assert_array_equal(got[1], hi)
    assert len(cal._standard_quantiles) <= 64


def test_avg_ece_is_the_mean_of_the_seven_columns_or_nan():
    """DESIGN: avg is the mean of cls and the six regressors. With no matched box the regressors have no
    ECE, and avg was the score's ECE alone (0.55 for a table with no box in it; review)."""
    from calibrators.calset import PARTS
    from calibrators.metrics import calibration_table

    names = [p for p in PARTS if p != "score"]
    rng = np.random.default_rng(0)
    scores, correct = rng.random(200), rng.random(200) < 0.5
    row = calibration_table(scores, correct, rng.random((50, 6)), names)
    assert row["avg"] == pytest.approx(np.mean([row[c] for c in ("cls", *names)]))
    empty = calibration_table(scores, correct, np.zeros((0, 6)), names)
    assert np.isfinite(empty["cls"]) and all(np.isnan(empty[n]) for n in names) and np.isnan(empty["avg"])


def test_metrics_refuse_what_is_not_a_probability_and_read_columns_as_pit_ece_does():
    """A NaN PIT value counted as above every level (half-NaN input gave ECE 0.24), scores of -0.2 and
    1.3 went into the end bins, and an (N, K) array gave a curve per sample (review)."""
    from calibrators.metrics import classification_ece, gaussian_pit, pit_ece, regression_calibration_curve

    rng = np.random.default_rng(1)
    u = rng.random((300, 6))
    with pytest.raises(ValueError, match="PIT values"):
        pit_ece(np.r_[u[:, 0], np.nan])
    with pytest.raises(ValueError, match="scores"):
        classification_ece(np.array([0.5, 1.3]), np.array([True, False]))
    with pytest.raises(ValueError, match="finite"):
        gaussian_pit(np.zeros(2), np.array([1.0, np.nan]), np.zeros(2))
    levels, curves = regression_calibration_curve(u)
    assert curves.shape == (len(levels), 6)
    for k in range(6):
        np.testing.assert_array_equal(curves[:, k], regression_calibration_curve(u[:, k])[1])
    np.testing.assert_allclose(np.abs(levels[:, None] - curves).mean(axis=0), pit_ece(u))


def test_conformal_ranks_are_exact_on_the_level_grid():
    from fractions import Fraction

    from calibrators.heading import GRID, conformal_rank

    for n in (1, 24, 99, 355, 1000):
        exact = [int(np.ceil(Fraction(n + 1) * Fraction(j, 200))) for j in range(1, 200)]
        assert conformal_rank(n, GRID).tolist() == exact, n
    assert int(conformal_rank(24, 0.28)) == 7  # float64: 25 * 0.28 = 7.000000000000001


def test_combine_takes_the_heading_pair_from_one_source():
    current = CalibratorSet("temperature").fit(miscalibrated_samples(400, 1), model_sha256="a" * 64)
    new = CalibratorSet("isotonic").fit(miscalibrated_samples(400, 2), model_sha256="a" * 64)
    split = {**dict.fromkeys(PARTS, False), "sin_yaw": True}
    with pytest.raises(ValueError, match="cos_yaw and sin_yaw are taken together"):
        CalibratorSet.combine(current, new, split)
    both = CalibratorSet.combine(current, new, {**split, "cos_yaw": True})
    assert both.heading_.to_dict() == new.heading_.to_dict()


@pytest.mark.parametrize(("n", "wild"), [(200, 1), (500, 2), (1500, 3), (5000, 1)])
def test_a_few_wild_residuals_leave_the_isotonic_map_of_calibrated_data_alone(n, wild):
    """The pre-scale leaves the wildest 2 + n / 1000 residuals out: from the largest |z| one bad match at
    500 sigmas among calibrated residuals multiplied the calibrated variance (0.99 -> 1.93 at n = 5000,
    27 at n = 500), and from the 99.9th percentile it still did under 1000 samples (review)."""
    from calibrators.regression import RegressorCalibrator

    z = np.random.default_rng(5).normal(size=n)
    z[:wild] = 500.0
    clean = RegressorCalibrator("isotonic").fit(np.zeros(n - wild), np.ones(n - wild), z[wild:])
    c = RegressorCalibrator("isotonic").fit(np.zeros(n), np.ones(n), z)
    assert c.scale_ == 1.0
    got, want = (float(x.calibrated_variance(np.ones(1))[0]) for x in (c, clean))
    assert abs(got - want) < 0.25 * want, (got, want)
