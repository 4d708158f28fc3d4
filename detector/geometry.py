"""The BEV geometry: the one description of the detector's input grid and output grid.

It travels in the model bundle's manifest, so training and serving never disagree about ranges,
resolution or channels.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

INTENSITY_CHANNELS = ("reflectance", "density", "none")
DENSITY_SATURATION = 64  # points per cell at which the density channel reaches 1


@dataclass(frozen=True)
class BEVGeometry:
    """Bird's-eye-view grid in the LiDAR frame (x forward, y left, z up, metres).

    The input tensor has shape ``(channels, nx, ny)``: ``n_slices`` binary height-slice occupancy
    channels followed by one intensity channel chosen by ``intensity_channel``: ``"reflectance"`` (mean
    reflectance of the cell, the default and the only behaviour of manifests without the key),
    ``"density"`` (``min(1, log(1 + count) / log(64))``: for sensors whose reflectance does not transfer)
    or ``"none"`` (no such channel). The network output is ``downsample`` times coarser.
    """

    x_min: float = 0.0
    x_max: float = 70.4
    y_min: float = -40.0
    y_max: float = 40.0
    z_min: float = -2.5
    z_max: float = 1.0
    resolution: float = 0.2
    z_resolution: float = 0.25
    downsample: int = 4
    intensity_channel: str = "reflectance"

    def __post_init__(self) -> None:
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"geometry: {name}_max must be finite and greater than {name}_min")
        if not (self.resolution > 0 and self.z_resolution > 0):
            raise ValueError("geometry: resolutions must be positive")
        for name, lo, hi in (("x", self.x_min, self.x_max), ("y", self.y_min, self.y_max)):
            cells = (hi - lo) / self.resolution
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(
                    f"geometry: the {name} range is not a whole number of {self.resolution} m cells"
                )
        if self.downsample < 1:
            raise ValueError("geometry: downsample must be >= 1")
        if self.intensity_channel not in INTENSITY_CHANNELS:
            raise ValueError(
                f"geometry: intensity_channel must be one of {INTENSITY_CHANNELS}, got {self.intensity_channel!r}"
            )
        if self.nx % self.downsample or self.ny % self.downsample:
            raise ValueError(
                f"geometry: grid {self.nx}x{self.ny} is not divisible by downsample {self.downsample}"
            )

    @property
    def nx(self) -> int:
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def ny(self) -> int:
        return int(round((self.y_max - self.y_min) / self.resolution))

    @property
    def n_slices(self) -> int:
        return int(math.ceil((self.z_max - self.z_min) / self.z_resolution - 1e-9))

    @property
    def channels(self) -> int:
        return self.n_slices + (self.intensity_channel != "none")

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return (self.channels, self.nx, self.ny)

    @property
    def output_shape(self) -> tuple[int, int]:
        return (self.nx // self.downsample, self.ny // self.downsample)

    @property
    def output_resolution(self) -> float:
        return self.resolution * self.downsample

    def pixel_centres(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Metric BEV centres ``(..., 2)`` of output pixels ``(ix, iy)``: the one definition the targets,
        the decoder and the camera mask share."""
        r = self.output_resolution
        return np.stack(
            [self.x_min + (np.asarray(ix) + 0.5) * r, self.y_min + (np.asarray(iy) + 0.5) * r], axis=-1
        )

    def holds_centres(self, boxes: np.ndarray) -> np.ndarray:
        """Which of ``boxes`` (N, >= 2; x, y first) have their centre on the grid's x / y range."""
        b = np.asarray(boxes, dtype=np.float64)
        x, y = b[..., 0], b[..., 1]
        return (self.x_min <= x) & (x < self.x_max) & (self.y_min <= y) & (y < self.y_max)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BEVGeometry:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"geometry: unknown keys {sorted(unknown)}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> BEVGeometry:
        return cls.from_dict(json.loads(text))
