"""Every benchmark script still imports and parses its flags (they run outside the test suite)."""

from __future__ import annotations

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


def test_real_refit_pools_ece_over_every_runs_held_out_samples():
    """--unseen's pooled ECE is one Table II row over all runs' samples, each calibrated by its own run.
    Two runs whose held-out PITs each lie on one side pool to a calibrated whole (the cancellation the
    report warns of), so the runs' own mean is printed beside it."""
    import importlib.util

    from calibrators.metrics import calibration_table
    from detector.codec import REGRESSORS

    spec = importlib.util.spec_from_file_location("real_refit", ROOT / "benchmarks" / "real_refit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(0)
    pit = np.sort(rng.uniform(size=(400, 6)), axis=0)  # each column's lower half in run 0, upper in run 1
    scores = rng.uniform(size=600)
    correct = rng.uniform(size=600) < scores
    parts = [
        {"scores": scores[:300], "correct": correct[:300], "pit": pit[:200]},
        {"scores": scores[300:], "correct": correct[300:], "pit": pit[200:]},
    ]
    runs = [{"calibrated": {"refit on 6 real frames": parts[0]}}, {"calibrated": {"refit on 5": parts[1]}}]
    pooled = mod.pooled_ece(runs)
    assert list(pooled) == ["refit on 6 real frames"]  # rows matched by position, named by the first run
    assert pooled["refit on 6 real frames"] == pytest.approx(
        calibration_table(scores, correct, pit, REGRESSORS)
    )
    alone = calibration_table(parts[0]["scores"], parts[0]["correct"], parts[0]["pit"], REGRESSORS)
    assert pooled["refit on 6 real frames"]["dx"] < 0.05 < alone["dx"]
    other = calibration_table(parts[1]["scores"], parts[1]["correct"], parts[1]["pit"], REGRESSORS)
    runs[0]["ece"], runs[1]["ece"] = {"refit on 6 real frames": alone}, {"refit on 5": other}
    mean = mod.runs_mean_ece(runs)["refit on 6 real frames"]
    assert mean == pytest.approx((alone["avg"] + other["avg"]) / 2)
    assert mean > pooled["refit on 6 real frames"]["avg"]
    md = mod.pooled_ece_markdown(
        pooled, 600, 400, mod.runs_mean_ece(runs), mod.noise_floor([10, 30], draws=50)
    )
    assert "over 600 held-out detections, 400 cars" in md and f"{mean:.3f}" in md
    # a perfectly calibrated regressor's ECE on 10 cars is far above that on 1000
    assert mod.noise_floor([10], draws=200) > 2 * mod.noise_floor([1000], draws=200)
