"""``reports/paper/README.md``: our tables and figures beside the paper's numbers, and each of the
paper's claims checked against ours."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import numpy as np

from calibrators.conformal import MIN_BAND

from .experiments import TABLE_COLUMNS, finite_mean

# Feng et al. 2019, transcribed from ../shared/paper/feng2019-can-we-trust-you.tex.
PAPER_TABLE1 = {
    "PIXOR": (86.79, 80.75, 76.60),
    "Ours": (87.48, 78.29, 75.41),
    "Ours + Calib. Loss": (90.91, 81.81, 79.12),
}
PAPER_TABLE2 = {
    "Uncalibrated (Baseline)": (0.109, 0.092, 0.117, 0.141, 0.179, 0.286, 0.186, 0.159),
    "Calib. Loss": (0.101, 0.067, 0.091, 0.131, 0.121, 0.142, 0.152, 0.115),
    "Temp. Scaling": (0.041, 0.079, 0.029, 0.025, 0.037, 0.126, 0.078, 0.059),
    "Isotonic Regr.": (0.005, 0.014, 0.003, 0.015, 0.018, 0.007, 0.018, 0.011),
    "Calib. Loss + Temp. Scaling": (0.048, 0.067, 0.016, 0.021, 0.018, 0.018, 0.060, 0.035),
    "Calib. Loss + Isotonic Regr.": (0.004, 0.005, 0.004, 0.007, 0.007, 0.004, 0.003, 0.005),
}
PAPER_TABLE3 = {  # our Table III row key -> the paper's avg. ECE on nuScenes
    "uncalibrated": 0.218,
    "ts_kitti64": 0.126,
    "ir_kitti64": 0.120,
    "ts_nuscenes32": 0.078,
    "ir_nuscenes32": 0.030,
}
PAPER_PCC = 0.62
READING = Path(__file__).with_name("reading.md")


def _f(v: Any, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{nd}f}"


def _floats(values: list[Any]) -> list[float]:
    """Numbers from results.json, where an undefined one was written as null."""
    return [float("nan") if v is None else float(v) for v in values]


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def claims(res: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """The paper's qualitative claims, each with our figures and whether ours agree."""
    t1, t2, t3 = res["table1"], res["table2"], res["table3"]
    out = []
    gain = {d: t1["calib_loss"][d] - t1["baseline"][d] for d in ("easy", "moderate", "hard")}
    out.append(
        (
            "Table I: training with the calibration loss raises BEV AP",
            ", ".join(f"{d} {g:+.2f}" for d, g in gain.items()),
            all(g > 0 for g in gain.values()),
        )
    )
    u = t2["Uncalibrated (Baseline)"]["avg"]
    for row in (
        "Calib. Loss",
        "Temp. Scaling",
        "Isotonic Regr.",
        "Calib. Loss + Temp. Scaling",
        "Calib. Loss + Isotonic Regr.",
    ):
        out.append(
            (
                f"Table II: {row} lowers avg ECE below the uncalibrated baseline",
                f"{t2[row]['avg']:.3f} vs {u:.3f}",
                t2[row]["avg"] < u,
            )
        )
    ir, ts = t2["Isotonic Regr."]["avg"], t2["Temp. Scaling"]["avg"]
    out.append(
        (
            "Table II: isotonic regression beats temperature scaling (large recal set)",
            f"{ir:.3f} vs {ts:.3f}",
            ir < ts,
        )
    )
    best = min(t2, key=lambda r: t2[r]["avg"] if r in PAPER_TABLE2 else np.inf)
    out.append(
        (
            "Table II: Calib. Loss + Isotonic Regr. is the best of the six",
            f"best: {best} ({t2[best]['avg']:.3f})",
            best == "Calib. Loss + Isotonic Regr.",
        )
    )
    f6 = res["fig6"]["methods"]
    if "0.01" in f6["temperature"] and "1" in f6["temperature"]:
        ts1, ts100 = f6["temperature"]["0.01"]["mean"], f6["temperature"]["1"]["mean"]
        ir1, ir100 = f6["isotonic"]["0.01"]["mean"], f6["isotonic"]["1"]["mean"]
        out.append(
            (
                "Fig. 6: both still recalibrate well with 1 % of the recal data",
                f"TS {ts1:.3f} (100 %: {ts100:.3f}), IR {ir1:.3f} (100 %: {ir100:.3f}) vs uncalibrated {u:.3f}",
                ts1 < u and ir1 < u,
            )
        )
    if "0.004" in f6["isotonic"]:
        ir04, ts04 = f6["isotonic"]["0.004"]["mean"], f6["temperature"]["0.004"]["mean"]
        out.append(
            (
                "Fig. 6: at 0.4 % isotonic degrades more than temperature scaling",
                f"IR {ir04:.3f} vs TS {ts04:.3f}",
                ir04 > ts04,
            )
        )
    unc = t3["uncalibrated"]["avg"]
    frac = res.get("nuscenes_fraction", 0.01)
    pct = f"{100 * frac:g} %" + ("" if frac == 0.01 else " (the paper: 1 %)")
    kit = ["ts_kitti64", "ir_kitti64"]
    nus = ["ts_nuscenes32", "ir_nuscenes32", "auto_nuscenes32"]
    out.append(
        (
            "Table III: calibrators fitted on kitti64 still lower ECE on nuscenes32",
            ", ".join(f"{t3[r]['avg']:.3f}" for r in kit) + f" vs {unc:.3f}",
            all(t3[r]["avg"] < unc for r in kit),
        )
    )
    out.append(
        (
            f"Table III: refitting on {pct} of nuscenes32 does better than the kitti64 calibrators",
            ", ".join(f"{t3[r]['avg']:.3f}" for r in nus)
            + " vs "
            + ", ".join(f"{t3[r]['avg']:.3f}" for r in kit),
            max(t3[r]["avg"] for r in nus[:2]) < min(t3[r]["avg"] for r in kit),
        )
    )
    nir, nts = "ir_nuscenes32", "ts_nuscenes32"
    out.append(
        (
            f"Table III: on {pct} of nuscenes32, isotonic beats temperature scaling",
            f"{t3[nir]['avg']:.3f} vs {t3[nts]['avg']:.3f}",
            t3[nir]["avg"] < t3[nts]["avg"],
        )
    )
    rd = res.get("refit_draws")
    finite = {m: d["mean"] for m, d in (rd or {}).get("methods", {}).items() if _finite_number(d["mean"])}
    if finite:
        best = min(finite, key=finite.__getitem__)
        b = finite[best]
        out.append(
            (
                f"Table III: a refit on {pct} of the new domain reaches avg ECE 0.030 (ours: mean of {rd['draws']} draws)",
                f"{best} {b:.4f}",
                b <= 0.030,
            )
        )
    sr = res.get("served_refit")
    served = {m: finite_mean(_floats(d["avg_ece"])) for m, d in (sr or {}).get("methods", {}).items()}
    served = {m: v for m, v in served.items() if np.isfinite(v)}
    if served:
        best = min(served, key=served.__getitem__)
        out.append(
            (
                f"Table III, the shipped model over HTTP: a refit on {sr.get('fit_frames')} nuscenes32 frames "
                f"reaches avg ECE 0.030 (ours: mean of {sr.get('draws')} draws)",
                f"{best} {served[best]:.4f}",
                served[best] <= 0.030,
            )
        )
    sw = res.get("lambda_sweep")
    if sw and sw.get("runs"):
        seeds, gains = sweep_gains(sw["runs"])
        if gains and len(seeds) >= 2:  # one seed cannot tell a gain from the seed-to-seed spread
            out.append(
                (
                    "Sweep: a calibration-loss weight raises BEV AP (moderate) on every seed",
                    "; ".join(f"lambda {x:g} " + ", ".join(f"{g:+.2f}" for g in d) for x, d in gains.items())
                    + f" (seeds {', '.join(map(str, seeds))}, against lambda 0 on the same seed)",
                    any(min(d) > 0 for d in gains.values()),
                )
            )
    att = [
        h
        for h in res["fig4"]["baseline"]
        if h["phase"] == 2 and h["ece_dy"] is not None and h["l2_dy"] is not None
    ]
    if len(att) >= 2:
        l2_falls = att[-1]["l2_dy"] < att[0]["l2_dy"]
        ece_rises = att[-1]["ece_dy"] > min(h["ece_dy"] for h in att)
        out.append(
            (
                "Fig. 4: the L2 error of dy falls over the attenuated epochs while its ECE turns up (over-fitting)",
                f"L2 {att[0]['l2_dy']:.4f} -> {att[-1]['l2_dy']:.4f}, ECE "
                + " -> ".join(f"{h['ece_dy']:.3f}" for h in att),
                l2_falls and ece_rises,
            )
        )
    pcc = res["fig7"]["straight_ahead"]["pearson_long_length"]
    out.append(
        (
            f"Fig. 7: longitudinal and length errors of cars straight ahead correlate (paper PCC {PAPER_PCC})",
            f"PCC {_f(pcc, 2)} (n={res['fig7']['straight_ahead']['n']})",
            bool(np.isfinite(pcc) and pcc > 0.3),
        )
    )
    return out


def _header(res: dict[str, Any], path: Path) -> list[str]:
    L: list[str] = []
    quick = res["mode"] == "quick"
    L += [
        "# Feng et al. 2019 on calidet's two synthetic domains",
        "",
        f"Regenerated by `{res.get('command') or f'calidet reproduce --out {path.parent}'}` on "
        f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} in {res['seconds']['total']:.0f} s "
        f"(stages: {', '.join(f'{k} {v:.0f} s' for k, v in res['seconds'].items() if k != 'total')}).",
        "Every number below is in `results.json` beside this file.",
        "",
    ]
    if quick:
        L += [
            "**Quick mode: a smoke test.** Tiny configs trained for seconds on a few dozen frames; the numbers",
            "only show that every stage runs, not what the method achieves.",
            "",
        ]
    return L


def _runs(res: dict[str, Any]) -> list[str]:
    """The runs and the kitti64 data they were judged on."""
    L: list[str] = []
    L += ["## Runs", ""]
    L += _table(
        ["model", "config", "key", "obtained", "epochs", "training time", "calib. loss weight"],
        [
            [
                t,
                f"`{r['config'].split('/')[-1]}`",
                r["key"],
                r["obtained"],
                str(r["epochs"]),
                f"{r['train_seconds'] / 60:.0f} min",
                f"{r['calib_weight']:g}",
            ]
            for t, r in res["runs"].items()
        ],
    )
    d = res["data"]
    L += [
        "",
        f"kitti64 val = recal ({d['kitti64_frames']['recal']} frames, {d['kitti64_samples']['recal']['scored']} scored "
        f"detections, {d['kitti64_samples']['recal']['matched']} matched boxes) + eval ({d['kitti64_frames']['eval']} frames, "
        f"{d['kitti64_samples']['eval']['scored']} / {d['kitti64_samples']['eval']['matched']}), the paper's 50:50 split of val.",
    ]
    return L


def _table1(res: dict[str, Any]) -> list[str]:
    """Table I: BEV AP of both runs beside the paper's."""
    L: list[str] = []
    L += ["", "## Table I: BEV AP (Car, IoU 0.7, R40) on kitti64 val", ""]
    rows = [[name, *(_f(v, 2) for v in vals), "paper"] for name, vals in PAPER_TABLE1.items()]
    rows += [
        [f"**{t}** (ours)", *(_f(res["table1"][t][k], 2) for k in ("easy", "moderate", "hard")), "ours"]
        for t in res["table1"]
    ]
    L += _table(["network", "easy", "moderate", "hard", "source"], rows)
    inr = res.get("table1_in_range")
    if inr:
        L += [
            "",
            f"The same with ground truth outside the detector's {res.get('grid', 'BEV')} grid ignored (not the official "
            "protocol, which counts every labelled car): "
            + "; ".join(
                f"{t} {' / '.join(_f(inr[t][k], 2) for k in ('easy', 'moderate', 'hard'))}" for t in inr
            )
            + ".",
        ]
    return L


def _fig3(res: dict[str, Any]) -> list[str]:
    """Fig. 3: reliability before and after the served calibrators."""
    L: list[str] = []
    L += [
        "",
        "## Fig. 3: calibration plots of the uncalibrated detector (kitti64 eval)",
        "",
        "![fig3](fig3_uncalibrated.png)",
        "",
        "After the served calibrators (auto, fitted on kitti64 recal):",
        "",
        "![fig3b](fig3_calibrated.png)",
        "",
    ]
    return L


def _fig4(res: dict[str, Any]) -> list[str]:
    """Fig. 4: validation ECE and L2 over training."""
    L: list[str] = []
    L += [
        "## Fig. 4: ECE and L2 of dy on val after loss attenuation starts",
        "",
        "![fig4](fig4_training.png)",
        "",
    ]
    f4rows = []
    for name, hist in res["fig4"].items():
        for h in hist:
            f4rows.append(
                [
                    name,
                    str(h["epoch"]),
                    str(h["phase"]),
                    _f(h["ece_dy"]),
                    _f(h["ece_dx"]),
                    _f(h["ece_avg"]),
                    _f(h["l2_dy"], 4),
                    _f(h["ap_moderate"], 2),
                ]
            )
    if f4rows:
        L += _table(["run", "epoch", "phase", "ECE dy", "ECE dx", "ECE avg", "L2 dy", "AP mod."], f4rows)
    else:
        L += ["No epoch was validated during training (the configs set `val_frames: 0`)."]
    return L


def _table2(res: dict[str, Any]) -> list[str]:
    """Table II: ECE per variable, ours and the paper's."""
    L: list[str] = []
    L += ["", "## Table II: ECE on kitti64 eval, recalibrated on kitti64 recal", "", "Ours:", ""]
    L += _table(
        ["method", *TABLE_COLUMNS],
        [[n, *(_f(r[c]) for c in TABLE_COLUMNS)] for n, r in res["table2"].items()],
    )
    L += [
        "",
        f"`auto` chose per variable: {', '.join(f'{k} {v}' for k, v in res['table2_chosen'].items())}.",
        "",
        "The paper (KITTI eval):",
        "",
    ]
    L += _table(["method", *TABLE_COLUMNS], [[n, *(_f(v) for v in vals)] for n, vals in PAPER_TABLE2.items()])
    return L


def _fig6(res: dict[str, Any]) -> list[str]:
    """Fig. 6: ECE against the recalibration set size."""
    L: list[str] = []
    st = res["fig6"]
    L += [
        "",
        f"## Fig. 6: avg ECE on kitti64 eval against the recalibration set size ({st['frames']} recal frames)",
        "",
        "![fig6](fig6_recal_size.png)",
        "",
    ]
    f6rows = []
    for frac in st["fractions"]:
        key = f"{frac:g}"
        ts, ir = st["methods"]["temperature"][key], st["methods"]["isotonic"][key]
        f6rows.append(
            [
                f"{100 * frac:g} %",
                str(ts["frames"]),
                f"{ts['matched_boxes_mean']:.0f}",
                f"{_f(ts['mean'])} ± {_f(ts['std'])}",
                f"{_f(ir['mean'])} ± {_f(ir['std'])}",
                f"{ts['draws']} ({ts['failed']} / {ir['failed']} too small)",
            ]
        )
    L += _table(
        [
            "recal set",
            "frames",
            "matched boxes",
            "Temp. Scaling",
            "Isotonic Regr.",
            "draws (unfittable TS / IR)",
        ],
        f6rows,
    )
    return L


def _table3(res: dict[str, Any]) -> list[str]:
    """Table III: domain shift to nuscenes32, rows by key."""
    L: list[str] = []
    info = res["table3_info"]
    times = ", ".join(f"{m} {d['seconds']:.1f} s" for m, d in info["recalibrate"].items())
    L += [
        "",
        "## Table III: avg ECE on nuscenes32 (domain shift)",
        "",
        f"Refitted on {info['fit_frames']} nuscenes32 frames through the running service's `/v1/recalibrate` over HTTP "
        f"({times}), evaluated on the other "
        f"{info['eval_frames']} frames ({info['eval_samples']['scored']} scored, {info['eval_samples']['matched']} matched). "
        f"BEV AP there: easy {_f(info['ap_bev']['easy'], 2)}, moderate {_f(info['ap_bev']['moderate'], 2)}, hard {_f(info['ap_bev']['hard'], 2)}.",
        "",
    ]
    t3rows = []
    for key, r in res["table3"].items():
        t3rows.append(
            [r["label"], _f(r["avg"]), _f(PAPER_TABLE3.get(key)), *(_f(r[c]) for c in TABLE_COLUMNS[:-1])]
        )
    L += _table(["method", "avg ECE", "paper", *TABLE_COLUMNS[:-1]], t3rows)
    L += [
        "",
        f"Version 0 downloaded from the service equals the kitti64 fit: {info['version0_matches_kitti_fit']}. `auto` on nuscenes32 chose: {', '.join(f'{k} {v}' for k, v in info['auto_chosen'].items())}.",
        "",
    ]
    return L


def _fig7(res: dict[str, Any]) -> list[str]:
    """Fig. 7: longitudinal against length errors."""
    L: list[str] = []
    f7 = res["fig7"]
    L += [
        "## Fig. 7: longitudinal against length errors, cars straight ahead (kitti64 eval)",
        "",
        "![fig7](fig7_error_correlation.png)",
        "",
        f"Pearson r (longitudinal dx error, length error): {_f(f7['straight_ahead']['pearson_long_length'], 2)} for the "
        f"{f7['straight_ahead']['n']} matched cars within 6° of straight ahead and within 15° of facing towards or away "
        f"(paper: {PAPER_PCC}); {_f(f7['all_matched']['pearson_long_length'], 2)} over all {f7['all_matched']['n']} matched cars. "
        f"Lateral dy against length: {_f(f7['straight_ahead']['pearson_lat_length'], 2)}. The paper's 'dy (longitudinal)' is "
        "its camera-frame depth; our LiDAR frame has x forward, so the same quantity is our `dx`.",
    ]
    return L


def _coverage(res: dict[str, Any]) -> list[str]:
    """95 % coverage in metric space."""
    L: list[str] = []
    L += ["", "## Beyond the paper: 95 % interval coverage in metric space", ""]
    cov_rows = []
    for dom, sets in res["coverage95"].items():
        for name, c in sets.items():
            cov_rows.append([dom, name, *(_f(c.get(m)) for m in ("x", "y", "l", "w", "yaw|heading", "yaw"))])
    L += _table(["data", "calibrators", "x", "y", "l", "w", "yaw (heading right)", "yaw (all)"], cov_rows)
    L += [
        "",
        "Nominal 0.950, all from the served intervals. Yaw intervals are conditional on the heading (the service "
        "gives a calibrated `flip_probability` beside them): 'heading right' counts the cars whose heading is within "
        "pi/2 of the predicted one, 'all' counts a flipped heading as a miss.",
    ]
    return L


def _bands(res: dict[str, Any]) -> list[str]:
    """ECE per distance band."""
    L: list[str] = []
    L += ["", "## Beyond the paper: ECE per distance band", ""]
    band_rows = []
    for dom, sets in res["distance_bands"].items():
        for name, b in sets.items():
            bands = list(b["cls"])
            band_rows.append(
                [
                    dom,
                    name,
                    *(
                        f"{_f(b['cls'][k])} / {_f(finite_mean([b[r][k] for r in b if r != 'cls']))}"
                        for k in bands
                    ),
                ]
            )
    first = next(iter(next(iter(res["distance_bands"].values())).values()))
    L += _table(["data", "calibrators", *list(first["cls"])], band_rows)
    L += ["", "Each cell: score ECE / mean regressor ECE in that band.", ""]
    return L


def _finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


def mean_sd(values: list[Any], digits: int = 3) -> str:
    """``mean ± sd`` (sample sd; the mean alone for one value), or a dash when any value is missing."""
    v = [x for x in values if _finite_number(x)]
    if len(v) < len(values) or not v:
        return "–"
    sd = f" ± {_f(float(np.std(v, ddof=1)), digits)}" if len(v) > 1 else ""
    return f"{_f(float(np.mean(v)), digits)}{sd}"


def sweep_gains(runs: list[dict[str, Any]]) -> tuple[list[int], dict[float, list[float]]]:
    """The seeds every lambda of the sweep has, and per lambda > 0 its BEV AP (moderate) minus lambda 0's
    on each of those seeds (paired: a seed's lambdas share its phase 1)."""
    lams = sorted({r["lambda"] for r in runs})
    ap = {(r["lambda"], r["seed"]): r["ap_bev_in_range"]["moderate"] for r in runs}
    seeds = sorted(s for s in {r["seed"] for r in runs} if all((x, s) in ap for x in lams))
    if 0.0 not in lams or not seeds:
        return seeds, {}
    return seeds, {x: [ap[x, s] - ap[0.0, s] for s in seeds] for x in lams if x > 0}


def _band_coverage(res: dict[str, Any]) -> list[str]:
    """Interval coverage per distance band: conformal against temperature and isotonic."""
    bc = res.get("band_coverage")
    if not bc:
        return []
    L = ["", "## Beyond the paper: interval coverage per distance band (68 / 95 %)", ""]
    for dom, sets in bc.items():
        cols = list(next(iter(sets.values()))["bands"]["0.95"])
        L += [f"**{dom}**, coverage at 68 % / 95 % per variable and band:", ""]
        rows = [
            [name, *(f"{_f(d['bands']['0.68'][c], 2)} / {_f(d['bands']['0.95'][c], 2)}" for c in cols)]
            for name, d in sets.items()
        ]
        L += _table(["calibrators", *cols], rows)
        worst = "; ".join(
            f"{name} {_f(d['worst_abs_error']['0.68'])} / {_f(d['worst_abs_error']['0.95'])}"
            for name, d in sets.items()
        )
        L += ["", f"Worst |coverage - level| over the bands, 68 % / 95 %: {worst}.", ""]
    L += [
        "`conformal` is split conformal on normalised residuals with one quantile per distance band "
        "(Mondrian): its guarantee is per band, on average over refits; temperature and isotonic are fitted "
        "on all bands at once."
    ]
    return L


def _refit_draws(res: dict[str, Any]) -> list[str]:
    """The small nuscenes32 refit over many draws."""
    rd = res.get("refit_draws")
    if not rd:
        return []
    L = [
        "",
        f"## Beyond the paper: the {rd['fit_frames']}-frame nuscenes32 refit, {rd['draws']} draws",
        "",
        f"Each draw fits every method on {rd['fit_frames']} random frames of the {rd['frames']} judged above and "
        "measures avg ECE on the others (same draws for every method; offline, the same `CalibratorSet.fit` "
        "as `/v1/recalibrate`). The paper's 1 % refit: 0.030.",
        "",
    ]
    L += _table(
        ["method", "mean avg ECE", "sd", "draws above 0.02", "failed"],
        [
            [
                m,
                _f(d["mean"], 4),
                _f(d["sd"], 4),
                f"{d['above_0.02']} of {len(d['per_draw'])}",
                str(d["failed"]),
            ]
            for m, d in rd["methods"].items()
        ],
    )
    L += [""]
    bc = rd.get("band_coverage")
    if bc:
        cols = list(next(iter(bc.values()))["bands"].get("0.95", {}))
        L += [
            f"Interval coverage per distance band at 95 %, averaged over the {rd['draws']} draws (what a "
            "per-band guarantee of split conformal is about); then the worst |mean coverage - level| over "
            "x, y, w, l and the bands, and the spread one refit shows: each draw's own worst band, averaged "
            f"over the draws. A band with fewer than {MIN_BAND} refit samples shares its neighbour's "
            "conformal quantiles, so in such a draw the guarantee covers the merged bands, not that band.",
            "",
        ]
        L += _table(
            ["method", *cols, "worst of the mean, 68 % / 95 %", "one draw's worst, 68 % / 95 %"],
            [
                [
                    m,
                    *(_f(d["bands"]["0.95"][c], 3) for c in cols),
                    f"{_f(d['worst_abs_error']['0.68'])} / {_f(d['worst_abs_error']['0.95'])}",
                    f"{_f(d['mean_draw_worst']['0.68'])} / {_f(d['mean_draw_worst']['0.95'])}",
                ]
                for m, d in bc.items()
                if d["bands"]
            ],
        )
        L += [""]
    return L


def _served_refit(res: dict[str, Any]) -> list[str]:
    """The shipped model's small nuscenes32 refit over HTTP (benchmarks/recal_nuscenes.py --json), when it
    ran into this directory."""
    sr = res.get("served_refit")
    if not sr or not sr.get("methods"):
        return []
    b = sr.get("bundle", {})
    L = [
        "",
        f"## Beyond the paper: the shipped model's {sr.get('fit_frames', '?')}-frame nuscenes32 refit over HTTP",
        "",
        f"`{sr.get('command', 'benchmarks/recal_nuscenes.py')}`: bundle `{b.get('name', '?')}` (ONNX "
        f"`{str(b.get('onnx_sha256', '?'))[:8]}`, not the models above); each of {sr.get('draws', '?')} draws "
        f"posts {sr.get('fit_frames', '?')} frames with their label_2 and calib files to a running service's "
        "`/v1/recalibrate`, reads the stored version back over HTTP and judges it on the other "
        f"{sr.get('held_frames', '?')} frames. The paper's 1 % refit: 0.030.",
        "",
    ]
    rows = [[name, _f(finite_mean(_floats(v)), 4), "", "", ""] for name, v in sr.get("base", {}).items()]
    for m, d in sr["methods"].items():
        avg = _floats(d["avg_ece"])
        finite = [x for x in avg if np.isfinite(x)]
        sd = float(np.std(finite)) if len(finite) > 1 else float("nan")
        secs = finite_mean(_floats(d.get("seconds", [])))
        rows.append(
            [
                f"{m} (refit)",
                _f(finite_mean(avg), 4),
                _f(sd, 4),
                f"{sum(x <= 0.02 for x in finite)} of {len(avg)}",
                f"{secs:.1f} s" if np.isfinite(secs) else "–",
            ]
        )
    L += _table(["calibrators", "mean avg ECE", "sd", "draws <= 0.02", "/v1/recalibrate"], rows)
    L += [""]
    return L


def _sweep(res: dict[str, Any]) -> list[str]:
    """The calibration-loss sweep of benchmarks/lambda_sweep.py, when it ran into this directory."""
    sw = res.get("lambda_sweep")
    if not sw or not sw.get("runs"):
        return []
    seeds, gains = sweep_gains(sw["runs"])
    runs = [r for r in sw["runs"] if r["seed"] in seeds]
    L = [
        "",
        "## Beyond the paper: the calibration loss, swept over lambda",
        "",
        f"`{sw['command']}`: config `{sw['config']}` ({sw['grid']} grid, {sw['train_frames']} training frames, "
        f"{sw['epochs_plain']} + {sw['epochs_attenuated']} epochs), each seed's phase 1 shared by its lambdas; AP on "
        f"{sw['frames']} kitti64 eval frames (ground truth outside the grid ignored), ECE there, calibrators fitted "
        f"on as many recal frames. Mean ± sd over the seeds every lambda has ({', '.join(map(str, seeds)) or 'none'}); "
        "every run in `lambda_sweep.md`.",
        "",
    ]
    if not sw.get("complete", True):
        L += ["**Partial: the sweep had not finished when this report was written.**", ""]
    rows = []
    for lam in sorted({r["lambda"] for r in runs}):
        rs = [r for r in runs if r["lambda"] == lam]
        g = gains.get(lam)
        rows.append(
            [
                f"{lam:g}",
                mean_sd([r["ap_bev_in_range"]["moderate"] for r in rs], 2),
                ", ".join(f"{x:+.2f}" for x in g) if g else "–",
                mean_sd([r["ece"]["uncalibrated"]["avg"] for r in rs]),
                mean_sd([(r["ece"]["isotonic"] or {}).get("avg") for r in rs]),
                mean_sd([(r["ece"]["temperature"] or {}).get("avg") for r in rs]),
            ]
        )
    L += _table(
        [
            "lambda",
            "BEV AP moderate",
            "AP against lambda 0, per seed",
            "avg ECE uncal.",
            "avg ECE isotonic",
            "avg ECE temp.",
        ],
        rows,
    )
    L += [""]
    return L


def _real(res: dict[str, Any]) -> list[str]:
    """The real KITTI frames and their refit."""
    L: list[str] = []
    real = res.get("real")
    L += ["## Beyond the paper: the real KITTI frames", ""]
    if real:
        summary = (
            f"{real['frames']} labelled frames from `{real['root']}`: {real['gt_cars']} cars, "
            f"{real['detections_scored']} scored detections ({real['detections_correct']} correct at IoU 0.7), "
            f"{real['matched_cars']} matched at IoU 0.5. BEV AP easy / moderate / hard: "
            f"{_f(real['ap_bev']['easy'], 1)} / {_f(real['ap_bev']['moderate'], 1)} / {_f(real['ap_bev']['hard'], 1)}. "
            "Far too few for an ECE to mean anything, so "
        )
        L += [
            summary + ("per matched car:" if real["cars"] else "nothing per car either: no car was matched."),
            "",
        ]
        if real["cars"]:
            L += _table(
                [
                    "frame",
                    "x",
                    "y",
                    "error x",
                    "error y",
                    "inside 95 % (x y l w yaw), uncalibrated",
                    "calibrated",
                ],
                [
                    [
                        c["frame"],
                        _f(c["x"], 1),
                        _f(c["y"], 1),
                        _f(c["error_x"], 2),
                        _f(c["error_y"], 2),
                        " ".join(
                            "y" if c["inside95_uncalibrated"][m] else "n" for m in ("x", "y", "l", "w", "yaw")
                        ),
                        " ".join(
                            "y" if c["inside95_calibrated"][m] else "n" for m in ("x", "y", "l", "w", "yaw")
                        ),
                    ]
                    for c in real["cars"]
                ],
            )
        if real["ece_uncalibrated"]:
            L += [
                "",
                f"Table II columns on these frames, uncalibrated: {', '.join(f'{k} {_f(v)}' for k, v in real['ece_uncalibrated'].items())}; calibrated: {', '.join(f'{k} {_f(v)}' for k, v in real['ece_calibrated'].items())}.",
            ]
    else:
        L += ["The real frames were not found (../shared/data/real); skipped."]
    L += real_refit_section(res.get("real_refit"))
    return L


def _claims(res: dict[str, Any]) -> list[str]:
    """The paper's claims against ours, then the reading notes (full runs)."""
    L: list[str] = []
    quick = res["mode"] == "quick"
    L += ["", "## The paper's claims against ours", ""]
    L += _table(["claim", "ours", "agrees"], [[c, o, "yes" if ok else "**no**"] for c, o, ok in claims(res)])
    if not quick and READING.is_file():
        L += ["", READING.read_text().strip()]
    return L


_SECTIONS = (
    _runs,
    _table1,
    _fig3,
    _fig4,
    _table2,
    _fig6,
    _table3,
    _refit_draws,
    _served_refit,
    _fig7,
    _coverage,
    _bands,
    _band_coverage,
    _sweep,
    _real,
    _claims,
)


def write_readme(res: dict[str, Any], path: Path) -> None:
    """The report: a header, then one renderer per section, each reading its named keys of ``res``."""
    L = _header(res, path)
    for section in _SECTIONS:
        L += section(res)
    path.write_text("\n".join(L) + "\n")


def real_refit_section(rr: dict[str, Any] | None) -> list[str]:
    """Markdown for :func:`reproduce.pipeline.real_refit_over_http`."""
    if not rr:
        return []
    L = [
        "",
        "### Real KITTI: a refit on half of the frames through /v1/recalibrate",
        "",
        f"Fitted over HTTP on {len(rr['fit_frames'])} frames ({', '.join(rr['fit_frames'])}), measured on the"
        f" other {len(rr['eval_frames'])} ({rr['eval_samples']['scored']} scored detections,"
        f" {rr['eval_samples']['matched']} matched cars). BEV AP easy / moderate / hard there:"
        f" {_f(rr['ap_bev']['easy'], 1)} / {_f(rr['ap_bev']['moderate'], 1)} / {_f(rr['ap_bev']['hard'], 1)}.",
        "",
    ]
    names = list(rr["ece"])
    cols = list(next(iter(rr["ece"].values())))
    L += _table(["calibrators", *cols], [[n, *(_f(rr["ece"][n][c]) for c in cols)] for n in names])
    cov_cols = list(next(iter(rr["coverage95"].values())))
    L += ["", "95 % interval coverage in metric space (nominal 0.95):", ""]
    L += _table(
        ["calibrators", *(c.replace("|", " given ") for c in cov_cols)],
        [[n, *(_f(rr["coverage95"][n][c], 2) for c in cov_cols)] for n in names],
    )
    for var in ("cls", "dx", "dy"):
        band_names = list(rr["distance_bands"][names[0]][var])
        L += ["", f"ECE per distance band ({var}):", ""]
        L += _table(
            ["calibrators", *band_names],
            [[n, *(_f(rr["distance_bands"][n][var][b]) for b in band_names)] for n in names],
        )
    return L
