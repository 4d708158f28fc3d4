"""The KITTI object format: label_2 lines, calib files, the camera <-> LiDAR box transform, difficulty.

The simulator writes this format and every reader of real and synthetic data goes through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DataFormatError

DONTCARE = "DontCare"  # KITTI's label for a region not to be scored
CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", DONTCARE)

# KITTI difficulty: min 2D box height (px), max occlusion level, max truncation.
DIFFICULTY_NAMES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)

# KITTI's usual left colour image (width, height) in px; frames are 1224-1242 x 370-376.
IMAGE_SIZE = (1242.0, 375.0)


@dataclass
class KittiObject:
    """One label_2 line: all fifteen fields, plus the optional score of a result file."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]  # left, top, right, bottom (px)
    dimensions: tuple[float, float, float]  # h, w, l (m)
    location: tuple[float, float, float]  # bottom centre in the rectified camera frame (m)
    rotation_y: float
    score: float | None = None

    @property
    def is_dontcare(self) -> bool:
        return self.type == DONTCARE

    @property
    def bbox_height(self) -> float:
        return self.bbox[3] - self.bbox[1]

    @property
    def in_image(self) -> bool:
        """In front of the camera with a 2D box of some height: what the camera's labels can cover."""
        return self.bbox_height > 0 and self.location[2] > 0

    def difficulty(self) -> int:
        """0 easy, 1 moderate, 2 hard, -1 when it meets none of KITTI's levels."""
        for level in range(3):
            if (
                self.bbox_height >= MIN_HEIGHT[level]
                and self.occluded <= MAX_OCCLUSION[level]
                and self.truncated <= MAX_TRUNCATION[level]
            ):
                return level
        return -1

    def to_line(self) -> str:
        vals = [
            self.type,
            f"{self.truncated:.2f}",
            str(int(self.occluded)),
            f"{self.alpha:.6f}",
            *(f"{v:.2f}" for v in self.bbox),
            *(f"{v:.6f}" for v in self.dimensions),
            *(f"{v:.6f}" for v in self.location),
            f"{self.rotation_y:.6f}",
        ]
        if self.score is not None:
            vals.append(f"{self.score:.6f}")
        return " ".join(vals)


def parse_label_line(line: str, where: str = "label") -> KittiObject:
    parts = line.split()
    if len(parts) not in (15, 16):
        raise DataFormatError(f"{where}: expected 15 or 16 fields, got {len(parts)}")
    try:
        nums = [float(v) for v in parts[1:]]
    except ValueError as exc:
        raise DataFormatError(f"{where}: non-numeric field ({exc})") from None
    if not all(math.isfinite(v) for v in nums):
        raise DataFormatError(f"{where}: non-finite number")
    if parts[0] not in CLASSES:
        raise DataFormatError(f"{where}: unknown object type {parts[0]!r}")
    occ = nums[1]
    if occ != int(occ) or not (-1 <= occ <= 3):
        raise DataFormatError(f"{where}: occlusion must be an integer in 0..3, got {parts[2]}")
    return KittiObject(
        type=parts[0],
        truncated=nums[0],
        occluded=int(occ),
        alpha=nums[2],
        bbox=(nums[3], nums[4], nums[5], nums[6]),
        dimensions=(nums[7], nums[8], nums[9]),
        location=(nums[10], nums[11], nums[12]),
        rotation_y=nums[13],
        score=nums[14] if len(nums) == 15 else None,
    )


def parse_labels(text: str, where: str = "label") -> list[KittiObject]:
    return [
        parse_label_line(line, f"{where} line {i + 1}")
        for i, line in enumerate(text.splitlines())
        if line.strip()
    ]


def read_text(path: Path) -> str:
    """A text file of a dataset; DataFormatError naming it when it is not UTF-8."""
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_labels(path: str | Path) -> list[KittiObject]:
    path = Path(path)
    return parse_labels(read_text(path), str(path))


def write_labels(path: str | Path, objects: list[KittiObject]) -> None:
    Path(path).write_text("".join(o.to_line() + "\n" for o in objects))


@dataclass
class KittiCalib:
    """The calib file: P0-P3 (3x4), R0_rect (3x3), Tr_velo_to_cam (3x4)."""

    P: list[np.ndarray] = field(default_factory=list)
    R0_rect: np.ndarray = field(default_factory=lambda: np.eye(3))
    Tr_velo_to_cam: np.ndarray = field(default_factory=lambda: np.zeros((3, 4)))

    @property
    def velo_to_rect(self) -> np.ndarray:
        """4x4 transform from the LiDAR frame to the rectified camera frame."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    def rect_to_velo(self, pts: np.ndarray) -> np.ndarray:
        homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        return (np.linalg.inv(self.velo_to_rect) @ homo.T).T[:, :3]

    def velo_to_rect_points(self, pts: np.ndarray) -> np.ndarray:
        homo = np.concatenate([pts[:, :3], np.ones((len(pts), 1))], axis=1)
        return (self.velo_to_rect @ homo.T).T[:, :3]

    def project_rect_to_image(self, pts_rect: np.ndarray, cam: int = 2) -> np.ndarray:
        homo = np.concatenate([pts_rect, np.ones((len(pts_rect), 1))], axis=1)
        uvw = (self.P[cam] @ homo.T).T
        return uvw[:, :2] / uvw[:, 2:3]

    def to_text(self) -> str:
        def row(name: str, m: np.ndarray) -> str:
            return name + ": " + " ".join(f"{v:.12e}" for v in m.ravel()) + "\n"

        text = "".join(row(f"P{i}", p) for i, p in enumerate(self.P))
        text += row("R0_rect", self.R0_rect)
        text += row("Tr_velo_to_cam", self.Tr_velo_to_cam)
        text += row("Tr_imu_to_velo", np.hstack([np.eye(3), np.zeros((3, 1))]))
        return text


_CALIB_SHAPES = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
}


_MAX_CONDITION = 1e12  # a calib transform's 3x3 part beyond this condition number is singular


MAX_CALIB_VALUE = 1e9  # KITTI's largest entries are ~7e2 (focal lengths in pixels); 1e308 was taken


def parse_calib(text: str, where: str = "calib") -> KittiCalib:
    """The calib file's matrices; DataFormatError when one is missing, malformed or singular."""
    values: dict[str, np.ndarray] = {}
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        if ":" not in line:
            raise DataFormatError(f"{where} line {i + 1}: expected 'KEY: values'")
        key, rest = line.split(":", 1)
        key = key.strip()
        if key not in _CALIB_SHAPES:
            continue
        try:
            arr = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataFormatError(f"{where}: {key} holds a non-numeric value") from None
        shape = _CALIB_SHAPES[key]
        if arr.size != shape[0] * shape[1]:
            raise DataFormatError(f"{where}: {key} needs {shape[0] * shape[1]} values, got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise DataFormatError(f"{where}: {key} holds a non-finite value")
        if np.abs(arr).max(initial=0.0) > MAX_CALIB_VALUE:  # products of such values overflow to inf
            raise DataFormatError(f"{where}: {key} holds a value beyond ±{MAX_CALIB_VALUE:g}")
        values[key] = arr.reshape(shape)
    missing = [k for k in _CALIB_SHAPES if k not in values]
    if missing:
        raise DataFormatError(f"{where}: missing {', '.join(missing)}")
    for key in ("R0_rect", "Tr_velo_to_cam", "P2"):  # the transforms boxes and points go through
        if not np.linalg.cond(values[key][:, :3]) < _MAX_CONDITION:
            raise DataFormatError(f"{where}: {key} is singular (its 3x3 part cannot be inverted)")
    return KittiCalib(
        P=[values[f"P{i}"] for i in range(4)],
        R0_rect=values["R0_rect"],
        Tr_velo_to_cam=values["Tr_velo_to_cam"],
    )


def read_calib(path: str | Path) -> KittiCalib:
    path = Path(path)
    return parse_calib(read_text(path), str(path))


def camera_to_lidar_boxes(objects: list[KittiObject], calib: KittiCalib) -> np.ndarray:
    """LiDAR-frame boxes ``[x, y, z, l, w, h, yaw]`` (gravity centre) of label objects, shape (N, 7)."""
    if not objects:
        return np.zeros((0, 7))
    loc = np.array([o.location for o in objects], dtype=np.float64)
    hwl = np.array([o.dimensions for o in objects], dtype=np.float64)
    ry = np.array([o.rotation_y for o in objects], dtype=np.float64)
    xyz = calib.rect_to_velo(loc)
    xyz[:, 2] += hwl[:, 0] / 2
    yaw = -(ry + np.pi / 2)
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return np.column_stack([xyz, hwl[:, 2], hwl[:, 1], hwl[:, 0], yaw])


def lidar_to_camera_box(box: np.ndarray, calib: KittiCalib) -> tuple[tuple[float, float, float], float]:
    """Bottom-centre location in the rectified camera frame and rotation_y of one LiDAR-frame box."""
    bottom = np.array([[box[0], box[1], box[2] - box[5] / 2]])
    loc = calib.velo_to_rect_points(bottom)[0]
    ry = -box[6] - np.pi / 2
    ry = (ry + np.pi) % (2 * np.pi) - np.pi
    return (float(loc[0]), float(loc[1]), float(loc[2])), float(ry)


def has_box3d(boxes: np.ndarray) -> np.ndarray:
    """Which (N, 7) LiDAR boxes are real 3D boxes: positive finite sizes. Real KITTI's DontCare labels
    are 2D regions with ``-1`` sizes; the simulator's carry the object's 3D box."""
    sizes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[:, 3:6]
    return (np.isfinite(sizes) & (sizes > 0)).all(axis=1)


@dataclass
class KittiFrame:
    """One frame of a KITTI object dataset: points, labels and their LiDAR-frame boxes."""

    frame_id: str
    points: np.ndarray
    objects: list[KittiObject]
    calib: KittiCalib
    boxes: np.ndarray  # (N, 7), one per object (DontCare included, as ignore regions)

    def boxes_of(self, *types: str) -> np.ndarray:
        idx = [i for i, o in enumerate(self.objects) if o.type in types]
        return self.boxes[idx] if idx else np.zeros((0, 7))


class KittiDataset:
    """A KITTI object dataset root (``training/`` layout or the root itself)."""

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        if (root / "training" / "velodyne").is_dir():
            root = root / "training"
        if not (root / "velodyne").is_dir():
            raise FileNotFoundError(f"{root}: no velodyne/ folder (not a KITTI object dataset)")
        self.root = root

    def frame_ids(self, split: str | None = None) -> list[str]:
        if split is not None:
            for base in (self.root / "ImageSets", self.root.parent / "ImageSets"):
                f = base / f"{split}.txt"
                if f.is_file():
                    return [ln.strip() for ln in read_text(f).splitlines() if ln.strip()]
            raise FileNotFoundError(f"{self.root}: no ImageSets/{split}.txt")
        return sorted(p.stem for p in (self.root / "velodyne").glob("*.bin"))

    def read(self, frame_id: str, with_labels: bool = True) -> KittiFrame:
        from .pointio import read_kitti_bin

        points = read_kitti_bin(self.root / "velodyne" / f"{frame_id}.bin")
        calib = read_calib(self.root / "calib" / f"{frame_id}.txt")
        objects: list[KittiObject] = []
        label = self.root / "label_2" / f"{frame_id}.txt"
        if with_labels and label.is_file():
            objects = read_labels(label)
        return KittiFrame(frame_id, points, objects, calib, camera_to_lidar_boxes(objects, calib))


def project_boxes_to_image(
    boxes: np.ndarray,
    calib: KittiCalib,
    image_size: tuple[float, float] = IMAGE_SIZE,
    clip: bool = True,
    min_depth: float = 0.1,
    cam: int = 2,
) -> np.ndarray:
    """2D image boxes ``(left, top, right, bottom)`` (px) of LiDAR-frame boxes, shape (N, 4).

    The eight corners go through ``velo_to_rect`` and ``P{cam}``; the box is their extent, clipped to
    ``[0, W - 1] x [0, H - 1]`` when ``clip``. A box with a corner at depth <= ``min_depth`` (behind or
    at the camera), or (clipped) with no area left in the image, gets the empty box ``(0, 0, 0, 0)``:
    its height is 0. The synthetic camera (sim/camera.py) labels its 2D boxes by the same rule.
    """
    from .boxes import corners_3d

    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(b), 4))
    if len(b) == 0:
        return out
    rect = calib.velo_to_rect_points(corners_3d(b).reshape(-1, 3)).reshape(-1, 8, 3)
    front = np.all(rect[..., 2] > min_depth, axis=1)
    if not front.any():
        return out
    uv = calib.project_rect_to_image(rect[front].reshape(-1, 3), cam).reshape(-1, 8, 2)
    ext = np.concatenate([uv.min(1), uv.max(1)], axis=1)  # u0, v0, u1, v1
    if clip:
        w, h = image_size
        ext = np.column_stack(
            [
                np.maximum(ext[:, 0], 0.0),
                np.maximum(ext[:, 1], 0.0),
                np.minimum(ext[:, 2], w - 1),
                np.minimum(ext[:, 3], h - 1),
            ]
        )
        ok = (ext[:, 2] > ext[:, 0]) & (ext[:, 3] > ext[:, 1])
        ext = np.where(ok[:, None], ext, 0.0)
    out[front] = ext
    return out


def detections_to_objects(
    boxes: np.ndarray,
    scores: np.ndarray,
    calib: KittiCalib,
    image_size: tuple[float, float] = IMAGE_SIZE,
    cls: str = "Car",
) -> list[KittiObject]:
    """LiDAR-frame detections as KITTI result objects (a results/<frame>.txt line each).

    Truncation and occlusion are -1 (unknown); the 2D box is :func:`project_boxes_to_image`'s;
    location is the bottom centre in the rectified camera frame; alpha = rotation_y - atan2(x, z).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    bbox = project_boxes_to_image(b, calib, image_size)
    objs = []
    for box, box2d, score in zip(b, bbox, np.asarray(scores, dtype=np.float64).reshape(-1), strict=True):
        loc, ry = lidar_to_camera_box(box, calib)
        alpha = ry - math.atan2(loc[0], loc[2])
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        objs.append(
            KittiObject(
                type=cls,
                truncated=-1.0,
                occluded=-1,
                alpha=float(alpha),
                bbox=tuple(float(v) for v in box2d),
                dimensions=(float(box[5]), float(box[4]), float(box[3])),
                location=loc,
                rotation_y=ry,
                score=float(score),
            )
        )
    return objs
