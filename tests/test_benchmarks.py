"""Every benchmark script still imports and parses its flags (they run outside the test suite)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "benchmarks").glob("*.py")))
def test_benchmark_script_imports_and_shows_its_help(script):
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "usage" in run.stdout.lower()


def test_real_refit_pools_coverage_by_held_out_cars():
    """--both-halves weighs each half's coverage by its matched cars, row by row in order."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("real_refit", ROOT / "benchmarks" / "real_refit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = {"eval_samples": {"matched": 30}, "coverage95": {"none": {"x": 1.0}, "fit on 12 real": {"x": 0.9}}}
    b = {"eval_samples": {"matched": 10}, "coverage95": {"none": {"x": 0.6}, "fit on 11 real": {"x": 0.5}}}
    a["coverage95"]["none"]["yaw|heading"] = b["coverage95"]["none"]["yaw|heading"] = 0.9
    pooled = mod.pooled_coverage([a, b])
    assert list(pooled) == ["none", "fit on 12 real"]
    assert "yaw|heading" not in pooled["none"]  # another denominator (unflipped cars): not pooled
    assert pooled["none"]["x"] == pytest.approx(0.9) and pooled["fit on 12 real"]["x"] == pytest.approx(0.8)
    assert "over 40 held-out cars" in mod.pooled_markdown(pooled, 40)


def _real_refit_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("real_refit", ROOT / "benchmarks" / "real_refit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_real_refit_pools_ece_over_every_runs_held_out_samples():
    """--unseen's pooled ECE is one Table II row over all runs' samples, each calibrated by its own run.
    Two runs whose held-out PITs each lie on one side pool to a calibrated whole (the cancellation the
    report warns of), so the runs' own mean is printed beside it."""
    from calibrators.metrics import calibration_table
    from detector.codec import REGRESSORS

    mod = _real_refit_module()
    rng = np.random.default_rng(0)
    pit = np.sort(rng.uniform(size=(400, 6)), axis=0)  # each column's lower half in run 0, upper in run 1
    scores = rng.uniform(size=600)
    correct = rng.uniform(size=600) < scores
    parts = [
        {"scores": scores[:300], "correct": correct[:300], "pit": pit[:200]},
        {"scores": scores[300:], "correct": correct[300:], "pit": pit[200:]},
    ]
    names = ("isotonic refit on 6 real frames (HTTP)", "isotonic refit on 5 real frames (HTTP)")
    tables = [calibration_table(q["scores"], q["correct"], q["pit"], REGRESSORS) for q in parts]
    runs = [
        {"calibrated": {n: q}, "ece": {n: e}, "eval_samples": {"matched": 200}}
        for n, q, e in zip(names, parts, tables, strict=True)
    ]
    for r in runs:
        mod.check_calibrated(r)
    pooled = mod.pooled_ece(runs)
    assert list(pooled) == ["isotonic refit"]  # rows matched by position, named without the frame count
    assert pooled["isotonic refit"] == pytest.approx(calibration_table(scores, correct, pit, REGRESSORS))
    assert pooled["isotonic refit"]["dx"] < 0.05 < tables[0]["dx"]
    mean = mod.runs_mean_ece(runs, REGRESSORS)["isotonic refit"]
    assert mean == pytest.approx(np.mean([[e[c] for c in REGRESSORS] for e in tables]))
    floors = (mod.noise_floor([200, 200], draws=50), mod.noise_floor([400], draws=50))
    md = mod.pooled_ece_markdown(pooled, 600, 400, mod.runs_mean_ece(runs, REGRESSORS), floors)
    assert "over 600 held-out detections, 400 cars" in md and f"{mean:.3f}" in md
    # a perfectly calibrated regressor's ECE on 10 cars is far above that on 1000; a 0-car run is left out
    assert mod.noise_floor([10], draws=200) > 2 * mod.noise_floor([1000], draws=200)
    assert mod.noise_floor([10, 0], draws=200) == mod.noise_floor([10], draws=200)
    # kept samples that are not what the run reported (say, uncalibrated scores) are refused
    runs[0]["calibrated"][names[0]] = {**parts[0], "scores": np.zeros(300)}
    with pytest.raises(RuntimeError, match="kept samples"):
        mod.check_calibrated(runs[0])


def test_real_refit_pooled_coverage_leaves_out_a_run_without_cars():
    mod = _real_refit_module()
    a = {"eval_samples": {"matched": 30}, "coverage95": {"conformal": {"x": 0.9}}}
    empty = {"eval_samples": {"matched": 0}, "coverage95": {"conformal": {"x": float("nan")}}}
    assert mod.pooled_coverage([a, empty])["conformal"]["x"] == pytest.approx(0.9)


def test_real_refit_unseen_serves_each_fold_model_on_the_frames_it_never_saw(tmp_path, monkeypatch):
    """--unseen's wiring: fold k's bundle, refitted and judged only on fold k's held-out ids, both halves;
    a fit half the service refuses (422) is a skip, any other failure is not."""
    mod = _real_refit_module()
    folds = [
        {"fold": 0, "fine_tuned_on": "dev[2:]", "held_out": ["a", "b"]},
        {"fold": 1, "fine_tuned_on": "dev[:2]", "held_out": ["c", "d"]},
    ]
    (tmp_path / "adapt.json").write_text(json.dumps({"folds": folds}))
    calls = []

    def fake(bundle, real, threads, methods, fit_half, ids, keep_calibrated):
        calls.append((bundle, fit_half, tuple(ids), keep_calibrated))
        if bundle.parent.name == "fold1" and fit_half == 1:
            raise RuntimeError("/v1/recalibrate (auto) answered 422: too few calibration samples")
        return {"calibrated": {}, "ece": {}}

    monkeypatch.setattr(mod, "real_refit_over_http", fake)
    runs = mod.unseen_runs(tmp_path, tmp_path, 1, ("auto",))
    assert calls == [
        (tmp_path / "fold0" / "bundle", 0, ("a", "b"), True),
        (tmp_path / "fold0" / "bundle", 1, ("a", "b"), True),
        (tmp_path / "fold1" / "bundle", 0, ("c", "d"), True),
        (tmp_path / "fold1" / "bundle", 1, ("c", "d"), True),
    ]
    assert [("skipped" in r, r["fold"], r["fit_half"]) for r in runs] == [
        (False, 0, 0),
        (False, 0, 1),
        (False, 1, 0),
        (True, 1, 1),
    ]

    def broken(*args, **kwargs):
        raise RuntimeError("the service did not start")

    monkeypatch.setattr(mod, "real_refit_over_http", broken)
    with pytest.raises(RuntimeError, match="did not start"):
        mod.unseen_runs(tmp_path, tmp_path, 1, ("auto",))
