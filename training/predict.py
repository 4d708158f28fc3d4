"""Torch-side prediction through the shared encoder and decoder (per-epoch validation, parity tests)."""

from __future__ import annotations

import numpy as np
import torch

from detector.bev import encode_bev
from detector.decode import DecodeConfig, Detections, Normalisation, decode_output
from detector.geometry import BEVGeometry

from .model import PIXOR


@torch.no_grad()
def torch_maps(model: PIXOR, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score probabilities, normalised means and log-variances: the outputs the ONNX model exports."""
    model.eval()
    score, reg, logvar = model(torch.from_numpy(np.ascontiguousarray(bev, np.float32)))
    return torch.sigmoid(score).numpy(), reg.numpy(), logvar.numpy()


def torch_detect(
    model: PIXOR, points: np.ndarray, geom: BEVGeometry, norm: Normalisation, dec: DecodeConfig
) -> Detections:
    score, reg, logvar = torch_maps(model, encode_bev(points, geom)[None])
    return decode_output(score[0, 0], reg[0], logvar[0], geom, norm, dec)
