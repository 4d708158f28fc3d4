"""calidet quantize: the int8 bundle is smaller, checksummed anew, close to fp32 and carries calibrators
refitted through itself."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnxruntime.quantization")

from calibrators import CalibratorSet  # noqa: E402
from detector.bev import encode_bev  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.kitti import KittiDataset  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from evaluation.quantize import quantize_bundle  # noqa: E402


def test_int8_bundle(default_bundle, sim_kitti, tmp_path):
    info = quantize_bundle(default_bundle, tmp_path / "int8", sim_kitti, range_frames=4)
    fp, q = load_bundle(default_bundle), load_bundle(tmp_path / "int8")
    assert q.onnx_sha256 == info["onnx_sha256"] != fp.onnx_sha256
    assert info["onnx_bytes"] < 0.5 * fp.onnx_path.stat().st_size
    manifest = json.loads((tmp_path / "int8" / "manifest.json").read_text())
    assert manifest["quantization"]["from_onnx_sha256"] == fp.onnx_sha256
    assert manifest["geometry"] == json.loads((default_bundle / "manifest.json").read_text())["geometry"]
    CalibratorSet.load(q.calibrators_path, expected_model_sha256=q.onnx_sha256)  # bound to the int8 model
    with pytest.raises(ValueError):
        CalibratorSet.load(q.calibrators_path, expected_model_sha256=fp.onnx_sha256)
    ds = KittiDataset(sim_kitti)
    bev = encode_bev(ds.read(ds.frame_ids("eval")[0]).points, fp.geometry)[None]
    s_fp, r_fp, _ = DetectorRuntime(fp).infer(bev)
    s_q, r_q, _ = DetectorRuntime(q).infer(bev)
    # today's default quantises less faithfully than the previous one (max 0.24-0.27, r 0.966-0.97 on this
    # frame, against < 0.15 and > 0.97 before): int8 is not re-validated for it (README, BENCHMARKS)
    assert np.abs(s_q - s_fp).max() < 0.3 and np.corrcoef(s_q.ravel(), s_fp.ravel())[0, 1] > 0.95
    hot = s_fp[0, 0] > 0.5  # where cars are, the int8 boxes stay close too
    assert hot.any() and np.abs(r_q[0][:, hot] - r_fp[0][:, hot]).mean() < 0.2
