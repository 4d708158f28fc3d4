"""The box codec: LiDAR-frame boxes <-> the encoding space of the regression heads.

Encoding (unnormalised): ``[cos_yaw, sin_yaw, dx, dy, log_w, log_l]``, with ``dx, dy`` in metres from
the output pixel's centre. Training builds targets with :func:`encode_boxes`; decoding and calibration
use :func:`decode_boxes` and :func:`encode_boxes` on the same pixel centres.
"""

from __future__ import annotations

import numpy as np

REGRESSORS = ("cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l")
N_REG = len(REGRESSORS)


def encode_boxes(boxes: np.ndarray, pixel_xy: np.ndarray) -> np.ndarray:
    """Encode boxes (N, 7) relative to output pixel centres (N, 2); returns (N, 6)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    p = np.asarray(pixel_xy, dtype=np.float64).reshape(-1, 2)
    return np.column_stack(
        [
            np.cos(b[:, 6]),
            np.sin(b[:, 6]),
            b[:, 0] - p[:, 0],
            b[:, 1] - p[:, 1],
            np.log(b[:, 4]),
            np.log(b[:, 3]),
        ]
    )


def decode_boxes(
    enc: np.ndarray, pixel_xy: np.ndarray, z_centre: float = -1.0, height: float = 1.5
) -> np.ndarray:
    """Boxes (N, 7) from encodings (N, 6) at pixel centres (N, 2); z and h are fixed (BEV detector)."""
    e = np.asarray(enc, dtype=np.float64).reshape(-1, N_REG)
    p = np.asarray(pixel_xy, dtype=np.float64).reshape(-1, 2)
    n = len(e)
    return np.column_stack(
        [
            p[:, 0] + e[:, 2],
            p[:, 1] + e[:, 3],
            np.full(n, z_centre),
            np.exp(e[:, 5]),
            np.exp(e[:, 4]),
            np.full(n, height),
            np.arctan2(e[:, 1], e[:, 0]),
        ]
    )
