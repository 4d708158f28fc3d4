"""POST /v1/detect: point clouds in, calibrated detections with variances and intervals out."""

from __future__ import annotations

import time
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from detector.kitti import KittiCalib
from detector.sim.camera import synthetic_calib

from ..deps import State
from ..errors import bad_request
from ..outputs import (
    OUTPUT_FORMATS,
    kitti_lines,
    nuscenes_document,
    ros_detection_array,
    ros_header,
)
from ..parsing import parse_frames, parse_levels, read_calibs, receive_frames
from ..schemas import DetectResponse, FormattedDocument, PointCloud2Body

router = APIRouter(tags=["detect"])


def _inline(schema: dict[str, Any]) -> dict[str, Any]:
    """A JSON schema with its ``$defs`` references replaced by the definitions (OpenAPI has no $defs)."""
    defs = schema.pop("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return walk(defs[ref.removeprefix("#/$defs/")])
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


_BODY_DOC = {
    "requestBody": {
        "content": {
            "application/octet-stream": {
                "schema": {"type": "string", "format": "binary"},
                "example": "raw little-endian float32 rows",
            },
            "application/json": {
                "schema": _inline(PointCloud2Body.model_json_schema()),
                "example": {
                    "height": 1,
                    "width": 1,
                    "fields": [
                        {"name": "x", "offset": 0, "datatype": 7, "count": 1},
                        {"name": "y", "offset": 4, "datatype": 7, "count": 1},
                        {"name": "z", "offset": 8, "datatype": 7, "count": 1},
                    ],
                    "is_bigendian": False,
                    "point_step": 12,
                    "row_step": 12,
                    "data": "AAAgQQAAAAAAAIC/",
                },
            },
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "file": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "one point file per frame: .bin, .pcd.bin, .pcd or .npy",
                        }
                    },
                }
            },
        },
        "required": True,
    }
}


@router.post(
    "/v1/detect",
    summary="detect cars in one or several point clouds",
    openapi_extra=_BODY_DOC,
    response_class=JSONResponse,
    responses={
        200: {
            "model": DetectResponse | FormattedDocument,
            "description": "the detections (calidet JSON; output=nuscenes / ros: their JSON documents)",
            "content": {
                "text/plain": {"schema": {"type": "string"}, "example": "Car -1 -1 ... (output=kitti)"}
            },
        }
    },
)
async def detect(
    request: Request,
    state: State,
    format: Annotated[
        str | None,
        Query(
            description="raw body layout: kitti (x y z r), nuscenes (x y z i ring), xyz; or pointcloud2 for "
            "a JSON sensor_msgs/PointCloud2 (application/json)"
        ),
    ] = None,
    score_threshold: Annotated[
        float | None, Query(ge=0.0, le=1.0, description="minimum (calibrated) score")
    ] = None,
    levels: Annotated[
        str | None, Query(description="interval levels, comma-separated (default 0.68,0.95)")
    ] = None,
    calibrated: Annotated[bool, Query(description="apply the active calibrators")] = True,
    output: Annotated[
        str | None,
        Query(
            description="answer format: calidet (default, this JSON), kitti (KITTI result lines), nuscenes "
            "(detection-submission JSON), ros (vision_msgs/Detection3DArray JSON with pose covariances)"
        ),
    ] = None,
    sample_token: Annotated[
        str | None, Query(description="output=nuscenes: the frames' sample tokens, comma-separated")
    ] = None,
    frame_id: Annotated[
        str | None,
        Query(
            max_length=256, description="output=ros: header.frame_id (default: the PointCloud2's, or lidar)"
        ),
    ] = None,
) -> Response:
    if output is not None and output not in OUTPUT_FORMATS:
        raise bad_request(f"unknown output {output!r}: expected one of {', '.join(OUTPUT_FORMATS)}")
    lv = parse_levels(levels)
    thr = state.settings.default_score_threshold if score_threshold is None else score_threshold
    # The whole body first, holding no slot (a slow sender is the body deadline's business, not the
    # limiter's); then admission; parsing and inference in worker threads, max_concurrency at a time.
    received = await receive_frames(request, format, state.settings.max_frames)
    async with state.limiter.admit(), state.limiter.compute():
        stats: dict[str, float] = {}
        names, result = await run_in_threadpool(
            _parse_and_detect, state, received, thr, lv, calibrated, stats
        )
        ros_headers, form = received.ros_headers, received.form
        del received
        parse_ms, work_ms = stats["parse_ms"], stats["pipeline_ms"]
    t2 = time.perf_counter()
    for name, frame in zip(names, result["frames"], strict=True):
        frame["name"] = name
        for stage, ms in frame["timing_ms"].items():
            if ms is not None:
                state.metrics.stage.labels(stage).observe(ms / 1e3)
        state.metrics.detections.inc(len(frame["detections"]))
    response = {
        "model": {"name": state.bundle.name, "sha256": state.bundle.onnx_sha256},
        **result,
        "levels": list(lv),
        "score_threshold": thr,
        "timing_ms": {"parse": round(parse_ms, 3), "pipeline": round(work_ms, 3)},
    }
    response["timing_ms"]["respond"] = round((time.perf_counter() - t2) * 1e3, 3)
    if output not in (None, "calidet"):
        calibs = await run_in_threadpool(read_calibs, form, len(names), state.settings.max_labels_bytes)
        return _formatted(output, response["frames"], calibs, sample_token, frame_id, ros_headers)
    # Serialised here (plain floats already) by orjson rather than by FastAPI's jsonable_encoder or
    # json.dumps: ~10x cheaper than json.dumps for the same values (a float in its shortest round-trip
    # form, 5e-05 written 0.00005); the cost is reported in a Server-Timing header, since a body cannot
    # hold its own encoding time.
    t3 = time.perf_counter()
    body = orjson.dumps(response, option=orjson.OPT_SERIALIZE_NUMPY)
    serialize_ms = (time.perf_counter() - t3) * 1e3
    timing = ", ".join(
        [
            f"parse;dur={parse_ms:.3f}",
            f"pipeline;dur={work_ms:.3f}",
            f"build;dur={stats.get('build_ms', 0.0):.3f}",
            f"serialize;dur={serialize_ms:.3f}",
        ]
    )
    return Response(body, media_type="application/json", headers={"Server-Timing": timing})


def _parse_and_detect(
    state: Any,
    received: Any,
    thr: float,
    lv: tuple[float, ...],
    calibrated: bool,
    stats: dict[str, float],
) -> tuple[list[str], dict[str, Any]]:
    """Parsing and the pipeline in one worker-thread hop (blocking); their times into ``stats``."""
    t0 = time.perf_counter()
    names, clouds = parse_frames(received, state.settings.max_points)
    t1 = time.perf_counter()
    result = state.engine.detect(clouds, thr, lv, calibrated, stats)
    stats["parse_ms"] = (t1 - t0) * 1e3
    stats["pipeline_ms"] = (time.perf_counter() - t1) * 1e3
    return names, result


def _formatted(
    output: str,
    frames: list[dict[str, Any]],
    calibs: list[KittiCalib] | None,
    sample_token: str | None,
    frame_id: str | None,
    ros_headers: list[dict[str, Any] | None],
) -> Response:
    """The answer as ``output`` (kitti, nuscenes, ros): one frame's document, or for several frames
    (multipart) ``{"frames": [{"name", <output>}]}``."""
    if output == "kitti":
        cams = calibs or [synthetic_calib()] * len(frames)
        texts = [kitti_lines(f["detections"], c) for f, c in zip(frames, cams, strict=True)]
        headers = {"X-Calidet-Calib": "given" if calibs else "synthetic"}
        if len(frames) == 1:
            return Response(texts[0], media_type="text/plain", headers=headers)
        body = {"frames": [{"name": f["name"], "kitti": t} for f, t in zip(frames, texts, strict=True)]}
        return JSONResponse(body, headers=headers)
    if output == "nuscenes":
        tokens = sample_token.split(",") if sample_token else [f["name"] for f in frames]
        if len(tokens) != len(frames):
            raise bad_request(f"{len(frames)} frames need as many sample tokens; got {len(tokens)}")
        return JSONResponse(
            nuscenes_document([(t, f["detections"]) for t, f in zip(tokens, frames, strict=True)])
        )
    given = ros_headers or [None] * len(frames)
    arrays = [
        ros_detection_array(f["detections"], ros_header(h, frame_id))
        for f, h in zip(frames, given, strict=True)
    ]
    if len(frames) == 1:
        return JSONResponse(arrays[0])
    return JSONResponse(
        {"frames": [{"name": f["name"], "ros": a} for f, a in zip(frames, arrays, strict=True)]}
    )
