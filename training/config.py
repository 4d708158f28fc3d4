"""Training configuration, read from YAML (``configs/<name>.yaml``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

from detector.decode import DecodeConfig
from detector.geometry import BEVGeometry

from .augment import AugmentConfig

CHECKPOINT = "last.pt"  # a run directory's resumable checkpoint


def read_yaml(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """A config file as a dict; ``base: other.yaml`` (relative to the file) is read first and overlaid.

    Nested mappings (geometry, augment, decode) merge key by key, so a twin config states only what differs.
    """
    path = Path(path).resolve()
    if path in _seen:
        raise ValueError(f"config: base cycle through {path}")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config: {path} must hold a mapping")
    base = data.pop("base", None)
    if base is None:
        return data
    merged = read_yaml(path.parent / str(base), (*_seen, path))
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


@dataclass
class TrainConfig:
    name: str = "default"
    geometry: BEVGeometry = field(default_factory=BEVGeometry)
    arch: str = "pixor"  # training.model.ARCHITECTURES
    width: float = 0.5
    blocks: tuple[int, int, int, int] = (3, 6, 6, 3)
    train_split: str = "train"
    val_split: str = "val"
    recal_split: str = "recal"
    val_frames: int = 100  # frames of val evaluated after every epoch
    batch_size: int = 2
    epochs_plain: int = 4  # phase 1: plain smooth-L1 regression
    epochs_attenuated: int = 3  # phase 2: loss attenuation (Eq. 1)
    lr: float = 0.01
    lr_attenuated: float = 0.002
    warmup_iters: int = 100  # linear learning-rate warm-up at the start of training
    lr_decay_epochs: tuple[int, ...] = ()  # 1-based epochs from which the rate is multiplied by lr_decay
    lr_decay: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    calib_weight: float = 0.0  # lambda of the calibration loss (Eq. 5); 0 = off
    max_frames: int | None = None  # cap on training frames (tiny configs)
    workers: int = 1
    threads: int = 2
    seed: int = 0
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # training frames only
    label_fov: str = "all"  # "camera": pixels outside the left camera's view are ignored (real KITTI)
    fov_image_width: float = 1242.0  # px, for label_fov: camera
    mix_data: str | None = None  # fine-tuning: a second (simulated) dataset root mixed into each epoch
    mix_split: str = "train"
    mix_ratio: float = 0.0  # frames of mix_data per training frame, drawn afresh every epoch

    def __post_init__(self) -> None:
        if self.label_fov not in ("all", "camera"):
            raise ValueError(f"config: label_fov must be 'all' or 'camera', got {self.label_fov!r}")
        if self.mix_ratio < 0:
            raise ValueError("config: mix_ratio must be >= 0")
        if not 0 < self.lr_decay <= 1:
            raise ValueError("config: lr_decay must be in (0, 1]")

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(read_yaml(path))

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = dict(data)
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"config: unknown keys {sorted(unknown)}")
        if "geometry" in data:
            data["geometry"] = BEVGeometry.from_dict(data["geometry"])
        if "decode" in data:
            data["decode"] = DecodeConfig.from_dict(data["decode"])
        if "augment" in data:
            data["augment"] = AugmentConfig.from_dict(data["augment"])
        if "blocks" in data:
            data["blocks"] = tuple(data["blocks"])
        if "lr_decay_epochs" in data:
            data["lr_decay_epochs"] = tuple(int(e) for e in data["lr_decay_epochs"])
        return cls(**data)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        d["lr_decay_epochs"] = list(self.lr_decay_epochs)
        d["augment"] = self.augment.to_dict()
        return d

    @property
    def total_epochs(self) -> int:
        return self.epochs_plain + self.epochs_attenuated

    def learning_rate(self, epoch: int) -> float:
        """The rate of 0-based ``epoch``: its phase's rate, stepped down at each of ``lr_decay_epochs``."""
        base = self.lr if epoch < self.epochs_plain else self.lr_attenuated
        steps = sum(1 for e in self.lr_decay_epochs if epoch + 1 >= e)
        return base * self.lr_decay**steps
