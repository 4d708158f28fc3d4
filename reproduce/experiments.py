"""The paper's measurements as pure functions of calibration samples (no I/O, no models).

Table II rows, the recalibration-size study of Fig. 6, metric-space interval coverage, ECE and interval
coverage per distance band, the error correlation of Fig. 7 and the small refit over many draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from calibrators import CalibrationSamples, CalibratorSet
from calibrators.intervals import METRIC, compute_intervals
from detector.codec import decode_boxes

TABLE_COLUMNS = ("cls", "cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l", "avg")
FIG6_FRACTIONS = (1.0, 0.1, 0.01, 0.004, 0.001)


def ece_row(calset: CalibratorSet, samples: CalibrationSamples) -> dict[str, float]:
    """One Table II row: ECE of the score, of each regressor, and their average."""
    table = calset.evaluate(samples)["table"]
    return {c: float(table[c]) for c in TABLE_COLUMNS}


def table2(
    base_recal: CalibrationSamples,
    base_eval: CalibrationSamples,
    calib_recal: CalibrationSamples,
    calib_eval: CalibrationSamples,
) -> tuple[dict[str, dict[str, float]], dict[str, CalibratorSet]]:
    """Table II: the six rows of the paper, fitted on recal and measured on eval; and the fitted sets."""
    fitted = {
        "Temp. Scaling": CalibratorSet("temperature").fit(base_recal),
        "Isotonic Regr.": CalibratorSet("isotonic").fit(base_recal),
        "Calib. Loss + Temp. Scaling": CalibratorSet("temperature").fit(calib_recal),
        "Calib. Loss + Isotonic Regr.": CalibratorSet("isotonic").fit(calib_recal),
        "auto (ours, served)": CalibratorSet("auto").fit(base_recal),
    }
    ident = CalibratorSet.identity()
    rows = {
        "Uncalibrated (Baseline)": ece_row(ident, base_eval),
        "Calib. Loss": ece_row(ident, calib_eval),
        "Temp. Scaling": ece_row(fitted["Temp. Scaling"], base_eval),
        "Isotonic Regr.": ece_row(fitted["Isotonic Regr."], base_eval),
        "Calib. Loss + Temp. Scaling": ece_row(fitted["Calib. Loss + Temp. Scaling"], calib_eval),
        "Calib. Loss + Isotonic Regr.": ece_row(fitted["Calib. Loss + Isotonic Regr."], calib_eval),
        "auto (ours, served)": ece_row(fitted["auto (ours, served)"], base_eval),
    }
    return rows, fitted


def subsample_frames(
    parts: Sequence[CalibrationSamples], fraction: float, rng: np.random.Generator
) -> CalibrationSamples:
    """A random ``fraction`` of the frames (at least one), their samples concatenated."""
    k = max(1, int(round(fraction * len(parts))))
    pick = rng.choice(len(parts), size=k, replace=False)
    return CalibrationSamples.concat([parts[i] for i in sorted(pick)])


def recal_size_study(
    recal_parts: Sequence[CalibrationSamples],
    eval_samples: CalibrationSamples,
    fractions: Sequence[float] = FIG6_FRACTIONS,
    seeds: int = 10,
    methods: Sequence[str] = ("temperature", "isotonic"),
) -> dict[str, Any]:
    """Fig. 6: eval ECE of calibrators fitted on a fraction of the recal frames, over several draws.

    A draw with fewer than two scored or matched samples cannot be fitted and is counted in ``failed``.
    """
    out: dict[str, Any] = {"frames": len(recal_parts), "fractions": list(fractions), "methods": {}}
    for method in methods:
        per: dict[str, Any] = {}
        for frac in fractions:
            draws = 1 if frac >= 1.0 else seeds
            avg, cols, failed, n_frames, n_reg = [], [], 0, 0, []
            for seed in range(draws):
                sub = subsample_frames(recal_parts, frac, np.random.default_rng(seed))
                n_frames = max(1, int(round(frac * len(recal_parts))))
                if sub.n_cls < 2 or sub.n_reg < 2:
                    failed += 1
                    continue
                row = ece_row(CalibratorSet(method).fit(sub), eval_samples)
                avg.append(row["avg"])
                cols.append([row[c] for c in TABLE_COLUMNS])
                n_reg.append(sub.n_reg)
            a = np.asarray(avg)
            per[f"{frac:g}"] = {
                "frames": n_frames,
                "draws": draws,
                "failed": failed,
                "matched_boxes_mean": float(np.mean(n_reg)) if n_reg else 0.0,
                "avg_ece": avg,
                "mean": float(a.mean()) if a.size else float("nan"),
                "std": float(a.std()) if a.size else float("nan"),
                "min": float(a.min()) if a.size else float("nan"),
                "max": float(a.max()) if a.size else float("nan"),
                "per_column_mean": dict(
                    zip(TABLE_COLUMNS, np.mean(cols, axis=0) if cols else np.full(8, np.nan), strict=True)
                ),
            }
        out["methods"][method] = per
    return out


def metric_truth(samples: CalibrationSamples) -> dict[str, np.ndarray]:
    """Ground-truth metric box parameters of the matched samples (needs ``reg_pixel``)."""
    b = decode_boxes(samples.target, samples.reg_pixel)  # the codec's own inverse of the targets
    return {"x": b[:, 0], "y": b[:, 1], "l": b[:, 3], "w": b[:, 4], "yaw": b[:, 6]}


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def metric_coverage(
    samples: CalibrationSamples, calset: CalibratorSet, level: float = 0.95
) -> dict[str, float]:
    """Fraction of true x, y, l, w, yaw inside the served central ``level`` interval (metric space)."""
    ok = np.all(np.isfinite(samples.reg_pixel), axis=1)
    if not ok.any():
        return {m: float("nan") for m in METRIC}
    s = samples.subset(np.arange(samples.n_cls), np.flatnonzero(ok))
    iv = compute_intervals(s.mean, s.variance, s.reg_pixel, calset, (level,))
    truth = metric_truth(s)
    out = {}
    for m in METRIC:
        lo, hi = iv.metric[m][level]
        if m == "yaw":  # conditional on the heading: a flipped heading (|error| > pi/2) is a miss here
            err = np.abs(_wrap(truth["yaw"] - iv.estimate["yaw"]))
            inside = err <= iv.yaw_half[level] + 1e-9
            kept = err <= np.pi / 2
            out["yaw|heading"] = float(inside[kept].mean()) if kept.any() else float("nan")
        else:
            inside = (truth[m] >= lo) & (truth[m] <= hi)
        out[m] = float(inside.mean())
    return out


def straight_ahead(
    samples: CalibrationSamples, max_bearing_deg: float = 6.0, max_heading_deg: float = 15.0
) -> np.ndarray:
    """Matched cars roughly straight in front of the sensor, facing towards it or away (Fig. 7)."""
    truth = metric_truth(samples)
    bearing = np.degrees(np.abs(np.arctan2(truth["y"], truth["x"])))
    heading = np.degrees(np.abs(_wrap(2.0 * truth["yaw"]))) / 2.0  # 0 when yaw is 0 or pi
    return (truth["x"] > 0) & (bearing <= max_bearing_deg) & (heading <= max_heading_deg)


def error_correlation(samples: CalibrationSamples, mask: np.ndarray | None = None) -> dict[str, Any]:
    """Fig. 7: errors of the longitudinal offset and of the length (metres), and their Pearson r.

    Longitudinal is along LiDAR x (our ``dx``; the paper's camera-frame ``dy``); lateral is our ``dy``.
    """
    sel = np.ones(samples.n_reg, bool) if mask is None else np.asarray(mask, bool)
    t, m = samples.target[sel], samples.mean[sel]
    e_long = t[:, 2] - m[:, 2]
    e_lat = t[:, 3] - m[:, 3]
    e_len = np.exp(t[:, 5]) - np.exp(m[:, 5])

    def pearson(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 0 and b.std() > 0 else float("nan")

    return {
        "n": int(sel.sum()),
        "pearson_long_length": pearson(e_long, e_len),
        "pearson_lat_length": pearson(e_lat, e_len),
        "e_long": e_long,
        "e_lat": e_lat,
        "e_len": e_len,
    }


def distance_bands(calset: CalibratorSet, samples: CalibrationSamples) -> dict[str, dict[str, float]]:
    """ECE of the score and of each regressor per distance band."""
    return calset.evaluate(samples)["ece_by_distance"]


BAND_VARIABLES = {"dx": "x", "dy": "y", "log_w": "w", "log_l": "l"}  # the regressors an interval covers


def band_coverage(calset: CalibratorSet, samples: CalibrationSamples) -> dict[str, Any]:
    """Interval coverage of x, y, w, l per distance band at 68 and 95 %, and the worst
    |coverage - level| over them per level: what a per-band (Mondrian) guarantee is about."""
    return _band_coverage_of(calset.evaluate(samples))


def _band_coverage_of(evaluation: dict[str, Any]) -> dict[str, Any]:
    """:func:`band_coverage` from a ``CalibratorSet.evaluate`` result."""
    cov = evaluation["coverage_by_distance"]
    out: dict[str, Any] = {"bands": {}, "worst_abs_error": {}}
    for lvl in ("0.68", "0.95"):
        tab = {f"{m} {b}": float(c) for r, m in BAND_VARIABLES.items() for b, c in cov[lvl][r].items()}
        out["bands"][lvl] = tab
        finite = [abs(c - float(lvl)) for c in tab.values() if np.isfinite(c)]
        out["worst_abs_error"][lvl] = max(finite) if finite else float("nan")
    return out


def refit_draws(
    parts: Sequence[CalibrationSamples],
    methods: Sequence[str],
    k: int,
    draws: int,
    seed: int = 0,
    band_methods: Sequence[str] = (),
) -> dict[str, Any]:
    """The small refit many times over: each draw fits every method on ``k`` random frames and measures
    avg ECE on all the other frames (the same draws for every method). Per method: mean, sd, the share
    of draws above 0.02 and each draw's figure; a draw a method cannot fit (or whose ECE is undefined)
    counts in ``failed`` instead. For ``band_methods`` also the interval coverage per distance band,
    averaged over the draws (a split-conformal band's guarantee is about that mean), with the worst
    |mean coverage - level| and, as the spread one refit shows, the mean over draws of each draw's own
    worst band (``band_coverage``)."""
    rng = np.random.default_rng(seed)
    orders = [rng.permutation(len(parts)) for _ in range(draws)]
    got: dict[str, list[float]] = {m: [] for m in methods}
    bands: dict[str, list[dict[str, Any]]] = {m: [] for m in band_methods}
    for order in orders:  # each draw's samples concatenated once, for every method
        fit = CalibrationSamples.concat([parts[i] for i in order[:k]])
        held = CalibrationSamples.concat([parts[i] for i in order[k:]])
        for method in dict.fromkeys([*methods, *band_methods]):
            try:
                ev = CalibratorSet(method).fit(fit).evaluate(held)
            except ValueError:  # too few samples in this draw
                ev = None
            if method in got:
                got[method].append(float(ev["table"]["avg"]) if ev is not None else float("nan"))
            if method in bands and ev is not None:
                bands[method].append(_band_coverage_of(ev))
    out: dict[str, Any] = {"frames": len(parts), "fit_frames": k, "draws": draws, "methods": {}}
    if band_methods:
        out["band_coverage"] = {m: _mean_band_coverage(b) for m, b in bands.items()}
    for method, vals in got.items():
        v = np.asarray(vals, dtype=float)
        v = v[np.isfinite(v)]
        out["methods"][method] = {
            "mean": float(v.mean()) if len(v) else float("nan"),
            "sd": float(v.std(ddof=1)) if len(v) > 1 else float("nan"),
            "above_0.02": int((v > 0.02).sum()),
            "per_draw": [float(x) for x in v],
            "failed": len(vals) - len(v),
        }
    return out


def _mean_band_coverage(per_draw: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Band coverage averaged over draws (cells NaN in a draw, an empty band, are left out of its mean)."""
    out: dict[str, Any] = {"draws": len(per_draw), "bands": {}, "worst_abs_error": {}, "mean_draw_worst": {}}
    if not per_draw:
        return out
    for lvl in per_draw[0]["bands"]:
        cells = per_draw[0]["bands"][lvl]
        mean = {c: finite_mean([d["bands"][lvl][c] for d in per_draw]) for c in cells}
        out["bands"][lvl] = mean
        finite = [abs(v - float(lvl)) for v in mean.values() if np.isfinite(v)]
        out["worst_abs_error"][lvl] = max(finite) if finite else float("nan")
        out["mean_draw_worst"][lvl] = finite_mean([d["worst_abs_error"][lvl] for d in per_draw])
    return out


def finite_mean(values: Sequence[float]) -> float:
    """The mean of the finite values (NaN when there is none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")
