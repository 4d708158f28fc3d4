"""``calidet quantize``: a bundle -> an int8 bundle (static QDQ quantisation, per-channel int8 weights,
uint8 activations), with activation ranges from training frames and calibrators refitted on the recal
split through the quantised model itself, since quantisation moves scores and variances. No torch."""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from calibrators import CalibratorSet
from detector.bev import encode_bev
from detector.bundle import CALIBRATORS_NAME, ONNX_NAME, is_bundle_dir, load_bundle, write_manifest
from detector.kitti import KittiDataset
from detector.staging import staged_dir

# ops between a head's last linear layer and the graph output that keep its values' meaning
_PASS_THROUGH = {"Sigmoid", "Tanh", "Exp", "Softplus", "Clip", "Identity", "Reshape", "Transpose", "Flatten",
                 "Squeeze", "Unsqueeze"}  # fmt: skip
_LINEAR = {"Conv", "ConvTranspose", "Gemm", "MatMul"}


def output_heads(model_path: str | Path) -> list[str]:
    """Names of the nodes from each graph output back to the linear layer that computes it (through
    activations and reshapes: the score's sigmoid, say): the heads that emit scores, boxes and
    variances. A graph whose output reaches no such layer, or whose nodes lack unique names, is refused."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    names = [n.name for n in graph.node]
    if any(not n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"{model_path}: graph nodes need unique names to keep the heads float")
    producer = {out: n for n in graph.node for out in n.output}
    heads: set[str] = set()
    for out in graph.output:
        node = producer.get(out.name)
        path = []
        while node is not None and node.op_type in _PASS_THROUGH:
            path.append(node.name)
            node = producer.get(node.input[0])
        if node is None or node.op_type not in _LINEAR:
            raise ValueError(f"{model_path}: output {out.name!r} comes from no Conv / Gemm / MatMul head")
        heads.update([*path, node.name])
    return sorted(heads)


def quantize_onnx(
    src: str | Path, dst: str | Path, inputs: Iterable[np.ndarray], float_heads: bool = True
) -> list[str]:
    """Static QDQ int8 quantisation of an ONNX model; ``inputs`` are BEV batches that set the activation
    ranges (consumed once). With ``float_heads`` the output heads stay float: quantised, the six
    regression channels and the six log-variances would each share one uint8 range. Returns the nodes
    kept float."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(inputs)

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {"bev": x}

    keep_float = output_heads(src) if float_heads else []
    with tempfile.TemporaryDirectory() as tmp:  # the quantiser writes helper files beside its input
        shutil.copy(src, Path(tmp) / "fp32.onnx")
        quantize_static(
            str(Path(tmp) / "fp32.onnx"),
            str(dst),
            Frames(),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            nodes_to_exclude=keep_float,
        )
    return keep_float


def quantize_bundle(
    src: str | Path,
    out: str | Path,
    data_root: str | Path,
    range_split: str = "train",
    range_frames: int = 32,
    recal_split: str = "recal",
    method: str = "auto",
    limit: int | None = None,
    float_heads: bool = True,
) -> dict[str, Any]:
    # what the quantiser needs (the train extra's onnx), imported before any work
    import onnx  # noqa: F401
    import onnxruntime.quantization  # noqa: F401

    from .evaluate import collect

    bundle = load_bundle(src)
    ds = KittiDataset(data_root)
    ids = ds.frame_ids(range_split)[:range_frames]
    if not ids:
        raise ValueError(f"{data_root}: split {range_split!r} has no frames for the activation ranges")
    out = Path(out)
    # built beside --out and moved there whole: an input named as --out, or a directory that is not a
    # bundle, is refused; a failure leaves a previous bundle there as it was
    with staged_dir(out, (src, data_root), replaces=is_bundle_dir) as stage:
        frames = (encode_bev(ds.read(f).points, bundle.geometry)[None] for f in ids)
        kept_float = quantize_onnx(bundle.onnx_path, stage / ONNX_NAME, frames, float_heads=float_heads)
        manifest = json.loads((Path(src) / "manifest.json").read_text())
        manifest["name"] = f"{bundle.name}-int8"
        manifest["quantization"] = {
            "from_onnx_sha256": bundle.onnx_sha256,
            "format": "QDQ",
            "weights": "int8 per channel",
            "activations": "uint8",
            "ranges_from": f"{range_split}[:{len(ids)}]",
            "float_nodes": kept_float,
        }
        write_manifest(stage, manifest)
        q = load_bundle(stage)
        samples = collect(q, data_root, recal_split, limit=limit, progress=False)["samples"]
        cs = CalibratorSet(method).fit(samples, model_sha256=q.onnx_sha256)
        cs.save(stage / CALIBRATORS_NAME)
    return {
        "bundle": str(out),
        "onnx_sha256": q.onnx_sha256,
        "onnx_bytes": (out / ONNX_NAME).stat().st_size,
        "calibrators": cs.chosen_,
        "n_samples": cs.n_samples_,
    }
