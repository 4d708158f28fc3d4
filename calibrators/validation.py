"""Validation of serialized calibrator state: every number finite, knots monotone, temperatures positive."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class CalibratorFormatError(ValueError):
    """A calibrator file or dict is malformed; the message names what is wrong."""


def refuse_json_constant(name: str) -> None:
    """``parse_constant`` of ``json.loads`` for stored state: NaN and Infinity are never written."""
    raise CalibratorFormatError(f"{name} is not allowed")


def number(value: Any, name: str) -> float:
    """A JSON number as a float: bools, other types and integers too large for a float refused."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibratorFormatError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        return float(value)
    except OverflowError:  # an integer too large for a float
        raise CalibratorFormatError(f"{name}: {str(value)[:20]}... is too large") from None


def positive(value: Any, name: str) -> float:
    v = number(value, name)
    if not math.isfinite(v) or v <= 0:
        raise CalibratorFormatError(f"{name}: must be a finite positive number, got {value!r}")
    return v


SCALE_RANGE = (1e-6, 1e6)  # far beyond any fitted temperature or scale; keeps squares finite


def scale(value: Any, name: str) -> float:
    """A positive multiplier (temperature, variance scale) within :data:`SCALE_RANGE`."""
    v = positive(value, name)
    lo, hi = SCALE_RANGE
    if not lo <= v <= hi:
        raise CalibratorFormatError(f"{name}: {v!r} is outside [{lo:g}, {hi:g}]")
    return v


def count(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CalibratorFormatError(f"{name}: expected a non-negative integer, got {value!r}")
    return value


def finite_array(value: Any, name: str, min_len: int = 1) -> np.ndarray:
    if not isinstance(value, list) or len(value) < min_len:
        raise CalibratorFormatError(f"{name}: expected a list of at least {min_len} numbers")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise CalibratorFormatError(f"{name}: holds a non-number")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer too large for a float
        raise CalibratorFormatError(f"{name}: holds a number too large for a float") from None
    if not np.all(np.isfinite(arr)):
        raise CalibratorFormatError(f"{name}: holds NaN or infinite values")
    return arr


def monotone_knots(d: dict[str, Any], kx: str, ky: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    x = finite_array(d.get(kx), f"{name} {kx}", 2)
    y = finite_array(d.get(ky), f"{name} {ky}", 2)
    if len(x) != len(y):
        raise CalibratorFormatError(f"{name}: {kx} and {ky} differ in length")
    if np.any(np.diff(x) < 0) or np.any(np.diff(y) < 0):
        raise CalibratorFormatError(f"{name}: knots must be monotone non-decreasing")
    return x, y
