"""The onnxruntime path from a point cloud to detections, shared by the service and ``calidet evaluate``.

points -> :func:`encode_bev` -> ONNX model -> :func:`decode_output`. No torch.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .bev import BatchBuffers, BEVEncoder
from .boxes import bev_iou_matrix
from .bundle import Bundle
from .decode import Detections, decode_output
from .nms import rotated_nms

log = logging.getLogger("calidet.runtime")

CPU = "CPUExecutionProvider"
# CALIDET_PROVIDERS' short names -> onnxruntime execution providers (the full names are accepted too)
PROVIDERS: dict[str, str] = {
    "cpu": CPU,
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "rocm": "ROCMExecutionProvider",
    "migraphx": "MIGraphXExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "directml": "DmlExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
}


def parse_providers(spec: str | Sequence[str]) -> list[str]:
    """``"cuda,cpu"`` (or a list of names) -> onnxruntime provider names in order of preference, CPU
    always last as the fallback. Unknown or repeated names raise ValueError."""
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    by_lower = {**PROVIDERS, **{v.lower(): v for v in PROVIDERS.values()}}
    out: list[str] = []
    for raw in names:
        name = raw.strip().lower()
        if not name:
            raise ValueError(f"empty provider name in {spec!r}")
        if name not in by_lower:
            raise ValueError(
                f"unknown onnxruntime execution provider {raw.strip()!r}; known: {', '.join(PROVIDERS)}"
            )
        provider = by_lower[name]
        if provider in out:
            raise ValueError(f"provider {raw.strip()!r} given twice in {spec!r}")
        out.append(provider)
    if CPU in out and out[-1] != CPU:
        raise ValueError(f"cpu must come last in {spec!r}: it is the fallback of every other provider")
    return [*out, CPU] if CPU not in out else out


SPINNING = ("run", "on", "off")
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def spinning_mode(value: object) -> str:
    """onnxruntime thread spinning as one of :data:`SPINNING`: ``run`` (spin while a run is active, stop
    when it returns), ``on`` (onnxruntime's default: go on spinning after it), ``off`` (never); booleans
    and their usual spellings mean ``on`` / ``off``. ValueError otherwise."""
    if isinstance(value, bool):
        return "on" if value else "off"
    v = str(value).strip().lower() if isinstance(value, str | int) else None
    if v in SPINNING:
        return v
    if v in _TRUE or v in _FALSE:
        return "on" if v in _TRUE else "off"
    raise ValueError(f"onnx spinning {value!r}: expected one of {', '.join(SPINNING)} (or true / false)")


@dataclass
class Timing:
    bev_ms: float = 0.0
    session_wait_ms: float = 0.0  # queued for the session while another request's run held it
    inference_ms: float = 0.0  # the onnxruntime run itself, per cloud of the batch
    decode_ms: float = 0.0
    points_in_range: int = 0  # counted by the BEV pass: x_min <= x < x_max, and so for y and z


class DetectorRuntime:
    """One onnxruntime session over a bundle's model."""

    def __init__(
        self,
        bundle: Bundle,
        threads: int = 2,
        optimization: str = "all",
        providers: str | Sequence[str] = ("cpu",),
        spinning: str | bool = "on",
    ) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # onnxruntime's pool threads spin (busy-wait) for work, and go on spinning after each run by
        # default ("on"); "run" stops them as soon as a run returns, "off" makes them block always
        self.spinning = spinning_mode(spinning)
        for pool in ("intra_op", "inter_op"):
            opts.add_session_config_entry(
                f"session.{pool}.allow_spinning", "0" if self.spinning == "off" else "1"
            )
        if self.spinning == "run":
            opts.add_session_config_entry("session.force_spinning_stop", "1")
        opts.graph_optimization_level = {
            "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[optimization]
        self.bundle = bundle
        self.requested_providers = parse_providers(providers)
        available = ort.get_available_providers()
        usable = [p for p in self.requested_providers if p in available]
        for p in self.requested_providers:
            if p not in available:
                log.warning(
                    "onnxruntime execution provider %s is not available in this onnxruntime build "
                    "(available: %s); falling back to %s",
                    p,
                    ", ".join(available),
                    ", ".join(usable),
                )
        self.session = ort.InferenceSession(str(bundle.onnx_path), opts, providers=usable)
        # what the session really uses: a provider the build has can still fail to start (no driver)
        self.providers: list[str] = list(self.session.get_providers())
        self.missing_providers = [p for p in self.requested_providers if p not in self.providers]
        for p in self.missing_providers:
            if p in available:
                log.warning(
                    "onnxruntime execution provider %s did not start; running on %s", p, self.providers
                )
        self.input_name = self.session.get_inputs()[0].name
        self.encoder = BEVEncoder(bundle.geometry)
        self._inputs = BatchBuffers(bundle.geometry.input_shape)
        # onnxruntime runs are serialised: its threads already fill the cores, and a second run at once
        # would only share them; meanwhile another request's parse, BEV and decoding go on in its thread
        self._run_lock = threading.Lock()

    def infer(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batch ``(B, C, nx, ny)`` -> score probabilities (B, 1, ..), normalised means and log-variances."""
        return self._run(bev)[0]

    def _run(self, bev: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], float, float]:
        """:meth:`infer`'s outputs, the seconds spent waiting for the session and those of the run: under
        concurrent requests the wait is another request's run, not this one's inference."""
        x = np.ascontiguousarray(bev, np.float32)
        t0 = time.perf_counter()
        with self._run_lock:  # one run at a time: concurrent requests overlap around it, not inside it
            t1 = time.perf_counter()
            score, reg, logvar = self.session.run(None, {self.input_name: x})
        return (score, reg, logvar), t1 - t0, time.perf_counter() - t1

    def detect_batch(
        self, clouds: list[np.ndarray], min_score: float = 0.0
    ) -> tuple[list[Detections], list[Timing]]:
        """Detections per cloud; ``min_score`` (raw) skips decoding what the caller would drop."""
        b = self.bundle
        timings = [Timing() for _ in clouds]
        # encoded straight into a reused input tensor (encode_bev's result, bit for bit)
        batch, dirty = self._inputs.take(len(clouds))
        try:
            for i, (t, pts) in enumerate(zip(timings, clouds, strict=True)):
                t0 = time.perf_counter()
                was, dirty[i] = dirty[i], True  # a row left half-written by an error is cleared whole
                t.points_in_range, dirty[i] = self.encoder.encode(pts, batch[i], was)
                t.bev_ms = (time.perf_counter() - t0) * 1e3
            (score, reg, logvar), wait_s, run_s = self._run(batch)
        finally:
            self._inputs.give(batch, dirty)
        dets = []
        for i, t in enumerate(timings):
            t.session_wait_ms = wait_s * 1e3  # every cloud of the batch waited the whole wait
            t.inference_ms = run_s * 1e3 / max(len(clouds), 1)
            t0 = time.perf_counter()
            dets.append(
                decode_output(
                    score[i, 0], reg[i], logvar[i], b.geometry, b.normalisation, b.decode, min_score
                )
            )
            t.decode_ms = (time.perf_counter() - t0) * 1e3
        return dets, timings

    def warm_up(self) -> None:
        """A detection of a one-point cloud, writable and read-only (numba compiles each kind apart; a
        parsed body is a read-only view of its bytes), one NMS and one IoU matrix of two boxes: numba's
        kernels compiled (or loaded from its cache) and onnxruntime's first run done before a request
        pays for them."""
        cloud = np.zeros((1, 4), np.float32)
        self.detect_batch([cloud])
        cloud.flags.writeable = False
        self.detect_batch([cloud])
        boxes = np.array([[0.0, 0, 0, 4, 2, 1, 0], [1.0, 0, 0, 4, 2, 1, 0]])
        rotated_nms(boxes, np.array([0.9, 0.8]))
        bev_iou_matrix(boxes, boxes)  # matching: /v1/recalibrate's

    def detect(self, points: np.ndarray) -> Detections:
        return self.detect_batch([points])[0][0]
