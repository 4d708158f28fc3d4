"""The training data pipeline: KITTI-format frames -> (BEV tensor, targets), with mirror augmentation.

It calls the same :func:`encode_bev` as the service, so what the model sees in training is what it sees
when served.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from detector.bev import encode_bev
from detector.decode import Normalisation
from detector.geometry import BEVGeometry
from detector.kitti import KittiDataset

from .targets import build_targets, normalisation_from, split_cars


class BEVDataset(Dataset):
    def __init__(
        self,
        root: str,
        split: str | None,
        geom: BEVGeometry,
        norm: Normalisation | None = None,
        augment: bool = False,
        limit: int | None = None,
    ) -> None:
        self.ds = KittiDataset(root)
        ids = self.ds.frame_ids(split)
        self.ids = ids[:limit] if limit else ids
        if not self.ids:
            raise ValueError(f"{root}: split {split!r} holds no frames")
        self.geom = geom
        self.norm = norm
        self.augment = augment and abs(geom.y_min + geom.y_max) < 1e-9

    def __len__(self) -> int:
        return len(self.ids)

    def raw(self, i: int, flip: bool = False):
        frame = self.ds.read(self.ids[i])
        pos, ign = split_cars(frame)
        pts = frame.points
        if flip:
            pts = pts * np.array([1, -1, 1, 1], np.float32)
            pos = pos * np.array([1, -1, 1, 1, 1, 1, -1])
            ign = ign * np.array([1, -1, 1, 1, 1, 1, -1])
        return pts, pos, ign

    def __getitem__(self, i: int):
        flip = self.augment and bool(torch.rand(()) < 0.5)  # torch RNG: seeded per loader worker
        pts, pos, ign = self.raw(i, flip)
        t = build_targets(pos, ign, self.geom)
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
        """Target normalisation, and the mean centre height and height of the cars (for decoding)."""
        idx = np.linspace(0, len(self) - 1, min(n, len(self))).astype(int)
        targets, cars = [], []
        for i in idx:
            _, pos, ign = self.raw(int(i))
            targets.append(build_targets(pos, ign, self.geom))
            cars.append(pos)
        allc = np.concatenate(cars) if cars else np.zeros((0, 7))
        z, h = (float(allc[:, 2].mean()), float(allc[:, 5].mean())) if len(allc) else (None, None)
        return normalisation_from(targets), z, h
