"""Training targets on the output grid: positives are the output pixels whose centre lies inside a GT car;
regression targets are the core codec's encodings, normalised with dataset statistics. Pixels outside the
labelled region (the camera's field of view, for real KITTI) can be made an ignore region."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from detector.boxes import count_points_in_boxes
from detector.codec import N_REG, encode_boxes
from detector.decode import Normalisation
from detector.geometry import BEVGeometry
from detector.kitti import KittiCalib, KittiFrame

MIN_POINTS = 3  # a car with fewer returns is an ignore region, not a positive
KITTI_IMAGE_WIDTH = 1242.0  # px: KITTI's left colour images are 1224-1242 wide
FOV_HEIGHTS = (-1.6, -0.8, 0.0)  # LiDAR-frame z (m) at which pixel columns are projected: ground to roof
MIN_DEPTH = 0.5  # m in front of the camera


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
        centres = geom.pixel_centres(ix, iy)
        dx, dy = centres[:, 0] - b[0], centres[:, 1] - b[1]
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
    return split_boxes(frame.points, frame.boxes_of("Car"), min_points)


def split_boxes(
    points: np.ndarray, cars: np.ndarray, min_points: int = MIN_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`split_cars` on given points and boxes (after augmentation moved or thinned them)."""
    cars = np.asarray(cars, dtype=np.float64).reshape(-1, 7)
    if len(cars) == 0:
        return cars, cars
    # only points near some car can be inside one: cut the cloud to the cars' extent first
    reach = np.hypot(cars[:, 3], cars[:, 4]).max()
    p = points
    near = (p[:, 0] >= cars[:, 0].min() - reach) & (p[:, 0] <= cars[:, 0].max() + reach)
    near &= (p[:, 1] >= cars[:, 1].min() - reach) & (p[:, 1] <= cars[:, 1].max() + reach)
    near &= p[:, 2] >= cars[:, 2].min() - 2.0
    n = count_points_in_boxes(p[near], cars)
    return cars[n >= min_points], cars[n < min_points]


def output_pixel_centres(geom: BEVGeometry) -> np.ndarray:
    """BEV centres of the output pixels, shape ``(ox, oy, 2)``."""
    ox, oy = geom.output_shape
    return geom.pixel_centres(*np.meshgrid(np.arange(ox), np.arange(oy), indexing="ij"))


def camera_fov(
    calib: KittiCalib, xy: np.ndarray, image_width: float = KITTI_IMAGE_WIDTH, cam: int = 2
) -> np.ndarray:
    """Which LiDAR-frame BEV positions ``xy`` (..., 2) the camera sees: at some height of
    :data:`FOV_HEIGHTS` the point is ``MIN_DEPTH`` in front of it and projects into ``0 <= u < width``."""
    flat = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    nh = len(FOV_HEIGHTS)
    pts = np.column_stack([np.repeat(flat, nh, axis=0), np.tile(FOV_HEIGHTS, len(flat))])
    rect = calib.velo_to_rect_points(pts)
    front = rect[:, 2] > MIN_DEPTH
    u = np.full(len(rect), -1.0)
    u[front] = calib.project_rect_to_image(rect[front], cam)[:, 0]
    seen = front & (u >= 0) & (u < image_width)
    return seen.reshape(-1, nh).any(axis=1).reshape(np.shape(xy)[:-1])


_FOV_CACHE: dict[tuple, np.ndarray] = {}


def camera_fov_grid(
    calib: KittiCalib,
    geom: BEVGeometry,
    image_width: float = KITTI_IMAGE_WIDTH,
    to_recorded: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """The output pixels inside the left camera's view, ``(ox, oy)`` bool. ``to_recorded`` maps
    augmented BEV positions back to the recorded frame; without it the mask is cached per calib."""
    if to_recorded is not None:
        return camera_fov(calib, to_recorded(output_pixel_centres(geom)), image_width)
    key = (
        np.asarray(calib.P[2], np.float64).tobytes(),
        calib.velo_to_rect.tobytes(),
        geom,
        float(image_width),
    )
    mask = _FOV_CACHE.get(key)
    if mask is None:
        if len(_FOV_CACHE) >= 64:  # a dataset has a handful of calibrations (one per drive)
            _FOV_CACHE.clear()
        mask = _FOV_CACHE[key] = camera_fov(calib, output_pixel_centres(geom), image_width)
        mask.flags.writeable = False
    return mask


def build_targets(
    positive: np.ndarray, ignored: np.ndarray, geom: BEVGeometry, labelled: np.ndarray | None = None
) -> Targets:
    """Targets from positive and ignored cars. ``labelled`` (``(ox, oy)`` bool) marks where the labels
    cover the scene: pixels outside it are ignored, except the positives of labelled cars."""
    ox, oy = geom.output_shape
    cls = np.zeros((ox, oy), np.float32)
    ignore = np.zeros((ox, oy), bool) if labelled is None else ~labelled
    reg = np.zeros((N_REG, ox, oy), np.float32)
    _, ix, iy = pixels_in_boxes(ignored, geom)
    ignore[ix, iy] = True
    k, ix, iy = pixels_in_boxes(positive, geom)
    if len(k):
        pix = geom.pixel_centres(ix, iy)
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
