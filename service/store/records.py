"""The version record every backend stores: the same JSON document, checked the same way."""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from pathlib import Path
from typing import Any

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.validation import refuse_json_constant

from .base import ActiveCalibration


def now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def version_zero(bundle_calibrators: Path, model_sha256: str) -> dict[str, Any]:
    """Version 0: the bundle's calibrators (identity when it ships none)."""
    if bundle_calibrators.is_file():
        cs = CalibratorSet.load(bundle_calibrators, expected_model_sha256=model_sha256)
    else:
        cs = CalibratorSet.identity(model_sha256)
    return {
        "version": 0,
        "parent": None,
        "created_at": None,  # made with the bundle, not at the server's first start (which is unknown)
        "source": "bundle",
        "method": cs.method,
        "evaluation": None,
        "calibrators": cs.to_dict(),
    }


def new_record(
    version: int, cs: CalibratorSet, parent: int, method: str, evaluation: dict, activate: bool, reason: str
) -> dict[str, Any]:
    return {
        "version": version,
        "parent": parent,
        "created_at": now(),
        "source": "recalibrate",
        "method": method,
        "evaluation": evaluation,
        "activated_on_creation": activate,
        "reason": reason,
        "calibrators": cs.to_dict(),
    }


def encode(record: dict[str, Any]) -> tuple[bytes, str]:
    """The stored bytes of a record and their sha256."""
    data = json.dumps(record, indent=1, allow_nan=False).encode()
    return data, hashlib.sha256(data).hexdigest()


def decode(raw: bytes, version: int, model_sha256: str) -> ActiveCalibration:
    """A stored record, validated: JSON, its own version number, calibrators bound to this model."""
    try:
        record = json.loads(raw, parse_constant=refuse_json_constant)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise CalibratorFormatError(f"calibration version {version}: not valid JSON ({exc})") from None
    if not isinstance(record, dict) or record.get("version") != version:
        raise CalibratorFormatError(f"calibration version {version}: record is malformed")
    cs = CalibratorSet.from_dict(record.get("calibrators"), expected_model_sha256=model_sha256)
    return ActiveCalibration(version, cs, {k: v for k, v in record.items() if k != "calibrators"})


def from_memory(zero: dict[str, Any], model_sha256: str) -> ActiveCalibration:
    """Version 0 built from its record in memory (a store that could not persist it)."""
    cs = CalibratorSet.from_dict(zero["calibrators"], model_sha256)
    return ActiveCalibration(0, cs, {k: v for k, v in zero.items() if k != "calibrators"})
