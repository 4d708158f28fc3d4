"""Training-time augmentation of one frame: points and boxes move together.

Geometric: y-mirror, rotation about the sensor's z axis, scaling about the sensor origin (one linear map,
:class:`Transform`, which also maps output pixels back to the recorded frame for the camera field of
view). Sensor: per-point dropout, per-beam dropout (beams from quantised elevation), reflectance jitter.
Ground-truth sampling pastes cars of a :class:`CarDatabase` (their points, at their recorded pose)
into frames where they collide with no labelled object. Every draw comes from the ``np.random.Generator`` the caller passes (the dataset seeds it from torch's
RNG, so each loader worker draws its own stream).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from detector.boxes import bev_iou_matrix, points_in_box_mask


@dataclass(frozen=True)
class AugmentConfig:
    """The ``augment:`` mapping of a training config. Defaults are on and modest; ``enabled: false``
    turns everything off."""

    enabled: bool = True
    flip: bool = True  # mirror y with p = 0.5 (grids symmetric about y = 0 only)
    rotation: float = 0.39  # rotate about z by U(-rotation, +rotation) rad
    scale: tuple[float, float] = (0.95, 1.05)  # scale xyz and box sizes by U(lo, hi)
    point_dropout: float = 0.1  # drop a U(0, point_dropout) fraction of the points
    beam_dropout: int = 0  # drop U{0..beam_dropout} of the beams present
    beam_step_deg: float = 0.4  # elevation quantum that defines a beam (HDL-64: ~0.42 deg apart)
    reflectance_gain: float = 0.1  # reflectance *= U(1 - gain, 1 + gain) per frame
    reflectance_noise: float = 0.02  # then += N(0, noise) per point, clipped to 0..1
    gt_sampling: int = 0  # paste up to this many database cars per frame (0: off)
    gt_database_frames: int = 200  # training frames whose cars make the database
    gt_min_points: int = 20  # database cars need this many returns

    def __post_init__(self) -> None:
        lo, hi = self.scale
        if not (0 < lo <= hi):
            raise ValueError(f"augment: scale must be 0 < lo <= hi, got {self.scale}")
        if not (0 <= self.point_dropout < 1):
            raise ValueError("augment: point_dropout must be in [0, 1)")
        if self.rotation < 0 or self.beam_dropout < 0 or self.beam_step_deg <= 0:
            raise ValueError("augment: rotation and beam_dropout must be >= 0, beam_step_deg > 0")
        if not (0 <= self.reflectance_gain < 1) or self.reflectance_noise < 0:
            raise ValueError("augment: reflectance_gain must be in [0, 1), reflectance_noise >= 0")
        if self.gt_sampling < 0 or self.gt_database_frames < 1 or self.gt_min_points < 1:
            raise ValueError("augment: gt_sampling >= 0, gt_database_frames and gt_min_points >= 1")

    @classmethod
    def mirror_only(cls, enabled: bool = True) -> AugmentConfig:
        """The augmentation before this module existed: the y-mirror alone."""
        return cls(
            enabled,
            rotation=0.0,
            scale=(1.0, 1.0),
            point_dropout=0.0,
            reflectance_gain=0.0,
            reflectance_noise=0.0,
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any] | bool | None) -> AugmentConfig:
        if data is None or isinstance(data, bool):
            return cls(enabled=bool(data))
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"augment: unknown keys {sorted(unknown)}")
        data = dict(data)
        if "scale" in data:
            data["scale"] = tuple(float(v) for v in data["scale"])
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["scale"] = list(self.scale)
        return d


@dataclass(frozen=True)
class Transform:
    """``xy' = scale * R(angle) @ F @ xy`` with ``F`` the optional y-mirror; ``z' = scale * z``."""

    flip: bool = False
    angle: float = 0.0
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return not self.flip and self.angle == 0.0 and self.scale == 1.0

    @property
    def matrix(self) -> np.ndarray:
        c, s = np.cos(self.angle), np.sin(self.angle)
        return self.scale * np.array([[c, -s], [s, c]]) @ np.diag([1.0, -1.0 if self.flip else 1.0])

    def points(self, pts: np.ndarray) -> np.ndarray:
        out = pts.copy()
        out[:, :2] = pts[:, :2] @ self.matrix.T.astype(pts.dtype)
        out[:, 2] = pts[:, 2] * self.scale
        return out

    def boxes(self, boxes: np.ndarray) -> np.ndarray:
        out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
        out[:, :2] = out[:, :2] @ self.matrix.T
        out[:, 2:6] *= self.scale
        yaw = (-out[:, 6] if self.flip else out[:, 6]) + self.angle
        out[:, 6] = (yaw + np.pi) % (2 * np.pi) - np.pi
        return out

    def inverse_xy(self, xy: np.ndarray) -> np.ndarray:
        """Where augmented BEV positions were in the recorded frame."""
        return xy @ np.linalg.inv(self.matrix).T


def draw_transform(cfg: AugmentConfig, rng: np.random.Generator, allow_flip: bool = True) -> Transform:
    flip = bool(cfg.flip and allow_flip and rng.random() < 0.5)
    angle = float(rng.uniform(-cfg.rotation, cfg.rotation)) if cfg.rotation > 0 else 0.0
    lo, hi = cfg.scale
    scale = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    return Transform(flip, angle, scale)


def beam_index(pts: np.ndarray, step_deg: float) -> np.ndarray:
    """A beam id per point: its elevation seen from the sensor origin, quantised to ``step_deg``."""
    elev = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    return np.floor(np.degrees(elev) / step_deg).astype(np.int64)


def sensor_noise(pts: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Point and beam dropout, then reflectance jitter (a new array; the input is left alone)."""
    keep = np.ones(len(pts), bool)
    if cfg.point_dropout > 0:
        keep &= rng.random(len(pts)) >= rng.uniform(0.0, cfg.point_dropout)
    if cfg.beam_dropout > 0 and len(pts):
        beam = beam_index(pts, cfg.beam_step_deg)
        present = np.unique(beam)
        k = min(int(rng.integers(0, cfg.beam_dropout + 1)), len(present))
        if k:
            keep &= ~np.isin(beam, rng.choice(present, k, replace=False))
    out = pts[keep]  # fancy indexing: a copy
    if out.shape[1] > 3 and (cfg.reflectance_gain > 0 or cfg.reflectance_noise > 0):
        r = out[:, 3] * rng.uniform(1 - cfg.reflectance_gain, 1 + cfg.reflectance_gain)
        if cfg.reflectance_noise > 0:
            r = r + rng.normal(0.0, cfg.reflectance_noise, len(out))
        out[:, 3] = np.clip(r, 0.0, 1.0)
    return out


@dataclass(frozen=True)
class CarDatabase:
    """Car point clusters for ground-truth sampling: ``points[offsets[i]:offsets[i + 1]]`` lie in
    ``boxes[i]``, both in the frame they were recorded in (so range, density and shadowing stay plausible)."""

    boxes: np.ndarray  # (N, 7)
    points: np.ndarray  # (M, 4) float32
    offsets: np.ndarray  # (N + 1,)

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def build(cls, frames: Iterable[tuple[np.ndarray, np.ndarray]], min_points: int = 20) -> CarDatabase:
        """From ``(points, car boxes)`` pairs: each car with at least ``min_points`` returns."""
        boxes, clusters = [], []
        for pts, cars in frames:
            for box in np.asarray(cars, dtype=np.float64).reshape(-1, 7):
                inside = pts[points_in_box_mask(pts, box)]
                if len(inside) >= min_points:
                    boxes.append(box)
                    clusters.append(inside.astype(np.float32))
        sizes = np.array([len(c) for c in clusters], dtype=np.int64)
        return cls(
            np.array(boxes).reshape(-1, 7),
            np.concatenate(clusters) if clusters else np.zeros((0, 4), np.float32),
            np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        )


def paste_cars(
    pts: np.ndarray,
    occupied: np.ndarray,
    db: CarDatabase,
    k: int,
    rng: np.random.Generator,
    max_structure_points: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Paste up to ``k`` random database cars that overlap (BEV) no box of ``occupied`` nor each other, nor
    stand where the scene has more than ``max_structure_points`` returns in the box above its lowest 0.3 m.
    Each car is first set on the scene's ground around it (``ground_offset``), its points with it. The
    scene's points inside a pasted box are removed. Returns the points and the pasted boxes."""
    if k <= 0 or len(db) == 0:
        return pts, np.zeros((0, 7))
    cand = rng.choice(len(db), min(k, len(db)), replace=False)
    boxes = db.boxes[cand].copy()
    keep = np.ones(len(cand), bool)
    if len(occupied):
        keep &= bev_iou_matrix(boxes, np.asarray(occupied).reshape(-1, 7)).max(axis=1) <= 0
    lift = np.zeros(len(cand))
    for i in np.flatnonzero(keep):
        lift[i] = ground_offset(pts, boxes[i])
    boxes[:, 2] += lift
    # free space: a car pasted into a wall, a hedge or a hillside (unlabelled structure standing in its
    # box above the lowest 0.3 m, where ground and kerb lie) makes an input no sensor could record
    masks: dict[int, np.ndarray] = {}
    for i, b in enumerate(boxes):
        if keep[i]:
            masks[i] = points_in_box_mask(pts, b, margin=0.1)
            keep[i] = int((pts[masks[i], 2] > b[2] - b[5] / 2 + 0.3).sum()) <= max_structure_points
    iou = bev_iou_matrix(boxes, boxes)
    for i in range(len(cand)):  # greedy over the placeable candidates: the first of two that overlap wins
        if keep[i]:
            keep[i + 1 :] &= iou[i, i + 1 :] <= 0
    inside = np.zeros(len(pts), bool)
    for i in np.flatnonzero(keep):
        inside |= masks[int(i)]
    cand, boxes = cand[keep], boxes[keep]
    if not len(cand):
        return pts, boxes
    pasted = [db.points[db.offsets[c] : db.offsets[c + 1]].astype(pts.dtype) for c in cand]
    for p, dz in zip(pasted, lift[keep], strict=True):
        p[:, 2] += dz
    return np.concatenate([pts[~inside], *pasted]), boxes


def ground_offset(pts: np.ndarray, box: np.ndarray, ring: float = 1.0, window: float = 0.6) -> float:
    """How far to move a pasted car up (+) or down so that its box bottom meets the scene's ground: a
    plane through the scene's returns in a ``ring`` m band around the box (within ``window`` m of its
    bottom), fitted to the lower half of them and then to those within 0.08 m of that fit (kerbs, walls
    and other cars' bodies stand above the ground there, nothing below it), evaluated at the box centre,
    so that sloped ground lifts no car; 0 where fewer than 8 returns lie there (nothing is seen)."""
    bottom = box[2] - box[5] / 2
    reach = 0.5 * float(np.hypot(box[3], box[4])) + ring
    near = pts[(np.abs(pts[:, 0] - box[0]) < reach) & (np.abs(pts[:, 1] - box[1]) < reach)]
    around = box.copy()
    around[2], around[3], around[4], around[5] = bottom, box[3] + 2 * ring, box[4] + 2 * ring, 2 * window
    near = near[points_in_box_mask(near, around) & ~points_in_box_mask(near, box, margin=0.1)]
    if len(near) < 8:
        return 0.0
    xyz = near[:, :3].astype(np.float64) - [box[0], box[1], 0.0]  # plane coefficients about the centre
    low = xyz[xyz[:, 2] <= np.median(xyz[:, 2])]
    coef = _plane(low)
    resid = xyz[:, 2] - (coef[0] + xyz[:, :2] @ coef[1:])
    fit = xyz[np.abs(resid) < 0.08]
    if len(fit) >= 8:
        coef = _plane(fit)
    return float(coef[0] - bottom)


def _plane(xyz: np.ndarray) -> np.ndarray:
    """Least-squares z = c0 + c1 x + c2 y (a level plane at the median where the points span no area)."""
    a = np.column_stack([np.ones(len(xyz)), xyz[:, :2]])
    coef, _, rank, _ = np.linalg.lstsq(a, xyz[:, 2], rcond=None)
    return coef if rank == 3 else np.array([float(np.median(xyz[:, 2])), 0.0, 0.0])
