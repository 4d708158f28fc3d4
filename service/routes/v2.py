"""The Open Inference Protocol (KServe v2 REST) next to /v1: health, server and model metadata, and
``POST /v2/models/calidet/infer`` answered by the same Engine as /v1/detect (see :mod:`service.oip`).

Errors take the protocol's shape, ``{"error": "..."}`` with a 4xx status (503 while loading or full)."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from detector.errors import DataFormatError, PointLimitExceeded

from .. import oip
from ..body_limit import BodyError
from ..errors import APIError
from ..parsing import parse_levels
from ..state import AppState


class V2Error(BaseModel):
    """The Open Inference Protocol's error body."""

    error: str = Field(description="what is wrong with the request")


_V2_ERRORS = {
    400: "malformed infer request (JSON, tensor shape or datatype, parameters)",
    404: "no such model or version",
    408: "the request body did not arrive in time",
    413: "body or point count over the limit",
    415: "unsupported Content-Encoding",
    422: "the points parse but are invalid (empty, NaN or infinite values)",
    503: "not ready, or over the concurrency limit (retry after Retry-After seconds)",
}
router = APIRouter(
    prefix="/v2",
    tags=["open inference protocol (v2)"],
    responses={code: {"model": V2Error, "description": text} for code, text in _V2_ERRORS.items()},
)

_INFER_DOC = {
    "requestBody": {
        "content": {
            "application/json": {
                "schema": {"type": "object"},
                "example": {
                    "inputs": [
                        {"name": "points", "datatype": "FP32", "shape": [1, 4], "data": [10, 0, -1, 0.5]}
                    ],
                    "parameters": {"score_threshold": 0.3},
                },
            },
            "application/octet-stream": {
                "schema": {"type": "string", "format": "binary"},
                "example": "JSON header (Inference-Header-Content-Length bytes) then the binary tensors",
            },
        },
        "required": True,
    }
}


_INFER_OK: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "output tensors: JSON, or a JSON header (Inference-Header-Content-Length bytes) "
        "followed by binary tensor data",
        "content": {
            "application/json": {"schema": {"type": "object"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


def v2_error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=headers)


async def _answer(work: Callable[[], Awaitable[Response]]) -> Response:
    """Run a v2 handler, turning every known failure into the protocol's error shape."""
    try:
        return await work()
    except ClientDisconnect:
        raise
    except oip.ProtocolError as exc:
        return v2_error(exc.status, str(exc))
    except APIError as exc:
        return v2_error(exc.status, exc.detail, exc.headers)
    except BodyError as exc:
        return v2_error(exc.status, str(exc))
    except PointLimitExceeded as exc:
        return v2_error(413, str(exc))
    except DataFormatError as exc:
        return v2_error(422, str(exc))


def _state(request: Request) -> AppState:
    state = getattr(request.app.state, "calidet", None)
    if state is None:
        raise APIError(503, "not_ready", "the model bundle is not loaded yet", {"Retry-After": "1"})
    return state


def _model(name: str, version: str | None = None) -> None:
    if name != oip.MODEL_NAME:
        raise oip.ProtocolError(f"unknown model {name!r}: this server serves {oip.MODEL_NAME!r}", 404)
    if version not in (None, "", oip.MODEL_VERSION):
        raise oip.ProtocolError(
            f"unknown version {version!r} of model {name!r}: it has version {oip.MODEL_VERSION}", 404
        )


@router.get("", summary="server metadata")
async def server_metadata() -> dict[str, Any]:
    return {"name": "calidet", "version": "0.1.0", "extensions": ["binary_tensor_data"]}


@router.get("/health/live", summary="liveness")
async def live() -> dict[str, bool]:
    return {"live": True}


@router.get("/health/ready", summary="readiness: 503 until the bundle is loaded")
async def ready(request: Request) -> Response:
    if getattr(request.app.state, "calidet", None) is None:
        return JSONResponse({"ready": False}, status_code=503, headers={"Retry-After": "1"})
    return JSONResponse({"ready": True})


async def _metadata(request: Request, model_name: str, version: str | None) -> Response:
    async def work() -> Response:
        _model(model_name, version)
        state = _state(request)
        meta = oip.model_metadata("onnxruntime_onnx")
        active = await run_in_threadpool(state.store.active)  # may read the pointer: off the loop
        meta["parameters"] = {
            "bundle": state.bundle.name,
            "sha256": state.bundle.onnx_sha256,
            "calibration_version": active.version,
        }
        return JSONResponse(meta)

    return await _answer(work)


@router.get("/models/{model_name}", summary="model metadata: the points input and the output tensors")
async def model_metadata(request: Request, model_name: str) -> Response:
    return await _metadata(request, model_name, None)


@router.get("/models/{model_name}/versions/{version}", summary="model metadata of a version")
async def model_version_metadata(request: Request, model_name: str, version: str) -> Response:
    return await _metadata(request, model_name, version)


async def _ready(request: Request, model_name: str, version: str | None) -> Response:
    async def work() -> Response:
        _model(model_name, version)
        loaded = getattr(request.app.state, "calidet", None) is not None
        return JSONResponse({"name": model_name, "ready": loaded}, status_code=200 if loaded else 503)

    return await _answer(work)


@router.get("/models/{model_name}/ready", summary="model readiness")
async def model_ready(request: Request, model_name: str) -> Response:
    return await _ready(request, model_name, None)


@router.get("/models/{model_name}/versions/{version}/ready", summary="model readiness of a version")
async def model_version_ready(request: Request, model_name: str, version: str) -> Response:
    return await _ready(request, model_name, version)


async def _infer(request: Request, model_name: str, version: str | None) -> Response:
    async def work() -> Response:
        _model(model_name, version)
        state = _state(request)
        body = await request.body()  # whole, holding no slot (as /v1/detect)
        async with state.limiter.admit(), state.limiter.compute():
            t0 = time.perf_counter()
            encoding = request.headers.get("content-encoding")
            header_length = request.headers.get("inference-header-content-length")

            def parse() -> oip.InferRequest:
                raw = oip.decode_body(body, encoding, state.settings.max_body_bytes)
                return oip.parse_infer_request(raw, header_length, state.settings.max_points)

            req = await run_in_threadpool(parse)
            thr, levels, calibrated = oip.request_options(req.parameters)
            lv = parse_levels(levels)
            thr = state.settings.default_score_threshold if thr is None else thr
            parse_ms = (time.perf_counter() - t0) * 1e3
            t1 = time.perf_counter()
            result = await run_in_threadpool(state.engine.detect, [req.points], thr, lv, calibrated)
            work_ms = (time.perf_counter() - t1) * 1e3
        frame = result["frames"][0]
        for stage, ms in frame["timing_ms"].items():
            if ms is not None:
                state.metrics.stage.labels(stage).observe(ms / 1e3)
        state.metrics.detections.inc(len(frame["detections"]))
        params = {
            "calibration_version": result["calibration_version"],
            "calibrated": result["calibrated"],
            "score_threshold": thr,
            "points": frame["points"],
            "points_in_range": frame["points_in_range"],
            "sha256": state.bundle.onnx_sha256,
        }
        out, headers = oip.encode_infer_response(req, oip.detection_tensors(frame["detections"], lv), params)
        headers["Server-Timing"] = f"parse;dur={parse_ms:.3f}, pipeline;dur={work_ms:.3f}"
        return Response(out, headers=headers)

    return await _answer(work)


@router.post(
    "/models/{model_name}/infer",
    summary="detect cars in one point cloud: FP32 points [N, 4] (KITTI) or [N, 5] (nuScenes)",
    openapi_extra=_INFER_DOC,
    response_class=Response,
    responses=_INFER_OK,
)
async def infer(request: Request, model_name: str) -> Response:
    return await _infer(request, model_name, None)


@router.post(
    "/models/{model_name}/versions/{version}/infer",
    summary="infer with a given model version",
    openapi_extra=_INFER_DOC,
    response_class=Response,
    responses=_INFER_OK,
)
async def infer_version(request: Request, model_name: str, version: str) -> Response:
    return await _infer(request, model_name, version)
