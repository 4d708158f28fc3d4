"""How real does the synthetic world look? Scan and label statistics of simulated vs real KITTI, side by side.

``calidet realism --sim [LABEL=]DIR ... --real DIR --out DIR [--frames N]`` reads the real KITTI frames
(split ``dev`` if the root has ``ImageSets/dev.txt``, else all frames) and the first ``N`` frames of each
simulated root (split ``train`` if present, else all), computes the statistics below per dataset and writes
``OUT/README.md`` (a table, real | sim columns, and the realism gates), ``OUT/realism.json`` and figures.

Statistics (all from the LiDAR frame: x forward, y left, z up; range = horizontal ``hypot(x, y)``):

* reflectance: median, mean, fraction of exact zeros, histogram (0..1, 50 bins);
* elevation angle ``atan2(z, hypot(x, y))`` of returns beyond 5 m: median, p10, p90, histogram
  (-26..+4 deg, 0.25 deg bins), which shows the beam pattern;
* returns per 10 m range band (0-80 m) per frame and total points per frame (means over frames);
* ground fraction, by a per-frame robust ground estimate (see :func:`ground_mask`);
* cars: labelled ``Car`` objects **inside the camera field of view only** (2D bbox height > 0 and the
  box in front of the camera). Real KITTI labels exist only inside the image while simulated labels are
  360 deg, so this restriction is applied to both sides to keep the car statistics comparable. For those:
  points inside each box (median per 10 m band), l/w/h mean and std, cars per frame, occlusion level mix
  (0/1/2/3) and truncation mix (0, (0,0.15], (0.15,0.3], (0.3,0.5], >0.5), and how each car is seen:
  ``|cos(heading - bearing)|`` (1 = its front or rear faces the sensor, 0 = its side does; it equals
  ``|sin(alpha)|`` of a KITTI label), as the share of cars seen end-on (above cos 45 deg) overall and per
  20 m band (cars beyond 80 m count only overall); and how deep inside its box a car's nearest return
  lies: the box's half-extent along the line of sight minus (range of the centre - range of the nearest
  return at least 0.3 m above the box bottom), median per 20 m band over cars with 5 such returns or
  more (0 = a return right on the box's near edge; a detector trained where that holds places the near
  edge at the nearest return, so a real inset pushes its boxes away by as much). Where the points of a car lie relative to its box centre follows from that: an end-on car shows
  its near face, about l / 2 in front of the centre; a side-on one about w / 2. And how high on a car its
  returns lie: the median of ``(z - box bottom) / h`` over the car's returns (0 = the box bottom, 1 = its
  top), median per 20 m band over cars with 10 returns or more. Per 20 m band also: the share of cars
  partly or largely occluded (levels 1-2, of cars at levels 0-2; note that the simulator's level is a
  LiDAR ray fraction, KITTI's an annotator's judgement in the image), and the median point count of the
  fully visible cars (level 0) scaled to 30 m by ``(r / 30 m)^2``, so that neither where in its band a
  car stands nor how many cars are hidden moves it.

Gates (per sim column): reflectance median within 20 % of real; zero-reflectance fraction within 0.04
absolute; elevation median within 1 deg; median points per car within 25 % of real in every 10 m band
with >= 3 real cars; car height std within 0.04 m; end-on share within 0.15 of real in every 20 m band
with >= 10 real cars.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from ..boxes import points_in_box_mask
from ..kitti import KittiDataset, KittiFrame

REFL_EDGES = np.linspace(0.0, 1.0, 51)
ELEV_EDGES = np.arange(-26.0, 4.0 + 1e-9, 0.25)
ELEV_MIN_RANGE = 5.0
BAND_EDGES = np.arange(0.0, 80.0 + 1e-9, 10.0)
BAND_NAMES = [f"{int(a)}-{int(b)}" for a, b in zip(BAND_EDGES[:-1], BAND_EDGES[1:], strict=True)]
TRUNC_BINS = ("0", "(0,0.15]", "(0.15,0.3]", "(0.3,0.5]", ">0.5")
GROUND_CELL = 2.0  # m
GROUND_TOL = 0.25  # m above the cell's ground height still counts as ground
GROUND_MAX_STEP = 0.5  # m: a cell whose lowest point is this far above the frame ground holds no ground

SMALL_BAND = 10  # real cars: below this a band's median is too uncertain to hold to +-25 % alone
VIEW_EDGES = np.array([0.0, 20.0, 40.0, 80.0])  # bands of the view-angle statistic (fewer cars per band)
VIEW_NAMES = [f"{int(a)}-{int(b)}" for a, b in zip(VIEW_EDGES[:-1], VIEW_EDGES[1:], strict=True)]
END_ON_COS = float(np.cos(np.pi / 4))  # |cos(heading - bearing)| above this: seen end-on
END_ON_TOL = 0.15
SIDE_Y = 2.5  # |y| beyond this (m, LiDAR frame): a car stands left or right of the sensor, not ahead
NORM_RANGE = 30.0  # metres: fully visible cars' point counts are scaled to this range
SIM_FRAMES = 800  # simulated frames measured per world by default (its train split's first)
CAR_SECTIONS = ("cars", "_car_arrays")  # a dataset's per-car statistics and arrays
REFL_MIN_RETURNS = 10  # a car's share of nonzero-reflectance returns is measured from this many returns
BOOTSTRAP = 2000  # resamples for the interval of a band's median

GATES = {
    "reflectance_median": "reflectance median within 20 % of real",
    "reflectance_zero_fraction": "zero-reflectance fraction within 0.04 absolute",
    "elevation_median": "elevation median within 1 deg",
    "points_per_car": (
        "median points per car within 25 % per 10 m band (bands with >= 3 real cars; where fewer than "
        f"{SMALL_BAND} real cars, inside the real median's bootstrap 90 % interval also passes)"
    ),
    "car_height_std": "car height std within 0.04 m",
    "car_view": f"share of cars seen end-on within {END_ON_TOL:g} of real per 20 m band (>= {SMALL_BAND} real cars)",
}


def _f(v) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


# --------------------------------------------------------------------------------------------- statistics


def reflectance_stats(reflectance: np.ndarray) -> dict:
    r = np.asarray(reflectance, dtype=np.float64).ravel()
    hist, _ = np.histogram(np.clip(r, 0.0, 1.0), bins=REFL_EDGES)
    n = max(len(r), 1)
    return {
        "n": len(r),
        "median": _f(np.median(r)) if len(r) else None,
        "mean": _f(r.mean()) if len(r) else None,
        "zero_fraction": float((r == 0).sum() / n),
        "hist_edges": REFL_EDGES.tolist(),
        "hist": (hist / n).tolist(),
    }


def elevation_deg(points: np.ndarray, min_range: float = ELEV_MIN_RANGE) -> np.ndarray:
    """Elevation angles (deg) of the returns beyond ``min_range`` (horizontal)."""
    rng = np.hypot(points[:, 0], points[:, 1])
    keep = rng > min_range
    return np.degrees(np.arctan2(points[keep, 2], rng[keep]))


def elevation_stats(elevation: np.ndarray) -> dict:
    e = np.asarray(elevation, dtype=np.float64).ravel()
    hist, _ = np.histogram(e, bins=ELEV_EDGES)
    n = max(len(e), 1)
    p10, p50, p90 = np.percentile(e, [10, 50, 90]) if len(e) else (np.nan,) * 3
    return {
        "n": len(e),
        "median": _f(p50),
        "p10": _f(p10),
        "p90": _f(p90),
        "hist_edges": ELEV_EDGES.tolist(),
        "hist": (hist / n).tolist(),
    }


def range_band_counts(points: np.ndarray) -> np.ndarray:
    """Returns per 10 m horizontal range band (0-80 m) of one frame, shape (8,)."""
    counts, _ = np.histogram(np.hypot(points[:, 0], points[:, 1]), bins=BAND_EDGES)
    return counts


def range_band_stats(per_frame_bands: np.ndarray, per_frame_points: np.ndarray) -> dict:
    bands = np.asarray(per_frame_bands, dtype=np.float64).reshape(-1, len(BAND_NAMES))
    pts = np.asarray(per_frame_points, dtype=np.float64)
    return {
        "bands": BAND_NAMES,
        "mean_per_frame": bands.mean(0).tolist() if len(bands) else [None] * len(BAND_NAMES),
        "points_per_frame_mean": _f(pts.mean()) if len(pts) else None,
        "points_per_frame_std": _f(pts.std()) if len(pts) else None,
    }


STRUCTURE_BAND = (2.0, 3.0)  # m above the frame's ground level: facades, walls, canopies; above most cars
STRUCTURE_X = 15.0  # m: beside the sensor, |x| below this
STRUCTURE_MIN_Y = 2.5  # m: the sensor's own car left out
STRUCTURE_MIN_POINTS = 20
STRUCTURE_PCT = 20  # the near edge of a side's structure: this percentile of its returns' |y|


def _cell_minima(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Each point's 2 m cell, each cell's lowest z, and the frame's ground level (their median)."""
    ij = np.floor(points[:, :2] / GROUND_CELL).astype(np.int64)
    ij -= ij.min(0)
    inv = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]  # one cell key per point
    cell_min = np.full(inv.max() + 1, np.inf)
    np.minimum.at(cell_min, inv, points[:, 2].astype(np.float64))
    return inv, cell_min, float(np.median(cell_min[np.isfinite(cell_min)]))


def ground_level(points: np.ndarray) -> float:
    """The frame's ground level: the median of the lowest z of each 2 m cell (see :func:`ground_mask`)."""
    return _cell_minima(points)[2]


def structure_offsets(points: np.ndarray) -> list[float]:
    """How far beside the sensor the street's structure stands, left then right: the 20th percentile of
    ``|y|`` of the returns 2-3 m above the ground within 15 m ahead or behind (NaN for a side with
    fewer than 20 such returns). Both sensors see that height band from 5 m out, so a real and a
    simulated scan measure the same thing."""
    if len(points) == 0:
        return [float("nan"), float("nan")]
    h = points[:, 2] - ground_level(points)
    near = (np.abs(points[:, 0]) < STRUCTURE_X) & (h > STRUCTURE_BAND[0]) & (h < STRUCTURE_BAND[1])
    out = []
    for side in (1.0, -1.0):
        y = points[near, 1] * side
        y = y[y > STRUCTURE_MIN_Y]
        out.append(float(np.percentile(y, STRUCTURE_PCT)) if len(y) >= STRUCTURE_MIN_POINTS else float("nan"))
    return out


def ground_mask(points: np.ndarray) -> np.ndarray:
    """Which points of one frame are ground, by a per-frame robust ground estimate.

    The xy plane is cut into 2 m cells; a cell's ground height is its lowest z. The frame's ground level
    is the median of those cell minima; a cell whose minimum lies more than 0.5 m above it (a car roof,
    a wall, a tree: no ground return in the cell) takes the frame level instead. A point is ground when
    it lies less than 0.25 m above its cell's ground height.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    inv, cell_min, level = _cell_minima(points)
    z = points[:, 2].astype(np.float64)
    cell_min = np.where(cell_min > level + GROUND_MAX_STEP, level, cell_min)
    return z < cell_min[inv] + GROUND_TOL


def in_camera_fov(frame: KittiFrame, types: tuple[str, ...] = ("Car",)) -> np.ndarray:
    """Indices of the objects of ``types`` inside the camera's field of view (bbox height > 0, in front)."""
    return np.array(
        [i for i, o in enumerate(frame.objects) if o.type in types and o.in_image],
        dtype=np.int64,
    )


NEAR_MIN_POINTS = 5  # returns above the box bottom a car needs for its near-face inset
NEAR_ABOVE_BOTTOM = 0.3  # m: returns lower than this above the box bottom may be ground


def near_inset(points: np.ndarray, box: np.ndarray, in_box: np.ndarray | None = None) -> float:
    """How deep inside ``box`` its nearest return lies along the line of sight (m); NaN when the box holds
    fewer than ``NEAR_MIN_POINTS`` returns above its bottom. ``in_box``: the box's point mask, if known."""
    if in_box is None:
        in_box = points_in_box_mask(points, box)
    inside = in_box & (points[:, 2] > box[2] - box[5] / 2 + NEAR_ABOVE_BOTTOM)
    if inside.sum() < NEAR_MIN_POINTS:
        return float("nan")
    rel = box[6] - np.arctan2(box[1], box[0])
    half = abs(box[3] / 2 * np.cos(rel)) + abs(box[4] / 2 * np.sin(rel))  # the box's extent towards us
    nearest = float(np.hypot(points[inside, 0], points[inside, 1]).min())
    return float(half - (np.hypot(box[0], box[1]) - nearest))


HEIGHT_MIN_POINTS = 10  # returns a car needs for the height of its returns in the box


def height_in_box(points: np.ndarray, box: np.ndarray, in_box: np.ndarray) -> float:
    """Median height of a car's returns in its box as a fraction of the box height (0 = bottom, 1 = top);
    NaN with fewer than ``HEIGHT_MIN_POINTS`` returns. Shows which surfaces the sensor sees: a car seen
    mostly on its roof and bonnet sits high, one seen on its sides and bumper low."""
    if in_box.sum() < HEIGHT_MIN_POINTS:
        return float("nan")
    return float(np.median((points[in_box, 2] - (box[2] - box[5] / 2)) / box[5]))


BLOCK_BIN_DEG = 0.2  # azimuth bins of the blocked share, about the HDL-64E's horizontal step (0.17 deg)
BLOCK_CLEAR = 0.3  # m: a blocking return lies at least this much closer than the box's nearest corner


BLOCK_OWN_MARGIN = 0.4  # m: returns this close to the box are the car's own (mirrors, bumpers), not a blocker


def blocked_share(
    r: np.ndarray, az: np.ndarray, el: np.ndarray, box: np.ndarray, own: np.ndarray | None = None
) -> float:
    """Share of a box's azimuth span (:data:`BLOCK_BIN_DEG` bins) in which some return lies between the
    sensor and the box, inside the box's elevation window (0.3 m above its bottom up to its top, seen at
    its nearest corner): occlusion as the scan itself shows it, measured alike on real and simulated
    frames (KITTI's occlusion levels are an annotator's judgement, the simulator's a ray fraction).

    ``r``, ``az``, ``el``: every return's horizontal range, azimuth and elevation (radians); ``own``: which
    of them belong to the car itself (its box grown by :data:`BLOCK_OWN_MARGIN`), never a blocker: a car
    seen side-on close by has its near face closer than its nearest corner."""
    c, s = np.cos(box[6]), np.sin(box[6])
    dx = np.array([1.0, 1.0, -1.0, -1.0]) * box[3] / 2
    dy = np.array([1.0, -1.0, 1.0, -1.0]) * box[4] / 2
    xs, ys = box[0] + dx * c - dy * s, box[1] + dx * s + dy * c
    a = np.arctan2(ys, xs)
    a0, a1 = float(a.min()), float(a.max())
    near = float(np.hypot(xs, ys).min())
    bottom, top = box[2] - box[5] / 2 + NEAR_ABOVE_BOTTOM, box[2] + box[5] / 2
    e0, e1 = np.arctan2(bottom, near), np.arctan2(top, near)
    closer = (r < near - BLOCK_CLEAR) & (az >= a0) & (az <= a1) & (el >= e0) & (el <= e1)
    if own is not None:
        closer &= ~own
    n_bins = max(1, int(np.ceil((a1 - a0) / np.radians(BLOCK_BIN_DEG))))
    hit = np.zeros(n_bins, dtype=bool)
    hit[np.minimum(((az[closer] - a0) / (a1 - a0 or 1.0) * n_bins).astype(int), n_bins - 1)] = True
    return float(hit.mean())


def nonzero_reflectance_share(points: np.ndarray, in_box: np.ndarray) -> float:
    """Share of a car's returns that report a nonzero reflectance (NaN under ``REFL_MIN_RETURNS``): how
    much of a car the sensor reads as more than nothing, which differs from car to car with its paint."""
    refl = points[in_box, 3]
    return float((refl > 0).mean()) if len(refl) >= REFL_MIN_RETURNS else float("nan")


def car_records(frame: KittiFrame) -> dict[str, np.ndarray]:
    """Per-car arrays of one frame (FOV cars only): range, points inside, l, w, h, |cos(heading -
    bearing)|, near-face inset, height of the returns in the box, their nonzero-reflectance share,
    occlusion, truncation."""
    idx = in_camera_fov(frame)
    boxes = frame.boxes[idx] if len(idx) else np.zeros((0, 7))
    masks = [points_in_box_mask(frame.points, b) for b in boxes]  # one pass per box: counts and insets
    counts = np.array([int(m.sum()) for m in masks], dtype=np.int64)
    p = frame.points[:, :3].astype(np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    az, el = np.arctan2(p[:, 1], p[:, 0]), np.arctan2(p[:, 2], r)
    keep = r > 1.5  # the sensor's own mount and the car carrying it are not occluders
    p, r, az, el = p[keep], r[keep], az[keep], el[keep]
    return {
        "range": np.hypot(boxes[:, 0], boxes[:, 1]),
        "points": counts.astype(np.int64),
        "l": boxes[:, 3],
        "w": boxes[:, 4],
        "h": boxes[:, 5],
        "view_cos": np.abs(np.cos(boxes[:, 6] - np.arctan2(boxes[:, 1], boxes[:, 0]))),
        "y": boxes[:, 1],
        "facing_sensor": (np.cos(boxes[:, 6]) < 0).astype(np.int64),  # heading against the sensor's +x
        "near_inset": np.array(
            [near_inset(frame.points, b, m) for b, m in zip(boxes, masks, strict=True)], dtype=np.float64
        ),
        "height_in_box": np.array(
            [height_in_box(frame.points, b, m) for b, m in zip(boxes, masks, strict=True)], dtype=np.float64
        ),
        "refl_nonzero": np.array(
            [nonzero_reflectance_share(frame.points, m) for m in masks], dtype=np.float64
        ),
        "blocked": np.array(
            [blocked_share(r, az, el, b, points_in_box_mask(p, b, BLOCK_OWN_MARGIN)) for b in boxes],
            dtype=np.float64,
        ),
        "occluded": np.array([frame.objects[i].occluded for i in idx], dtype=np.int64),
        "truncated": np.array([frame.objects[i].truncated for i in idx], dtype=np.float64),
    }


def median_interval(values: np.ndarray, rng: np.random.Generator, level: float = 0.90) -> list[float]:
    """Bootstrap interval of the median of ``values`` (percentile method)."""
    draws = np.median(rng.choice(np.asarray(values), (BOOTSTRAP, len(values))), axis=1)
    tail = 100 * (1 - level) / 2
    return [float(v) for v in np.percentile(draws, [tail, 100 - tail])]


def car_stats(cars: dict[str, np.ndarray], n_frames: int) -> dict:
    n = len(cars["range"])
    band = np.digitize(cars["range"], BAND_EDGES) - 1  # -1 below 0 m, 8 beyond 80 m
    per_band_median, per_band_n, per_band_ci = [], [], []
    rng = np.random.default_rng(0)
    for b in range(len(BAND_NAMES)):
        sel = cars["points"][band == b]
        per_band_n.append(len(sel))
        per_band_median.append(_f(np.median(sel)) if len(sel) else None)
        per_band_ci.append(median_interval(sel, rng) if len(sel) else None)
    occ = cars["occluded"]
    occ_valid = occ[(occ >= 0) & (occ <= 3)]
    t = cars["truncated"]
    trunc_counts = [
        (t <= 0).sum(),
        ((t > 0) & (t <= 0.15)).sum(),
        ((t > 0.15) & (t <= 0.3)).sum(),
        ((t > 0.3) & (t <= 0.5)).sum(),
        (t > 0.5).sum(),
    ]
    size = {}
    for k in ("l", "w", "h"):
        size[f"{k}_mean"] = _f(cars[k].mean()) if n else None
        size[f"{k}_std"] = _f(cars[k].std()) if n else None
    vband = np.digitize(cars["range"], VIEW_EDGES) - 1
    end_on = cars["view_cos"] > END_ON_COS
    view_n = [int((vband == b).sum()) for b in range(len(VIEW_NAMES))]
    view_share = [_f(end_on[vband == b].mean()) if k else None for b, k in enumerate(view_n)]

    def view_band_medians(key: str, q: float = 50.0) -> tuple[list[float | None], list[int]]:
        values = cars.get(key, np.full(n, np.nan))
        finite = [values[(vband == b) & np.isfinite(values)] for b in range(len(VIEW_NAMES))]
        return [_f(np.percentile(v, q)) if len(v) else None for v in finite], [int(len(v)) for v in finite]

    inset_median, inset_n = view_band_medians("near_inset")
    height_median, height_n = view_band_medians("height_in_box")
    refl_median, refl_n = view_band_medians("refl_nonzero")
    refl_p90, _ = view_band_medians("refl_nonzero", 90.0)
    # occlusion per band: the layout's share of the points-per-car gap, apart from the sensor's
    judged = (occ >= 0) & (occ <= 2)  # level 3 is "unknown": neither visible nor occluded
    occ_n = [int((judged & (vband == b)).sum()) for b in range(len(VIEW_NAMES))]
    occ_share = [
        _f(((occ == 1) | (occ == 2))[judged & (vband == b)].mean()) if k else None
        for b, k in enumerate(occ_n)
    ]
    # occlusion as the scan shows it, the same measure for both (blocked_share)
    blocked = cars.get("blocked", np.full(n, np.nan))
    sel = [(vband == b) & np.isfinite(blocked) for b in range(len(VIEW_NAMES))]
    blocked_n = [int(m.sum()) for m in sel]
    blocked_mean = [_f(blocked[m].mean()) if k else None for m, k in zip(sel, blocked_n, strict=True)]
    blocked_half = [_f((blocked[m] > 0.5).mean()) if k else None for m, k in zip(sel, blocked_n, strict=True)]
    # a fully visible car's returns scaled to 30 m (x (r / 30 m)^2): the sensor's density on a car, free of
    # where in its band the cars stand and of how many are hidden
    scaled = cars["points"] * (cars["range"] / NORM_RANGE) ** 2
    visible = [scaled[(occ == 0) & (vband == b)] for b in range(len(VIEW_NAMES))]
    # which way the cars face, by side of the sensor (kerbside rows face their lane's traffic)
    facing = cars.get("facing_sensor")
    side_y = cars.get("y")
    facing_share, facing_n = {}, {}
    if facing is not None and side_y is not None:
        for name, on in (("left", side_y > SIDE_Y), ("right", side_y < -SIDE_Y)):
            facing_n[name] = int(on.sum())
            facing_share[name] = _f(facing[on].mean()) if on.any() else None
    return {
        "n": n,
        "per_frame": n / max(n_frames, 1),
        "facing_sensor_share_by_side": facing_share,
        "n_by_side": facing_n,
        "height_in_box_median_per_band": height_median,
        "n_height_in_box_per_band": height_n,
        "near_inset_median_per_band": inset_median,
        "refl_nonzero_median_per_band": refl_median,
        "refl_nonzero_p90_per_band": refl_p90,
        "n_refl_nonzero_per_band": refl_n,
        "occluded_share_per_band": occ_share,
        "blocked_share_mean_per_band": blocked_mean,
        "blocked_half_share_per_band": blocked_half,
        "n_blocked_per_band": blocked_n,
        "n_occlusion_per_band": occ_n,
        "visible_points_30m_median_per_band": [_f(np.median(v)) if len(v) else None for v in visible],
        "n_visible_per_band": [int(len(v)) for v in visible],
        "n_near_inset_per_band": inset_n,
        "view_bands": VIEW_NAMES,
        "end_on_share_per_band": view_share,
        "n_per_view_band": view_n,
        "end_on_share": _f(end_on.mean()) if n else None,
        "points_bands": BAND_NAMES,
        "points_median_per_band": per_band_median,
        "n_per_band": per_band_n,
        "points_median_ci90_per_band": per_band_ci,
        **size,
        "occlusion_mix": [float((occ_valid == k).sum() / max(len(occ_valid), 1)) for k in range(4)],
        "truncation_bins": list(TRUNC_BINS),
        "truncation_mix": [float(c / max(n, 1)) for c in trunc_counts],
    }


# ---------------------------------------------------------------------------------------------- datasets


def frame_ids(root: str | Path, split: str, limit: int | None = None) -> list[str]:
    """``split``'s frame ids if the root lists it, else all frames; the first ``limit`` of them."""
    ds = KittiDataset(root)
    try:
        ids = ds.frame_ids(split)
    except FileNotFoundError:
        ids = ds.frame_ids()
    return ids[:limit] if limit is not None else ids


STRUCTURE_QUANTILES = (10, 25, 50, 75, 90)


def structure_stats(offsets: np.ndarray) -> dict:
    """Quantiles over the frames' sides of :func:`structure_offsets`, and the share of sides without."""
    ok = offsets[np.isfinite(offsets)]
    return {
        "quantiles": list(STRUCTURE_QUANTILES),
        "values": [_f(v) for v in np.percentile(ok, STRUCTURE_QUANTILES)] if len(ok) else None,
        "sides": int(len(offsets)),
        "none_share": _f(1.0 - len(ok) / len(offsets)) if len(offsets) else None,
    }


def dataset_stats(root: str | Path, ids: list[str]) -> dict:
    """All the statistics of the frames ``ids`` of a KITTI root."""
    ds = KittiDataset(root)
    refl, elev, bands, npts, ground, sides = [], [], [], [], [], []
    cars: dict[str, list[np.ndarray]] = {}
    for fid in ids:
        frame = ds.read(fid)
        p = frame.points
        refl.append(p[:, 3])
        elev.append(elevation_deg(p).astype(np.float32))
        bands.append(range_band_counts(p))
        npts.append(len(p))
        ground.append(int(ground_mask(p).sum()))
        sides.extend(structure_offsets(p))
        for k, v in car_records(frame).items():
            cars.setdefault(k, []).append(v)
    if not ids:
        raise ValueError(f"{root}: no frames to measure")
    car_arrays = {k: np.concatenate(v) for k, v in cars.items()}
    total = int(np.sum(npts))
    return {
        "root": str(root),
        "frames": len(ids),
        "reflectance": reflectance_stats(np.concatenate(refl)),
        "elevation": elevation_stats(np.concatenate(elev)),
        "range_bands": range_band_stats(np.array(bands), np.array(npts)),
        "ground_fraction": float(np.sum(ground) / max(total, 1)),
        "structure_offset": structure_stats(np.array(sides, dtype=np.float64)),
        "cars": car_stats(car_arrays, len(ids)),
        "_car_arrays": {  # NaN (a car too sparse for its inset) as null: strict JSON
            k: [_f(x) for x in v] if v.dtype.kind == "f" else v.tolist() for k, v in car_arrays.items()
        },
    }


# ------------------------------------------------------------------------------------------------- gates


def _rel(sim: float | None, real: float | None) -> float | None:
    if sim is None or real is None or real == 0:
        return None
    return sim / real


def gates(sim: dict, real: dict) -> dict:
    """Pass/fail of each realism gate for one simulated dataset's stats against the real stats."""
    out = {}
    ratio = _rel(sim["reflectance"]["median"], real["reflectance"]["median"])
    out["reflectance_median"] = {
        "ratio": ratio,
        "pass": ratio is not None and abs(ratio - 1.0) <= 0.20,
    }
    dz = abs(sim["reflectance"]["zero_fraction"] - real["reflectance"]["zero_fraction"])
    out["reflectance_zero_fraction"] = {"abs_diff": dz, "pass": dz <= 0.04}
    se, re_ = sim["elevation"]["median"], real["elevation"]["median"]
    de = abs(se - re_) if se is not None and re_ is not None else None
    out["elevation_median"] = {"abs_diff_deg": de, "pass": de is not None and de <= 1.0}
    band_ratios, band_inside, ok = {}, {}, True
    real_ci = real["cars"].get("points_median_ci90_per_band") or [None] * len(BAND_NAMES)
    for name, nr, mr, ms, ci in zip(
        BAND_NAMES,
        real["cars"]["n_per_band"],
        real["cars"]["points_median_per_band"],
        sim["cars"]["points_median_per_band"],
        real_ci,
        strict=True,
    ):
        if nr < 3:
            continue
        r = _rel(ms, mr)
        band_ratios[name] = r
        close = r is not None and abs(r - 1.0) <= 0.25
        if nr < SMALL_BAND and ci is not None and ms is not None:
            band_inside[name] = bool(ci[0] <= ms <= ci[1])
            close = close or band_inside[name]
        ok = ok and close
    out["points_per_car"] = {"ratio_per_band": band_ratios, "inside_real_ci90": band_inside, "pass": ok}
    sh, rh = sim["cars"]["h_std"], real["cars"]["h_std"]
    dh = abs(sh - rh) if sh is not None and rh is not None else None
    out["car_height_std"] = {"abs_diff_m": dh, "pass": dh is not None and dh <= 0.04}
    view_diff, ok = {}, True
    for name, nr, r, sv in zip(
        VIEW_NAMES,
        real["cars"]["n_per_view_band"],
        real["cars"]["end_on_share_per_band"],
        sim["cars"]["end_on_share_per_band"],
        strict=True,
    ):
        if nr < SMALL_BAND:
            continue
        d = None if r is None or sv is None else sv - r
        view_diff[name] = d
        ok = ok and d is not None and abs(d) <= END_ON_TOL
    out["car_view"] = {"diff_per_band": view_diff, "pass": ok}  # no band with enough real cars: passes
    return out


def compare(
    sim_roots: dict[str, str], real_root: str, frames: int = SIM_FRAMES, real_frames: int | None = None
) -> dict:
    """Statistics of the real root and of each labelled sim root, and each sim root's gates.

    Real: split ``dev`` if listed, else all frames (the first ``real_frames`` if given); each sim root:
    the first ``frames`` of split ``train`` if listed, else of all frames.
    """
    if not sim_roots:
        raise ValueError("give at least one simulated dataset")
    real_ids = frame_ids(real_root, "dev", real_frames)
    real = dataset_stats(real_root, real_ids)
    sims = {label: dataset_stats(root, frame_ids(root, "train", frames)) for label, root in sim_roots.items()}
    return {
        "real": real,
        "sim": sims,
        "gates": {label: gates(s, real) for label, s in sims.items()},
        "notes": {
            "cars": "Car labels inside the camera field of view only (2D bbox height > 0, in front), "
            "real and sim alike: real KITTI labels exist only inside the image, sim labels are 360 deg.",
            "range": "horizontal range hypot(x, y) in the LiDAR frame",
            "facing": f"a car faces the sensor when its heading points against the sensor's +x (cos(yaw) < 0;"
            f" KITTI rotation_y > 0); left / right of the sensor: y > {SIDE_Y:g} m / y < -{SIDE_Y:g} m. Kerbside"
            " rows face their lane's traffic, so with right-hand traffic the left kerb's cars face the sensor.",
            "structure": " ".join(structure_offsets.__doc__.split()),
            "blocked": " ".join(blocked_share.__doc__.split("\n\n")[0].split()).replace(
                ":data:`BLOCK_BIN_DEG` bins", f"{BLOCK_BIN_DEG} deg bins"
            ),
            "ground": ground_mask.__doc__.split("\n\n")[1].strip().replace("\n    ", " "),
            "real_split": "dev if ImageSets/dev.txt exists, else all frames",
            "sim_split": f"the first frames of train if ImageSets/train.txt exists, else of all: {frames} in "
            "this run (a kept column's own count is its frames row)",
        },
    }


# ------------------------------------------------------------------------------------------------ report


def _fmt(v, nd: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "PASS" if v else "FAIL"
    if isinstance(v, int | np.integer):
        return str(int(v))
    return f"{v:.{nd}f}"


def _rows(result: dict) -> list[tuple[str, list[str]]]:
    cols = [result["real"], *result["sim"].values()]
    rows: list[tuple[str, list[str]]] = []

    def add(name: str, get, nd: int = 3) -> None:
        rows.append((name, [_fmt(get(c), nd) for c in cols]))

    add("frames", lambda c: c["frames"])
    add("points per frame (mean)", lambda c: c["range_bands"]["points_per_frame_mean"], 0)
    add("reflectance median", lambda c: c["reflectance"]["median"])
    add("reflectance mean", lambda c: c["reflectance"]["mean"])
    add("reflectance zero fraction", lambda c: c["reflectance"]["zero_fraction"])
    add("elevation median (deg, >5 m)", lambda c: c["elevation"]["median"], 2)
    add("elevation p10 (deg)", lambda c: c["elevation"]["p10"], 2)
    add("elevation p90 (deg)", lambda c: c["elevation"]["p90"], 2)
    for i, b in enumerate(BAND_NAMES):
        add(f"returns/frame {b} m", lambda c, i=i: c["range_bands"]["mean_per_frame"][i], 0)
    add("ground fraction", lambda c: c["ground_fraction"])
    for j, q in enumerate(STRUCTURE_QUANTILES):
        add(
            f"structure 2-3 m above ground beside the sensor, lateral distance p{q} over sides (m)",
            lambda c, j=j: (c.get("structure_offset", {}).get("values") or [None] * 5)[j],
            1,
        )
    add("FOV cars per frame", lambda c: c["cars"]["per_frame"], 2)
    add("FOV cars (total)", lambda c: c["cars"]["n"])

    def band_cell(c: dict, i: int) -> str:
        cell = f"{_fmt(c['cars']['points_median_per_band'][i], 1)} ({c['cars']['n_per_band'][i]})"
        ci = (c["cars"].get("points_median_ci90_per_band") or [None] * len(BAND_NAMES))[i]
        return cell if ci is None else f"{cell} [{_fmt(ci[0], 0)}, {_fmt(ci[1], 0)}]"

    for i, b in enumerate(BAND_NAMES):
        rows.append((f"points/car median {b} m (n) [90 % CI]", [band_cell(c, i) for c in cols]))
    for k in ("l", "w", "h"):
        add(f"car {k} mean (m)", lambda c, k=k: c["cars"][f"{k}_mean"])
        add(f"car {k} std (m)", lambda c, k=k: c["cars"][f"{k}_std"])
    add("cars seen end-on (share)", lambda c: c["cars"]["end_on_share"], 2)
    for side in ("left", "right"):
        rows.append(
            (
                f"cars facing the sensor (heading against its +x), {side} of it, |y| > {SIDE_Y:g} m (share; n)",
                [
                    f"{_fmt(c['cars'].get('facing_sensor_share_by_side', {}).get(side), 2)}"
                    f" ({c['cars'].get('n_by_side', {}).get(side, 0)})"
                    for c in cols
                ],
            )
        )
    for i, b in enumerate(VIEW_NAMES):
        rows.append(
            (
                f"cars seen end-on {b} m (n)",
                [
                    f"{_fmt(c['cars']['end_on_share_per_band'][i], 2)} ({c['cars']['n_per_view_band'][i]})"
                    for c in cols
                ],
            )
        )
    # per view band: a median (or share) and its count, as "value (n)"
    for value, count, title, nd in (
        (
            "near_inset_median_per_band",
            "n_near_inset_per_band",
            "nearest return inside the box {} m (m, median; n)",
            2,
        ),
        (
            "height_in_box_median_per_band",
            "n_height_in_box_per_band",
            "returns' height in the box {} m (of h, median; n)",
            2,
        ),
        (
            "refl_nonzero_median_per_band",
            "n_refl_nonzero_per_band",
            "share of a car's returns with nonzero reflectance {} m (median over cars; n)",
            2,
        ),
        (
            "refl_nonzero_p90_per_band",
            "n_refl_nonzero_per_band",
            "share of a car's returns with nonzero reflectance {} m (p90 over cars; n)",
            2,
        ),
        (
            "occluded_share_per_band",
            "n_occlusion_per_band",
            "cars partly or largely occluded (level 1-2) {} m (share; n)",
            2,
        ),
        (
            "blocked_share_mean_per_band",
            "n_blocked_per_band",
            "share of a car's azimuth span blocked by closer returns {} m (mean; n)",
            2,
        ),
        (
            "blocked_half_share_per_band",
            "n_blocked_per_band",
            "cars more than half blocked by closer returns {} m (share; n)",
            2,
        ),
        (
            "visible_points_30m_median_per_band",
            "n_visible_per_band",
            "points/car x (r / 30 m)^2 median, fully visible cars (level 0) {} m (n)",
            1,
        ),
    ):
        for i, b in enumerate(VIEW_NAMES):
            cells = [
                f"{_fmt(c['cars'].get(value, [None] * 3)[i], nd)} ({c['cars'].get(count, [0] * 3)[i]})"
                for c in cols
            ]
            rows.append((title.format(b), cells))
    for j in range(4):
        add(f"occlusion {j} fraction", lambda c, j=j: c["cars"]["occlusion_mix"][j])
    for j, b in enumerate(TRUNC_BINS):
        add(f"truncation {b} fraction", lambda c, j=j: c["cars"]["truncation_mix"][j])
    return rows


def _gate_detail(name: str, g: dict) -> str:
    if name == "reflectance_median":
        return f"ratio {_fmt(g['ratio'])}"
    if name == "reflectance_zero_fraction":
        return f"Δ {_fmt(g['abs_diff'])}"
    if name == "elevation_median":
        return f"Δ {_fmt(g['abs_diff_deg'], 2)}°"
    if name == "points_per_car":
        inside = g.get("inside_real_ci90", {})
        return (
            " ".join(
                f"{b}:{_fmt(r, 2)}"
                + ("" if b not in inside else " (in CI)" if inside[b] else " (outside CI)")
                for b, r in g["ratio_per_band"].items()
            )
            or "no band"
        )
    if name == "car_view":
        return " ".join(f"{b}:{_fmt(d, 2)}" for b, d in g["diff_per_band"].items()) or "no band"
    return f"Δ {_fmt(g['abs_diff_m'])} m"


def markdown(result: dict) -> str:
    labels = list(result["sim"])
    head = "| statistic | real | " + " | ".join(f"sim {lab}" for lab in labels) + " |\n"
    head += "|---|" + "---|" * (1 + len(labels)) + "\n"
    body = "".join(f"| {name} | " + " | ".join(vals) + " |\n" for name, vals in _rows(result))
    gate_head = "| gate | " + " | ".join(f"sim {lab}" for lab in labels) + " |\n"
    gate_head += "|---|" + "---|" * len(labels) + "\n"
    gate_body = ""
    for name, desc in GATES.items():
        cells = []
        for lab in labels:
            g = result["gates"][lab][name]
            cells.append(f"{_fmt(g['pass'])} ({_gate_detail(name, g)})")
        gate_body += f"| {desc} | " + " | ".join(cells) + " |\n"
    notes = "".join(f"- {k}: {v}\n" for k, v in result["notes"].items())
    return (
        "# Simulator realism: sim vs real KITTI\n\n"
        f"Real: `{result['real']['root']}`. "
        + ", ".join(f"sim {lab}: `{s['root']}`" for lab, s in result["sim"].items())
        + "\n\n"
        + head
        + body
        + "\n## Gates\n\n"
        + gate_head
        + gate_body
        + "\n## Method\n\n"
        + notes
    )


def _figures(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = {"real": result["real"], **{f"sim {k}": v for k, v in result["sim"].items()}}
    styles = {"real": {"color": "black", "lw": 2.0}}

    def style(name: str) -> dict:
        return styles.get(name, {"lw": 1.2})

    def step_fig(key: str, xlabel: str, fname: str, title: str) -> None:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for name, c in cols.items():
            e = np.array(c[key]["hist_edges"])
            ax.stairs(np.array(c[key]["hist"]), e, label=name, **style(name))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of returns")
        ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)

    step_fig("reflectance", "reflectance", "reflectance.png", "Reflectance")
    step_fig("elevation", "elevation (deg), returns beyond 5 m", "elevation.png", "Elevation (beam pattern)")

    centres = (BAND_EDGES[:-1] + BAND_EDGES[1:]) / 2
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, c in cols.items():
        arr = c["_car_arrays"]
        ax.scatter(
            arr["range"],
            np.maximum(arr["points"], 0.5),
            s=6,
            alpha=0.3,
            **({"color": "black"} if name == "real" else {}),
        )
        med = [np.nan if v is None else v for v in c["cars"]["points_median_per_band"]]
        ax.plot(centres, med, marker="o", label=f"{name} (median per band)", **style(name))
    ax.set_yscale("log")
    ax.set_xlabel("car range (m)")
    ax.set_ylabel("points inside box")
    ax.set_title("Points per car (camera-FOV cars)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "points_per_car.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    bins = {"l": np.linspace(2.5, 6.0, 36), "w": np.linspace(1.2, 2.3, 23), "h": np.linspace(1.0, 2.2, 25)}
    for ax, k in zip(axes, ("l", "w", "h"), strict=True):
        for name, c in cols.items():
            v = np.array(c["_car_arrays"][k])
            if len(v):
                ax.hist(v, bins=bins[k], density=True, histtype="step", label=name, **style(name))
        ax.set_xlabel(f"car {k} (m)")
    axes[0].set_ylabel("density")
    axes[0].legend()
    fig.suptitle("Car sizes (camera-FOV cars)")
    fig.tight_layout()
    fig.savefig(out / "car_sizes.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    width = 8.0 / max(len(cols), 1)
    for j, (name, c) in enumerate(cols.items()):
        vals = [np.nan if v is None else v for v in c["range_bands"]["mean_per_frame"]]
        ax.bar(BAND_EDGES[:-1] + 1 + j * width, vals, width=width, align="edge", label=name)
    ax.set_yscale("log")
    ax.set_xticks(centres, BAND_NAMES)
    ax.set_xlabel("horizontal range band (m)")
    ax.set_ylabel("returns per frame (mean)")
    ax.set_title("Returns per range band")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "range_bands.png", dpi=110)
    plt.close(fig)


def write_report(result: dict, out: str | Path, figures: bool = True) -> Path:
    """``OUT/README.md``, ``OUT/realism.json`` and (unless ``figures=False``) the five figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "README.md").write_text(markdown(result))
    (out / "realism.json").write_text(json.dumps(result, indent=1))
    if figures:
        _figures(result, out)
    return out


# --------------------------------------------------------------------------------------------------- CLI


def parse_sim_args(values: list[str]) -> dict[str, str]:
    """``[LABEL=]DIR`` arguments to ``{label: dir}``; an unlabelled dir is labelled by its folder name."""
    roots: dict[str, str] = {}
    for v in values:
        label, sep, path = v.partition("=")
        if not sep:
            label, path = Path(v).name or v, v
        if not label or not path:
            raise ValueError(f"--sim {v!r}: expected [LABEL=]DIR")
        if label in roots:
            raise ValueError(f"--sim label {label!r} given twice")
        roots[label] = path
    return roots


def keep_columns(result: dict, previous: dict) -> dict:
    """``result`` with the simulated columns of an earlier report put first (their statistics as stored,
    their gates recomputed), so that a simulator change adds its column without re-simulating the worlds
    before it. The earlier report must have measured the same real frames with the same statistics; a
    per-car figure added since (a key of ``cars`` or ``_car_arrays`` the earlier report lacks, one the
    report's rows read with a default) is left blank in the kept columns."""
    real, old_real = result["real"], previous.get("real", {})
    if not _same(_strip_root(old_real), _strip_root(_cars_as_in(real, old_real))):
        raise ValueError("the earlier report measured other real frames, or with other statistics: rerun it")
    keys = set(next(iter(result["sim"].values())))
    old_sims = previous.get("sim", {})
    if not old_sims:
        raise ValueError("the earlier report holds no simulated column to keep")
    for label, stats in old_sims.items():
        if set(stats) != keys:
            raise ValueError(
                f"the earlier report's column {label!r} lacks statistics this code measures: rerun it"
            )
        if label in result["sim"]:
            raise ValueError(f"column {label!r} is both kept and measured again")
    sims = {**old_sims, **result["sim"]}
    return {**result, "sim": sims, "gates": {label: gates(s, real) for label, s in sims.items()}}


def _cars_as_in(stats: dict, earlier: dict) -> dict:
    """``stats`` with its per-car sections cut to the keys ``earlier`` holds (figures measured since)."""
    out = dict(stats)
    for section in CAR_SECTIONS:
        if isinstance(earlier.get(section), dict) and isinstance(stats.get(section), dict):
            out[section] = {k: v for k, v in stats[section].items() if k in earlier[section]}
    return out


def _same(a, b) -> bool:
    """Equal statistics, as stored in JSON and as measured again: numbers to 1e-6 relative (a statistic of
    float32 values, such as an elevation percentile, came back one float32 digit off the stored one:
    -16.131079 stored, -16.131078 measured again), counts (integers) exactly, lists and tuples alike,
    None for a missing value."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool) or (isinstance(a, int) and isinstance(b, int)):
        return a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12) or (math.isnan(a) and math.isnan(b))
    return a == b


def _strip_root(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if k != "root"}


def _run(args: argparse.Namespace) -> int:
    result = compare(parse_sim_args(args.sim), args.real, args.frames)
    if args.keep is not None:
        result = keep_columns(result, json.loads(Path(args.keep).read_text()))
    out = write_report(result, args.out)
    summary = {label: {name: g["pass"] for name, g in gs.items()} for label, gs in result["gates"].items()}
    print(json.dumps({"out": str(out), "gates": summary}, indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("realism", help="measure simulated datasets against real KITTI scans, side by side")
    p.add_argument("--sim", action="append", required=True, metavar="[LABEL=]DIR", help="repeatable")
    p.add_argument("--real", required=True, help="a real KITTI object root (split dev if listed)")
    p.add_argument("--out", type=Path, required=True, help="report directory (README, JSON, figures)")
    p.add_argument(
        "--frames",
        type=int,
        default=SIM_FRAMES,
        help=f"sim frames per dataset (default {SIM_FRAMES}: a world's cars come in streets, and 200 frames "
        "left band medians and shares a few points from where 800 put them)",
    )
    p.add_argument(
        "--keep",
        type=Path,
        metavar="REALISM_JSON",
        help="put the simulated columns of an earlier report (its realism.json) first, as measured then",
    )
    p.set_defaults(func=_run)
