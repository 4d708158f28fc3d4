"""What the routes call: detection with calibrated uncertainty, and recalibration on a labelled batch.

Blocking work (BEV, onnxruntime, decoding, fitting) runs in worker threads, never on the event loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from calibrators import CalibrationSamples, CalibratorSet, compute_intervals, samples_from_detections
from calibrators.calset import HEADING_PAIR, PARTS, TABLE_COLUMN, heading_pair_better
from calibrators.covariance import N_VAR
from calibrators.covariance import VARIABLES as METRIC_VARIABLES
from detector.bundle import Bundle
from detector.codec import REGRESSORS
from detector.decode import Detections
from detector.evaluation import FrameGT, outside_image
from detector.runtime import DetectorRuntime

from .store import ActiveCalibration, CalibrationStore

IDENTITY = CalibratorSet.identity()
VARIABLES = ("cls", *REGRESSORS)  # the hold-out table's columns, judged one by one


def _r(v: float, nd: int = 5) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


_EXACT = 2.0**52  # beyond this a float64 has no fraction left to round


def rounded(a: np.ndarray, nd: int) -> list:
    """``[_r(v, nd) for v in a]`` for a whole array at once (nested lists for 2-D): :func:`rounded_many`
    of one array."""
    return rounded_many([(a, nd)])[0]


def rounded_many(groups: Sequence[tuple[np.ndarray, int]]) -> list[list]:
    """Each ``(array, decimals)`` as :func:`_r` rounds it element by element (nested lists for 2-D), all
    groups in one vectorised pass, to the bit: Python's round is the exact decimal rounding (half to
    even) of the binary value, and ``rint(a * 10**nd) / 10**nd`` is the same number wherever
    ``a * 10**nd`` lies clear of a tie by more than its own rounding error (the division of two exact
    values is correctly rounded, as strtod is); the few values next to a tie, too large, or not finite
    go through :func:`_r` itself."""
    arrays = [np.asarray(a, dtype=np.float64) for a, _ in groups]
    sizes = [a.size for a in arrays]
    src = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0)
    scale = np.repeat([10.0**nd for _, nd in groups], sizes)
    with np.errstate(over="ignore", invalid="ignore"):
        t = src * scale
        near_tie = np.abs(t - np.floor(t) - 0.5) <= 1e-9 * np.maximum(1.0, np.abs(t))
        odd = near_tie | ~(np.abs(t) < _EXACT)
        y = np.rint(t) / scale
    fix = np.flatnonzero(odd).tolist()
    if fix:
        digits = np.repeat([nd for _, nd in groups], sizes)
        flat = y.tolist()
        for i in fix:
            flat[i] = _r(src[i], int(digits[i]))
    out = []
    lo = 0
    for a, size in zip(arrays, sizes, strict=True):
        if not fix:
            out.append(y[lo : lo + size].reshape(a.shape).tolist())
        elif a.ndim <= 1:
            out.append(flat[lo : lo + size])
        else:  # 2-D: rows of the flat list
            rows, cols = a.shape
            out.append([flat[lo + r * cols : lo + (r + 1) * cols] for r in range(rows)])
        lo += size
    return out


def covariance_info(cs: CalibratorSet) -> dict[str, Any]:
    """What every detection's ``covariance`` means: its variables in order and the correlation matrix
    it was built with, and where that came from (``fitted``, or ``zero: <why>``)."""
    return {
        "variables": list(METRIC_VARIABLES),
        "correlation": rounded(cs.correlation_.matrix_, 6),
        "source": cs.correlation_.source_,
    }


class Engine:
    def __init__(self, bundle: Bundle, runtime: DetectorRuntime, store: CalibrationStore) -> None:
        self.bundle = bundle
        self.runtime = runtime
        self.store = store
        # raw-score cutoff per (calibration version, calibrated, threshold): a 10 k-point grid through
        # the score calibrator, the same answer for every request until the version changes
        self._cutoffs: dict[tuple[int, bool, float], tuple[CalibratorSet, float]] = {}

    def raw_score_cutoff(self, version: int, cs: CalibratorSet, calibrated: bool, threshold: float) -> float:
        key = (version, calibrated, float(threshold))
        hit = self._cutoffs.get(key)
        if hit is not None and hit[0] is cs:
            return hit[1]
        cutoff = cs.raw_score_cutoff(threshold)
        if len(self._cutoffs) >= 64:
            self._cutoffs.clear()
        self._cutoffs[key] = (cs, cutoff)
        return cutoff

    # -- detect -----------------------------------------------------------------------------------
    def detect(
        self,
        clouds: list[np.ndarray],
        score_threshold: float,
        levels: tuple[float, ...],
        calibrated: bool,
        stats: dict[str, float] | None = None,
    ) -> dict[str, Any]:
        """Detections of each cloud; ``stats`` (optional) receives ``build_ms``, the part of the frames'
        ``calibration`` time spent building the answer's dicts (the service's Server-Timing ``build``)."""
        cal = self.store.active()  # one consistent set for the whole request
        cs = cal.calibrators if calibrated else IDENTITY
        cutoff = self.raw_score_cutoff(cal.version, cs, calibrated, score_threshold)
        dets, timings = self.runtime.detect_batch(clouds, cutoff)
        frames = []
        build_ms = 0.0
        for pts, det, tm in zip(clouds, dets, timings, strict=True):
            t0 = time.perf_counter()
            body, t_build = self._frame(det, cs, score_threshold, levels)
            cal_ms = (time.perf_counter() - t0) * 1e3
            build_ms += (time.perf_counter() - t_build) * 1e3 if t_build else 0.0
            frames.append(
                {
                    "points": int(len(pts)),
                    "points_in_range": int(tm.points_in_range),  # counted by the BEV pass
                    "detections": body,
                    "timing_ms": {
                        "bev": _r(tm.bev_ms, 3),
                        "session_wait": _r(tm.session_wait_ms, 3),
                        "inference": _r(tm.inference_ms, 3),
                        "decode_nms": _r(tm.decode_ms, 3),
                        "calibration": _r(cal_ms, 3),
                    },
                }
            )
        if stats is not None:
            stats["build_ms"] = build_ms
        return {
            "calibration_version": cal.version,
            "calibrated": calibrated,
            "covariance": covariance_info(cs),
            "frames": frames,
        }

    def _frame(
        self, det: Detections, cs: CalibratorSet, threshold: float, levels: tuple[float, ...]
    ) -> tuple[list[dict], float]:
        """The frame's detections as answered, and when building them began (perf_counter; 0: nothing
        to build)."""
        if len(det) == 0:
            return [], 0.0
        scores = cs.calibrate_scores(det.scores)
        keep = scores >= threshold
        if not keep.any():
            return [], 0.0
        idx = np.flatnonzero(keep)
        iv = compute_intervals(det.mean[idx], det.variance[idx], det.pixel_xy[idx], cs, levels)
        dist_names = {n: cs.regressors_[n].distribution for n in REGRESSORS}
        t_build = time.perf_counter()
        # every number rounded at once, one matrix per number of decimals, then the dicts filled in
        n, n_reg = len(idx), len(REGRESSORS)
        boxes = det.boxes[idx]
        metric = ("x", "y", "l", "w")
        r3, r4, r5, r6, r8, cov = rounded_many(
            [
                (det.pixel_xy[idx], 3),
                (
                    np.column_stack(
                        [boxes[:, :6], *(iv.metric[m][p][k] for p in levels for m in metric for k in (0, 1))]
                    ),
                    4,
                ),
                (
                    np.column_stack(
                        [
                            scores[idx],
                            det.scores[idx],
                            boxes[:, 6],
                            iv.flip_probability,
                            iv.estimate["yaw"],
                            *(iv.yaw_half[p] for p in levels),
                        ]
                    ),
                    5,
                ),
                (det.mean[idx], 6),
                (np.column_stack([det.variance[idx], iv.variance]), 8),
                (iv.covariance.reshape(n * N_VAR, N_VAR), 8),  # N_VAR rows per detection
            ]
        )
        dists = [dist_names[name] for name in REGRESSORS]
        keys = [f"{p:g}" for p in levels]
        out = []
        for j in range(n):
            b, f, m, v = r4[j], r5[j], r6[j], r8[j]
            intervals = {}
            for li, key in enumerate(keys):
                o = 6 + 8 * li
                intervals[key] = {
                    "x": [b[o], b[o + 1]],
                    "y": [b[o + 2], b[o + 3]],
                    "l": [b[o + 4], b[o + 5]],
                    "w": [b[o + 6], b[o + 7]],
                    "yaw": {"center": f[4], "half_width": f[5 + li]},
                }
            out.append(
                {
                    "class": "Car",
                    "score": f[0],
                    "raw_score": f[1],
                    "box": {"x": b[0], "y": b[1], "z": b[2], "l": b[3], "w": b[4], "h": b[5], "yaw": f[2]},
                    "pixel": {"x": r3[j][0], "y": r3[j][1]},
                    "encoding": {
                        name: {
                            "mean": m[k],
                            "variance_raw": v[k],
                            "variance_calibrated": v[n_reg + k],
                            "distribution": dists[k],
                        }
                        for k, name in enumerate(REGRESSORS)
                    },
                    "flip_probability": f[3],
                    "intervals": intervals,
                    "covariance": cov[N_VAR * j : N_VAR * (j + 1)],
                }
            )
        return out, t_build

    # -- recalibrate ------------------------------------------------------------------------------
    def samples(self, clouds: list[np.ndarray], labels: list[FrameGT]) -> list[CalibrationSamples]:
        """Calibration samples per frame; inference in batches of four to bound memory. A frame labelled
        only inside its camera image (a calib given) takes no classification sample outside it."""
        dets: list[Detections] = []
        for i in range(0, len(clouds), 4):
            dets.extend(self.runtime.detect_batch(clouds[i : i + 4])[0])
        return [
            samples_from_detections(
                d, gb, gi, det_ignore=None if cal is None else outside_image(d.boxes, cal)
            )
            for d, (gb, gi, cal) in zip(dets, labels, strict=True)
        ]

    def recalibrate(
        self,
        clouds: list[np.ndarray],
        labels: list[FrameGT],
        method: str,
        holdout: float,
        force: bool,
        seed: int,
    ) -> dict[str, Any]:
        """Fit a new set on the fit part of the batch and judge it per variable on the hold-out (see
        :func:`judge`): the version stored is the active set with the better refitted calibrators swapped
        in (activated), the refit itself when no variable improves or there is no hold-out (not
        activated), or the refit whole with ``force`` (activated)."""
        t0 = time.perf_counter()
        with self.store.transaction():
            pass  # a read-only store refuses now, before the fit's work (StoreUnwritable)
        n_cars = sum(len(boxes) for boxes, _, _ in labels)
        if n_cars < 2:  # the fit needs two matched cars: refused before the batch's inference is run
            raise ValueError(
                f"the labels hold {n_cars} Car boxes, and a refit needs at least 2 matched cars "
                "(send labels with cars)"
            )
        per_frame = self.samples(clouds, labels)
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(per_frame))
        n_hold = int(round(len(per_frame) * holdout))
        if holdout > 0 and len(per_frame) >= 2:  # a hold-out was asked for: at least one frame each side
            n_hold = min(max(n_hold, 1), len(per_frame) - 1)
        hold_idx, fit_idx = order[:n_hold], order[n_hold:]
        fit = CalibrationSamples.concat([per_frame[i] for i in fit_idx])
        held = CalibrationSamples.concat([per_frame[i] for i in hold_idx])
        if fit.n_cls < 2 or fit.n_reg < 2:
            raise ValueError(
                f"too few calibration samples in the fit part: {fit.n_cls} scored detections, "
                f"{fit.n_reg} matched boxes (send more frames or labels with cars)"
            )
        new = CalibratorSet(method).fit(fit, model_sha256=self.bundle.onnx_sha256)
        with self.store.transaction():
            current: ActiveCalibration = self.store.active()
            before = current.calibrators.evaluate(held) if held.n_cls and held.n_reg else None
            refit = new.evaluate(held) if held.n_cls and held.n_reg else None
            per_variable = judge(_raw(before), _raw(refit), force)
            take_new = {p: per_variable[TABLE_COLUMN[p]]["taken"] == "new" for p in PARTS}
            n_new = sum(take_new.values())
            if force:
                stored, activate, decision, reason = new, True, "forced", "forced"
            elif before is None:
                stored, activate, decision = new, False, "no_holdout"
                reason = "no held-out samples to compare on; not activated (use force=true)"
            elif n_new == 0:  # stored for the record (activate it by hand), not activated
                stored, activate, decision = new, False, "kept_current"
                reason = (
                    f"no variable's held-out ECE is below version {current.version}'s "
                    f"(new vs current: {_compare(per_variable)}); not activated"
                )
            else:
                combined = n_new < len(PARTS)
                stored = CalibratorSet.combine(current.calibrators, new, take_new) if combined else new
                activate, decision = True, "mixed" if combined else "new"
                kept = [v for v, d in per_variable.items() if d["taken"] == "current"]
                reason = f"held-out ECE (new vs current) lower for {_compare(per_variable, 'new')}" + (
                    f"; kept version {current.version}'s calibrators for {', '.join(kept)}" if kept else ""
                )
            after = refit if stored is new else stored.evaluate(held)
            if activate and not force:
                reason += f"; held-out avg ECE {after['table']['avg']:.4f} <= {before['table']['avg']:.4f}"
            curves = (
                {"before": _curves(current.calibrators, held), "after": _curves(stored, held)}
                if held.n_cls
                else None
            )
            evaluation = {
                "curves": curves,
                "holdout_frames": int(len(hold_idx)),
                "fit_frames": int(len(fit_idx)),
                "n_fit": {"cls": fit.n_cls, "reg": fit.n_reg},
                "n_holdout": {"cls": held.n_cls, "reg": held.n_reg},
                "ece_before": _table(before),
                "ece_after": _table(after),
                "ece_refit": _table(refit),
                "per_variable": per_variable,
                "decision": decision,
                "stored": "refit" if stored is new else "combined",
                "chosen": stored.chosen_,
            }
            version = self.store.add_version(stored, current.version, method, evaluation, activate, reason)
        return {
            "version": version,
            "parent": current.version,
            "activated": activate,
            "reason": reason,
            "method": method,
            **evaluation,
            "seconds": round(time.perf_counter() - t0, 3),
        }


def _curves(cs: CalibratorSet, held: CalibrationSamples) -> dict[str, Any]:
    """Reliability curve of the scores and regression calibration curves on the hold-out, for plots."""
    from calibrators.metrics import regression_calibration_curve, reliability_curve

    rc = reliability_curve(cs.calibrate_scores(held.scores), held.correct)
    out: dict[str, Any] = {
        "score": {
            "mean_score": [_r(v) for v in rc.mean_score],
            "fraction_correct": [_r(v) for v in rc.fraction_correct],
            "count": [int(c) for c in rc.count],
        }
    }
    if held.n_reg:
        pit = cs.pit(held.mean, held.variance, held.target, held.reg_distance)
        for k, n in enumerate(REGRESSORS):
            levels, obs = regression_calibration_curve(pit[:, k])
            out[n] = {"levels": [_r(v) for v in levels], "observed": [_r(v) for v in obs]}
    return out


def _table(ev: dict[str, Any] | None) -> dict[str, float | None] | None:
    return None if ev is None else {k: _r(v, 6) for k, v in ev["table"].items()}


def _raw(ev: dict[str, Any] | None) -> dict[str, float] | None:
    return None if ev is None else ev["table"]


def judge(
    before: dict[str, float] | None, refit: dict[str, float] | None, force: bool
) -> dict[str, dict[str, Any]]:
    """Per variable (``cls`` and each regressor): the hold-out ECE of the active calibrator and of the
    refit, and which of the two serves that variable from now on. The refit is taken where its ECE is
    strictly lower (ties and incomparable values keep the current one), or everywhere with ``force``;
    cos_yaw and sin_yaw by their summed ECE, together (``calibrators.calset.HEADING_PAIR``)."""
    out: dict[str, dict[str, Any]] = {}
    pair = heading_pair_better(before or {}, refit or {})
    for var in VARIABLES:
        cur = float(before[var]) if before and var in before else float("nan")
        new = float(refit[var]) if refit and var in refit else float("nan")
        better = pair if var in HEADING_PAIR else math.isfinite(cur) and math.isfinite(new) and new < cur
        out[var] = {
            "ece_current": _r(cur, 6),
            "ece_new": _r(new, 6),
            "taken": "new" if force or better else "current",
        }
    return out


def _compare(per_variable: dict[str, dict[str, Any]], taken: str | None = None) -> str:
    """``cls 0.1800 vs 0.0960, ...`` (new vs current) for the variables that took ``taken`` (all if None)."""

    def f(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.4f}"

    return ", ".join(
        f"{var} {f(d['ece_new'])} vs {f(d['ece_current'])}"
        for var, d in per_variable.items()
        if taken is None or d["taken"] == taken
    )
