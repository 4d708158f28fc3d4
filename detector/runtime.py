"""The onnxruntime path from a point cloud to detections, shared by the service and ``calidet evaluate``.

points -> :func:`encode_bev` -> ONNX model -> :func:`decode_output`. No torch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .bev import BatchBuffers, BEVEncoder
from .bundle import Bundle
from .decode import Detections, decode_output


@dataclass
class Timing:
    bev_ms: float = 0.0
    inference_ms: float = 0.0
    decode_ms: float = 0.0
    points_in_range: int = 0  # counted by the BEV pass: x_min <= x < x_max, and so for y and z


class DetectorRuntime:
    """One onnxruntime session over a bundle's model."""

    def __init__(
        self, bundle: Bundle, threads: int = 2, optimization: str = "all", spinning: bool = True
    ) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # onnxruntime's pool threads spin (busy-wait) for work after each run by default; "0" makes them
        # block instead, leaving the core to the rest of the request and to concurrent requests
        for pool in ("intra_op", "inter_op"):
            opts.add_session_config_entry(f"session.{pool}.allow_spinning", "1" if spinning else "0")
        opts.graph_optimization_level = {
            "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[optimization]
        self.bundle = bundle
        self.session = ort.InferenceSession(str(bundle.onnx_path), opts, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.encoder = BEVEncoder(bundle.geometry)
        self._inputs = BatchBuffers(bundle.geometry.input_shape)

    def infer(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batch ``(B, C, nx, ny)`` -> score probabilities (B, 1, ..), normalised means and log-variances."""
        score, reg, logvar = self.session.run(None, {self.input_name: np.ascontiguousarray(bev, np.float32)})
        return score, reg, logvar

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
            t0 = time.perf_counter()
            score, reg, logvar = self.infer(batch)
            inf_ms = (time.perf_counter() - t0) * 1e3 / max(len(clouds), 1)
        finally:
            self._inputs.give(batch, dirty)
        dets = []
        for i, t in enumerate(timings):
            t.inference_ms = inf_ms
            t0 = time.perf_counter()
            dets.append(
                decode_output(
                    score[i, 0], reg[i], logvar[i], b.geometry, b.normalisation, b.decode, min_score
                )
            )
            t.decode_ms = (time.perf_counter() - t0) * 1e3
        return dets, timings

    def detect(self, points: np.ndarray) -> Detections:
        return self.detect_batch([points])[0][0]
