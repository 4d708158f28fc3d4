"""Liveness, readiness, Prometheus metrics, the model manifest."""

from __future__ import annotations

import os

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool

from ..deps import State

router = APIRouter(tags=["health"])


# probes may ask with HEAD (FastAPI routes GET alone): the same answer, its body left out by uvicorn;
# kept out of the schema, where it would share the GET operation's id
@router.head("/healthz", include_in_schema=False)
@router.get("/healthz", summary="liveness: the process answers")
async def healthz() -> dict:
    return {"status": "ok"}


@router.head("/readyz", include_in_schema=False)
@router.get("/readyz", summary="readiness: 503 until the bundle and calibrators are loaded")
async def readyz(request: Request):
    state = getattr(request.app.state, "calidet", None)
    if state is None:
        return JSONResponse({"status": "loading"}, status_code=503, headers={"Retry-After": "1"})
    # off the event loop, in one hop: the file store reads its pointer and probes its directory when its
    # answers are stale, and a hung shared disk must not stall detection; the probe read once, so that
    # writable and problem agree
    problem, active = await run_in_threadpool(lambda: (state.store.read_only_reason, state.store.active()))
    return {
        "status": "ready",
        "model_sha256": state.bundle.onnx_sha256,
        "calibration_version": active.version,
        # detection serves from memory either way; recalibrate / activate need a writable store
        "store": {"writable": problem is None, "problem": problem},
        "worker_pid": os.getpid(),
    }


@router.head("/metrics", include_in_schema=False)
@router.get(
    "/metrics",
    summary="Prometheus metrics of the service: every worker's, whichever answers (calidet serve)",
    response_class=Response,
)
async def metrics(state: State) -> Response:
    state.metrics.calibration_version.set((await run_in_threadpool(state.store.active)).version)
    if state.limiter.gauge is None:  # a limiter that does not keep the gauge itself: this worker's now
        state.metrics.inflight.set(state.limiter.inflight)
    body = await run_in_threadpool(state.metrics.exposition)  # reads the workers' files
    return Response(body, media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/model", summary="the bundle manifest (geometry, normalisation, checksums, training metrics)")
async def model(state: State) -> dict:
    m = dict(state.bundle.manifest)
    training = dict(m.get("training", {}))
    training.pop("history", None)
    m["training"] = training
    runtime = state.engine.runtime
    providers = {"in_use": runtime.providers, "requested": runtime.requested_providers}
    return {**m, "name": state.bundle.name, "execution_providers": providers}
