"""Measure and fix miscalibration of a probabilistic detector (numpy + scikit-learn; no torch)."""

from .calset import CalibratorSet
from .intervals import Intervals, compute_intervals
from .methods import FIT_METHODS, METHODS, Method
from .metrics import (
    calibration_table,
    classification_ece,
    classification_mce,
    ece_by_distance,
    gaussian_nll,
    gaussian_pit,
    interval_coverage,
    pit_ece,
    regression_calibration_curve,
    regression_ece,
    reliability_curve,
    sharpness,
)
from .regression import RegressorCalibrator, temperature_closed_form
from .samples import CalibrationSamples, samples_from_detections, samples_from_frame
from .score import IdentityScoreCalibrator, IsotonicScoreCalibrator, TemperatureScoreCalibrator
from .validation import CalibratorFormatError

__all__ = [
    "FIT_METHODS",
    "METHODS",
    "Method",
    "CalibrationSamples",
    "CalibratorFormatError",
    "CalibratorSet",
    "IdentityScoreCalibrator",
    "Intervals",
    "IsotonicScoreCalibrator",
    "RegressorCalibrator",
    "TemperatureScoreCalibrator",
    "calibration_table",
    "classification_ece",
    "classification_mce",
    "compute_intervals",
    "ece_by_distance",
    "gaussian_nll",
    "gaussian_pit",
    "interval_coverage",
    "pit_ece",
    "regression_calibration_curve",
    "regression_ece",
    "reliability_curve",
    "samples_from_detections",
    "samples_from_frame",
    "sharpness",
    "temperature_closed_form",
]
