"""A calibrator set: one score calibrator plus one calibrator per box regressor, fitted together,
evaluated together and serialized to JSON with a schema version (never pickle)."""

from __future__ import annotations

import copy
import datetime as _dt
import hashlib
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from detector.codec import REGRESSORS

from . import metrics
from .conformal import ConformalRegressorCalibrator
from .covariance import (
    ErrorCorrelation,
    ellipse_coverage,
    metric_errors,
    metric_sd,
    normalised_errors,
    pair_values,
    pairwise_correlation,
)
from .covariance import covariance as joint_covariance
from .heading import GRID, HeadingCalibrator, heading_errors, heading_geometry
from .methods import AUTO, AUTO_FALLBACK, METHODS, auto_candidates, check_fit_method, method
from .regression import RegressorCalibrator
from .samples import CalibrationSamples
from .score import score_calibrator_from_dict
from .validation import CalibratorFormatError, count, number, refuse_json_constant

SCHEMA = "calidet.calibrators"
SCHEMA_VERSION = 1
# Below this many samples `auto` compares only the small-batch maps (``Method.small_score`` /
# ``small_regressor``: temperature scaling, the paper's Fig. 6, and a shift and scale, which a new
# domain's location shift needs); above, the isotonic maps too. The 100 was set when `auto` took
# temperature alone below it: 200 then cost the 20-frame nuscenes32 draws with fewer than 200 matched cars
# (benchmarks/one_percent.py: avg ECE 0.035 +- 0.039 at 200, 0.023 +- 0.004 at 100, 20 draws).
MIN_ISOTONIC = 100
PARTS = ("score", *REGRESSORS)  # the calibrators of a set, as named in ``chosen_`` (and ``combine``)
TABLE_COLUMN = {"score": "cls", **{n: n for n in REGRESSORS}}  # part -> its ECE column in ``evaluate``
# the heading's two regressors come from one source: the heading calibrator (flip probability, yaw
# widths) is fitted on both of its set's calibrated variances
HEADING_PAIR = ("cos_yaw", "sin_yaw")


def heading_pair_better(current: Mapping[str, float], new: Mapping[str, float]) -> bool:
    """Whether ``new``'s cos_yaw and sin_yaw, judged together by their summed ECE, beat ``current``'s
    (strictly; a missing or non-finite value keeps the current pair)."""
    try:
        cur = sum(float(current[n]) for n in HEADING_PAIR)
        got = sum(float(new[n]) for n in HEADING_PAIR)
    except (KeyError, TypeError):
        return False
    return bool(np.isfinite(cur) and np.isfinite(got) and got < cur)


def _score_for(name: str):
    return method(name).score_calibrator()


Regressor = RegressorCalibrator | ConformalRegressorCalibrator
_REGRESSOR_KINDS = {"location-scale": RegressorCalibrator, "conformal": ConformalRegressorCalibrator}


def _regressor_for(name: str) -> Regressor:
    return _REGRESSOR_KINDS[method(name).kind](name)


def regressor_from_dict(d: Any, name: str) -> Regressor:
    """A stored regressor calibrator, by its method's kind."""
    known = isinstance(d, dict) and isinstance(d.get("method"), str) and d["method"] in METHODS
    return _REGRESSOR_KINDS[METHODS[d["method"]].kind if known else "location-scale"].from_dict(d, name)


def _folds(keys: tuple[np.ndarray, ...], k: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` (held-out, fit) index pairs over samples given by their columns ``keys``. The folds are drawn
    over the samples sorted by their values, and each index array lists its samples in that order, so
    the same samples in any order get the same folds and the same fits: a refit does not depend on the
    order its frames were posted in."""
    canon = np.lexsort(keys)
    n = len(canon)
    out = []
    for part in np.array_split(np.random.default_rng(seed).permutation(n), k):
        held = np.zeros(n, dtype=bool)
        held[part] = True
        out.append((canon[held], canon[~held]))
    return out


def _cv_score_logloss(s, c, method: str, k: int, seed: int) -> float:
    """Mean ``k``-fold cross-validated log-loss of a score map (:func:`metrics.log_loss`).

    A proper scoring rule, not ECE: on the ~120 scores of a fold of a 1 % batch a binned ECE rewards the
    step map of isotonic regression, which fills fewer bins (benchmarks/one_percent.py, 18 of 20 draws
    chose it; the held-out ECE was 0.0215 against Platt's 0.0164)."""
    total = 0.0
    for hold, fit in _folds((c, s), k, seed):
        cal = _score_for(method).fit(s[fit], c[fit])
        total += float(np.sum(metrics.log_loss(cal.transform(s[hold]), c[hold])))
    return total / len(s)


def _cv_reg_crps(m, v, y, d, method: str, k: int, seed: int) -> float:
    """Mean ``k``-fold cross-validated CRPS of a regressor map's calibrated distribution, in units of
    the raw sd (:func:`metrics.quantile_crps` on its quantiles): a proper rule, where the PIT ECE of a
    fold's ~50 cars is a noisy, improper one."""
    total = 0.0
    levels = metrics.CRPS_LEVELS[:, None]
    for hold, fit in _folds((d, y, v, m), k, seed):
        cal = _regressor_for(method).fit(m[fit], v[fit], y[fit], d[fit])
        shape = (len(levels), len(hold))
        mh, vh, dh = (np.broadcast_to(a[hold], shape) for a in (m, v, d))
        q = cal.ppf(mh.ravel(), vh.ravel(), np.broadcast_to(levels, shape).ravel(), dh.ravel())
        sd = np.sqrt(v[hold])
        total += float(np.sum(metrics.quantile_crps(y[hold] / sd, q.reshape(shape) / sd)))
    return total / len(m)


class CalibratorSet:
    """Score + six regressor calibrators. ``method`` is ``auto`` (per variable, the candidate of
    ``calibrators.methods`` with the lowest cross-validated proper score on the fit batch: log-loss for
    the score and the flip probability, CRPS for each regressor) or one registered method for all."""

    def __init__(
        self, method: str = AUTO, min_isotonic: int = MIN_ISOTONIC, cv_folds: int = 5, seed: int = 0
    ):
        self.method = method
        self.min_isotonic = min_isotonic
        self.cv_folds = cv_folds
        self.seed = seed

    def fit(self, samples: CalibrationSamples, model_sha256: str | None = None) -> CalibratorSet:
        check_fit_method(self.method)
        if samples.n_cls < 2 or samples.n_reg < 2:
            raise ValueError(
                f"too few calibration samples: {samples.n_cls} scored detections and {samples.n_reg} matched boxes"
            )
        s, c = samples.scores, samples.correct.astype(np.float64)
        self.chosen_: dict[str, str] = {}
        self.chosen_["score"] = self._choose(
            samples.n_cls,
            lambda meth: _cv_score_logloss(s, c, meth, self.cv_folds, self.seed),
            "score",
        )
        self.score_ = _score_for(self.chosen_["score"]).fit(s, c)
        self.regressors_: dict[str, Regressor] = {}
        d = samples.reg_distance
        for k, name in enumerate(REGRESSORS):
            m, v, y = samples.mean[:, k], samples.variance[:, k], samples.target[:, k]
            meth = self._choose(
                samples.n_reg,
                lambda meth, m=m, v=v, y=y: _cv_reg_crps(m, v, y, d, meth, self.cv_folds, self.seed),
                "regressor",
            )
            self.chosen_[name] = meth
            self.regressors_[name] = _regressor_for(meth).fit(m, v, y, d)
        self.heading_ = self._fit_heading(samples)
        self.correlation_ = self._fit_correlation(samples)
        self.n_samples_ = {"cls": samples.n_cls, "reg": samples.n_reg}
        self.model_sha256_ = model_sha256
        self.created_at_ = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        self.fit_metrics_ = self.evaluate(samples)["table"]
        return self

    def _fit_heading(self, samples: CalibrationSamples) -> HeadingCalibrator:
        """The flip probability (calibrated like the score) and conditional yaw widths, on the calibrated
        (cos, sin) variances; ``identity`` leaves the heading uncalibrated."""
        if self.method == "identity":
            return HeadingCalibrator.identity()
        cal_var = self.calibrated_variance(samples.variance, samples.reg_distance)
        p_raw = heading_geometry(samples.mean, cal_var)[2]
        flipped = heading_errors(samples.mean, samples.target)[1].astype(np.float64)
        flip_method = self._choose(
            samples.n_reg,
            lambda meth: _cv_score_logloss(p_raw, flipped, meth, self.cv_folds, self.seed),
            "score",
        )
        return HeadingCalibrator(type(_score_for(flip_method))).fit(samples.mean, cal_var, samples.target)

    def _fit_correlation(self, samples: CalibrationSamples) -> ErrorCorrelation:
        """One correlation per pair of metric errors, normalised by the calibrated sds the set serves
        (after the regressors and the heading are fitted); ``identity`` leaves them uncorrelated."""
        if self.method == "identity":
            return ErrorCorrelation.zero("zero: method identity")
        msd = self.second_moment(samples.variance, samples.reg_distance)
        return ErrorCorrelation().fit(samples.mean, msd, samples.target, self.heading_.scale_)

    def _choose(self, n: int, cv, part: str) -> str:
        """``auto``'s map for ``part`` ("score" or "regressor") on ``n`` samples: the candidate with the
        lowest cross-validated score ``cv(method)``; below ``min_isotonic`` samples only the small-batch
        candidates compete, and below two per fold none (:data:`AUTO_FALLBACK`)."""
        if self.method != AUTO:
            return self.method
        if n < 2 * self.cv_folds:
            return AUTO_FALLBACK
        errs = {meth: cv(meth) for meth in auto_candidates(part, small=n < self.min_isotonic)}
        return min(errs, key=errs.get)

    @classmethod
    def identity(cls, model_sha256: str | None = None) -> CalibratorSet:
        """The uncalibrated baseline, as a set (version 0 of a bundle without fitted calibrators)."""
        self = cls("identity")
        self.score_ = method("identity").score_calibrator()
        self.regressors_ = {
            n: RegressorCalibrator("identity").fit(np.zeros(2), np.ones(2), np.array([-1.0, 1.0]))
            for n in REGRESSORS
        }
        self.chosen_ = {"score": "identity", **{n: "identity" for n in REGRESSORS}}
        self.heading_ = HeadingCalibrator.identity()
        self.correlation_ = ErrorCorrelation.zero("zero: uncalibrated")
        self.n_samples_ = {"cls": 0, "reg": 0}
        self.model_sha256_ = model_sha256
        self.created_at_ = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        self.fit_metrics_ = {}
        return self

    @classmethod
    def combine(
        cls, current: CalibratorSet, new: CalibratorSet, take_new: Mapping[str, bool]
    ) -> CalibratorSet:
        """A set holding, for each part (``"score"`` and the six regressors, see :data:`PARTS`), the
        calibrator of ``new`` where ``take_new[part]`` is true and that of ``current`` otherwise.

        Both sets must be bound to the same model (``model_sha256_``); the result is bound to it too.
        ``chosen_`` and the ``fit_metrics_`` columns follow each part's source (each column is that
        calibrator's metric on its own fit samples; ``avg`` is their mean when all seven are known);
        ``n_samples_`` gives ``cls`` of the score calibrator's source and ``reg`` of ``new`` when any
        regressor comes from it (each regressor also carries its own count). The calibrators are
        copied, so neither input is shared with the result. ``method`` is the common fit method of the
        sources used, ``auto`` (chosen per variable) where they differ.
        """
        if set(take_new) != set(PARTS):
            raise ValueError(f"take_new must name exactly {', '.join(PARTS)} (got {', '.join(take_new)})")
        if take_new[HEADING_PAIR[0]] != take_new[HEADING_PAIR[1]]:
            raise ValueError(
                "cos_yaw and sin_yaw are taken together: the heading calibrator is fitted on both"
            )
        if current.model_sha256_ != new.model_sha256_:
            raise ValueError(
                f"cannot combine calibrators of model {str(current.model_sha256_)[:12]}... "
                f"with those of model {str(new.model_sha256_)[:12]}..."
            )
        src = {p: new if take_new[p] else current for p in PARTS}
        methods = {s.method for s in src.values()}
        self = cls(methods.pop() if len(methods) == 1 else AUTO, new.min_isotonic, new.cv_folds, new.seed)
        self.score_ = copy.deepcopy(src["score"].score_)
        self.regressors_ = {n: copy.deepcopy(src[n].regressors_[n]) for n in REGRESSORS}
        self.chosen_ = {p: src[p].chosen_[p] for p in PARTS}
        self.heading_ = copy.deepcopy(src["cos_yaw"].heading_)  # fitted on that source's pair
        reg_src = new if any(take_new[n] for n in REGRESSORS) else current
        # the correlations are scale-free (normalised errors): the refit's when any regressor is taken
        self.correlation_ = copy.deepcopy(reg_src.correlation_)
        self.n_samples_ = {
            "cls": int(src["score"].n_samples_.get("cls", 0)),
            "reg": int(reg_src.n_samples_.get("reg", 0)),
        }
        self.model_sha256_ = new.model_sha256_
        self.created_at_ = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        fm: dict[str, float] = {}
        for p in PARTS:
            v = src[p].fit_metrics_.get(TABLE_COLUMN[p])
            if isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v):
                fm[TABLE_COLUMN[p]] = float(v)
        if len(fm) == len(PARTS):
            fm["avg"] = float(np.mean(list(fm.values())))
        self.fit_metrics_ = fm
        return self

    # -- applying -----------------------------------------------------------------------------------
    def calibrate_scores(self, scores: np.ndarray) -> np.ndarray:
        return self.score_.transform(scores)

    def centre_offsets(self) -> np.ndarray:
        """(6,) how far each regressor's calibrated distribution is centred from the predicted mean, in
        units of the raw sd: the mean of its standardised calibrated quantiles at the levels k / 200. An
        isotonic map moves it (a domain's bias, e.g. longer cars); Gaussian and conformal ones are
        symmetric about the prediction (0)."""
        got = getattr(self, "_offsets", None)
        if got is not None and got[0] is self.regressors_:
            return got[1]
        out = np.zeros(len(REGRESSORS))
        for k, n in enumerate(REGRESSORS):
            cal = self.regressors_[n]
            if not cal.gaussian and METHODS[cal.method].kind == "location-scale":
                out[k] = float(np.mean(cal.ppf(np.zeros(len(GRID)), np.ones(len(GRID)), GRID)))
        self._offsets = (self.regressors_, out)
        return out

    def second_moment(
        self,
        variance: np.ndarray,
        distance: np.ndarray | None = None,
        calibrated: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 6) calibrated mean squared error about the predicted mean: the calibrated variance plus
        the squared :meth:`centre_offsets` (equal to the variance where the distribution is centred).
        cos and sin keep their calibrated variance: the heading calibrator's scale, fitted on those,
        already makes the yaw sd the RMS yaw error about the served heading. ``calibrated``: the
        :meth:`calibrated_variance` of ``variance`` when the caller has it already."""
        v = np.asarray(variance, dtype=np.float64).reshape(-1, len(REGRESSORS))
        offsets = self.centre_offsets() * (np.arange(len(REGRESSORS)) >= 2)
        cal = self.calibrated_variance(v, distance) if calibrated is None else calibrated
        return cal + v * offsets**2

    def covariance(
        self, mean: np.ndarray, variance: np.ndarray, distance: np.ndarray | None = None
    ) -> np.ndarray:
        """(N, 5, 5) calibrated covariance of the x, y, l, w, yaw errors about the served box (see
        calibrators.covariance) from encoding means and raw variances (N, 6); ``distance`` picks a
        conformal calibrator's band."""
        return self.correlation_.covariance(
            mean, self.second_moment(variance, distance), self.heading_.scale_
        )

    def raw_score_cutoff(self, threshold: float, resolution: int = 10_001) -> float:
        """A raw score below which no calibrated score reaches ``threshold``: every score map is monotone
        non-decreasing, so raw scores under the grid point just before the first that reaches it are safe
        to drop before NMS."""
        grid = np.linspace(0.0, 1.0, resolution)
        reach = np.flatnonzero(self.calibrate_scores(grid) >= threshold)
        if len(reach) == 0:
            return 1.0
        return float(grid[max(reach[0] - 1, 0)])

    def pit(
        self, mean: np.ndarray, variance: np.ndarray, target: np.ndarray, distance: np.ndarray | None = None
    ) -> np.ndarray:
        """Calibrated PIT values, (N, 6); ``distance`` (m) picks the band of a conformal calibrator."""
        return np.column_stack(
            [
                self.regressors_[n].cdf(mean[:, k], variance[:, k], target[:, k], distance)
                for k, n in enumerate(REGRESSORS)
            ]
        ).reshape(-1, len(REGRESSORS))

    def calibrated_variance(self, variance: np.ndarray, distance: np.ndarray | None = None) -> np.ndarray:
        return np.column_stack(
            [
                self.regressors_[n].calibrated_variance(variance[:, k], distance)
                for k, n in enumerate(REGRESSORS)
            ]
        ).reshape(-1, len(REGRESSORS))

    def evaluate(self, samples: CalibrationSamples, levels=(0.68, 0.95)) -> dict[str, Any]:
        """Table II row, NLL (Gaussian part only), coverage, sharpness and ECE per distance band."""
        scores = self.calibrate_scores(samples.scores) if samples.n_cls else samples.scores
        d = samples.reg_distance
        pit = (
            self.pit(samples.mean, samples.variance, samples.target, d) if samples.n_reg else np.zeros((0, 6))
        )
        table = metrics.calibration_table(scores, samples.correct, pit, REGRESSORS)
        cal_var = self.calibrated_variance(samples.variance, d) if samples.n_reg else samples.variance
        coverage = {
            f"{lvl:g}": {n: metrics.interval_coverage(pit[:, k], lvl) for k, n in enumerate(REGRESSORS)}
            for lvl in levels
        }
        bands = metrics.ece_by_distance(
            (scores, samples.correct), samples.cls_distance, metrics.classification_ece
        )
        coverage_bands = {
            f"{lvl:g}": {
                n: metrics.ece_by_distance(
                    (pit[:, k],), d, lambda u, lvl=lvl: metrics.interval_coverage(u, lvl)
                )
                for k, n in enumerate(REGRESSORS)
            }
            for lvl in levels
        }
        reg_bands = {
            n: metrics.ece_by_distance((pit[:, k],), samples.reg_distance, metrics.pit_ece)
            for k, n in enumerate(REGRESSORS)
        }
        return {
            "table": table,
            "n_cls": samples.n_cls,
            "n_reg": samples.n_reg,
            "mce_cls": metrics.classification_mce(scores, samples.correct),
            "coverage": coverage,
            "coverage_by_distance": coverage_bands,
            "sharpness": {n: metrics.sharpness(cal_var[:, k]) for k, n in enumerate(REGRESSORS)}
            if samples.n_reg
            else {},
            "ece_by_distance": {"cls": bands, **reg_bands},
            "heading": self.heading_metrics(samples, levels),
            **self.joint_metrics(samples, levels),
        }

    def joint_metrics(self, samples: CalibrationSamples, levels=(0.68, 0.95)) -> dict[str, Any]:
        """Coverage of the 2-D ellipses of (x, y) and (x, l) (chi-square 2-dof quantiles of the matched
        errors' Mahalanobis distance), with the fitted correlations and without (``_independent``); the
        fitted correlations and those observed on these samples (normalised errors, about zero)."""
        if samples.n_reg == 0:
            return {"ellipse_coverage": {}, "ellipse_coverage_independent": {}, "correlation": {}}
        msd = self.second_moment(samples.variance, samples.reg_distance)
        sd = metric_sd(samples.mean, msd, self.heading_.scale_)
        errors = metric_errors(samples.mean, samples.target)
        cov = joint_covariance(sd, self.correlation_.matrix_)
        diag = sd[:, :, None] ** 2 * np.eye(sd.shape[1])[None]
        return {
            "ellipse_coverage": ellipse_coverage(errors, cov, levels),
            "ellipse_coverage_independent": ellipse_coverage(errors, diag, levels),
            "correlation": {
                "source": self.correlation_.source_,
                "fitted": pair_values(self.correlation_.matrix_),
                "observed": pair_values(pairwise_correlation(normalised_errors(errors, sd))[0]),
            },
        }

    def heading_metrics(self, samples: CalibrationSamples, levels=(0.68, 0.95)) -> dict[str, Any]:
        """Flip rate and flip-probability ECE; yaw coverage of the conditional intervals among unflipped
        matches, and over all matches (a flip counts as a miss)."""
        if samples.n_reg == 0:
            return {"n": 0}
        cal_var = self.calibrated_variance(samples.variance, samples.reg_distance)
        _, yaw_sd, _ = heading_geometry(samples.mean, cal_var)
        err, flipped = heading_errors(samples.mean, samples.target)
        p_flip = self.heading_.flip_probability(samples.mean, cal_var)
        cover = {f"{lvl:g}": np.abs(err) <= self.heading_.half_width(yaw_sd, lvl) + 1e-12 for lvl in levels}
        keep = ~flipped
        return {
            "n": int(samples.n_reg),
            "flip_rate": float(flipped.mean()),
            "flip_probability_mean": float(p_flip.mean()),
            "flip_ece": metrics.classification_ece(p_flip, flipped),
            "yaw_coverage": {
                k: float(v[keep].mean()) if keep.any() else float("nan") for k, v in cover.items()
            },
            "yaw_coverage_all": {k: float(v.mean()) for k, v in cover.items()},
        }

    # -- serialization ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "created_at": self.created_at_,
            "model_sha256": self.model_sha256_,
            "method": self.method,
            "chosen": self.chosen_,
            "n_samples": self.n_samples_,
            "fit_metrics": _finite_or_none(self.fit_metrics_),
            "score": self.score_.to_dict(),
            "regressors": {n: self.regressors_[n].to_dict() for n in REGRESSORS},
            "heading": self.heading_.to_dict(),
            "correlation": self.correlation_.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Any, expected_model_sha256: str | None = None) -> CalibratorSet:
        """A set read back from :meth:`to_dict`'s form; CalibratorFormatError (naming the problem) for
        anything else, whatever inside the document is broken."""
        try:
            return cls._from_dict(d, expected_model_sha256)
        except CalibratorFormatError:
            raise
        except (TypeError, ValueError, OverflowError, KeyError, IndexError, AttributeError) as exc:
            raise CalibratorFormatError(f"calibrators: malformed ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_dict(cls, d: Any, expected_model_sha256: str | None) -> CalibratorSet:
        if not isinstance(d, dict):
            raise CalibratorFormatError("calibrators: expected a JSON object")
        if d.get("schema") != SCHEMA:
            raise CalibratorFormatError(
                f"calibrators: not a calidet calibrator file (schema {d.get('schema')!r})"
            )
        if d.get("schema_version") != SCHEMA_VERSION:
            raise CalibratorFormatError(
                f"calibrators: unsupported schema_version {d.get('schema_version')!r} (this build reads {SCHEMA_VERSION})"
            )
        sha = d.get("model_sha256")
        if expected_model_sha256 is not None and sha != expected_model_sha256:
            raise CalibratorFormatError(
                f"calibrators: fitted for model {str(sha)[:12]}..., not for this model {expected_model_sha256[:12]}..."
            )
        regs = d.get("regressors")
        if not isinstance(regs, dict) or set(regs) != set(REGRESSORS):
            raise CalibratorFormatError(f"calibrators: regressors must be exactly {', '.join(REGRESSORS)}")
        try:
            fit_method = check_fit_method(d.get("method", AUTO))
        except ValueError as exc:
            raise CalibratorFormatError(f"calibrators: {exc}") from None
        self = cls(fit_method)
        self.score_ = score_calibrator_from_dict(d.get("score"))
        self.regressors_ = {n: regressor_from_dict(regs[n], f"regressor {n}") for n in REGRESSORS}
        self.chosen_ = {"score": self.score_.method, **{n: self.regressors_[n].method for n in REGRESSORS}}
        stored = d.get("chosen")  # the registry names the fit chose (a map's own name may differ: platt)
        if isinstance(stored, dict) and set(stored) == set(self.chosen_):
            try:
                self.chosen_ = {k: check_fit_method(v) for k, v in stored.items()}
            except (TypeError, ValueError):
                pass  # a malformed record: keep the names the maps give themselves
        # files written before the heading model: raw flip probability, Gaussian yaw intervals
        self.heading_ = (
            HeadingCalibrator.from_dict(d["heading"]) if "heading" in d else HeadingCalibrator.identity()
        )
        # files written before the joint model, or with a malformed block: zero correlation, and
        # ``correlation_.source_`` says so (the detect response carries it)
        self.correlation_ = ErrorCorrelation.load(d.get("correlation"))
        ns = d.get("n_samples", {})
        if not isinstance(ns, dict):
            raise CalibratorFormatError("calibrators: n_samples must be an object")
        self.n_samples_ = {str(k): count(v, f"calibrators: n_samples.{k}") for k, v in ns.items()}
        self.model_sha256_ = sha
        self.created_at_ = str(d.get("created_at", ""))
        fm = d.get("fit_metrics") or {}
        if not isinstance(fm, dict):
            raise CalibratorFormatError("calibrators: fit_metrics must map names to numbers or null")
        # null: a metric that was not finite when written (to_dict writes NaN as null)
        self.fit_metrics_ = {
            str(k): float("nan") if v is None else number(v, f"calibrators: fit_metrics.{k}")
            for k, v in fm.items()
        }
        return self

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes, expected_model_sha256: str | None = None) -> CalibratorSet:
        try:
            data = json.loads(text, parse_constant=refuse_json_constant)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibratorFormatError(f"calibrators: not valid JSON ({exc})") from None
        return cls.from_dict(data, expected_model_sha256)

    def save(self, path: str | Path) -> str:
        """Atomic write (temp file, fsync, rename); returns the file's sha256."""
        return atomic_write(path, self.to_json().encode())

    @classmethod
    def load(cls, path: str | Path, expected_model_sha256: str | None = None) -> CalibratorSet:
        return cls.from_json(Path(path).read_bytes(), expected_model_sha256)


def _finite_or_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (float(v) if v is not None and np.isfinite(v) else None) for k, v in d.items()}


def atomic_write(path: str | Path, data: bytes) -> str:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # readable like any written file, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return hashlib.sha256(data).hexdigest()
