"""Request bodies -> point clouds and labels, every problem a 4xx naming it."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from fastapi import Request
from pydantic import BaseModel, Field, ValidationError, field_validator
from starlette.datastructures import UploadFile

from calibrators.regression import interval_quantiles
from detector.errors import DataFormatError
from detector.kitti import camera_to_lidar_boxes, parse_calib, parse_labels
from detector.pointio import parse_points_file, parse_raw

from .errors import APIError, bad_request

RAW_FORMATS = ("kitti", "nuscenes", "xyz")


def _check_cloud(points: np.ndarray, where: str, max_points: int) -> np.ndarray:
    if len(points) > max_points:
        raise APIError(413, "too_many_points", f"{where}: {len(points)} points, the limit is {max_points}")
    return points


async def read_frames(
    request: Request, fmt: str | None, max_points: int, max_frames: int, field: str | None = None
) -> tuple[list[str], list[np.ndarray], Any]:
    """Frames of a detect or recalibrate request, plus the parsed form (multipart) or None."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype in ("application/octet-stream", "application/x-binary"):
        if fmt is not None and fmt not in RAW_FORMATS:
            raise bad_request(f"unknown format {fmt!r}: expected one of {', '.join(RAW_FORMATS)}")
        body = await request.body()
        pts = parse_raw(body, fmt or "kitti", "body")
        return ["body"], [_check_cloud(pts, "body", max_points)], None
    if ctype == "multipart/form-data":
        try:
            form = await request.form(max_files=max_frames * 3 + 4, max_fields=64)
        except Exception as exc:  # noqa: BLE001 - starlette raises several kinds on broken multipart
            raise bad_request(f"malformed multipart body ({exc})") from None
        uploads = [
            (k, v)
            for k, v in form.multi_items()
            if isinstance(v, UploadFile) and (k == field if field else k in ("file", "files", "frames"))
        ]
        if not uploads:
            raise bad_request("multipart body holds no point file (use the field 'file', one per frame)")
        if len(uploads) > max_frames:
            raise APIError(413, "too_many_frames", f"{len(uploads)} frames, the limit is {max_frames}")
        names, clouds = [], []
        for _, up in uploads:
            data = await up.read()
            name = up.filename or "upload"
            if fmt is not None and not any(name.lower().endswith(e) for e in (".bin", ".pcd", ".npy")):
                if fmt not in RAW_FORMATS:
                    raise bad_request(f"unknown format {fmt!r}: expected one of {', '.join(RAW_FORMATS)}")
                pts = parse_raw(data, fmt, name)
            else:
                pts = parse_points_file(data, name)
            names.append(name)
            clouds.append(_check_cloud(pts, name, max_points))
        return names, clouds, form
    if not ctype:
        raise APIError(
            415,
            "unsupported_media_type",
            "missing Content-Type: send application/octet-stream or multipart/form-data",
        )
    raise APIError(
        415,
        "unsupported_media_type",
        f"Content-Type {ctype!r} is not accepted: send application/octet-stream or multipart/form-data",
    )


def parse_levels(levels: str | None) -> tuple[float, ...]:
    if levels is None or levels == "":
        return (0.68, 0.95)
    try:
        vals = tuple(float(v) for v in levels.split(","))
    except ValueError:
        raise bad_request(f"levels must be comma-separated numbers, got {levels!r}") from None
    if not vals or len(vals) > 8 or any(not (0 < v < 1) or math.isnan(v) for v in vals):
        raise bad_request("levels must be 1 to 8 numbers strictly between 0 and 1")
    for v in vals:
        try:
            interval_quantiles(v)
        except ValueError as exc:
            raise bad_request(f"levels: {exc}") from None
    return vals


class LabelBox(BaseModel):
    cls: str = Field("Car", alias="class")
    box: list[float] = Field(
        ..., min_length=7, max_length=7, description="[x, y, z, l, w, h, yaw], LiDAR frame"
    )

    @field_validator("box")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("box values must be finite")
        if min(v[3:6]) <= 0:
            raise ValueError("l, w, h must be positive")
        return v


class FrameLabels(BaseModel):
    boxes: list[LabelBox] = Field(default_factory=list, max_length=500)


class LabelsDocument(BaseModel):
    frames: list[FrameLabels]


def labels_from_json(text: str, n_frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """JSON labels ``{"frames": [{"boxes": [{"class": "Car", "box": [...]}]}]}`` -> (boxes, ignore) per frame.

    Cars count, Vans are ignored (neither true nor false positives), other classes are dropped."""
    try:
        doc = LabelsDocument.model_validate(json.loads(text))
    except json.JSONDecodeError as exc:
        raise APIError(422, "invalid_labels", f"labels are not valid JSON ({exc})") from None
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:5])
        raise APIError(422, "invalid_labels", f"labels do not match the schema: {msgs}") from None
    if len(doc.frames) != n_frames:
        raise APIError(
            422, "labels_mismatch", f"labels describe {len(doc.frames)} frames but {n_frames} were sent"
        )
    out = []
    for fr in doc.frames:
        keep = [b for b in fr.boxes if b.cls in ("Car", "Van")]
        boxes = np.array([b.box for b in keep], dtype=np.float64).reshape(-1, 7)
        out.append((boxes, np.array([b.cls == "Van" for b in keep], dtype=bool)))
    return out


def labels_from_kitti(
    labels: list[str], calibs: list[str], n_frames: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    if len(labels) != n_frames or len(calibs) != n_frames:
        raise APIError(
            422,
            "labels_mismatch",
            f"{n_frames} frames need as many label_2 and calib files; got {len(labels)} and {len(calibs)}",
        )
    out = []
    for i, (lt, ct) in enumerate(zip(labels, calibs, strict=True)):
        try:
            objs = parse_labels(lt, f"label_2 #{i}")
            calib = parse_calib(ct, f"calib #{i}")
        except DataFormatError as exc:
            raise APIError(422, "invalid_labels", str(exc)) from None
        boxes = camera_to_lidar_boxes(objs, calib)
        keep = [k for k, o in enumerate(objs) if o.type in ("Car", "Van")]
        out.append((boxes[keep].reshape(-1, 7), np.array([objs[k].type == "Van" for k in keep], dtype=bool)))
    return out
