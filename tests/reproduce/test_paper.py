"""reproduce/: the measurements behind ``calidet reproduce`` on known inputs, and the quick mode of
the command itself end to end (simulate, train two tiny runs, export, detect, refit over HTTP, report)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from calibrators import CalibrationSamples, CalibratorSet  # noqa: E402
from calibrators.methods import RECOMMENDED  # noqa: E402
from calibrators.metrics import interval_coverage  # noqa: E402
from calibrators.synthetic import miscalibrated_samples  # noqa: E402
from reproduce import experiments as ex  # noqa: E402
from reproduce.report import PAPER_TABLE2  # noqa: E402
from reproduce.runs import config_key, find_run, same_schedule  # noqa: E402
from training.config import TrainConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _with_pixels(s: CalibrationSamples, rng: np.random.Generator) -> CalibrationSamples:
    s.reg_pixel = rng.uniform([5.0, -20.0], [60.0, 20.0], (s.n_reg, 2))
    return s


def test_metric_coverage_of_x_y_l_w_equals_the_encoding_space_coverage():
    rng = np.random.default_rng(3)
    s = _with_pixels(miscalibrated_samples(4000, seed=3), rng)
    s.target[:, 0], s.target[:, 1] = np.cos(0.3), np.sin(0.3)
    for cs in (CalibratorSet.identity(), CalibratorSet("temperature").fit(s)):
        cov = ex.metric_coverage(s, cs, 0.95)
        pit = cs.pit(s.mean, s.variance, s.target)
        for name, k in (("x", 2), ("y", 3), ("w", 4), ("l", 5)):
            assert cov[name] == pytest.approx(interval_coverage(pit[:, k], 0.95), abs=1e-3)
    # temperature scaling brings an over-confident regressor to the nominal level
    assert abs(ex.metric_coverage(s, CalibratorSet("temperature").fit(s))["x"] - 0.95) < 0.02


def test_yaw_coverage_wraps_around_pi():
    rng = np.random.default_rng(0)
    n = 2000
    yaw = rng.choice([np.pi - 0.01, -np.pi + 0.01], n)
    mean = np.zeros((n, 6))
    mean[:, 0], mean[:, 1] = np.cos(yaw), np.sin(yaw)
    true = yaw + rng.normal(0, 0.05, n)
    target = mean.copy()
    target[:, 0], target[:, 1] = np.cos(true), np.sin(true)
    var = np.full((n, 6), 0.05**2)
    s = CalibrationSamples(
        np.full(n, 0.9),
        np.ones(n, bool),
        np.full(n, 10.0),
        mean,
        var,
        target,
        np.full(n, 10.0),
        np.zeros((n, 2)),
    )
    cov = ex.metric_coverage(s, CalibratorSet.identity(), 0.95)
    assert 0.92 < cov["yaw"] < 0.98  # a naive lo <= yaw <= hi test would find almost none inside


def test_error_correlation_and_straight_ahead_selection():
    rng = np.random.default_rng(1)
    n = 3000
    px = rng.uniform(5, 60, n)
    py = rng.uniform(-20, 20, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    e_long = rng.normal(0, 0.3, n)
    mean = np.zeros((n, 6))
    mean[:, 5] = np.log(4.0)
    target = np.zeros((n, 6))
    target[:, 0], target[:, 1] = np.cos(yaw), np.sin(yaw)
    target[:, 2] = e_long
    target[:, 3] = rng.normal(0, 0.2, n)
    target[:, 5] = np.log(4.0 + 2 * e_long + rng.normal(0, 0.1, n))
    s = CalibrationSamples(
        np.full(n, 0.5),
        np.ones(n, bool),
        np.hypot(px, py),
        mean,
        np.ones((n, 6)),
        target,
        np.hypot(px, py),
        np.column_stack([px, py]),
    )
    mask = ex.straight_ahead(s)
    truth = ex.metric_truth(s)
    assert mask.any() and not mask.all()
    assert np.all(np.abs(np.degrees(np.arctan2(truth["y"][mask], truth["x"][mask]))) <= 6.0)
    assert np.all(
        np.minimum(np.abs(truth["yaw"][mask]), np.pi - np.abs(truth["yaw"][mask])) <= np.radians(15) + 1e-9
    )
    corr = ex.error_correlation(s, mask)
    assert corr["n"] == mask.sum() and corr["pearson_long_length"] > 0.9
    assert abs(ex.error_correlation(s)["pearson_lat_length"]) < 0.1


def test_recal_size_study_subsamples_frames_and_isotonic_needs_data():
    parts = [miscalibrated_samples(60, seed=i) for i in range(200)]
    ev = miscalibrated_samples(20000, seed=999)
    study = ex.recal_size_study(parts, ev, fractions=(1.0, 0.05, 0.005), seeds=4)
    ts, ir = study["methods"]["temperature"], study["methods"]["isotonic"]
    assert ts["1"]["draws"] == 1 and ts["0.05"]["draws"] == 4
    assert ts["0.05"]["frames"] == 10 and ts["0.005"]["frames"] == 1
    assert ts["0.05"]["matched_boxes_mean"] == pytest.approx(600)
    uncal = ex.ece_row(CalibratorSet.identity(), ev)["avg"]
    assert ir["1"]["mean"] < ts["1"]["mean"] < uncal  # plenty of data: isotonic wins (paper Table II)
    assert ir["0.005"]["mean"] > ir["1"]["mean"]  # and it degrades with one frame (paper Fig. 6)
    assert len(ts["0.05"]["avg_ece"]) == 4 and ts["0.05"]["std"] > 0


def test_band_coverage_reads_every_band_and_conformal_holds_them():
    rng = np.random.default_rng(3)
    fit = _with_pixels(miscalibrated_samples(6000, seed=1), rng)
    held = _with_pixels(miscalibrated_samples(20000, seed=2), rng)
    raw = ex.band_coverage(CalibratorSet.identity(), held)
    conf = ex.band_coverage(CalibratorSet("conformal").fit(fit), held)
    assert set(conf["bands"]) == {"0.68", "0.95"}
    assert len(conf["bands"]["0.95"]) % 4 == 0 and any(k.startswith("w ") for k in conf["bands"]["0.95"])
    worst = max(abs(c - 0.95) for c in conf["bands"]["0.95"].values())
    assert conf["worst_abs_error"]["0.95"] == pytest.approx(worst)
    assert conf["worst_abs_error"]["0.95"] < 0.03 < raw["worst_abs_error"]["0.95"]


def test_refit_draws_fit_each_method_on_the_same_small_draws():
    parts = [miscalibrated_samples(60, seed=i) for i in range(40)]
    got = ex.refit_draws(parts, ("temperature", "isotonic"), k=4, draws=5, seed=0)
    assert got["frames"] == 40 and got["fit_frames"] == 4 and got["draws"] == 5
    uncal = ex.ece_row(CalibratorSet.identity(), CalibrationSamples.concat(parts))["avg"]
    for m in ("temperature", "isotonic"):
        d = got["methods"][m]
        assert len(d["per_draw"]) == 5 and d["failed"] == 0
        assert d["mean"] == pytest.approx(np.mean(d["per_draw"])) and d["mean"] < uncal
        assert d["above_0.02"] == sum(x > 0.02 for x in d["per_draw"])
    again = ex.refit_draws(parts, ("temperature",), k=4, draws=5, seed=0)
    assert again["methods"]["temperature"]["per_draw"] == got["methods"]["temperature"]["per_draw"]
    other = ex.refit_draws(parts, ("temperature",), k=4, draws=5, seed=1)
    assert other["methods"]["temperature"]["per_draw"] != got["methods"]["temperature"]["per_draw"]


def test_refit_draws_average_band_coverage_over_the_same_draws():
    rng = np.random.default_rng(5)
    parts = [_with_pixels(miscalibrated_samples(150, seed=i), rng) for i in range(30)]
    got = ex.refit_draws(
        parts, ("temperature",), k=6, draws=4, seed=2, band_methods=("conformal", "isotonic")
    )
    assert set(got["methods"]) == {"temperature"}  # band methods add coverage, not ECE rows
    bc = got["band_coverage"]
    assert set(bc) == {"conformal", "isotonic"} and bc["conformal"]["draws"] == 4
    orders = [p for r in [np.random.default_rng(2)] for p in [r.permutation(30) for _ in range(4)]]
    per_draw = [
        ex.band_coverage(
            CalibratorSet("conformal").fit(CalibrationSamples.concat([parts[i] for i in o[:6]])),
            CalibrationSamples.concat([parts[i] for i in o[6:]]),
        )
        for o in orders
    ]
    for lvl in ("0.68", "0.95"):
        for cell, mean in bc["conformal"]["bands"][lvl].items():
            assert mean == pytest.approx(np.mean([d["bands"][lvl][cell] for d in per_draw]))
        worst = max(abs(v - float(lvl)) for v in bc["conformal"]["bands"][lvl].values())
        assert bc["conformal"]["worst_abs_error"][lvl] == pytest.approx(worst)
        assert bc["conformal"]["mean_draw_worst"][lvl] == pytest.approx(
            np.mean([d["worst_abs_error"][lvl] for d in per_draw])
        )
        # averaging over draws can only shrink the worst band's error
        assert bc["conformal"]["worst_abs_error"][lvl] <= bc["conformal"]["mean_draw_worst"][lvl] + 1e-12
    assert bc["conformal"]["worst_abs_error"]["0.95"] < 0.03


def test_config_key_ignores_labels_but_not_the_loss():
    a = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    b = TrainConfig.from_yaml(ROOT / "configs" / "tiny-calib.yaml")
    assert same_schedule(a, b) == []
    assert config_key(a) != config_key(b)
    c = TrainConfig.from_dict({**a.to_dict(), "name": "renamed", "threads": 1})
    assert config_key(c) == config_key(a)
    d = TrainConfig.from_dict({**a.to_dict(), "lr": 0.5})
    assert config_key(d) != config_key(a) and same_schedule(a, d) == ["lr"]
    x = TrainConfig.from_yaml(ROOT / "configs" / "default.yaml")
    y = TrainConfig.from_yaml(ROOT / "configs" / "calib.yaml")
    assert same_schedule(x, y) == [] and x.calib_weight == 0 and y.calib_weight > 0


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reproduce")
    out, runs = tmp / "report", tmp / "runs"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "calidet", "reproduce", "--quick", "--out", str(out), "--runs", str(runs)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, runs, json.loads((out / "results.json").read_text()), proc


def test_quick_reproduce_writes_every_table_and_figure(quick):
    out, _, res, _ = quick
    readme = (out / "README.md").read_text()
    for heading in (
        "Table I",
        "Fig. 3",
        "Fig. 4",
        "Table II",
        "Fig. 6",
        "Table III",
        "Fig. 7",
        "coverage",
        "distance band",
        "interval coverage per distance band",
        "real KITTI",
        "claims",
    ):
        assert heading in readme, heading
    for png in (
        "fig3_uncalibrated",
        "fig3_calibrated",
        "fig4_training",
        "fig6_recal_size",
        "fig7_error_correlation",
    ):
        data = (out / f"{png}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert set(res["table2"]) >= set(PAPER_TABLE2)  # the paper's six rows
    assert set(res["table1"]) == set(res["table1_in_range"]) == {"baseline", "calib_loss"}
    assert "grid ignored (not the official protocol" in readme
    assert "Regenerated by `calidet reproduce --quick --out " in readme
    assert res["runs"]["baseline"]["calib_weight"] == 0 and res["runs"]["calib_loss"]["calib_weight"] > 0
    assert res["runs"]["baseline"]["onnx_sha256"] != res["runs"]["calib_loss"]["onnx_sha256"]
    # the score calibrators, fitted on recal, cut the score ECE on eval (hundreds of scored detections)
    t2 = res["table2"]
    assert t2["Isotonic Regr."]["cls"] < t2["Uncalibrated (Baseline)"]["cls"] / 2
    assert np.isfinite([t2[r]["avg"] for r in t2]).all()
    assert set(res["fig6"]["methods"]) == {"temperature", "isotonic"}
    assert res["seconds"]["total"] > 0 and "recalibration over HTTP" in res["seconds"]


def test_quick_reproduce_refits_through_the_service(quick):
    _, _, res, _ = quick
    info = res["table3_info"]
    # five refits, five new versions on top of version 0, and version 0 is the kitti64 fit served
    from reproduce.pipeline import HTTP_METHODS

    methods = ("temperature", "isotonic", "auto", RECOMMENDED, "conformal")
    assert HTTP_METHODS == methods
    assert [info["recalibrate"][m]["version"] for m in methods] == [1, 2, 3, 4, 5]
    assert info["version0_matches_kitti_fit"] is True
    assert info["fit_frames"] + info["eval_frames"] == 40
    t3 = res["table3"]
    assert len(t3) == 9
    assert t3["asi_nuscenes32"]["label"].startswith(f"{RECOMMENDED} (nuscenes32")
    assert t3["cp_nuscenes32"]["label"].startswith("conformal (nuscenes32")
    bc = res["band_coverage"]
    assert set(bc) == {"kitti64 eval", "nuscenes32 rest (50% refit, HTTP)"}
    for sets in bc.values():
        assert set(sets) == {"temperature", "isotonic", "conformal"}
        assert all(set(d["worst_abs_error"]) == {"0.68", "0.95"} for d in sets.values())
    assert t3["ir_nuscenes32"]["label"].startswith("Isotonic Regr. (nuscenes32")
    assert t3["ir_nuscenes32"]["cls"] < t3["uncalibrated"]["cls"]


def test_quick_reproduce_reuses_finished_runs(quick):
    _, runs, res, _ = quick
    for tag, cfg in (("baseline", "tiny.yaml"), ("calib_loss", "tiny-calib.yaml")):
        run, done = find_run(TrainConfig.from_yaml(ROOT / "configs" / cfg), runs)
        assert done and str(run) in res["runs"][tag]["checkpoint"]
        assert res["runs"][tag]["obtained"] == "trained"


def test_quick_results_are_strict_json_and_the_report_says_what_it_ran(quick):
    out, _, _, _ = quick

    def refuse(constant):
        raise AssertionError(f"results.json holds {constant}, which is not JSON")

    res = json.loads((out / "results.json").read_text(), parse_constant=refuse)
    readme = (out / "README.md").read_text()
    pct = f"{100 * res['nuscenes_fraction']:g} %"
    assert f"on {pct} (the paper: 1 %) of nuscenes32" in readme  # quick refits 50 %
    if "## Beyond the paper: the real KITTI frames" in readme and res.get("real"):
        assert "Far too few for an ECE to mean anything, so " in readme


def _sweep_run(lam: float, seed: int, ap: float, iso: float | None = 0.02) -> dict:
    ece = {"avg": 0.1, "cls": 0.1}
    return {
        "lambda": lam,
        "seed": seed,
        "ap_bev_in_range": {"easy": ap, "moderate": ap, "hard": ap},
        "ece": {"uncalibrated": ece, "isotonic": None if iso is None else {"avg": iso}, "temperature": ece},
    }


def _sweep_doc(runs: list[dict], complete: bool) -> dict:
    return {
        "command": "python benchmarks/lambda_sweep.py",
        "config": "configs/sweep.yaml",
        "grid": "38.4 m x 38.4 m",
        "train_frames": 600,
        "epochs_plain": 4,
        "epochs_attenuated": 3,
        "frames": 300,
        "complete": complete,
        "runs": runs,
    }


def test_sweep_gains_pair_by_seed_and_a_partial_sweep_is_marked():
    from reproduce.report import _sweep, sweep_gains

    # lambda 0 on seeds 0 and 1, lambda 5 on seed 0 only: only seed 0 is comparable
    runs = [_sweep_run(0.0, 0, 10.0), _sweep_run(0.0, 1, 20.0), _sweep_run(5.0, 0, 12.0)]
    seeds, gains = sweep_gains(runs)
    assert seeds == [0] and gains == {5.0: [2.0]}
    text = "\n".join(_sweep({"lambda_sweep": _sweep_doc(runs, complete=False)}))
    assert "Partial" in text and "+2.00" in text
    assert "| 0 | 10.00 |" in text  # seed 1's lambda 0 is left out of the mean
    # an unfitted calibrator (None) shows as a dash, not nan
    runs = [_sweep_run(0.0, 0, 10.0), _sweep_run(5.0, 0, 9.0, iso=None)]
    text = "\n".join(_sweep({"lambda_sweep": _sweep_doc(runs, complete=True)}))
    assert "nan" not in text and "Partial" not in text and "–" in text


def test_sweep_claim_needs_a_gain_on_every_seed():
    from reproduce.report import claims

    def claim(runs):
        res = _claims_base()
        res["lambda_sweep"] = _sweep_doc(runs, complete=True)
        return [c for c in claims(res) if c[0].startswith("Sweep")]

    def two_seeds(ap5_seed0: float, ap5_seed1: float) -> list[dict]:  # lambda 0 at 10 on both seeds
        return [_sweep_run(0.0, 0, 10.0), _sweep_run(0.0, 1, 10.0)] + [
            _sweep_run(5.0, 0, ap5_seed0),
            _sweep_run(5.0, 1, ap5_seed1),
        ]

    assert claim(two_seeds(13.0, 9.0))[0][2] is False
    both = two_seeds(11.0, 10.5)
    assert claim(both)[0][2] is True
    assert claim(both[::2]) == []  # one seed: no claim either way


def test_refit_draw_claim_skips_methods_without_a_figure():
    from reproduce.report import _refit_draws, claims

    res = _claims_base()
    res["refit_draws"] = {
        "frames": 100,
        "fit_frames": 20,
        "draws": 3,
        "methods": {
            "temperature": {
                "mean": float("nan"),
                "sd": float("nan"),
                "above_0.02": 0,
                "per_draw": [],
                "failed": 3,
            },
            "isotonic": {
                "mean": 0.025,
                "sd": 0.004,
                "above_0.02": 2,
                "per_draw": [0.02, 0.03, 0.025],
                "failed": 0,
            },
        },
    }
    got = [c for c in claims(res) if "0.030" in c[0]]
    assert got[0][1] == "isotonic 0.0250" and got[0][2] is True
    text = "\n".join(_refit_draws(res))
    assert "| temperature | – | – | 0 of 0 | 3 |" in text and "2 of 3" in text
    assert "averaged over the 3 draws" not in text  # no band coverage recorded: no table
    cell = {"0.68": {"x 0-20m": 0.66}, "0.95": {"x 0-20m": 0.951}}
    res["refit_draws"]["band_coverage"] = {
        "conformal": {
            "draws": 3,
            "bands": cell,
            "worst_abs_error": {"0.68": 0.02, "0.95": 0.001},
            "mean_draw_worst": {"0.68": 0.05, "0.95": 0.03},
        }
    }
    text = "\n".join(_refit_draws(res))
    assert "averaged over the 3 draws" in text
    assert "| conformal | 0.951 | 0.020 / 0.001 | 0.050 / 0.030 |" in text


def test_the_shipped_models_refit_over_http_gets_a_section_and_a_claim():
    from reproduce.report import _served_refit, claims

    res = _claims_base()
    assert _served_refit(res) == [] and not [c for c in claims(res) if "over HTTP" in c[0]]
    res["served_refit"] = {
        "command": "python benchmarks/recal_nuscenes.py --draws 3",
        "bundle": {"name": "default", "onnx_sha256": "661d60a9ccbf00"},
        "fit_frames": 20,
        "held_frames": 1980,
        "draws": 3,
        "seed": 0,
        "base": {"uncalibrated": [0.2, 0.2, None]},
        "methods": {
            "auto": {"avg_ece": [0.018, 0.022, None], "seconds": [4.0, 5.0, 6.0]},
            "isotonic": {"avg_ece": [0.03, 0.04, 0.035], "seconds": [1.0, 1.0, 1.0]},
        },
    }
    text = "\n".join(_served_refit(res))
    assert "ONNX `661d60a9`" in text and "the other 1980 frames" in text
    assert "| auto (refit) | 0.0200 | 0.0020 | 1 of 3 | 5.0 s |" in text  # a null draw is left out
    assert "| uncalibrated | 0.2000 |" in text
    got = [c for c in claims(res) if "over HTTP" in c[0]]
    assert got == [(got[0][0], "auto 0.0200", True)] and "mean of 3 draws" in got[0][0]


def _claims_base() -> dict:
    """The smallest results dict claims() reads, every claim but the ones under test neutral."""
    row = {c: 0.1 for c in ex.TABLE_COLUMNS}
    t2 = {k: dict(row) for k in PAPER_TABLE2}
    t3 = {
        k: dict(row)
        for k in (
            "uncalibrated",
            "ts_kitti64",
            "ir_kitti64",
            "ts_nuscenes32",
            "ir_nuscenes32",
            "auto_nuscenes32",
        )
    }
    ap = {"easy": 1.0, "moderate": 1.0, "hard": 1.0}
    return {
        "table1": {"baseline": ap, "calib_loss": ap},
        "table2": t2,
        "table3": t3,
        "fig6": {"methods": {"temperature": {}, "isotonic": {}}},
        "fig4": {"baseline": []},
        "fig7": {"straight_ahead": {"pearson_long_length": 0.5, "n": 10}},
        "nuscenes_fraction": 0.01,
    }


def test_fig4_without_validated_epochs_says_so(tmp_path):
    from reproduce import figures
    from reproduce.report import _fig4

    figures.fig4_training({"baseline": [], "calib. loss": []}, tmp_path / "fig4.png")
    assert (tmp_path / "fig4.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = "\n".join(_fig4({"fig4": {"baseline": [], "calib. loss": []}}))
    assert "No epoch was validated" in text
