"""Prints the fit time of a full calibrator set on 10 k samples (per method) and the apply time per
100 detections (scores, CDFs, calibrated variances and 68/95 % intervals)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from calibrators import CalibratorSet, compute_intervals
from calibrators.synthetic import miscalibrated_samples


def main() -> None:
    argparse.ArgumentParser(description=__doc__).parse_args()  # no options: --help says what it measures
    samples = miscalibrated_samples(10_000, 0)
    pix = np.random.default_rng(0).uniform(0, 60, (100, 2))
    for method in ("temperature", "isotonic", "temperature+isotonic", "auto"):
        t = time.perf_counter()
        cs = CalibratorSet(method).fit(samples)
        fit = time.perf_counter() - t
        reps = 200
        t = time.perf_counter()
        for _ in range(reps):
            cs.calibrate_scores(samples.scores[:100])
            compute_intervals(samples.mean[:100], samples.variance[:100], pix, cs)
        apply = (time.perf_counter() - t) / reps
        print(
            f"{method:<22} fit on 10k samples: {fit * 1e3:8.1f} ms   apply per 100 detections: {apply * 1e3:.2f} ms"
        )


if __name__ == "__main__":
    main()
