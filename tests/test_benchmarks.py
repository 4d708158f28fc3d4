"""Every benchmark script still imports and parses its flags (they run outside the test suite)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
