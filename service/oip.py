"""The Open Inference Protocol (KServe v2, REST) as calidet speaks it: an infer request's points tensor
in, the detections of :class:`service.engine.Engine` out as tensors. JSON tensor data and the binary
tensor data extension (what ``tritonclient`` sends by default) both work, either way round.

One input, ``points``: FP32 ``[N, 4]`` (KITTI x y z reflectance) or ``[N, 5]`` (nuScenes LIDAR_TOP x y z
intensity ring, turned into the KITTI frame as ``?format=nuscenes`` does). Request parameters
``score_threshold``, ``levels`` (``"0.68,0.95"`` or a list), ``calibrated`` and ``binary_data_output``.
Outputs (K detections, L levels), all FP32: :data:`OUTPUTS`. The point limit is checked from the
declared shape before any tensor data is decoded."""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import pydantic_core

from detector.codec import REGRESSORS
from detector.errors import PointLimitExceeded
from detector.pointio import MAX_FLOATS_PER_POINT, parse_raw

from .jsonbudget import JSON_OVERHEAD_VALUES, json_budget_problem

MODEL_NAME = "calidet"
MODEL_VERSION = "1"
INPUT_NAME = "points"
INTERVAL_VARIABLES = ("x", "y", "l", "w")
BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")

# name -> (shape with -1 for K / L, what it holds)
OUTPUTS: dict[str, tuple[list[int], str]] = {
    "boxes": ([-1, 7], "x, y, z, l, w, h, yaw in the KITTI LiDAR frame (metres, radians)"),
    "scores": ([-1], "calibrated probability that the box is a correct detection"),
    "raw_scores": ([-1], "the network's score"),
    "variances": ([-1, 6], f"calibrated variances of the encoding ({', '.join(REGRESSORS)})"),
    "raw_variances": ([-1, 6], "the network's variances, same order"),
    "flip_probability": ([-1], "calibrated probability that the heading is more than pi/2 off"),
    "intervals": ([-1, -1, 4, 2], "per level: [lower, upper] of x, y, l, w (metres)"),
    "yaw_half_width": ([-1, -1], "per level: the yaw interval is yaw +- this (radians)"),
    "covariance": ([-1, 5, 5], "joint covariance of the errors of x, y, l, w, yaw (m^2, m rad, rad^2)"),
    "levels": ([-1], "the interval levels, in the order of the intervals' second axis"),
}


class ProtocolError(Exception):
    """An infer request the protocol (or this model) cannot take; ``status`` is the HTTP code."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class InferRequest:
    id: str | None
    points: np.ndarray  # (N, 4) float32, KITTI frame
    parameters: dict[str, Any]
    outputs: list[str]  # the output names to answer, in order
    binary: dict[str, bool]  # output name -> binary tensor data


MAX_GZIP_MEMBERS = 64  # a client writes one; concatenated files make a few
_INFLATE_PIECE = 1 << 16


def decode_body(body: bytes, encoding: str | None, max_bytes: int) -> bytes:
    """The request body with its ``Content-Encoding`` (gzip, deflate) undone, refused past
    ``max_bytes`` decompressed (a compressed body may not expand past the body limit)."""
    enc = (encoding or "identity").strip().lower()
    if enc == "identity":
        return body
    if enc not in ("gzip", "deflate"):
        raise ProtocolError(f"Content-Encoding {enc!r} is not supported (gzip, deflate or none)", 415)
    # gzip may hold several members one after the other (RFC 1952), read in turn; a deflate body is one
    # zlib stream. Bytes after the last stream (but NUL padding, as gzip(1) allows) or a stream cut short
    # are refused, not passed over. The body is fed in pieces: zlib copies what follows a stream's end
    # into unused_data, which with the whole rest of the body was quadratic in the member count.
    view, pos, size, members = memoryview(body), 0, 0, 0
    parts: list[bytes] = []
    while True:
        members += 1
        if members > MAX_GZIP_MEMBERS:
            raise ProtocolError(f"the {enc} body holds more than {MAX_GZIP_MEMBERS} members")
        d = zlib.decompressobj(31 if enc == "gzip" else 15)
        while not d.eof and pos < len(body):
            piece = view[pos : pos + _INFLATE_PIECE]
            pos += len(piece)
            try:
                part = d.decompress(piece, max_bytes + 1 - size)  # max_length >= 1: 0 means no limit
            except zlib.error as exc:
                raise ProtocolError(f"the {enc} body cannot be decompressed ({exc})") from None
            parts.append(part)
            size += len(part)
            if size > max_bytes or d.unconsumed_tail:
                raise ProtocolError(
                    f"the body decompresses to more than {max_bytes} bytes (the body limit)", 413
                )
        if not d.eof:
            raise ProtocolError(f"the {enc} body ends inside its compressed stream")
        pos -= len(d.unused_data)
        if pos == len(body) or (enc == "gzip" and body[pos] == 0 and not body[pos:].strip(b"\0")):
            break  # (a member starts with 0x1f: the padding test copies the rest at most once)
        if enc == "deflate":
            raise ProtocolError(f"{len(body) - pos} bytes follow the deflate stream")
    return b"".join(parts)


def _header(body: bytes, header_length: str | None, max_points: int) -> tuple[dict[str, Any], memoryview]:
    if header_length is None:
        json_part, binary = body, memoryview(b"")
    else:
        try:
            n = int(header_length)
        except ValueError:
            raise ProtocolError(
                f"Inference-Header-Content-Length must be an integer, got {header_length!r}"
            ) from None
        if not 0 < n <= len(body):
            raise ProtocolError(f"Inference-Header-Content-Length is {n}, the body holds {len(body)} bytes")
        json_part, binary = body[:n], memoryview(body)[n:]
    if not json_part.strip():
        raise ProtocolError('empty infer request: send {"inputs": [...]}')
    # a tensor of the point limit, flat or nested by rows: at most one value a float and one array a row
    problem = json_budget_problem(
        json_part,
        max_points * (MAX_FLOATS_PER_POINT + 1) + JSON_OVERHEAD_VALUES,
        max_points + JSON_OVERHEAD_VALUES,
    )
    if problem is not None:
        raise ProtocolError(
            f"infer request: {problem} (a tensor of at most the point limit, {max_points} points, needs no "
            "more; send the points as binary tensor data, or fewer of them)",
            413,
        )
    try:
        doc = pydantic_core.from_json(json_part)
    except ValueError as exc:
        raise ProtocolError(f"the infer request is not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ProtocolError("the infer request must be a JSON object")
    return doc, binary


def _shape(tensor: dict[str, Any], name: str) -> list[int]:
    shape = tensor.get("shape")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
        raise ProtocolError(f"input {name!r}: shape must be a list of integers")
    return shape


def _binary_size(tensor: dict[str, Any], name: str) -> int | None:
    params = tensor.get("parameters") or {}
    if not isinstance(params, dict):
        raise ProtocolError(f"input {name!r}: parameters must be an object")
    size = params.get("binary_data_size")
    if size is None:
        return None
    if not isinstance(size, int) or isinstance(size, bool) or size < 0:
        raise ProtocolError(f"input {name!r}: binary_data_size must be a non-negative integer")
    return size


def parse_infer_request(body: bytes, header_length: str | None, max_points: int) -> InferRequest:
    """An infer request (JSON, or JSON + binary tensor data when ``header_length`` is given) ->
    points and what to answer. Blocking (JSON of a large tensor): run it in a worker thread."""
    doc, binary = _header(body, header_length, max_points)
    inputs = doc.get("inputs")
    if not isinstance(inputs, list) or not inputs or not all(isinstance(t, dict) for t in inputs):
        raise ProtocolError("the infer request needs 'inputs': a list of tensors")
    names = [t.get("name") for t in inputs]
    if INPUT_NAME in names:
        index = names.index(INPUT_NAME)
    elif len(inputs) == 1:
        index = 0
    else:
        raise ProtocolError(f"{len(inputs)} inputs and none named {INPUT_NAME!r}: send one, 'points'")
    offset = 0  # binary tensors lie one after the other in input order
    start = end = None
    for i, t in enumerate(inputs):
        size = _binary_size(t, str(names[i]))
        if size is not None:
            if i == index:
                start, end = offset, offset + size
            offset += size
    if offset != len(binary):
        raise ProtocolError(
            f"the inputs' binary_data_size add up to {offset} bytes, the body holds {len(binary)} "
            "after the JSON header"
        )
    tensor, name = inputs[index], str(names[index])
    if tensor.get("datatype") != "FP32":
        raise ProtocolError(f"input {name!r}: datatype must be FP32, got {tensor.get('datatype')!r}")
    shape = _shape(tensor, name)
    if len(shape) != 2 or shape[1] not in (4, 5) or shape[0] < 0:
        raise ProtocolError(f"input {name!r}: shape must be [N, 4] (KITTI) or [N, 5] (nuScenes), got {shape}")
    n, k = shape
    if n > max_points:
        raise PointLimitExceeded(f"input {name!r}", n, max_points)
    if start is not None and end is not None:
        if end - start != 4 * n * k:
            raise ProtocolError(
                f"input {name!r}: binary_data_size is {end - start} bytes, shape {shape} of FP32 needs {4 * n * k}"
            )
        raw = bytes(binary[start:end])
    else:
        data = tensor.get("data")
        if not isinstance(data, list):
            raise ProtocolError(f"input {name!r}: no binary_data_size, so 'data' must be a list of numbers")
        not_numbers = ProtocolError(f"input {name!r}: data must be numbers (a flat or nested list)")
        try:
            arr = np.asarray(data)  # as JSON gave it: strings and booleans keep their own kind
        except (ValueError, TypeError, OverflowError):
            raise not_numbers from None
        if arr.dtype.kind not in "iufO":  # O: numbers and nulls (a null reads as NaN, refused below)
            raise ProtocolError(f"input {name!r}: data must be numbers, not {arr.dtype.kind!r}-kind values")
        if arr.size != n * k:
            raise ProtocolError(f"input {name!r}: data holds {arr.size} values, shape {shape} needs {n * k}")
        if arr.ndim != 1 and list(arr.shape) != shape:  # flat, or nested as the shape says
            raise ProtocolError(
                f"input {name!r}: data nested as {list(arr.shape)}; send it flat or nested as {shape}"
            )
        json_end = len(body) - len(binary)  # where the JSON spells no boolean, no element is looked at
        maybe = body.find(b"true", 0, json_end) >= 0 or body.find(b"false", 0, json_end) >= 0
        if maybe and _holds_bool(data):  # numpy reads true as 1.0 beside numbers
            raise ProtocolError(f"input {name!r}: data must be numbers, not booleans")
        try:
            with np.errstate(over="ignore"):
                arr = arr.astype(np.float32)  # a number past float32's range becomes infinite: refused below
        except (ValueError, TypeError, OverflowError):
            raise not_numbers from None
        raw = arr.astype("<f4", copy=False).tobytes()
    points = parse_raw(raw, "kitti" if k == 4 else "nuscenes", f"input {name!r}", max_points)
    parameters = doc.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise ProtocolError("parameters must be an object")
    outputs, binary_out = _requested_outputs(doc, _flag(parameters, "binary_data_output", False, "parameter"))
    rid = doc.get("id")
    return InferRequest(rid if isinstance(rid, str) else None, points, parameters, outputs, binary_out)


def _holds_bool(data: list) -> bool:
    """Whether a flat or once-nested JSON array holds a boolean (the element types are gathered in C)."""
    kinds = set(map(type, data))
    if bool in kinds:
        return True
    return list in kinds and any(bool in set(map(type, row)) for row in data if type(row) is list)


def _flag(params: dict[str, Any], key: str, default: bool, what: str) -> bool:
    """A boolean parameter: JSON true or false (a string "false" is not false); null or absent, the
    default."""
    value = params.get(key)
    if value is None:  # absent, or JSON null: the default
        return default
    if not isinstance(value, bool):
        raise ProtocolError(f"{what} {key} must be true or false, got {value!r}")
    return value


def _requested_outputs(doc: dict[str, Any], binary_default: bool) -> tuple[list[str], dict[str, bool]]:
    wanted = doc.get("outputs")
    if wanted is None:
        return list(OUTPUTS), {n: binary_default for n in OUTPUTS}
    if not isinstance(wanted, list) or not all(isinstance(o, dict) for o in wanted):
        raise ProtocolError('outputs must be a list of {"name": ...} objects')
    names, binary = [], {}
    for o in wanted:
        name = o.get("name")
        if not isinstance(name, str) or name not in OUTPUTS:
            raise ProtocolError(f"unknown output {name!r}: expected some of {', '.join(OUTPUTS)}")
        params = o.get("parameters") or {}
        if not isinstance(params, dict):
            raise ProtocolError(f"output {name!r}: parameters must be an object")
        names.append(name)
        binary[name] = _flag(params, "binary_data", binary_default, f"output {name!r}: parameter")
    return names, binary


def request_options(parameters: dict[str, Any]) -> tuple[float | None, str | None, bool]:
    """score_threshold, levels (as /v1/detect's query string) and calibrated from the request's
    parameters."""
    thr = parameters.get("score_threshold")
    if thr is not None:
        if not isinstance(thr, int | float) or isinstance(thr, bool) or not 0 <= thr <= 1:
            raise ProtocolError(f"parameter score_threshold must be a number in [0, 1], got {thr!r}")
        thr = float(thr)
    levels = parameters.get("levels")
    if isinstance(levels, list):
        if not 1 <= len(levels) <= 8:
            raise ProtocolError(f"parameter levels must hold 1 to 8 numbers, got {len(levels)}")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in levels):
            raise ProtocolError("parameter levels must be numbers")
        try:
            levels = ",".join(repr(float(v)) for v in levels)
        except OverflowError:
            raise ProtocolError("parameter levels must be numbers in (0, 1)") from None
    elif levels is not None and not isinstance(levels, str):
        raise ProtocolError("parameter levels must be a string '0.68,0.95' or a list of numbers")
    calibrated = parameters.get("calibrated", True)
    if not isinstance(calibrated, bool):
        raise ProtocolError(f"parameter calibrated must be true or false, got {calibrated!r}")
    return thr, levels, calibrated


def detection_tensors(detections: list[dict[str, Any]], levels: tuple[float, ...]) -> dict[str, np.ndarray]:
    """/v1/detect's detections of one frame (``Engine.detect``) as the output tensors: the same numbers."""
    k, nl = len(detections), len(levels)
    keys = [f"{p:g}" for p in levels]

    def f32(rows: list, shape: tuple[int, ...]) -> np.ndarray:
        return np.array(rows, dtype=np.float32).reshape(shape)  # None (non-finite) -> NaN

    return {
        "boxes": f32([[d["box"][c] for c in BOX_FIELDS] for d in detections], (k, 7)),
        "scores": f32([d["score"] for d in detections], (k,)),
        "raw_scores": f32([d["raw_score"] for d in detections], (k,)),
        "variances": f32(
            [[d["encoding"][r]["variance_calibrated"] for r in REGRESSORS] for d in detections], (k, 6)
        ),
        "raw_variances": f32(
            [[d["encoding"][r]["variance_raw"] for r in REGRESSORS] for d in detections], (k, 6)
        ),
        "flip_probability": f32([d["flip_probability"] for d in detections], (k,)),
        "intervals": f32(
            [[[d["intervals"][p][m] for m in INTERVAL_VARIABLES] for p in keys] for d in detections],
            (k, nl, 4, 2),
        ),
        "yaw_half_width": f32(
            [[d["intervals"][p]["yaw"]["half_width"] for p in keys] for d in detections], (k, nl)
        ),
        "covariance": f32([d["covariance"] for d in detections], (k, 5, 5)),
        "levels": np.array(levels, dtype=np.float32),
    }


def _json_data(arr: np.ndarray) -> list[float | None]:
    flat = arr.reshape(-1).tolist()
    if np.isnan(arr).any():
        flat = [None if math.isnan(v) else v for v in flat]
    return flat


def encode_infer_response(
    req: InferRequest, tensors: dict[str, np.ndarray], parameters: dict[str, Any]
) -> tuple[bytes, dict[str, str]]:
    """The response body and its headers: JSON, or JSON + binary tensor data (with the
    ``Inference-Header-Content-Length`` header) when any output is asked for as binary."""
    outputs, blobs = [], []
    for name in req.outputs:
        arr = np.ascontiguousarray(tensors[name], dtype="<f4")
        out: dict[str, Any] = {"name": name, "datatype": "FP32", "shape": list(arr.shape)}
        if req.binary.get(name):
            blob = arr.tobytes()
            out["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            out["data"] = _json_data(arr)
        outputs.append(out)
    doc: dict[str, Any] = {"model_name": MODEL_NAME, "model_version": MODEL_VERSION}
    if req.id is not None:
        doc["id"] = req.id
    doc["parameters"] = parameters
    doc["outputs"] = outputs
    head = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    if not blobs:
        return head, {"Content-Type": "application/json"}
    return b"".join([head, *blobs]), {
        "Content-Type": "application/octet-stream",
        "Inference-Header-Content-Length": str(len(head)),
    }


def model_metadata(platform: str) -> dict[str, Any]:
    return {
        "name": MODEL_NAME,
        "versions": [MODEL_VERSION],
        "platform": platform,
        "inputs": [{"name": INPUT_NAME, "datatype": "FP32", "shape": [-1, -1]}],
        "outputs": [{"name": n, "datatype": "FP32", "shape": s} for n, (s, _) in OUTPUTS.items()],
    }
