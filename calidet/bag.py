"""``calidet detect --bag``: the sensor_msgs/PointCloud2 messages of a ROS 1 (.bag) or ROS 2 (directory,
sqlite3 or mcap) bag, read with rosbags (no ROS install), detected against a running service (``--url``,
through :mod:`calidet.client`) or locally (``--bundle``), one JSON line per message:
``{"topic", "stamp": {"sec", "nanosec"}, "log_time_ns", "frame_id", "points", "detections"}`` with
``detections`` exactly as /v1/detect answers them."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from detector.cliargs import positive_int, probability, seconds
from detector.pointio import parse_pointcloud2

POINTCLOUD2_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")


@dataclass
class BagScan:
    topic: str
    log_time_ns: int
    sec: int
    nanosec: int
    frame_id: str
    points: np.ndarray  # (N, 4) float32, KITTI layout (x y z intensity 0-1)


def _typestore_for(path: Path):  # noqa: ANN202 - a rosbags Typestore
    from rosbags.typesys import Stores, get_typestore

    # for ROS 2 bags that carry no message definitions; ROS 1 bags always carry theirs
    return get_typestore(Stores.ROS2_HUMBLE)


def count_messages(bag: Path, topic: str) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag], default_typestore=_typestore_for(bag)) as reader:
        return sum(c.msgcount for c in reader.connections if c.topic == topic)


def read_scans(bag: Path, topic: str, max_points: int | None = None) -> Iterator[BagScan]:
    """The PointCloud2 messages of ``topic`` in ``bag``, in log-time order, as point clouds."""
    from rosbags.highlevel import AnyReader

    with AnyReader([bag], default_typestore=_typestore_for(bag)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            topics = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "none"
            raise ValueError(f"{bag}: no topic {topic!r} (topics: {topics})")
        bad = [c.msgtype for c in conns if c.msgtype not in POINTCLOUD2_TYPES]
        if bad:
            raise ValueError(f"{bag}: topic {topic!r} carries {bad[0]}, not sensor_msgs/PointCloud2")
        for conn, log_time, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            where = f"{topic} @ {log_time}"
            points = parse_pointcloud2(
                msg.fields,
                msg.data,
                msg.width,
                msg.height,
                msg.point_step,
                msg.row_step,
                bool(msg.is_bigendian),
                where,
                max_points,
            )
            stamp = msg.header.stamp
            yield BagScan(
                topic, int(log_time), int(stamp.sec), int(stamp.nanosec), msg.header.frame_id, points
            )


Detector = Callable[[np.ndarray], list[dict]]


def remote_detector(
    url: str,
    token: str | None,
    score_threshold: float | None,
    levels: list[float] | None,
    timeout: float = 30.0,
) -> Detector:
    """Each scan POSTed to the service at ``url``; an answer not complete within ``timeout`` seconds
    is an error (a peer that accepts and never answers)."""
    from .client import Client

    client = Client(url, token=token, timeout=timeout)

    def detect(points: np.ndarray) -> list[dict]:
        return client.detect_json(points, score_threshold, levels)["frames"][0]["detections"]

    return detect


def local_detector(
    bundle: Path, state_dir: Path, score_threshold: float | None, levels: list[float] | None
) -> Detector:
    """The service's Engine in this process: the bundle's calibrators (version 0 of a fresh store, which
    the caller removes), or the active version of ``state_dir``."""
    from detector.bundle import load_bundle
    from detector.runtime import DetectorRuntime
    from service.engine import Engine
    from service.settings import Settings
    from service.store import open_store

    settings = Settings(bundle=bundle, state_dir=state_dir)
    b = load_bundle(bundle)
    engine = Engine(
        b,
        DetectorRuntime(
            b,
            settings.onnx_threads,
            providers=settings.execution_providers,
            spinning=settings.onnx_spinning,
        ),
        open_store(settings, b),
    )
    thr = settings.default_score_threshold if score_threshold is None else score_threshold
    lv = tuple(levels) if levels else (0.68, 0.95)

    def detect(points: np.ndarray) -> list[dict]:
        return engine.detect([points], thr, lv, True)["frames"][0]["detections"]

    return detect


def _detect_bag(args: argparse.Namespace) -> int:
    if args.url or args.state_dir:
        return _detect_bag_with(args, args.state_dir)
    with tempfile.TemporaryDirectory(prefix="calidet-bag-") as fresh:  # a fresh store, gone afterwards
        return _detect_bag_with(args, Path(fresh))


def _detect_bag_with(args: argparse.Namespace, state_dir: Path | None) -> int:
    from tqdm import tqdm

    levels = [float(v) for v in args.levels.split(",")] if args.levels else None
    if args.url:
        detect = remote_detector(args.url, args.token, args.score_threshold, levels, args.timeout)
    else:
        detect = local_detector(args.bundle, state_dir, args.score_threshold, levels)
    from detector.staging import staged_file

    from .client import CalidetError

    total = count_messages(args.bag, args.topic)
    n = 0
    # written beside --out and renamed over it when whole: a failure leaves an earlier --out as it was,
    # and --out naming the bag (or a file in a ROS 2 bag's folder) is refused (it truncated the bag)
    with (
        staged_file(args.out, [args.bag]) as tmp,
        tmp.open("w") as out,
        tqdm(total=total, unit="msg", disable=args.quiet or None, file=sys.stderr) as bar,
    ):
        for scan in read_scans(args.bag, args.topic, args.max_points):
            line = {
                "topic": scan.topic,
                "stamp": {"sec": scan.sec, "nanosec": scan.nanosec},
                "log_time_ns": scan.log_time_ns,
                "frame_id": scan.frame_id,
                "points": int(len(scan.points)),
            }
            try:
                line["detections"] = detect(scan.points)
            except CalidetError as exc:
                raise ValueError(f"{scan.topic} @ {scan.log_time_ns}: the service answered {exc}") from None
            out.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
            n += 1
            bar.update(1)
    print(json.dumps({"out": str(args.out), "messages": n}))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detect", help="detect cars in the PointCloud2 messages of a ROS 1 or ROS 2 bag, one JSON line each"
    )
    p.add_argument("--bag", type=Path, required=True, help="a ROS 1 .bag file or a ROS 2 bag directory")
    p.add_argument("--topic", required=True, help="the sensor_msgs/PointCloud2 topic, e.g. /velodyne_points")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--url", help="a running calidet service, e.g. http://127.0.0.1:8000")
    where.add_argument("--bundle", type=Path, help="detect in this process with this model bundle")
    p.add_argument("--out", type=Path, required=True, help="JSON lines to write (one per message)")
    p.add_argument(
        "--score-threshold", type=probability, default=None, help="minimum calibrated score (service default)"
    )
    p.add_argument("--levels", default=None, help="interval levels, comma-separated (default 0.68,0.95)")
    p.add_argument("--token", default=None, help="bearer token sent to --url (not needed to detect)")
    p.add_argument(
        "--state-dir", type=Path, default=None, help="--bundle: calibrator store (default: a fresh one)"
    )
    p.add_argument(
        "--max-points", type=positive_int, default=None, help="refuse messages of more points (no limit)"
    )
    p.add_argument(
        "--timeout", type=seconds, default=30.0, help="--url: seconds to wait for each answer (default 30)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_detect_bag)
