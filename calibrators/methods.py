"""The calibration methods, declared once: the fit, ``auto``'s candidates, the stored files' validation,
the service's and the CLI's accepted values and the OpenAPI enum all read this registry.

A method is a location-scale map on each regressor's standardised residual (an optional temperature or
shift and scale, then an optional isotonic map on the PIT value, raw or kernel-smoothed, optionally shrunk
towards the identity at small n), or a conformal table per distance band, together with the score
calibrator it fits. A new method of either kind is one line in :data:`METHODS`.

What the 1 % nuscenes32 refit measured for each (benchmarks/one_percent.py, BENCHMARKS.md): the shift of
the new domain is a location shift of the standardised residuals (wider cars: log_w by +1.9 sd), which a
temperature cannot move; past that, every method's error is the sampling error of a 240-car fit set.
"""

from __future__ import annotations

from dataclasses import dataclass

from .score import (
    BetaScoreCalibrator,
    CentredIsotonicScoreCalibrator,
    IdentityScoreCalibrator,
    IsotonicScoreCalibrator,
    PlattScoreCalibrator,
    TemperatureScoreCalibrator,
)

ScoreCalibrator = (
    IdentityScoreCalibrator
    | IsotonicScoreCalibrator
    | CentredIsotonicScoreCalibrator
    | TemperatureScoreCalibrator
    | PlattScoreCalibrator
    | BetaScoreCalibrator
)

SHRINK = 300.0  # prior count of the shrunk PIT maps: weight n / (n + 300) on the map (see below)


@dataclass(frozen=True)
class Method:
    name: str
    score: type[ScoreCalibrator]  # what calibrates the score under this method
    scale: bool  # regressors: a temperature, sigma^2 <- sigma^2 / T (paper Sec. V-B)
    pit_map: bool  # regressors: an isotonic map on the PIT value (Kuleshov et al. 2018)
    auto_score: bool  # ``auto`` may choose it for the score
    auto_regressor: bool  # ``auto`` may choose it for a regressor
    summary: str
    kind: str = "location-scale"  # or "conformal": per-band quantiles (calibrators.conformal)
    # regressors, with ``scale``: a shift as well, z <- (z - b) / s, both fitted to the central 90 % of
    # the empirical CDF of z (a minimum-distance fit, robust to the heavy tails of a few bad matches)
    shift: bool = False
    smooth: bool = False  # with ``pit_map``: the isotonic map kernel-smoothed (a smoothed ECDF)
    shrink: float = 0.0  # with ``pit_map``: prior count n0, the map weighted n / (n + n0) against u
    # a central level whose interval is widened, where needed, to what split conformal prediction gives
    # on the fit samples (calibrators.regression.conformal_central_level); 0: no guard
    guard_level: float = 0.0
    # ``auto`` below ``MIN_ISOTONIC`` samples compares these only: temperature and Platt scaling for the
    # score; temperature and the recommended map for a regressor (a shift and scale, its PIT map shrunk to
    # weight n / (n + 300), under 0.25 there, and the conformal guard on its 95 % intervals). From 100 on
    # every map with ``auto_regressor`` competes, the guarded one among them (CRPS takes it where the
    # batch's tails are heavier than its map's: 95 % coverage up by up to 0.009 on the 1 % refits, the same
    # ECE; BENCHMARKS.md)
    small_score: bool = False
    small_regressor: bool = False

    def score_calibrator(self) -> ScoreCalibrator:
        return self.score()


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("identity", IdentityScoreCalibrator, False, False, False, False, "leave as predicted"),
        Method(
            "temperature",
            TemperatureScoreCalibrator,
            True,
            False,
            True,
            True,
            "temperature scaling",
            small_score=True,
            small_regressor=True,
        ),
        Method("isotonic", IsotonicScoreCalibrator, False, True, True, True, "isotonic regression"),
        # isotonic absorbs any monotone pre-map of the score, so the score part is plain isotonic
        Method(
            "temperature+isotonic",
            IsotonicScoreCalibrator,
            True,
            True,
            False,
            True,
            "temperature, then isotonic",
        ),
        # split conformal on normalised residuals, Mondrian by distance band; the score part is isotonic
        Method(
            "conformal", IsotonicScoreCalibrator, False, False, False, False, "split conformal", "conformal"
        ),
        # two parameters per variable: Platt scaling of the score's logit, a shift and scale of each
        # regressor's standardised residual (a Gaussian, no longer centred on the prediction)
        Method(
            "affine",
            PlattScoreCalibrator,
            True,
            False,
            True,
            True,
            "Platt / shift and scale",
            shift=True,
            small_score=True,
        ),
        Method("beta", BetaScoreCalibrator, True, False, True, False, "beta calibration", shift=True),
        # smoothed isotonic: centred isotonic for the score, a kernel-smoothed isotonic PIT map
        Method(
            "smoothed-isotonic",
            CentredIsotonicScoreCalibrator,
            True,
            True,
            True,
            True,
            "smoothed isotonic regression",
            shift=True,
            smooth=True,
        ),
        # a PIT map shrunk towards the identity at small n: towards the shifted and scaled Gaussian, or
        # towards the temperature map; the score keeps the two-parameter map (shrinkage did not help it)
        Method(
            "affine+isotonic",
            PlattScoreCalibrator,
            True,
            True,
            False,
            True,
            "shift and scale, then isotonic shrunk towards it",
            shift=True,
            shrink=SHRINK,
        ),
        Method(
            "affine+smoothed-isotonic",
            PlattScoreCalibrator,
            True,
            True,
            False,
            True,
            "shift and scale, then smoothed isotonic shrunk towards it",
            shift=True,
            smooth=True,
            shrink=SHRINK,
        ),
        # the same map, its 95 % intervals never narrower than split conformal's on the fit samples: a
        # small batch's map under-covers in the tails it cannot see (ECE levels and PIT values within
        # [0.05, 0.95] unchanged)
        Method(
            "affine+smoothed-isotonic+conformal",
            PlattScoreCalibrator,
            True,
            True,
            False,
            True,
            "shift and scale, smoothed isotonic shrunk towards it, conformal 95 % intervals",
            shift=True,
            smooth=True,
            shrink=SHRINK,
            guard_level=0.95,
            small_regressor=True,
        ),
        Method(
            "temperature+shrunk-isotonic",
            IsotonicScoreCalibrator,
            True,
            True,
            False,
            False,  # cannot undo a shifted domain either: the map it shrinks towards is centred
            "temperature, then isotonic shrunk towards it",
            shrink=SHRINK,
        ),
    )
}
AUTO = "auto"  # per variable, the candidate with the lowest cross-validated log-loss / CRPS
# for a small batch (the 1 % refit): the map with the lowest held-out avg ECE of benchmarks/one_percent.py on
# both sets of draws (BENCHMARKS.md, "Calibration on new domains"), with the conformal guard on its 95 %
# intervals (the same ECE; 95 % coverage 0.95-0.96 against 0.90-0.96 unguarded, same draws)
RECOMMENDED = "affine+smoothed-isotonic+conformal"
AUTO_FALLBACK = "temperature"  # what ``auto`` takes under 2 x cv_folds samples (no cross-validation)
FIT_METHODS: tuple[str, ...] = (AUTO, *METHODS)


def method(name: str) -> Method:
    """The registered method called ``name``; ValueError naming the known ones otherwise."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown calibration method {name!r} (known: {', '.join(METHODS)})") from None


def check_fit_method(name: object) -> str:
    """``name`` when it is ``auto`` or a registered method; ValueError otherwise (route, CLI, files)."""
    if not isinstance(name, str) or name not in FIT_METHODS:
        raise ValueError(f"unknown calibration method {name!r}: expected one of {', '.join(FIT_METHODS)}")
    return name


def auto_candidates(part: str, small: bool = False) -> tuple[str, ...]:
    """The methods ``auto`` compares for ``part`` ("score" or "regressor"); ``small``: those it compares
    on a batch too small for an isotonic map."""
    if part not in ("score", "regressor"):
        raise ValueError(f"part must be 'score' or 'regressor', got {part!r}")
    flag = ("small_" if small else "auto_") + ("score" if part == "score" else "regressor")
    return tuple(name for name, m in METHODS.items() if getattr(m, flag))
