"""/v1/detect's answers in the field's formats (``?output=``), built from the calidet frames the Engine
returns (the default answer is left as it is):

- ``kitti``: KITTI result lines (``Car -1 -1 alpha left top right bottom h w l x y z ry score``) in the
  rectified camera frame of the frame's calib file (multipart ``calib``, one per frame) or, without one,
  of a KITTI-like camera (:func:`detector.sim.camera.synthetic_calib`).
- ``nuscenes``: the nuScenes detection-submission document, boxes in the LIDAR_TOP axes (x right,
  y forward, z up; a nuScenes scan sent with ``format=nuscenes`` or as ``.pcd.bin`` comes back in its own
  frame): translation, size (w, l, h), rotation (w, x, y, z), ``car``, the calibrated score.
- ``ros``: a ``vision_msgs/Detection3DArray`` as JSON (ROS 2 field names), each hypothesis with a 6 x 6
  pose covariance (x, y, z, roll, pitch, yaw; row-major): the (x, y, yaw) block of the detection's joint
  ``covariance`` (calibrators.covariance: calibrated variances by the delta method and calibrated
  correlations); z, roll and pitch are not estimated by this bird's-eye-view detector and carry
  :data:`UNKNOWN_VARIANCE`."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from detector.kitti import KittiCalib, detections_to_objects

OUTPUT_FORMATS = ("calidet", "kitti", "nuscenes", "ros")
UNKNOWN_VARIANCE = 1e6  # z, roll, pitch: fixed by the detector, not estimated
NUSCENES_META = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}


def _boxes(detections: list[dict[str, Any]]) -> np.ndarray:
    return np.array(
        [[d["box"][k] for k in ("x", "y", "z", "l", "w", "h", "yaw")] for d in detections], np.float64
    ).reshape(-1, 7)


def kitti_lines(detections: list[dict[str, Any]], calib: KittiCalib) -> str:
    """One frame's KITTI result file (empty when nothing was detected)."""
    scores = np.array([d["score"] for d in detections], np.float64)
    objs = detections_to_objects(_boxes(detections), scores, calib)
    return "".join(o.to_line() + "\n" for o in objs)


def nuscenes_boxes(detections: list[dict[str, Any]], sample_token: str) -> list[dict[str, Any]]:
    """One sample's nuScenes detection boxes: KITTI LiDAR axes (x forward, y left) turned into
    LIDAR_TOP's (x right, y forward): x_n = -y, y_n = x, yaw_n = yaw + pi/2."""
    out = []
    for d in detections:
        b = d["box"]
        yaw = math.remainder(b["yaw"] + math.pi / 2, 2 * math.pi)
        out.append(
            {
                "sample_token": sample_token,
                "translation": [round(-b["y"], 4), round(b["x"], 4), round(b["z"], 4)],
                "size": [b["w"], b["l"], b["h"]],
                "rotation": [round(math.cos(yaw / 2), 6), 0.0, 0.0, round(math.sin(yaw / 2), 6)],
                "velocity": [0.0, 0.0],  # not estimated from one scan
                "detection_name": "car",
                "detection_score": d["score"],
                "attribute_name": "",
            }
        )
    return out


def nuscenes_document(frames: list[tuple[str, list[dict[str, Any]]]]) -> dict[str, Any]:
    return {"meta": NUSCENES_META, "results": {tok: nuscenes_boxes(dets, tok) for tok, dets in frames}}


def pose_covariance(detections: list[dict[str, Any]]) -> np.ndarray:
    """(K, 36) row-major 6 x 6 covariances over x, y, z, roll, pitch, yaw: the (x, y, yaw) block of each
    detection's joint ``covariance`` (calibrated variances and correlations, yaw given the heading);
    z, roll and pitch :data:`UNKNOWN_VARIANCE`."""
    k = len(detections)
    cov = np.zeros((k, 6, 6))
    if k == 0:
        return cov.reshape(0, 36)
    joint = np.array([d["covariance"] for d in detections], np.float64).reshape(k, 5, 5)
    src, dst = np.array([0, 1, 4]), np.array([0, 1, 5])  # x, y, yaw of (x, y, l, w, yaw)
    cov[:, dst[:, None], dst[None, :]] = joint[:, src[:, None], src[None, :]]
    cov[:, 2, 2] = cov[:, 3, 3] = cov[:, 4, 4] = UNKNOWN_VARIANCE
    return np.where(np.isfinite(cov), cov, UNKNOWN_VARIANCE).reshape(k, 36)


def ros_detection_array(detections: list[dict[str, Any]], header: dict[str, Any]) -> dict[str, Any]:
    """A vision_msgs/Detection3DArray (ROS 2 vision_msgs >= 4) as a JSON object."""
    cov = pose_covariance(detections)
    out = []
    for i, d in enumerate(detections):
        b = d["box"]
        pose = {
            "position": {"x": b["x"], "y": b["y"], "z": b["z"]},
            "orientation": {
                "x": 0.0,
                "y": 0.0,
                "z": round(math.sin(b["yaw"] / 2), 6),
                "w": round(math.cos(b["yaw"] / 2), 6),
            },
        }
        out.append(
            {
                "header": header,
                "results": [
                    {
                        "hypothesis": {"class_id": "car", "score": d["score"]},
                        "pose": {"pose": pose, "covariance": [float(f"{v:.8g}") for v in cov[i]]},
                    }
                ],
                "bbox": {"center": pose, "size": {"x": b["l"], "y": b["w"], "z": b["h"]}},
                "id": str(i),
            }
        )
    return {"header": header, "detections": out}


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def ros_header(given: dict[str, Any] | None, frame_id: str | None) -> dict[str, Any]:
    """The std_msgs/Header of a ROS answer: the PointCloud2's own (when one was sent), else stamp 0 and
    ``frame_id`` (default ``lidar``)."""
    stamp = {"sec": 0, "nanosec": 0}
    fid = frame_id or "lidar"
    if given:
        s = given.get("stamp")
        if isinstance(s, dict):
            sec, ns = s.get("sec", s.get("secs", 0)), s.get("nanosec", s.get("nsecs", 0))
            # builtin_interfaces/Time: int32 sec, uint32 nanosec below 1e9; anything else is not a stamp
            if _int(sec) and _int(ns) and -(2**31) <= sec < 2**31 and 0 <= ns < 1_000_000_000:
                stamp = {"sec": sec, "nanosec": ns}
        if frame_id is None and isinstance(given.get("frame_id"), str):
            fid = given["frame_id"]
    return {"stamp": stamp, "frame_id": fid}
