"""Training targets on the output grid: positives are the output pixels whose centre lies inside a GT car;
regression targets are the core codec's encodings, normalised with dataset statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.boxes import count_points_in_boxes
from detector.codec import N_REG, encode_boxes
from detector.decode import Normalisation
from detector.geometry import BEVGeometry
from detector.kitti import KittiFrame

MIN_POINTS = 3  # a car with fewer returns is an ignore region, not a positive


@dataclass
class Targets:
    cls: np.ndarray  # (H, W) float32 0/1
    ignore: np.ndarray  # (H, W) bool: no score loss here
    reg: np.ndarray  # (6, H, W) raw encodings at positives (zeros elsewhere)


def pixels_in_boxes(boxes: np.ndarray, geom: BEVGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(box index, ix, iy) of every output pixel whose centre lies inside a box (BEV)."""
    r = geom.output_resolution
    ox, oy = geom.output_shape
    out_b, out_x, out_y = [], [], []
    for k, b in enumerate(boxes):
        rad = 0.5 * float(np.hypot(b[3], b[4]))
        x0 = max(int(np.floor((b[0] - rad - geom.x_min) / r)), 0)
        x1 = min(int(np.ceil((b[0] + rad - geom.x_min) / r)), ox - 1)
        y0 = max(int(np.floor((b[1] - rad - geom.y_min) / r)), 0)
        y1 = min(int(np.ceil((b[1] + rad - geom.y_min) / r)), oy - 1)
        if x1 < x0 or y1 < y0:
            continue
        ix, iy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1), indexing="ij")
        ix, iy = ix.ravel(), iy.ravel()
        dx = geom.x_min + (ix + 0.5) * r - b[0]
        dy = geom.y_min + (iy + 0.5) * r - b[1]
        c, s = np.cos(b[6]), np.sin(b[6])
        inside = (np.abs(dx * c + dy * s) <= b[3] / 2) & (np.abs(-dx * s + dy * c) <= b[4] / 2)
        out_b.append(np.full(int(inside.sum()), k))
        out_x.append(ix[inside])
        out_y.append(iy[inside])
    if not out_b:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z
    return np.concatenate(out_b), np.concatenate(out_x), np.concatenate(out_y)


def split_cars(frame: KittiFrame, min_points: int = MIN_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Cars to learn (enough returns) and cars to ignore (too few to be seen)."""
    cars = frame.boxes_of("Car")
    if len(cars) == 0:
        return cars, cars
    # only points near some car can be inside one: cut the cloud to the cars' extent first
    reach = np.hypot(cars[:, 3], cars[:, 4]).max()
    p = frame.points
    near = (p[:, 0] >= cars[:, 0].min() - reach) & (p[:, 0] <= cars[:, 0].max() + reach)
    near &= (p[:, 1] >= cars[:, 1].min() - reach) & (p[:, 1] <= cars[:, 1].max() + reach)
    near &= p[:, 2] >= cars[:, 2].min() - 2.0
    n = count_points_in_boxes(p[near], cars)
    return cars[n >= min_points], cars[n < min_points]


def build_targets(positive: np.ndarray, ignored: np.ndarray, geom: BEVGeometry) -> Targets:
    ox, oy = geom.output_shape
    cls = np.zeros((ox, oy), np.float32)
    ignore = np.zeros((ox, oy), bool)
    reg = np.zeros((N_REG, ox, oy), np.float32)
    _, ix, iy = pixels_in_boxes(ignored, geom)
    ignore[ix, iy] = True
    k, ix, iy = pixels_in_boxes(positive, geom)
    if len(k):
        r = geom.output_resolution
        pix = np.column_stack([geom.x_min + (ix + 0.5) * r, geom.y_min + (iy + 0.5) * r])
        reg[:, ix, iy] = encode_boxes(positive[k], pix).T.astype(np.float32)
        cls[ix, iy] = 1.0
        ignore[ix, iy] = False
    return Targets(cls, ignore, reg)


def normalisation_from(targets: list[Targets]) -> Normalisation:
    """Per-regressor mean and std of the encodings over all positive pixels."""
    vals = np.concatenate([t.reg[:, t.cls > 0].T for t in targets]) if targets else np.zeros((0, N_REG))
    if len(vals) < 2:
        return Normalisation()
    return Normalisation(tuple(vals.mean(0).tolist()), tuple(np.maximum(vals.std(0), 1e-3).tolist()))
