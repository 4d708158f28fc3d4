"""What the service tests share: the admin token ServiceProcess starts with, and a recalibration request
built from simulated frames (JSON labels, or KITTI label_2 + calib files)."""

from __future__ import annotations

import json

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
