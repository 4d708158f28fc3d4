"""The calibration methods, declared once: the fit, ``auto``'s candidates, the stored files' validation,
the service's and the CLI's accepted values and the OpenAPI enum all read this registry.

A method is a location-scale map on each regressor's standardised residual (an optional temperature and
an optional isotonic map on the PIT value), or a conformal table per distance band, together with the
score calibrator it fits. A new method of either kind is one line in :data:`METHODS`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .score import IdentityScoreCalibrator, IsotonicScoreCalibrator, TemperatureScoreCalibrator

ScoreCalibrator = IdentityScoreCalibrator | IsotonicScoreCalibrator | TemperatureScoreCalibrator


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

    def score_calibrator(self) -> ScoreCalibrator:
        return self.score()


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("identity", IdentityScoreCalibrator, False, False, False, False, "leave as predicted"),
        Method("temperature", TemperatureScoreCalibrator, True, False, True, True, "temperature scaling"),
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
    )
}
AUTO = "auto"  # per variable, the candidate with the lowest cross-validated ECE
AUTO_FALLBACK = "temperature"  # what ``auto`` takes with too few samples for isotonic regression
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


def auto_candidates(part: str) -> tuple[str, ...]:
    """The methods ``auto`` compares for ``part`` ("score" or "regressor")."""
    if part not in ("score", "regressor"):
        raise ValueError(f"part must be 'score' or 'regressor', got {part!r}")
    flag = "auto_score" if part == "score" else "auto_regressor"
    return tuple(name for name, m in METHODS.items() if getattr(m, flag))
