"""Calibration: the active version, all versions, rollback, reliability plots, and /v1/recalibrate."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from ..deps import Admin, State
from ..errors import APIError, bad_request
from ..parsing import check_labels_size, media_type, parse_frames, read_labels, receive_frames
from ..plotting import PlotCache
from ..schemas import (
    ActivateResponse,
    CalibrationResponse,
    RecalibrateForm,
    RecalibrateResponse,
    VersionsResponse,
)
from ..store import MAX_VERSION, CalibrationStore

router = APIRouter(tags=["calibration"])
_PLOTS = PlotCache()

_RECAL_DOC = {
    "requestBody": {
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "frames": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "point files (.bin, .pcd.bin, .pcd, .npy), one per frame",
                        },
                        "labels": {
                            "type": "string",
                            "description": "JSON {frames: [{boxes: [{class, box: [x,y,z,l,w,h,yaw]}]}]}",
                        },
                        "label_2": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "KITTI label_2 files, one per frame (instead of labels)",
                        },
                        "calib": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "KITTI calib files, one per frame (with label_2)",
                        },
                        **RecalibrateForm.model_json_schema()["properties"],
                    },
                }
            }
        },
        "required": True,
    }
}


def _form(form) -> RecalibrateForm:
    """The form's option fields, validated by :class:`RecalibrateForm` (400 naming the field)."""
    given = {k: form.get(k) for k in RecalibrateForm.model_fields if form.get(k) not in (None, "")}
    if any(not isinstance(v, str) for v in given.values()):
        raise bad_request(
            f"form fields {', '.join(RecalibrateForm.model_fields)} must be plain values, not files"
        )
    try:
        return RecalibrateForm.model_validate(given)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc']))}: {e['msg']} (got {e.get('input')!r})" for e in exc.errors()
        )
        raise bad_request(f"invalid form field {problems}") from None


@router.get(
    "/v1/calibration",
    summary="the active calibration version, its metrics and lineage",
    response_model=CalibrationResponse,
)
async def active(state: State) -> dict:
    # the store may read its pointer, its ancestors' files (cached after the first call) and probe its
    # directory: off the event loop, in one hop
    return await run_in_threadpool(_active_document, state.store)


def _active_document(store: CalibrationStore) -> dict:
    cur = store.active()
    return {
        "version": cur.version,
        **{k: val for k, val in cur.record.items() if k != "version"},
        "chosen": cur.calibrators.chosen_,
        "n_samples": cur.calibrators.n_samples_,
        "fit_metrics": cur.calibrators.fit_metrics_,
        "lineage": store.lineage(cur.version),
        "read_only": store.read_only_reason,
    }


@router.get(
    "/v1/calibration/versions", summary="every stored calibration version", response_model=VersionsResponse
)
async def versions(state: State) -> dict:
    active, listed = await run_in_threadpool(lambda: (state.store.active(), state.store.versions()))
    return {"active": active.version, "versions": listed}


@router.get(
    "/v1/calibration/versions/{version}/calibrators",
    summary="a stored version's calibrators, as the calidet.calibrators JSON document",
)
async def calibrators_document(version: Annotated[int, Path(ge=0, le=MAX_VERSION)], state: State) -> dict:
    got = await run_in_threadpool(state.store.get, version)
    return got.calibrators.to_dict()


@router.post(
    "/v1/calibration/activate/{version}",
    summary="activate a stored version (rollback); admin",
    response_model=ActivateResponse,
)
async def activate(version: Annotated[int, Path(ge=0, le=MAX_VERSION)], state: State, _: Admin) -> dict:
    got = await run_in_threadpool(state.store.activate, version, f"activated by admin (version {version})")
    state.metrics.calibration_version.set(got.version)
    return {"version": got.version, "activated": True}


@router.get(
    "/v1/calibration/plot.png",
    summary="reliability diagram of a version on its recalibration hold-out",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
async def plot(state: State, version: Annotated[int | None, Query(ge=0, le=MAX_VERSION)] = None) -> Response:
    cur = await run_in_threadpool(state.store.active)
    got = cur if version is None or version == cur.version else None
    png = await run_in_threadpool(_PLOTS.png, got or version, state.store)
    return Response(png, media_type="image/png")


@router.post(
    "/v1/recalibrate",
    summary="refit the calibrators on a labelled batch from a new domain; admin",
    openapi_extra=_RECAL_DOC,
    response_model=RecalibrateResponse,
)
async def recalibrate(request: Request, state: State, _: Admin) -> dict:
    s = state.settings
    if media_type(request) != "multipart/form-data":  # refused before its body is read
        raise APIError(
            415, "unsupported_media_type", "recalibrate takes multipart/form-data (frames + labels)"
        )
    got = await receive_frames(request, None, s.max_recal_frames, field="frames")
    form = got.form
    opts = _form(form)
    check_labels_size(form, s.max_labels_bytes)  # labels too large: refused before the frames are parsed
    # the frames and labels are parsed inside a slot, as /v1/detect's: a batch of large or hostile
    # files holds at most one of the max_concurrency CPU slots
    async with state.limiter.slot():
        names, clouds = await run_in_threadpool(parse_frames, got, s.max_points)
        labels = await read_labels(form, len(clouds), s.max_labels_bytes, opts.label_region)
        try:
            result = await run_in_threadpool(
                state.engine.recalibrate, clouds, labels, opts.method, opts.holdout, opts.force, opts.seed
            )
        except ValueError as exc:
            raise APIError(422, "recalibration_failed", str(exc)) from None
    state.metrics.recalibrations.labels(str(result["activated"]).lower()).inc()
    region = "camera" if any(cal is not None for _, _, cal in labels) else "all"
    return {"frames": len(names), "label_region": region, **result}
