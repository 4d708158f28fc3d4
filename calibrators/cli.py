"""``calidet calibrate fit|evaluate``: offline calibration for pipelines, on samples files (.npz)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .calset import MIN_ISOTONIC, CalibratorSet
from .methods import FIT_METHODS
from .samples import CalibrationSamples


def _fit(args: argparse.Namespace) -> int:
    samples = CalibrationSamples.load(args.samples)
    cs = CalibratorSet(args.method, min_isotonic=args.min_isotonic).fit(
        samples, model_sha256=args.model_sha256
    )
    sha = cs.save(args.out)
    print(
        json.dumps(
            {
                "out": str(args.out),
                "sha256": sha,
                "chosen": cs.chosen_,
                "n_samples": cs.n_samples_,
                "fit_table": cs.fit_metrics_,
            },
            indent=1,
        )
    )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    samples = CalibrationSamples.load(args.samples)
    cs = CalibratorSet.load(args.calibrators)
    report = {"calibrated": cs.evaluate(samples), "uncalibrated": CalibratorSet.identity().evaluate(samples)}
    text = json.dumps(report, indent=1, default=float)
    if args.out:
        Path(args.out).write_text(text)
    if args.plot:
        from .plots import reliability_png

        reliability_png(
            cs.calibrate_scores(samples.scores),
            samples.correct,
            cs.pit(samples.mean, samples.variance, samples.target, samples.reg_distance),
            "calibrated",
            args.plot,
        )
    print(
        json.dumps(
            {
                "avg_ece_uncalibrated": report["uncalibrated"]["table"]["avg"],
                "avg_ece_calibrated": report["calibrated"]["table"]["avg"],
                "table": report["calibrated"]["table"],
            },
            indent=1,
        )
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit or evaluate a calibrator set on a samples file")
    s = p.add_subparsers(dest="calibrate_command", required=True)
    f = s.add_parser("fit", help="fit a calibrator set (JSON) from a samples .npz")
    f.add_argument(
        "--samples", type=Path, required=True, help="calibration samples (.npz, calidet export --samples)"
    )
    f.add_argument("--out", type=Path, required=True, help="calibrators JSON to write")
    f.add_argument(
        "--method",
        choices=FIT_METHODS,
        default="auto",
        help="auto: per variable by cross-validated log-loss (score) or CRPS (regressors)",
    )
    f.add_argument(
        "--min-isotonic",
        type=int,
        default=MIN_ISOTONIC,
        help="below this many samples auto compares only the small-batch maps",
    )
    f.add_argument("--model-sha256", default=None, help="bind the calibrators to this ONNX model")
    f.set_defaults(func=_fit)
    e = s.add_parser("evaluate", help="evaluate a calibrator set on another samples file")
    e.add_argument("--calibrators", type=Path, required=True, help="calibrators JSON to evaluate")
    e.add_argument("--samples", type=Path, required=True, help="held-out samples (.npz)")
    e.add_argument("--out", type=Path, help="write the full report JSON here")
    e.add_argument("--plot", type=Path, help="write a reliability diagram PNG here")
    e.set_defaults(func=_evaluate)
