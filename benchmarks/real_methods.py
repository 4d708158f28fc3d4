"""Each calibration method cross-fitted on the out-of-fold real samples of ``calidet adapt``.

Fits on the samples of one fold's held-out frames, measures on the other's, both ways (the split adapt
used), and prints avg ECE, score ECE and 95 % coverage of dx, dy, log_l, log_w per method: which method
to ship for the real domain, judged on frames its fit never saw.

    python benchmarks/real_methods.py --adapt runs/real
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators import CalibrationSamples, CalibratorSet, metrics  # noqa: E402
from calibrators.methods import FIT_METHODS  # noqa: E402


def fold_samples(adapt_dir: Path) -> list[CalibrationSamples]:
    """The out-of-fold samples split back into folds (adapt concatenates fold 0's, then fold 1's)."""
    oof = CalibrationSamples.load(adapt_dir / "oof_samples.npz")
    report = json.loads((adapt_dir / "adapt.json").read_text())
    cf = report["cross_fitted_calibration"]
    n0 = cf["fit_fold0"]["n_fit"]
    c, r = np.arange(oof.n_cls), np.arange(oof.n_reg)
    return [oof.subset(c[: n0["cls"]], r[: n0["reg"]]), oof.subset(c[n0["cls"] :], r[n0["reg"] :])]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--adapt", type=Path, default=ROOT / "runs" / "real", help="calidet adapt's --out")
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    folds = fold_samples(args.adapt)
    print(f"folds: {[(f.n_cls, f.n_reg) for f in folds]} (scored detections, matched cars)")
    rows = {}
    for method in ("identity", *(m for m in FIT_METHODS if m not in ("auto", "identity")), "auto"):
        if method == "identity":
            evs = [CalibratorSet.identity().evaluate(folds[1 - k]) for k in range(2)]
        else:
            evs = [CalibratorSet(method).fit(folds[k]).evaluate(folds[1 - k]) for k in range(2)]
        row = {
            "avg_ece": float(np.mean([e["table"]["avg"] for e in evs])),
            "score_ece": float(np.mean([e["table"]["cls"] for e in evs])),
            **{
                f"cov95_{n}": float(np.mean([e["coverage"]["0.95"][n] for e in evs]))
                for n in ("dx", "dy", "log_l", "log_w")
            },
        }
        rows[method] = row
        print(f"{method:<22}" + "  ".join(f"{k} {v:.3f}" for k, v in row.items()))
    # what a perfectly calibrated regressor would score with this few matched cars: the noise floor
    rng = np.random.default_rng(0)
    floor = [
        float(np.mean([metrics.pit_ece(rng.uniform(0, 1, f.n_reg)) for _ in range(500)])) for f in folds[::-1]
    ]
    rows["noise_floor_regressor_ece"] = {"per_fold": floor, "mean": float(np.mean(floor))}
    print(
        f"noise floor of a regressor's ECE at these sample sizes (perfectly calibrated): {np.mean(floor):.3f}"
    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
