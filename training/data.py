"""The training data pipeline: KITTI-format frames -> (BEV tensor, targets), with augmentation.

It calls the same :func:`encode_bev` as the service, so what the model sees in training is what it sees
when served. Augmentation (:mod:`training.augment`) moves points and boxes together, then the cars are
re-split into positives and ignore regions on the augmented cloud. With ``label_fov="camera"`` (real
KITTI: labels exist only inside the left camera image) the output pixels outside the camera's view are an
ignore region for the score loss. Ground-truth sampling (``augment.gt_sampling``) pastes cars collected
from the first ``gt_database_frames`` frames of the split.

Split specs: ``NAME`` is ``ImageSets/NAME.txt``; ``NAME[a:b]`` is a Python slice of its ids *sorted*, so
``dev[:16]`` / ``dev[16:]`` are a fixed, file-order-independent partition of one list.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from detector.bev import encode_bev
from detector.decode import Normalisation
from detector.geometry import BEVGeometry
from detector.kitti import DONTCARE, KittiDataset, KittiFrame, has_box3d

from .augment import AugmentConfig, CarDatabase, Transform, draw_transform, paste_cars, sensor_noise
from .targets import KITTI_IMAGE_WIDTH, build_targets, camera_fov_grid, normalisation_from, split_boxes

LABEL_FOV = ("all", "camera")
_SPLIT = re.compile(r"^(?P<name>[\w.-]+)(?:\[(?P<a>-?\d*):(?P<b>-?\d*)\])?$")


def parse_split(spec: str) -> tuple[str, slice | None]:
    """``"dev[:16]"`` -> ``("dev", slice(None, 16))``; ``"train"`` -> ``("train", None)``."""
    m = _SPLIT.match(spec.strip())
    if not m:
        raise ValueError(f"split {spec!r}: expected NAME or NAME[a:b]")
    if m["a"] is None:
        return m["name"], None
    return m["name"], slice(int(m["a"]) if m["a"] else None, int(m["b"]) if m["b"] else None)


def split_ids(ds: KittiDataset, spec: str | None) -> list[str]:
    """The frame ids of a split spec (see the module docstring); ``None`` is every frame."""
    if spec is None:
        return ds.frame_ids(None)
    name, sl = parse_split(spec)
    ids = ds.frame_ids(name)
    return ids if sl is None else sorted(ids)[sl]


def stage_splits(root: str | Path, specs: dict[str, str | list[str]], where: str | Path) -> str:
    """A dataset root under ``where`` that links ``root``'s frames and holds ``ImageSets/<key>.txt``
    for each split spec (or list of ids), so code that only knows plain split names (validation,
    export) reads them."""
    ds = KittiDataset(root)
    stage = Path(where)
    (stage / "ImageSets").mkdir(parents=True, exist_ok=True)
    for sub in ("velodyne", "label_2", "calib"):
        link, target = stage / sub, (ds.root / sub).resolve()
        if link.is_symlink() and link.resolve() != target:  # staged before from another root: relinked
            link.unlink()
        if link.exists() and not link.is_symlink():
            raise ValueError(f"{link} is not a link {stage_splits.__name__} made: stage elsewhere")
        if (ds.root / sub).is_dir() and not link.is_symlink():
            os.symlink(target, link, target_is_directory=True)
    for key, spec in specs.items():
        ids = split_ids(ds, spec) if isinstance(spec, str) else spec
        (stage / "ImageSets" / f"{key}.txt").write_text("".join(f"{i}\n" for i in ids))
    return str(stage)


def staged_name(spec: str) -> str:
    """The plain split name :func:`stage_splits` writes for a spec (``dev[:16]`` -> ``dev_0_16``)."""
    name, sl = parse_split(spec)
    if sl is None:
        return name
    return f"{name}_{'' if sl.start is None else sl.start}_{'' if sl.stop is None else sl.stop}".replace(
        "-", "m"
    )


def dontcare_boxes(frame: KittiFrame) -> np.ndarray:
    """The 3D boxes of DontCare labels that have one (the simulator writes them; real KITTI's are 2D
    only, ``-1`` sizes): ignore regions for the score loss, like cars with too few returns."""
    boxes = frame.boxes_of(DONTCARE).reshape(-1, 7)
    return boxes[has_box3d(boxes)]


def on_grid(boxes: np.ndarray, geom: BEVGeometry) -> np.ndarray:
    """The boxes whose centre lies on the BEV grid: a database car pasted at its recorded pose elsewhere
    (behind the sensor, in a 360-degree simulated frame) would never reach the loss."""
    b = np.asarray(boxes).reshape(-1, 7)
    return b[geom.holds_centres(b)]


class BEVDataset(Dataset):
    def __init__(
        self,
        root: str,
        split: str | None,
        geom: BEVGeometry,
        norm: Normalisation | None = None,
        augment: AugmentConfig | bool = False,
        limit: int | None = None,
        label_fov: str = "all",
        image_width: float = KITTI_IMAGE_WIDTH,
    ) -> None:
        if label_fov not in LABEL_FOV:
            raise ValueError(f"label_fov must be one of {LABEL_FOV}, got {label_fov!r}")
        self.ds = KittiDataset(root)
        ids = split_ids(self.ds, split)
        self.ids = ids[:limit] if limit else ids
        if not self.ids:
            raise ValueError(f"{root}: split {split!r} holds no frames")
        self.geom = geom
        self.norm = norm
        self.aug = AugmentConfig.mirror_only(augment) if isinstance(augment, bool) else augment
        self.allow_flip = abs(geom.y_min + geom.y_max) < 1e-9
        self.label_fov = label_fov
        self.image_width = image_width
        self.cars: CarDatabase | None = None
        if self.aug.enabled and self.aug.gt_sampling > 0:
            self.cars = CarDatabase.build(
                (
                    (f.points, on_grid(split_boxes(f.points, f.boxes_of("Car"))[0], geom))
                    for f in (self.ds.read(fid) for fid in self.ids[: self.aug.gt_database_frames])
                ),
                self.aug.gt_min_points,
            )

    def __len__(self) -> int:
        return len(self.ids)

    def raw(self, i: int, rng: np.random.Generator | None = None):
        """Points, positive and ignored cars, and the labelled output pixels (None: all) of frame ``i``,
        augmented with draws from ``rng`` when given."""
        frame = self.ds.read(self.ids[i])
        pts, cars, tf = frame.points, frame.boxes_of("Car"), Transform()
        dontcare = dontcare_boxes(frame)
        if rng is not None and self.aug.enabled:
            if self.cars is not None:
                occupied = frame.boxes[[not o.is_dontcare for o in frame.objects]]
                occupied = np.concatenate([occupied.reshape(-1, 7), dontcare])
                pts, pasted = paste_cars(pts, occupied, self.cars, self.aug.gt_sampling, rng)
                cars = np.concatenate([cars.reshape(-1, 7), pasted])
            pts = sensor_noise(pts, self.aug, rng)
            tf = draw_transform(self.aug, rng, self.allow_flip)
            if not tf.is_identity:
                pts, cars = tf.points(pts), tf.boxes(cars)
                dontcare = tf.boxes(dontcare) if len(dontcare) else dontcare
        pos, ign = split_boxes(pts, cars)
        ign = np.concatenate([ign.reshape(-1, 7), dontcare])
        labelled = None
        if self.label_fov == "camera":
            to_recorded = None if tf.is_identity else tf.inverse_xy
            labelled = camera_fov_grid(frame.calib, self.geom, self.image_width, to_recorded)
        return pts, pos, ign, labelled

    def __getitem__(self, i: int):
        # torch RNG: seeded per loader worker; numpy draws from a generator seeded by it
        rng = np.random.default_rng(int(torch.randint(0, 2**62, ()))) if self.aug.enabled else None
        pts, pos, ign, labelled = self.raw(i, rng)
        t = build_targets(pos, ign, self.geom, labelled)
        norm = self.norm or Normalisation()
        reg = (t.reg - np.asarray(norm.mean, np.float32)[:, None, None]) / np.asarray(norm.std, np.float32)[
            :, None, None
        ]
        reg *= t.cls[None]
        return (
            torch.from_numpy(encode_bev(pts, self.geom)),
            torch.from_numpy(t.cls),
            torch.from_numpy(t.ignore),
            torch.from_numpy(reg.astype(np.float32)),
        )

    def estimate_statistics(self, n: int = 300) -> tuple[Normalisation, float | None, float | None]:
        """Target normalisation, and the mean centre height and height of the cars (for decoding).

        The normalisation is that of the targets training sees, augmented ones when augmentation is on
        (rotation spreads sin_yaw far beyond a road-aligned dataset's spread; fixed draws, torch's RNG
        untouched); the heights are those of the recorded cars, which inference decodes."""
        idx = np.linspace(0, len(self) - 1, min(n, len(self))).astype(int)
        rng = np.random.default_rng(0) if self.aug.enabled else None
        targets, cars = [], []
        for i in idx:
            _, pos, ign, labelled = self.raw(int(i), rng)
            targets.append(build_targets(pos, ign, self.geom, labelled))
            cars.append(pos if rng is None else self.raw(int(i))[1])
        allc = np.concatenate(cars) if cars else np.zeros((0, 7))
        z, h = (float(allc[:, 2].mean()), float(allc[:, 5].mean())) if len(allc) else (None, None)
        return normalisation_from(targets), z, h


class RandomFrames(Dataset):
    """``n`` frames of ``ds`` drawn at random (with replacement, torch RNG) on every access: mixes a few
    frames of another domain into each epoch without fixing which."""

    def __init__(self, ds: Dataset, n: int) -> None:
        self.ds, self.n = ds, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.ds[int(torch.randint(len(self.ds), ()))]
