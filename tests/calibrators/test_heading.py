"""The heading model: calibrated flip probability and yaw intervals conditional on the heading."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrators import CalibrationSamples, CalibratorFormatError, CalibratorSet
from calibrators.heading import GRID, HeadingCalibrator, conformal_quantiles, heading_errors, wrap
from detector.codec import N_REG


def _cars(n: int, seed: int, flip_share: float = 0.1) -> CalibrationSamples:
    """Matched boxes whose (cos, sin) heads are overconfident by 2x and point the wrong way round for a
    share of cars, more often where the prediction is weak (a short (cos, sin) vector)."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, n)
    sd = rng.uniform(0.03, 0.3, n)
    weak = rng.uniform(0.3, 1.0, n)  # length of the predicted (cos, sin) vector
    flipped = rng.random(n) < flip_share * 2 * (1 - weak) / 0.7
    pred = yaw + np.where(flipped, np.pi, 0.0) + rng.normal(0, 1, n) * sd
    mean = rng.normal(0, 0.1, (n, N_REG))
    var = np.full((n, N_REG), 0.01)
    target = mean + rng.normal(0, 0.1, (n, N_REG))
    mean[:, 0], mean[:, 1] = weak * np.cos(pred), weak * np.sin(pred)
    var[:, 0] = var[:, 1] = (weak * sd / 2) ** 2  # the heads claim half the real spread
    target[:, 0], target[:, 1] = np.cos(yaw), np.sin(yaw)
    scores = rng.uniform(0, 1, n)
    return CalibrationSamples(
        scores, rng.random(n) < scores, rng.uniform(0, 70, n), mean, var, target, rng.uniform(0, 70, n)
    )


def test_conformal_quantiles_are_the_finite_sample_ones():
    z = np.arange(1.0, 20.0)  # n = 19
    q = conformal_quantiles(z, np.array([0.5, 0.9, 0.95, 0.99]))
    assert q[0] == 10.0 and q[1] == 18.0 and q[2] == 19.0  # ceil(20 p)-th smallest
    assert q[3] > 1e5  # ceil(20 * 0.99) = 20 > n: no finite quantile, the half width becomes pi
    for level, qq in zip(GRID, conformal_quantiles(z), strict=True):
        assert np.mean(z <= qq) >= level or qq > 1e5


def test_a_fitted_heading_covers_held_out_cars_and_says_when_it_flips():
    fit, held = _cars(3000, 0), _cars(3000, 1)
    raw = CalibratorSet("identity").fit(fit).heading_metrics(held)
    assert raw["yaw_coverage"]["0.95"] < 0.75  # the heads are 2x overconfident
    cs = CalibratorSet("auto").fit(fit)
    got = cs.heading_metrics(held)
    assert 0.06 < got["flip_rate"] < 0.14
    for level in ("0.68", "0.95"):  # split conformal: nominal coverage among unflipped cars
        assert abs(got["yaw_coverage"][level] - float(level)) < 0.025, got
    assert got["yaw_coverage_all"]["0.95"] < got["yaw_coverage"]["0.95"]  # flips are misses there
    assert got["flip_ece"] < 0.03 < raw["flip_ece"]
    assert abs(got["flip_probability_mean"] - got["flip_rate"]) < 0.02


def test_yaw_intervals_never_exceed_a_half_turn_and_grow_with_the_level():
    cs = CalibratorSet("auto").fit(_cars(500, 2))
    sd = np.array([1e-3, 0.1, 1.0, 50.0])
    h68, h95, h999 = (cs.heading_.half_width(sd, p) for p in (0.68, 0.95, 0.999))
    assert np.all(h68 <= h95) and np.all(h95 <= h999) and np.all(h999 <= np.pi) and h999[-1] == np.pi


def test_heading_round_trips_and_older_files_load_uncalibrated():
    cs = CalibratorSet("auto").fit(_cars(800, 3))
    again = CalibratorSet.from_json(cs.to_json())
    s = _cars(50, 4)
    assert np.allclose(
        again.heading_.flip_probability(s.mean, s.variance), cs.heading_.flip_probability(s.mean, s.variance)
    )
    assert again.heading_.z(0.95) == pytest.approx(cs.heading_.z(0.95))
    old = json.loads(cs.to_json())
    del old["heading"]
    legacy = CalibratorSet.from_dict(old)
    assert legacy.heading_.z_quantiles_ is None and legacy.heading_.flip_.method == "identity"
    bad = json.loads(cs.to_json())
    bad["heading"]["z_quantiles"][5] = -1.0
    with pytest.raises(CalibratorFormatError, match="z_quantiles"):
        CalibratorSet.from_dict(bad)


def test_heading_errors_wrap_and_flag_flips():
    mean = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    target = np.array([[np.cos(3.0), np.sin(3.0)], [np.cos(-0.2), np.sin(-0.2)], [-1.0, 0.0]])
    err, flipped = heading_errors(mean, target)
    assert np.allclose(err, wrap(np.array([3.0, -0.2, np.pi / 2]))) and flipped.tolist() == [
        True,
        False,
        False,
    ]
    assert HeadingCalibrator.identity().z(0.95) == pytest.approx(1.959964, rel=1e-5)
