"""Export: a checkpoint -> a model bundle (``detector.onnx``, ``manifest.json``, ``calibrators.json``).

The calibrators are fitted on a recalibration split that training never saw, through the same
onnxruntime path the service runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from detector.bundle import CALIBRATORS_NAME, ONNX_NAME, is_bundle_dir, load_bundle, write_manifest
from detector.staging import staged_dir

from .train import checkpoint_lineage, load_checkpoint


class ExportWrapper(nn.Module):
    """What the ONNX graph computes: score probabilities, normalised means, log-variances."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, bev: torch.Tensor):
        score, reg, logvar = self.model(bev)
        return torch.sigmoid(score), reg, logvar


def export_onnx(
    model: nn.Module, input_shape: tuple[int, int, int], path: str | Path, opset: int = 17
) -> None:
    model.eval()
    dummy = torch.zeros(1, *input_shape)
    torch.onnx.export(
        ExportWrapper(model),
        (dummy,),
        str(path),
        dynamo=False,
        opset_version=opset,
        input_names=["bev"],
        output_names=["score", "reg", "logvar"],
        dynamic_axes={
            "bev": {0: "batch"},
            "score": {0: "batch"},
            "reg": {0: "batch"},
            "logvar": {0: "batch"},
        },
        do_constant_folding=True,
    )


def export_bundle(
    checkpoint: str | Path,
    out: str | Path,
    data_root: str | None = None,
    recal_split: str | None = None,
    method: str = "auto",
    name: str | None = None,
    limit: int | None = None,
    samples: str | Path | None = None,
    cross_fit: str | Path | None = None,
) -> dict[str, Any]:
    """``samples``: fit the calibrators on these saved calibration samples (e.g. the out-of-fold samples
    of ``calidet adapt`` on real frames) instead of running the bundle over ``data_root``'s recal split.
    ``cross_fit``: that adapt report; each part keeps the fitted calibrator only where the cross-fitted
    ones beat none on held-out frames (identity otherwise)."""
    from calibrators import CalibrationSamples, CalibratorSet

    model, cfg, norm, history = load_checkpoint(checkpoint)
    out = Path(out)
    # built beside --out and moved there whole, so a failure (a bad samples file, a bad method) leaves a
    # previous bundle there as it was, not half new; an input named as --out is refused
    inputs = (checkpoint, data_root, samples, cross_fit)
    with staged_dir(out, inputs, replaces=is_bundle_dir) as stage:
        export_onnx(model, cfg.geometry.input_shape, stage / ONNX_NAME)
        params = sum(p.numel() for p in model.parameters())
        manifest = {
            "name": name or cfg.name,
            "class_names": ["Car"],
            "geometry": cfg.geometry.to_dict(),
            "normalisation": norm.to_dict(),
            "decode": cfg.decode.to_dict(),
            "model": {
                "arch": "PIXOR",
                "width": cfg.width,
                "blocks": list(cfg.blocks),
                "parameters": params,
                "outputs": {
                    "score": "sigmoid probability",
                    "reg": "normalised means",
                    "logvar": "log variance of normalised targets",
                },
            },
            "training": {
                "config": cfg.to_dict(),
                "history": history,
                "initialised_from": checkpoint_lineage(checkpoint),
            },
        }
        write_manifest(stage, manifest)
        bundle = load_bundle(stage)
        if samples is not None or data_root:
            from evaluation.evaluate import collect

            fit = (
                CalibrationSamples.load(samples)
                if samples is not None
                else collect(bundle, data_root, recal_split or cfg.recal_split, limit=limit)["samples"]
            )
            if fit.n_cls >= 2 and fit.n_reg >= 2:
                cs = CalibratorSet(method).fit(fit, model_sha256=bundle.onnx_sha256)
                if cross_fit is not None:
                    from .adapt import cross_fit_choice

                    take = cross_fit_choice(json.loads(Path(cross_fit).read_text()))
                    cs = CalibratorSet.combine(CalibratorSet.identity(bundle.onnx_sha256), cs, take)
            else:  # a model that finds nothing yet (a smoke-test run) ships the identity calibrators
                cs = CalibratorSet.identity(bundle.onnx_sha256)
        else:
            cs = CalibratorSet.identity(bundle.onnx_sha256)
        cs.save(stage / CALIBRATORS_NAME)
    return {
        "bundle": str(out),
        "onnx_sha256": bundle.onnx_sha256,
        "parameters": params,
        "calibrators": cs.chosen_,
        "n_samples": cs.n_samples_,
        "onnx_bytes": (out / ONNX_NAME).stat().st_size,
        "fit_table": json.loads(json.dumps(cs.fit_metrics_, default=float)),
    }


def onnx_torch_parity(model: nn.Module, onnx_path: str | Path, bev: np.ndarray) -> float:
    """Largest relative difference between onnxruntime and torch outputs on one input."""
    import onnxruntime as ort

    from .predict import torch_maps

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    ort_out = sess.run(None, {"bev": bev.astype(np.float32)})
    worst = 0.0
    for a, b in zip(ort_out, torch_maps(model, bev), strict=True):
        worst = max(worst, float(np.max(np.abs(a - b) / (np.abs(b) + 1e-3))))
    return worst
