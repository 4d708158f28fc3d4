"""Request bodies -> point clouds and labels, every problem a 4xx naming it.

A request is read in two steps: :func:`receive_frames` waits for the complete body (nothing else; the
detect route admits a request only after it), then :func:`parse_frames` parses it in a worker thread,
checking the point limit before each frame is decoded. Labels are size-checked before they are read and
parsed off the event loop (:func:`read_labels`)."""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pydantic_core
from fastapi import Request
from pydantic import BaseModel, Field, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.requests import ClientDisconnect

from calibrators.regression import interval_quantiles
from detector.errors import DataFormatError, PointLimitExceeded
from detector.evaluation import FrameGT, calibration_gt, calibration_gt_by_class, label_region
from detector.kitti import KittiCalib, camera_to_lidar_boxes, parse_calib, parse_labels
from detector.pointio import RAW_FORMATS, parse_pointcloud2, parse_points_file, parse_raw

from .body_limit import BodyError
from .errors import APIError, bad_request
from .jsonbudget import JSON_OVERHEAD_VALUES, json_budget_problem
from .schemas import PointCloud2Body
from .settings import Settings

DEFAULT_MAX_LABELS_BYTES = int(Settings.model_fields["max_labels_mb"].default * 1024 * 1024)


def _check_cloud(points: np.ndarray, where: str, max_points: int) -> np.ndarray:
    if len(points) > max_points:
        raise APIError(413, "too_many_points", f"{where}: {len(points)} points, the limit is {max_points}")
    return points


@dataclass
class ReceivedFrames:
    """A request body that has arrived whole: the raw body, or the multipart form and its point files."""

    fmt: str | None
    body: bytes | None = None
    uploads: list[UploadFile] = field(default_factory=list)
    form: FormData | None = None
    max_bytes: int | None = None  # what a compressed frame may decode to (the body limit)
    ros_headers: list[dict[str, Any] | None] = field(
        default_factory=list
    )  # of PointCloud2 bodies, once parsed


def media_type(request: Request) -> str:
    """The request's Content-Type without its parameters, lower-cased ("" when absent)."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def receive_frames(
    request: Request, fmt: str | None, max_frames: int, field: str | None = None
) -> ReceivedFrames:
    """Wait for the whole body of a detect or recalibrate request and check its shape (content type,
    format, frame count); no point is parsed here."""
    ctype = media_type(request)
    encoding = request.headers.get("content-encoding", "").strip().lower()
    if encoding not in ("", "identity"):  # read as it came, a compressed body would pass for points
        raise APIError(
            415,
            "unsupported_media_type",
            f"Content-Encoding {encoding!r} is not accepted here: send the body uncompressed (a PCD may "
            "be binary_compressed; /v2/models/calidet/infer takes gzip and deflate)",
        )
    settings = getattr(request.app.state, "settings", None)
    max_bytes = settings.max_body_bytes if settings is not None else None
    labels_bytes = settings.max_labels_bytes if settings is not None else DEFAULT_MAX_LABELS_BYTES
    if fmt == POINTCLOUD2 or ctype == "application/json":
        if fmt != POINTCLOUD2 or ctype != "application/json":
            raise APIError(
                415,
                "unsupported_media_type",
                "a PointCloud2 body is JSON: send ?format=pointcloud2 with Content-Type application/json",
            )
        return ReceivedFrames(fmt, body=await request.body(), max_bytes=max_bytes)
    if ctype in ("application/octet-stream", "application/x-binary"):
        if fmt is not None and fmt not in RAW_FORMATS:
            raise bad_request(
                f"unknown format {fmt!r}: expected one of {', '.join(RAW_FORMATS)} for a raw body "
                f"(or {POINTCLOUD2} with Content-Type application/json)"
            )
        return ReceivedFrames(fmt or "kitti", body=await request.body(), max_bytes=max_bytes)
    if ctype == "multipart/form-data":
        # a text part (JSON labels sent as a field) may be as large as the labels limit, not Starlette's
        # 1 MB default; a larger one is refused as labels too large (413), before it is held in memory
        part = max(labels_bytes, 1 << 20) + 1
        try:
            form = await request.form(max_files=max_frames * 3 + 4, max_fields=64, max_part_size=part)
        except (BodyError, ClientDisconnect):
            raise  # 413 / 408 (service.body_limit), a client gone: not a malformed body
        except Exception as exc:  # noqa: BLE001 - starlette raises several kinds on broken multipart
            why = str(getattr(exc, "detail", "") or exc)  # MultiPartException, or it as an HTTPException
            if "exceeded maximum size" in why:  # a text part over max_part_size
                raise APIError(
                    413,
                    "labels_too_large",
                    f"a form field exceeds {labels_bytes} bytes, the labels limit (CALIDET_MAX_LABELS_MB)",
                ) from None
            if "Too many files" in why:  # far past the frame limit: refused before the parts are read
                raise APIError(
                    413,
                    "too_many_frames",
                    f"more than {max_frames * 3 + 4} file parts; the frame limit is {max_frames}",
                ) from None
            raise bad_request(f"malformed multipart body ({exc})") from None
        uploads = [
            v
            for k, v in form.multi_items()
            if isinstance(v, UploadFile) and (k == field if field else k in ("file", "files", "frames"))
        ]
        if not uploads:
            names = (field,) if field else ("file", "files", "frames")
            texts = [k for k in form.keys() if k in names]
            if texts:
                raise bad_request(
                    f"the field {texts[0]!r} came as a text field: send each frame as a file part "
                    "(a filename in its Content-Disposition)"
                )
            raise bad_request(
                f"multipart body holds no point file (use the field {names[0]!r}, one per frame; a body "
                "cut short, or without its closing boundary, holds none)"
            )
        if len(uploads) > max_frames:
            raise APIError(413, "too_many_frames", f"{len(uploads)} frames, the limit is {max_frames}")
        return ReceivedFrames(fmt, uploads=uploads, form=form, max_bytes=max_bytes)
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


POINTCLOUD2 = "pointcloud2"
PC2_LIST_BYTES_PER_POINT = (
    32  # a PointCloud2 data list: this many bytes per point of the limit (XYZIR padded)
)


def _b64decode(text: str) -> bytes:
    """Strict base64, but for line breaks and spaces (MIME's 76-column lines: Python's encodebytes)."""
    try:
        return base64.b64decode(text, validate=True)
    except ValueError:  # binascii.Error, or a str with non-ASCII characters
        if not any(c in text for c in " \t\r\n"):
            raise
        return base64.b64decode("".join(text.split()), validate=True)


def parse_pointcloud2_json(
    body: bytes, where: str, max_points: int
) -> tuple[np.ndarray, dict[str, Any] | None]:
    """A :class:`~service.schemas.PointCloud2Body` (rosbridge's JSON of a sensor_msgs/PointCloud2, data
    in base64) -> points and its header; width x height is checked against ``max_points`` before the
    data is decoded. ``data`` may be a list of byte values too, up to ``max_points`` 32-byte points of
    them (each value is a Python object while it is parsed); larger clouds come as base64."""
    budget = max_points * PC2_LIST_BYTES_PER_POINT + JSON_OVERHEAD_VALUES
    problem = json_budget_problem(body, budget, JSON_OVERHEAD_VALUES)
    if problem is not None:
        raise APIError(
            413,
            "json_too_large",
            f"{where}: {problem} (a PointCloud2 envelope with a data list of at most {max_points} x "
            f"{PC2_LIST_BYTES_PER_POINT} bytes needs no more): send data as a base64 string",
        )
    try:
        msg = PointCloud2Body.model_validate_json(body)
    except ValidationError as exc:
        msgs = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors()[:5]
        )
        raise APIError(422, "invalid_point_cloud", f"{where}: not a PointCloud2 envelope ({msgs})") from None
    if msg.width * msg.height > max_points:
        raise PointLimitExceeded(where, msg.width * msg.height, max_points)
    if isinstance(msg.data, str):
        try:
            data = _b64decode(msg.data)
        except ValueError as exc:  # binascii.Error, or non-ASCII text
            raise APIError(422, "invalid_point_cloud", f"{where}: data is not base64 ({exc})") from None
    else:
        data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    pts = parse_pointcloud2(
        [f.model_dump() for f in msg.fields],
        data,
        msg.width,
        msg.height,
        msg.point_step,
        msg.row_step,
        msg.is_bigendian,
        where,
        max_points,
    )
    return pts, msg.header


def parse_frames(got: ReceivedFrames, max_points: int) -> tuple[list[str], list[np.ndarray]]:
    """The point clouds of a received body (blocking: run it in a worker thread). Each frame is read and
    decoded one at a time, and refused with 413 as soon as its header or size says more than
    ``max_points`` points."""
    try:
        if got.body is not None and got.fmt == POINTCLOUD2:
            pts, header = parse_pointcloud2_json(got.body, "body", max_points)
            got.ros_headers = [header]
            return ["body"], [_check_cloud(pts, "body", max_points)]
        if got.body is not None:
            pts = parse_raw(got.body, got.fmt or "kitti", "body", max_points)
            return ["body"], [_check_cloud(pts, "body", max_points)]
        names, clouds = [], []
        for up in got.uploads:
            up.file.seek(0)
            data = up.file.read()
            name = up.filename or "upload"
            if got.fmt is not None and not any(name.lower().endswith(e) for e in (".bin", ".pcd", ".npy")):
                if got.fmt not in RAW_FORMATS:
                    raise bad_request(f"unknown format {got.fmt!r}: expected one of {', '.join(RAW_FORMATS)}")
                pts = parse_raw(data, got.fmt, name, max_points)
            else:
                pts = parse_points_file(data, name, max_points, got.max_bytes)
            del data
            names.append(name)
            clouds.append(_check_cloud(pts, name, max_points))
        return names, clouds
    except PointLimitExceeded as exc:
        raise APIError(413, "too_many_points", str(exc)) from None


def read_calibs(form: FormData | None, n_frames: int, max_bytes: int) -> list[KittiCalib] | None:
    """The KITTI ``calib`` files of a detect form (one per frame, in order), or None when there are none
    (blocking: run it in a worker thread)."""
    items = form.getlist("calib") if form is not None else []
    if not items:
        return None
    if len(items) != n_frames:
        raise APIError(422, "invalid_calib", f"{n_frames} frames need as many calib files; got {len(items)}")
    out = []
    for i, text in enumerate(_part_texts(items, max_bytes, "invalid_calib", "calib files")):
        try:
            out.append(parse_calib(text, f"calib #{i}"))
        except DataFormatError as exc:
            raise APIError(422, "invalid_calib", str(exc)) from None
    return out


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
    # answers name each interval by its level to 6 significant digits (f"{p:g}"): two levels must not
    # share a name, and none may read as 0 or 1
    keys = [f"{v:g}" for v in vals]
    if len(set(keys)) != len(keys) or {"0", "1"} & set(keys):
        raise bad_request(
            f"levels {levels!r}: each must differ from the others, and from 0 and 1, within 6 significant "
            f"digits (they read {', '.join(keys)})"
        )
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


def _labels_too_large(size: int, max_bytes: int) -> APIError:
    return APIError(
        413, "labels_too_large", f"labels of {size} bytes, the limit is {max_bytes} (CALIDET_MAX_LABELS_MB)"
    )


def labels_from_json(text: str, n_frames: int, max_bytes: int = DEFAULT_MAX_LABELS_BYTES) -> list[FrameGT]:
    """JSON labels ``{"frames": [{"boxes": [{"class": "Car", "box": [...]}]}]}`` -> (boxes, ignore, None)
    per frame (LiDAR-frame boxes: taken as labelling the whole scan).

    Cars count; Vans and DontCare boxes (a car too small or sparse to label, given with its 3D box) are
    ignored (a detection matching one at the IoU rule is neither true nor false positive); other classes
    are dropped. A document
    over ``max_bytes`` is refused before parsing (413); the parser (pydantic's, in Rust) refuses nesting
    deeper than a few hundred levels; the frame count is compared before the frames are validated, so a
    document of millions of frames costs one parse, not millions of models."""
    size = len(text.encode("utf-8"))
    if size > max_bytes:
        raise _labels_too_large(size, max_bytes)
    try:
        raw = pydantic_core.from_json(text)
    except ValueError as exc:
        why = "nest too deeply" if "recursion limit" in str(exc) else "are not valid JSON"
        raise APIError(422, "invalid_labels", f"labels {why} ({exc})") from None
    frames = raw.get("frames") if isinstance(raw, dict) else None
    if isinstance(frames, list) and len(frames) != n_frames:
        raise APIError(
            422, "labels_mismatch", f"labels describe {len(frames)} frames but {n_frames} were sent"
        )
    try:
        doc = LabelsDocument.model_validate(raw)
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:5])
        raise APIError(422, "invalid_labels", f"labels do not match the schema: {msgs}") from None
    out = []
    for fr in doc.frames:
        boxes = np.array([b.box for b in fr.boxes], dtype=np.float64).reshape(-1, 7)
        out.append((*calibration_gt_by_class([b.cls for b in fr.boxes], boxes), None))
    return out


def labels_from_kitti(
    labels: list[str],
    calibs: list[str],
    n_frames: int,
    max_bytes: int = DEFAULT_MAX_LABELS_BYTES,
    region: str = "auto",
) -> list[FrameGT]:
    """KITTI label_2 + calib files -> (boxes, ignore, calib) per frame; the calib is kept when the labels
    cover only the camera image (``region`` camera, or auto deciding so: :func:`label_region`), else
    None (labelled 360 deg)."""
    if len(labels) != n_frames or len(calibs) != n_frames:
        raise APIError(
            422,
            "labels_mismatch",
            f"{n_frames} frames need as many label_2 and calib files; got {len(labels)} and {len(calibs)}",
        )
    size = sum(len(t.encode("utf-8")) for t in [*labels, *calibs])
    if size > max_bytes:
        raise _labels_too_large(size, max_bytes)
    parsed = []
    for i, (lt, ct) in enumerate(zip(labels, calibs, strict=True)):
        try:
            objs = parse_labels(lt, f"label_2 #{i}")
        except DataFormatError as exc:
            raise APIError(422, "invalid_labels", str(exc)) from None
        try:
            parsed.append((objs, parse_calib(ct, f"calib #{i}")))
        except DataFormatError as exc:  # as /v1/detect names a broken calib file
            raise APIError(422, "invalid_calib", str(exc)) from None
    camera = label_region(region, (objs for objs, _ in parsed)) == "camera"
    return [
        (*calibration_gt(objs, camera_to_lidar_boxes(objs, calib)), calib if camera else None)
        for objs, calib in parsed
    ]


def _parts_size(items: list[Any]) -> int:
    """Bytes of form parts (uploads by their size, text fields UTF-8 encoded), none read."""
    return sum(it.size or 0 if isinstance(it, UploadFile) else len(str(it).encode("utf-8")) for it in items)


def _part_texts(
    items: list[Any], max_bytes: int, error: str = "invalid_labels", what: str = "label files"
) -> list[str]:
    """The text of form parts (uploads or fields), their sizes checked against ``max_bytes`` together
    before any is read (blocking: run it in a worker thread); ``error`` and ``what`` name a part that is
    not UTF-8."""
    size = _parts_size(items)
    if size > max_bytes:
        raise _labels_too_large(size, max_bytes)
    out = []
    for it in items:
        if isinstance(it, UploadFile):
            it.file.seek(0)
            raw = it.file.read(max_bytes + 1)
        else:
            raw = str(it).encode()
        try:
            out.append(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise APIError(422, error, f"{what} must be UTF-8 text") from None
    return out


def _labels_of_form(form: FormData, n_frames: int, max_bytes: int, region: str = "auto") -> list[FrameGT]:
    if form.get("labels") is not None:
        if region == "camera":
            raise APIError(
                422, "invalid_labels", "label_region camera needs label_2 + calib files, not JSON labels"
            )
        (text,) = _part_texts([form.get("labels")], max_bytes)
        return labels_from_json(text, n_frames, max_bytes)
    if form.getlist("label_2"):
        label_2, calib = form.getlist("label_2"), form.getlist("calib")
        check_labels_size(form, max_bytes)  # the label_2 and calib parts together
        label_texts = _part_texts(label_2, max_bytes)
        calib_texts = _part_texts(calib, max_bytes, "invalid_calib", "calib files")
        return labels_from_kitti(label_texts, calib_texts, n_frames, max_bytes, region)
    raise APIError(422, "invalid_labels", "send labels (JSON) or label_2 + calib files with the frames")


def check_labels_size(form: FormData, max_bytes: int) -> None:
    """413 where the form's label parts (JSON ``labels``, or ``label_2`` + ``calib`` together) exceed
    ``max_bytes``, by their sizes alone: before any frame or label is parsed."""
    parts = (
        [form.get("labels")]
        if form.get("labels") is not None
        else [*form.getlist("label_2"), *form.getlist("calib")]
    )
    size = _parts_size(parts)
    if size > max_bytes:
        raise _labels_too_large(size, max_bytes)


async def read_labels(form: FormData, n_frames: int, max_bytes: int, region: str = "auto") -> list[FrameGT]:
    """The labels of a /v1/recalibrate form, JSON ``labels`` or KITTI ``label_2`` + ``calib`` files:
    sizes checked before the parts are read (413 over ``max_bytes``), read and parsed in a worker thread."""
    return await run_in_threadpool(_labels_of_form, form, n_frames, max_bytes, region)
