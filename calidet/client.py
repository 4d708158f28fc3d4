"""A small typed client of the calidet service (httpx): detect, recalibrate, calibration, versions and
activate, with dataclass results; :class:`Client` blocks, :class:`AsyncClient` awaits.

>>> with Client("http://127.0.0.1:8000") as c:
...     result = c.detect(points)            # (N, 4) float32 KITTI x y z r
...     for d in result.frames[0].detections:
...         print(d.score, d.box.x, d.intervals["0.95"].x)

Every non-2xx answer raises :class:`CalidetError` with the service's ``error`` code and ``detail``."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

Frame = np.ndarray | bytes | Path  # a cloud: (N, 4) KITTI points, raw KITTI .bin bytes, or a point file
Bound = tuple[float | None, float | None]


class CalidetError(Exception):
    """A 4xx / 5xx answer: ``status``, the service's ``error`` code and its ``detail``."""

    def __init__(self, status: int, error: str, detail: Any) -> None:
        super().__init__(f"{status} {error}: {detail}")
        self.status, self.error, self.detail = status, error, detail


@dataclass(frozen=True)
class Box:
    x: float
    y: float
    z: float
    l: float  # noqa: E741 (a box's length)
    w: float
    h: float
    yaw: float


@dataclass(frozen=True)
class Intervals:
    """Central intervals at one level: metres for x y l w, the heading as center +- half_width."""

    x: Bound
    y: Bound
    l: Bound  # noqa: E741
    w: Bound
    yaw_center: float | None
    yaw_half_width: float | None


@dataclass(frozen=True)
class Detection:
    class_name: str
    score: float
    raw_score: float
    box: Box
    flip_probability: float
    variances: dict[str, float | None]  # calibrated, encoding space (cos_yaw ... log_l)
    raw_variances: dict[str, float | None]
    intervals: dict[str, Intervals]  # level ("0.95") -> intervals

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Detection:
        return cls(
            class_name=d["class"],
            score=d["score"],
            raw_score=d["raw_score"],
            box=Box(**d["box"]),
            flip_probability=d["flip_probability"],
            variances={k: v["variance_calibrated"] for k, v in d["encoding"].items()},
            raw_variances={k: v["variance_raw"] for k, v in d["encoding"].items()},
            intervals={
                p: Intervals(
                    tuple(iv["x"]),
                    tuple(iv["y"]),
                    tuple(iv["l"]),
                    tuple(iv["w"]),
                    iv["yaw"]["center"],
                    iv["yaw"]["half_width"],
                )
                for p, iv in d["intervals"].items()
            },
        )


@dataclass(frozen=True)
class FrameResult:
    name: str
    points: int
    points_in_range: int
    detections: list[Detection]
    raw: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class DetectResult:
    model_sha256: str
    calibration_version: int
    calibrated: bool
    levels: list[float]
    score_threshold: float
    frames: list[FrameResult]
    raw: dict[str, Any] = field(repr=False)  # the response as sent

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> DetectResult:
        frames = [
            FrameResult(
                f["name"],
                f["points"],
                f["points_in_range"],
                [Detection.from_json(d) for d in f["detections"]],
                f,
            )
            for f in body["frames"]
        ]
        return cls(
            body["model"]["sha256"],
            body["calibration_version"],
            body["calibrated"],
            body["levels"],
            body["score_threshold"],
            frames,
            body,
        )


@dataclass(frozen=True)
class RecalibrateResult:
    version: int
    parent: int
    activated: bool
    decision: str
    reason: str
    method: str
    ece_before: dict[str, float | None] | None
    ece_after: dict[str, float | None] | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, b: dict[str, Any]) -> RecalibrateResult:
        return cls(
            b["version"],
            b["parent"],
            b["activated"],
            b["decision"],
            b["reason"],
            b["method"],
            b["ece_before"],
            b["ece_after"],
            b,
        )


@dataclass(frozen=True)
class Calibration:
    version: int
    parent: int | None
    method: str
    source: str
    created_at: str | None
    lineage: list[int]
    read_only: str | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, b: dict[str, Any]) -> Calibration:
        return cls(
            b["version"],
            b["parent"],
            b["method"],
            b["source"],
            b["created_at"],
            b["lineage"],
            b["read_only"],
            b,
        )


# -- requests, shared by both clients ------------------------------------------------------------------
def _file(frame: Frame, i: int) -> tuple[str, bytes]:
    if isinstance(frame, Path):
        return frame.name, frame.read_bytes()
    if isinstance(frame, np.ndarray):
        return f"{i:06d}.bin", _kitti_bytes(frame)
    return f"{i:06d}.bin", bytes(frame)


def _kitti_bytes(points: np.ndarray) -> bytes:
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4) (x y z reflectance), got {points.shape}")
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def _detect_request(
    frames: Frame | Sequence[Frame],
    score_threshold: float | None,
    levels: Sequence[float] | None,
    calibrated: bool,
    output: str | None,
) -> dict[str, Any]:
    params: dict[str, Any] = {"calibrated": str(calibrated).lower()}
    if score_threshold is not None:
        params["score_threshold"] = score_threshold
    if levels is not None:
        params["levels"] = ",".join(f"{v:g}" for v in levels)
    if output is not None:
        params["output"] = output
    if isinstance(frames, np.ndarray | bytes):  # one cloud: the raw body
        body = _kitti_bytes(frames) if isinstance(frames, np.ndarray) else frames
        return {
            "params": {**params, "format": "kitti"},
            "content": body,
            "headers": {"Content-Type": "application/octet-stream"},
        }
    if isinstance(frames, Path):
        frames = [frames]
    return {"params": params, "files": [("file", _file(f, i)) for i, f in enumerate(frames)]}


def _recalibrate_request(
    frames: Sequence[Frame],
    labels: dict[str, Any] | None,
    label_2: Sequence[str] | None,
    calib: Sequence[str] | None,
    options: dict[str, Any],
) -> dict[str, Any]:
    files = [("frames", _file(f, i)) for i, f in enumerate(frames)]
    data = {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in options.items() if v is not None}
    if labels is not None:
        data["labels"] = json.dumps(labels)
    else:
        if label_2 is None or calib is None:
            raise ValueError("give labels (JSON) or label_2 and calib texts, one per frame")
        files += [("label_2", (f"{i:06d}.txt", t.encode())) for i, t in enumerate(label_2)]
        files += [("calib", (f"{i:06d}.txt", t.encode())) for i, t in enumerate(calib)]
    return {"files": files, "data": data}


def _checked(r: httpx.Response) -> httpx.Response:
    if r.is_success:
        return r
    try:
        body = r.json()
        error, detail = body.get("error", "error"), body.get("detail", "")
    except (ValueError, AttributeError):
        error, detail = "error", r.text[:500]
    raise CalidetError(r.status_code, str(error), detail)


class Client:
    """Blocking client. ``token``: the admin token (recalibrate, activate)."""

    def __init__(
        self,
        url: str,
        token: str | None = None,
        timeout: float = 120.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=url, headers=headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def detect_json(
        self,
        frames: Frame | Sequence[Frame],
        score_threshold: float | None = None,
        levels: Sequence[float] | None = None,
        calibrated: bool = True,
        output: str | None = None,
    ) -> Any:
        """The answer as the service sent it (``output``: calidet, kitti, nuscenes or ros)."""
        r = _checked(
            self._http.post(
                "/v1/detect", **_detect_request(frames, score_threshold, levels, calibrated, output)
            )
        )
        return r.text if output == "kitti" else r.json()

    def detect(
        self,
        frames: Frame | Sequence[Frame],
        score_threshold: float | None = None,
        levels: Sequence[float] | None = None,
        calibrated: bool = True,
    ) -> DetectResult:
        """Detections of one cloud (an array or raw bytes: the raw body) or several (multipart)."""
        return DetectResult.from_json(self.detect_json(frames, score_threshold, levels, calibrated))

    def recalibrate(
        self,
        frames: Sequence[Frame],
        labels: dict[str, Any] | None = None,
        label_2: Sequence[str] | None = None,
        calib: Sequence[str] | None = None,
        method: str | None = None,
        holdout: float | None = None,
        force: bool | None = None,
        seed: int | None = None,
    ) -> RecalibrateResult:
        opts = {"method": method, "holdout": holdout, "force": force, "seed": seed}
        req = _recalibrate_request(frames, labels, label_2, calib, opts)
        return RecalibrateResult.from_json(_checked(self._http.post("/v1/recalibrate", **req)).json())

    def calibration(self) -> Calibration:
        return Calibration.from_json(_checked(self._http.get("/v1/calibration")).json())

    def versions(self) -> dict[str, Any]:
        return _checked(self._http.get("/v1/calibration/versions")).json()

    def activate(self, version: int) -> int:
        return _checked(self._http.post(f"/v1/calibration/activate/{version}")).json()["version"]


class AsyncClient:
    """The same calls, awaited (``async with AsyncClient(url) as c: await c.detect(points)``)."""

    def __init__(
        self,
        url: str,
        token: str | None = None,
        timeout: float = 120.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.AsyncClient(base_url=url, headers=headers, timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def detect_json(
        self,
        frames: Frame | Sequence[Frame],
        score_threshold: float | None = None,
        levels: Sequence[float] | None = None,
        calibrated: bool = True,
        output: str | None = None,
    ) -> Any:
        req = _detect_request(frames, score_threshold, levels, calibrated, output)
        r = _checked(await self._http.post("/v1/detect", **req))
        return r.text if output == "kitti" else r.json()

    async def detect(
        self,
        frames: Frame | Sequence[Frame],
        score_threshold: float | None = None,
        levels: Sequence[float] | None = None,
        calibrated: bool = True,
    ) -> DetectResult:
        return DetectResult.from_json(await self.detect_json(frames, score_threshold, levels, calibrated))

    async def recalibrate(
        self,
        frames: Sequence[Frame],
        labels: dict[str, Any] | None = None,
        label_2: Sequence[str] | None = None,
        calib: Sequence[str] | None = None,
        method: str | None = None,
        holdout: float | None = None,
        force: bool | None = None,
        seed: int | None = None,
    ) -> RecalibrateResult:
        opts = {"method": method, "holdout": holdout, "force": force, "seed": seed}
        req = _recalibrate_request(frames, labels, label_2, calib, opts)
        return RecalibrateResult.from_json(_checked(await self._http.post("/v1/recalibrate", **req)).json())

    async def calibration(self) -> Calibration:
        return Calibration.from_json(_checked(await self._http.get("/v1/calibration")).json())

    async def versions(self) -> dict[str, Any]:
        return _checked(await self._http.get("/v1/calibration/versions")).json()

    async def activate(self, version: int) -> int:
        return _checked(await self._http.post(f"/v1/calibration/activate/{version}")).json()["version"]
