"""The service's answers and the recalibrate form as pydantic models: one source for validation, the
OpenAPI document and the README's field names.

``/v1/detect`` keeps its own serialisation (plain floats, orjson: far cheaper than validating every
detection); its model documents that body in OpenAPI and the tests check real answers against it.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator

from calibrators.methods import AUTO, FIT_METHODS
from calibrators.regression import DISTRIBUTIONS

from .store import MAX_VERSION

FitMethod = Literal[FIT_METHODS]  # type: ignore[valid-type]  (the registry's names, auto first)


# -- /v1/detect -------------------------------------------------------------------------------------
class Box(BaseModel):
    x: float
    y: float
    z: float
    l: float  # noqa: E741 (a box's length)
    w: float
    h: float
    yaw: float


class Pixel(BaseModel):
    x: float
    y: float


class Regressor(BaseModel):
    mean: float = Field(description="encoding-space mean")
    variance_raw: float
    variance_calibrated: float
    distribution: Literal[DISTRIBUTIONS] = Field(  # type: ignore[valid-type]
        description="'gaussian': N(mean, variance_calibrated); 'gaussian (shifted)': a Gaussian of that "
        "variance centred off the mean (at the midpoint of the central intervals); 'non-gaussian "
        "(isotonic)': reshaped by an isotonic PIT map; 'non-gaussian (conformal)': a split-conformal "
        "table per distance band"
    )


class YawInterval(BaseModel):
    center: float = Field(description="the predicted heading, radians in [-pi, pi)")
    half_width: float = Field(ge=0, le=3.1416, description="radians; the interval is center +- half_width")


class LevelIntervals(BaseModel):
    x: list[float | None] = Field(description="[lower, upper], metres")
    y: list[float | None]
    l: list[float | None]  # noqa: E741 (a box's length)
    w: list[float | None]
    yaw: YawInterval = Field(description="given the heading is right (see flip_probability)")


Row5 = Annotated[list[float | None], Field(min_length=5, max_length=5)]
Matrix5 = Annotated[list[Row5], Field(min_length=5, max_length=5)]


class CovarianceInfo(BaseModel):
    variables: list[Literal["x", "y", "l", "w", "yaw"]] = Field(
        description="the rows and columns of every detection's covariance, in order"
    )
    correlation: Matrix5 = Field(description="the calibrated correlation matrix the covariances use")
    source: str = Field(
        description="'fitted' (on the calibration's matched boxes), or 'zero: <why>' (uncalibrated, or "
        "a calibrator file without correlations: the covariance is then diagonal)"
    )


class Detection(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    class_: Literal["Car"] = Field(alias="class")
    score: float = Field(description="calibrated probability that the box is a correct detection")
    raw_score: float
    box: Box = Field(description="LiDAR frame, metres and radians")
    pixel: Pixel = Field(description="the output cell that predicted the box")
    encoding: dict[str, Regressor] = Field(description="cos_yaw, sin_yaw, dx, dy, log_w, log_l")
    flip_probability: float = Field(
        ge=0, le=1, description="calibrated probability that the true heading is more than pi/2 from box.yaw"
    )
    intervals: dict[str, LevelIntervals] = Field(description="level (e.g. '0.95') -> central intervals")
    covariance: Matrix5 = Field(
        description="5 x 5 covariance of the errors of (x, y, l, w, yaw) about `box`, row-major, metres and "
        "radians (m^2, m*rad, rad^2): calibrated variances by the delta method and the calibrated "
        "correlations of `DetectResponse.covariance`; the yaw entries are given the heading is right "
        "(see flip_probability)"
    )


class FrameTiming(BaseModel):
    """Milliseconds per stage of the frame's pipeline."""

    bev: float | None
    session_wait: float | None = Field(
        description="waiting for the onnxruntime session while other requests' runs held it (one run at a "
        "time per worker): queueing under concurrent load, not inference"
    )
    inference: float | None = Field(description="the onnxruntime run (a batch's run shared by its frames)")
    decode_nms: float | None
    calibration: float | None


class Frame(BaseModel):
    name: str
    points: int
    points_in_range: int
    detections: list[Detection]
    timing_ms: FrameTiming


class ModelRef(BaseModel):
    name: str
    sha256: str


class DetectResponse(BaseModel):
    model: ModelRef
    calibration_version: int
    calibrated: bool
    covariance: CovarianceInfo
    frames: list[Frame]
    levels: list[float]
    score_threshold: float
    timing_ms: dict[str, float]


class FormattedDocument(BaseModel):
    """``output=nuscenes``: a nuScenes detection-submission document; ``output=ros``: a
    vision_msgs/Detection3DArray as JSON (README, output formats)."""

    model_config = ConfigDict(extra="allow")


# -- ?format=pointcloud2 ----------------------------------------------------------------------------
class PointFieldBody(BaseModel):
    name: str = Field(max_length=64)
    offset: int = Field(ge=0, description="byte offset of the value in each point")
    datatype: int = Field(
        ge=1, le=8, description="1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32, 7 FLOAT32, 8 FLOAT64"
    )
    count: int = Field(1, ge=1)


class PointCloud2Body(BaseModel):
    """A ROS ``sensor_msgs/PointCloud2`` as JSON, the way rosbridge writes it: the layout fields of the
    message and ``data`` in base64 (or a list of byte values). ``header`` is accepted and not used."""

    model_config = ConfigDict(extra="ignore")

    header: dict[str, Any] | None = None
    height: int = Field(1, ge=0)
    width: int = Field(ge=0)
    fields: list[PointFieldBody] = Field(max_length=64)
    is_bigendian: StrictBool = False  # JSON true / false: "yes" or 1 is refused, not read as true
    point_step: int = Field(ge=1, le=1 << 16)
    row_step: int = Field(ge=0)
    data: str | list[Annotated[int, Field(ge=0, le=255)]] = Field(description="the point records, base64")
    is_dense: StrictBool | None = None

    @field_validator("header")
    @classmethod
    def _frame_id_bounded(cls, header: dict[str, Any] | None) -> dict[str, Any] | None:
        """header.frame_id comes back in an output=ros answer: as long as the frame_id parameter may be."""
        fid = (header or {}).get("frame_id")
        if isinstance(fid, str) and len(fid) > 256:
            raise ValueError(f"header.frame_id is {len(fid)} characters, at most 256")
        return header


# -- calibration --------------------------------------------------------------------------------------
class VariableJudgement(BaseModel):
    ece_current: float | None
    ece_new: float | None
    taken: Literal["new", "current"]


class RecalibrateForm(BaseModel):
    """The non-file fields of ``POST /v1/recalibrate`` (files: ``frames``, and ``labels`` or
    ``label_2`` + ``calib``)."""

    model_config = ConfigDict(extra="ignore")

    method: FitMethod = Field(
        AUTO, description="auto: per variable by cross-validated log-loss (score) or CRPS (regressors)"
    )
    holdout: float = Field(0.5, ge=0.0, lt=1.0, description="fraction of frames held out to judge the refit")
    force: bool = Field(False, description="store and activate the refit whole, whatever the hold-out says")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the fit / hold-out split")
    label_region: Literal["auto", "camera", "all"] = Field(
        "auto",
        description="where label_2 files label cars: camera (only in the camera image, as real KITTI: a "
        "detection outside it gives no score sample), all, or auto (camera when the batch holds >= 20 "
        "labels and none outside the image); JSON labels count everywhere",
    )


class RecalibrateResponse(BaseModel):
    frames: int
    version: int
    parent: int
    activated: bool
    reason: str
    method: FitMethod
    decision: Literal["new", "mixed", "kept_current", "no_holdout", "forced"]
    stored: Literal["refit", "combined"]
    per_variable: dict[str, VariableJudgement]
    ece_before: dict[str, float | None] | None
    ece_refit: dict[str, float | None] | None
    ece_after: dict[str, float | None] | None
    label_region: Literal["camera", "all"]
    holdout_frames: int
    fit_frames: int
    n_fit: dict[str, int]
    n_holdout: dict[str, int]
    chosen: dict[str, str]
    curves: dict[str, Any] | None = Field(description="hold-out reliability curves before and after")
    seconds: float


class CalibrationResponse(BaseModel):
    model_config = ConfigDict(extra="allow")  # the version's record: evaluation, reason, pointer, ...

    version: int = Field(ge=0, le=MAX_VERSION)
    parent: int | None
    created_at: str | None
    source: str
    method: str
    chosen: dict[str, str]
    n_samples: dict[str, int]
    fit_metrics: dict[str, Any]
    lineage: list[int] = Field(description="the parents of this version, nearest first")
    read_only: str | None = Field(description="why the store cannot take writes now; null when it can")


class VersionEntry(BaseModel):
    model_config = ConfigDict(extra="allow")

    version: int
    active: bool
    valid: bool
    problem: str | None = None


class VersionsResponse(BaseModel):
    active: int
    versions: list[VersionEntry]


class ActivateResponse(BaseModel):
    version: int
    activated: Literal[True]
