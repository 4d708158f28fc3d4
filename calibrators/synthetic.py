"""Synthetic miscalibrated samples with known truth, for tests and benchmarks."""

from __future__ import annotations

import numpy as np

from detector.codec import N_REG

from .samples import CalibrationSamples

# per regressor: (factor by which the predicted sigma is too small, Student-t degrees of freedom or 0)
DEFAULT_DISTORTION = ((2.0, 0), (1.5, 0), (0.6, 0), (2.5, 4), (1.8, 3), (1.2, 0))


def miscalibrated_samples(n: int, seed: int = 0, distortion=DEFAULT_DISTORTION) -> CalibrationSamples:
    """Overconfident scores (true probability ``s**2``) and regressors whose sigma is off by a factor,
    some with heavy-tailed residuals, so neither method is perfect for all."""
    rng = np.random.default_rng(seed)
    scores = rng.beta(2.0, 1.5, n)
    correct = rng.random(n) < scores**2
    mean = rng.normal(0, 1, (n, N_REG))
    sigma_true = rng.uniform(0.05, 0.5, (n, N_REG))
    noise = np.empty((n, N_REG))
    var_pred = np.empty((n, N_REG))
    for k, (factor, dof) in enumerate(distortion):
        z = rng.standard_t(dof, n) / np.sqrt(dof / (dof - 2)) if dof else rng.standard_normal(n)
        noise[:, k] = z * sigma_true[:, k]
        var_pred[:, k] = (sigma_true[:, k] / factor) ** 2
    dist = rng.uniform(0, 70, n)
    return CalibrationSamples(scores, correct, dist, mean, var_pred, mean + noise, dist)
