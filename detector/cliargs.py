"""argparse types shared by the subcommands: counts, seeds, ports and thresholds refused with a message
naming the option (``--frames -1`` wrote an empty dataset, ``--port 99999`` listened on 34463)."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1 (a count, a frame limit)."""
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """An argparse type: an integer of at least 0 (a seed)."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected an integer of at least {low}, got {value}")
    return value


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1] (a score threshold)."""
    return _float_within(text, 0.0, 1.0, "a number in [0, 1]")


def port(text: str) -> int:
    """An argparse type: a TCP port, 0 (any free one) to 65535."""
    value = _int_at_least(text, 0)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"expected a port from 0 to 65535, got {value}")
    return value


def pixels_per_metre(text: str) -> float:
    """An argparse type: a picture's scale, 1 to 40 pixels a metre (1e6 asked for 21 PiB)."""
    return _float_within(text, 1.0, 40.0, "1 to 40 pixels per metre")


def seconds(text: str) -> float:
    """An argparse type: a duration above 0 and at most a day (a timeout, a load test's length)."""
    value = _float_within(text, 0.0, 86400.0, "a number of seconds above 0, at most 86400")
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"expected a number of seconds above 0, got {text}")
    return value


def _float_within(text: str, low: float, high: float, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not low <= value <= high:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value
