"""What the service tests share: the admin token ServiceProcess starts with, and a recalibration request
built from simulated frames (JSON labels, or KITTI label_2 + calib files)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
from collections.abc import Iterator

import httpx

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def recal_payload(frames, kitti_labels: bool = False):
    files = [("frames", (f"{i:06d}.bin", f.scan.points.tobytes())) for i, f in enumerate(frames)]
    if kitti_labels:
        files += [
            ("label_2", (f"{i}.txt", "".join(o.to_line() + "\n" for o in f.labels).encode()))
            for i, f in enumerate(frames)
        ]
        files += [("calib", (f"{i}.txt", f.calib.to_text().encode())) for i, f in enumerate(frames)]
        return files, None
    labels = {
        "frames": [
            {"boxes": [{"class": o.type, "box": b.tolist()} for o, b in zip(f.labels, f.boxes, strict=True)]}
            for f in frames
        ]
    }
    return files, json.dumps(labels)


def recalibrate(svc, frames, data=None, kitti_labels=False, headers=AUTH):
    files, labels = recal_payload(frames, kitti_labels)
    form = dict(data or {})
    if labels is not None:
        form["labels"] = labels
    return httpx.post(svc.url + "/v1/recalibrate", files=files, data=form, headers=headers, timeout=300)


# -- ROS sensor_msgs/PointCloud2 records built by hand (the layouts drivers write) ---------------------------
FLOAT32, FLOAT64, UINT16 = 7, 8, 4


def pointcloud2_record(points, layout: str = "velodyne") -> tuple[list[dict], bytes, int, bool]:
    """(fields, data, point_step, is_bigendian) of a PointCloud2 holding ``points`` (N, 4) as ``layout``:
    velodyne (x y z, 4 pad bytes, intensity, ring u16, 32-byte points), reversed64 (intensity first, then
    z y x as float64), xyz (no intensity), bigendian (x y z intensity float32, big-endian)."""
    import numpy as np

    n = len(points)
    if layout == "velodyne":
        dt = np.dtype(
            {"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4"] * 4 + ["<u2"], "offsets": [0, 4, 8, 16, 20], "itemsize": 32}
        )  # fmt: skip
        fields = [
            {"name": "x", "offset": 0, "datatype": FLOAT32, "count": 1},
            {"name": "y", "offset": 4, "datatype": FLOAT32, "count": 1},
            {"name": "z", "offset": 8, "datatype": FLOAT32, "count": 1},
            {"name": "intensity", "offset": 16, "datatype": FLOAT32, "count": 1},
            {"name": "ring", "offset": 20, "datatype": UINT16, "count": 1},
        ]
        cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], "intensity": points[:, 3], "ring": 7}
        big = False
    elif layout == "reversed64":
        dt = np.dtype([("intensity", "<f4"), ("z", "<f8"), ("y", "<f8"), ("x", "<f8")])
        fields = [
            {"name": "intensity", "offset": 0, "datatype": FLOAT32, "count": 1},
            {"name": "z", "offset": 4, "datatype": FLOAT64, "count": 1},
            {"name": "y", "offset": 12, "datatype": FLOAT64, "count": 1},
            {"name": "x", "offset": 20, "datatype": FLOAT64, "count": 1},
        ]
        cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], "intensity": points[:, 3]}
        big = False
    elif layout == "xyz":
        dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
        fields = [{"name": c, "offset": 4 * i, "datatype": FLOAT32, "count": 1} for i, c in enumerate("xyz")]
        cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
        big = False
    elif layout == "bigendian":
        dt = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("intensity", ">f4")])
        fields = [
            {"name": c, "offset": 4 * i, "datatype": FLOAT32, "count": 1}
            for i, c in enumerate(["x", "y", "z", "intensity"])
        ]
        cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], "intensity": points[:, 3]}
        big = True
    else:
        raise ValueError(layout)
    rec = np.zeros(n, dt)
    for name, values in cols.items():
        rec[name] = values
    return fields, rec.tobytes(), dt.itemsize, big


def pointcloud2_json(points, layout: str = "velodyne", frame_id: str = "velodyne") -> dict:
    """The rosbridge JSON of a PointCloud2 (``?format=pointcloud2``): layout fields, data in base64."""
    import base64

    fields, data, step, big = pointcloud2_record(points, layout)
    return {
        "header": {"stamp": {"sec": 1, "nanosec": 500}, "frame_id": frame_id},
        "height": 1,
        "width": len(points),
        "fields": fields,
        "is_bigendian": big,
        "point_step": step,
        "row_step": step * len(points),
        "data": base64.b64encode(data).decode(),
        "is_dense": True,
    }


@contextlib.contextmanager
def silent_peer() -> Iterator[str]:
    """The URL of a TCP server on 127.0.0.1 that accepts connections, reads what is sent and never
    answers: a hung service, as a client sees it."""
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()
    held: list[socket.socket] = []

    def serve() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
                conn.setblocking(False)
                held.append(conn)  # kept open, never answered
            except TimeoutError:
                pass
            for c in held:
                with contextlib.suppress(OSError):
                    while c.recv(1 << 16):
                        pass

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        th.join()
        for c in held:
            c.close()
        server.close()
