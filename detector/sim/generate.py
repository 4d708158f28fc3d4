"""Frames and datasets of the synthetic world, written in the KITTI object format."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..kitti import KittiCalib, KittiObject, write_labels
from .camera import make_label, occlusion_level, synthetic_calib
from .profiles import SensorProfile, get_profile, overrides_text, with_overrides
from .raycast import Scan, cast
from .scene import Scene, make_scene

# Labels are written for objects whose centre lies in this LiDAR-frame region (the detector's and more).
LABEL_REGION = (-5.0, 90.0, -50.0, 50.0)


@dataclass
class SimFrame:
    scene: Scene
    scan: Scan
    calib: KittiCalib
    labels: list[KittiObject]
    boxes: np.ndarray  # LiDAR-frame boxes of the labels, (N, 7)


def frame_rng(prof: SensorProfile, seed: int, index: int) -> np.random.Generator:
    """Deterministic per (profile, seed, frame index), whatever else is generated."""
    return np.random.default_rng(np.random.SeedSequence([prof.index, int(seed), int(index)]))


def simulate_frame(profile: str | SensorProfile, seed: int, index: int) -> SimFrame:
    prof = get_profile(profile) if isinstance(profile, str) else profile
    rng = frame_rng(prof, seed, index)
    scene = make_scene(prof, rng)
    scan = cast(scene, prof, rng)
    calib = synthetic_calib()
    labels, boxes = [], []
    x0, x1, y0, y1 = LABEL_REGION
    returns = np.bincount(scan.hit_owner[scan.hit_owner >= 0], minlength=len(scene.objects))
    for k, obj in enumerate(scene.objects):
        if not (x0 <= obj.box[0] <= x1 and y0 <= obj.box[1] <= y1):
            continue
        occ = occlusion_level(int(scan.rays_alone[k]), int(scan.rays_visible[k]))
        label = make_label(obj.cls, obj.box, calib, occ)
        if not annotated(label, int(returns[k]), prof):
            if scan.rays_visible[k] == 0:
                continue  # nothing of it can be seen: an annotator would not know it is there
            label = replace(label, type="DontCare")
        labels.append(label)
        boxes.append(obj.box)
    return SimFrame(scene, scan, calib, labels, np.array(boxes).reshape(-1, 7))


def annotated(label: KittiObject, returns: int, prof: SensorProfile) -> bool:
    """Whether an annotator would label the object with its class: tall enough in the image (when it is
    in the image at all) and with enough LiDAR returns to place a 3D box on."""
    if prof.label_min_points > 0 and returns < prof.label_min_points:
        return False
    return not (label.in_image and label.bbox_height < prof.label_min_height_px)


def _write_frame(args: tuple[SensorProfile, int, int, str]) -> int:
    profile, seed, index, out = args
    root = Path(out)
    name = f"{index:06d}"
    velo = root / "velodyne" / f"{name}.bin"
    if velo.is_file() and (root / "calib" / f"{name}.txt").is_file():  # written by an earlier run
        return velo.stat().st_size // 16
    frame = simulate_frame(profile, seed, index)
    write_labels(root / "label_2" / f"{name}.txt", frame.labels)
    tmp = velo.with_suffix(".tmp")
    frame.scan.points.astype("<f4").tofile(tmp)
    tmp.replace(velo)
    # the calib file is written last: its presence marks the frame complete (resume skips it)
    (root / "calib" / f"{name}.txt").write_text(frame.calib.to_text())
    return len(frame.scan.points)


def split_ids(n: int) -> dict[str, list[str]]:
    """train / val 50:50 (the paper's split), val halved again into recal / eval."""
    ids = [f"{i:06d}" for i in range(n)]
    train, val = ids[0::2], ids[1::2]
    return {"train": train, "val": val, "recal": val[0::2], "eval": val[1::2], "trainval": ids}


# the sources that decide a world's frames: the simulator (not its realism report) and the KITTI writer
_WORLD_SOURCES = (
    "sim/camera.py",
    "sim/generate.py",
    "sim/profiles.py",
    "sim/raycast.py",
    "sim/scene.py",
    "kitti.py",
)
UNRECORDED = "unrecorded (the world was begun before its stamp named the simulator)"


def simulator_digest() -> str:
    """The first 16 hex digits of the sha256 of the sources that write a world's frames, in a fixed
    order: a world's stamp names it, so that frames written by two versions of that code never share a
    root. Any edit of those files changes it, a comment's too: that errs on the side of not mixing."""
    h = hashlib.sha256()
    base = Path(__file__).resolve().parents[1]
    for rel in _WORLD_SOURCES:
        h.update(rel.encode() + b"\0" + (base / rel).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _recorded_simulator(stamp_text: str) -> str | None:
    """The ``simulator=`` of an existing world's stamp (None: a stamp older than that line)."""
    for line in stamp_text.splitlines():
        if line.startswith("simulator="):
            return line.removeprefix("simulator=")
    return None


def generate_dataset(
    profile: str,
    frames: int,
    seed: int,
    out: str | Path,
    workers: int | None = None,
    progress: bool = True,
    overrides: dict[str, str] | None = None,
) -> Iterator[int] | list[int]:
    """Write ``frames`` frames to ``out`` (velodyne/, label_2/, calib/, ImageSets/). Returns point counts.
    ``overrides``: profile fields set from text (``with_overrides``). The world's stamp (README.txt)
    names the profile, seed, fields and the simulator's digest (:func:`simulator_digest`), so that frames
    of two different worlds, or of two versions of the simulator, never mix in one root: resuming refuses
    either. A world stamped before the digest was recorded resumes as ``simulator=unrecorded``."""
    overrides = dict(overrides or {})
    prof = with_overrides(get_profile(profile), overrides)  # refuse a bad field before writing anything
    root = Path(out)
    changed = f" set={overrides_text(prof, overrides)}" if overrides else ""
    stamp = f"calidet synthetic LiDAR world: profile={profile} seed={seed}{changed}\n"
    readme = root / "README.txt"
    simulator = simulator_digest()
    if readme.is_file():  # refused before anything is written
        text = readme.read_text()
        if not text.startswith(stamp):
            raise ValueError(f"{root} holds another world ({text.splitlines()[0]}); not mixing")
        recorded = _recorded_simulator(text)
        if recorded is None or recorded == UNRECORDED:
            simulator = UNRECORDED  # what wrote its first frames is not known: it stays unknown
        elif recorded != simulator:
            raise ValueError(
                f"{root} was begun by simulator {recorded}, this is {simulator} (detector/sim changed); "
                "not mixing: write the world to a new root"
            )
    for sub in ("velodyne", "label_2", "calib", "ImageSets"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for name, ids in split_ids(frames).items():
        (root / "ImageSets" / f"{name}.txt").write_text("".join(i + "\n" for i in ids))
    readme.write_text(
        stamp
        + f"simulator={simulator}\nframes={frames}\nKITTI object format; LiDAR frame x forward, y left, z up.\n"
        "Frames already present (calib written last) are kept: rerunning resumes.\n"
    )
    jobs = [(prof, seed, i, str(root)) for i in range(frames)]
    workers = workers or max(1, min(os.cpu_count() or 1, frames))
    from tqdm import tqdm

    counts: list[int] = []
    bar = tqdm(total=frames, desc=f"simulate {profile}", unit="frame", disable=not progress)
    if workers == 1:
        for job in jobs:
            counts.append(_write_frame(job))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for n in pool.map(_write_frame, jobs, chunksize=4):
                counts.append(n)
                bar.update()
    bar.close()
    return counts
