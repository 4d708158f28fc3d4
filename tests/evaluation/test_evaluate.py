"""``calidet evaluate``'s report holds the 2-D ellipse coverage of the served covariance next to the
marginal coverage (evaluation/evaluate.py on real KITTI frames, through onnxruntime)."""

from __future__ import annotations

import json

from calibrators import CalibrationSamples, CalibratorSet
from calibrators.covariance import ellipse_coverage, metric_errors
from detector.bundle import load_bundle
from evaluation.evaluate import evaluate_bundle, summary_line


def test_the_report_has_ellipse_coverage_next_to_the_marginal(default_bundle, real_data, tmp_path):
    root = real_data / "kitti" / "training"
    report = evaluate_bundle(default_bundle, root, None, tmp_path, limit=6)
    cal = report["calibrated"]
    assert set(cal["ellipse_coverage"]) == set(cal["coverage"]) == {"0.68", "0.95"}
    for lvl, pairs in cal["ellipse_coverage"].items():
        assert set(pairs) == {"x,y", "x,l"} and all(0 <= v <= 1 for v in pairs.values()), lvl
    assert set(cal["ellipse_coverage_independent"]["0.95"]) == {"x,y", "x,l"}
    assert "x,l" in cal["correlation"]["fitted"] and "x,l" in cal["correlation"]["observed"]
    # the figure is the served covariance's, recomputed from the saved samples
    samples = CalibrationSamples.load(tmp_path / "samples.npz")
    bundle = load_bundle(default_bundle)
    cs = CalibratorSet.load(bundle.calibrators_path, expected_model_sha256=bundle.onnx_sha256)
    cov = cs.covariance(samples.mean, samples.variance, samples.reg_distance)
    want = ellipse_coverage(metric_errors(samples.mean, samples.target), cov)
    assert samples.n_reg > 0 and cal["ellipse_coverage"] == want
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["calibrated"]["ellipse_coverage"] == json.loads(json.dumps(want))
    line = summary_line(report)
    assert line["ellipse_coverage_calibrated"]["0.95"]["x,l"] == round(want["0.95"]["x,l"], 4)
    assert set(line["coverage_calibrated"]["0.95"]) == {"dx", "dy", "log_l"}
    assert line["correlation_x_l"] == cs.correlation_.matrix_[0, 2]


def test_an_empty_split_is_refused_not_a_report_of_nans(default_bundle, tmp_path, capsys):
    from calidet.cli import main

    root = tmp_path / "data"
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / "empty.txt").write_text("")
    (root / "training" / "velodyne").mkdir(parents=True)
    args = [
        "evaluate",
        "--bundle",
        str(default_bundle),
        "--data",
        str(root),
        "--split",
        "empty",
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(args) == 2
    assert "holds no frames" in capsys.readouterr().err
    assert not (tmp_path / "o" / "metrics.json").exists()
