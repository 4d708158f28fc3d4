"""``calidet evaluate``: a bundle, through the service's onnxruntime path, on a KITTI-format split.

Car AP by the official KITTI protocol (detector/evaluation.py: easy / moderate / hard, R40 and R11;
BEV and 3D at IoU 0.7 and 0.5, plus the non-official ``ap_bev_in_range``) and the calibration table of
calibrators/ before and after the bundle's calibrators (with the marginal interval coverage, the coverage of
the 2-D 68 / 95 % ellipses of (x, y) and (x, l) from the served covariance, and the fitted correlations); JSON, reliability plots and, under
``--out``, ``results/<frame>.txt`` in the KITTI result format (for the devkit itself). No torch.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from calibrators import CalibrationSamples, CalibratorSet, samples_from_detections
from detector.bundle import Bundle, load_bundle
from detector.evaluation import calibration_gt, kitti_official, label_region, outside_image
from detector.kitti import KittiDataset, detections_to_objects, write_labels
from detector.runtime import DetectorRuntime


def collect(
    bundle: Bundle,
    data_root: str | Path,
    split: str | None,
    limit: int | None = None,
    threads: int = 2,
    batch: int = 1,
    progress: bool = True,
    ids: list[str] | None = None,
    region: str = "auto",
) -> dict[str, Any]:
    """Run the bundle over a split (or the given frame ids): per-frame detections for AP
    (``(det_boxes, det_scores, objects, gt_boxes, calib)``, in ``ids`` order), and calibration
    samples, concatenated and per frame. ``region``: where the labels exist (``camera``: only in the
    camera image, as real KITTI; ``all``; ``auto``: decided from the labels, :func:`label_region`)."""
    from tqdm import tqdm

    ds = KittiDataset(data_root)
    if ids is None:
        ids = ds.frame_ids(split)
        if not ids:  # an empty split gave a report of NaNs
            raise ValueError(f"{data_root}: split {split!r} holds no frames")
    ids = list(ids)
    if limit:
        ids = ids[:limit]
    rt = DetectorRuntime(bundle, threads=threads)
    results, dets_all = [], []
    t0 = time.time()
    for i in tqdm(range(0, len(ids), batch), desc=f"evaluate {split}", disable=not progress, file=sys.stderr):
        frames = [ds.read(fid) for fid in ids[i : i + batch]]
        dets, _ = rt.detect_batch([f.points for f in frames])
        for f, det in zip(frames, dets, strict=True):
            results.append((det.boxes, det.scores, f.objects, f.boxes, f.calib))
            dets_all.append(det)
    used = label_region(region, (r[2] for r in results))  # real KITTI: labels only in the image
    parts = []
    for det, (_, _, objects, boxes, calib) in zip(dets_all, results, strict=True):
        gt_b, gt_i = calibration_gt(objects, boxes)
        off = outside_image(det.boxes, calib) if used == "camera" else None
        parts.append(samples_from_detections(det, gt_b, gt_i, det_ignore=off))
    return {
        "results": results,
        "ids": ids,
        "label_region": used,
        "samples": CalibrationSamples.concat(parts),
        "parts": parts,
        "frames": len(ids),
        "seconds": time.time() - t0,
    }


def evaluate_bundle(
    bundle_dir: str | Path,
    data_root: str | Path,
    split: str | None,
    out: str | Path | None,
    limit: int | None = None,
    calibrators: str | Path | None = None,
    region: str = "auto",
) -> dict[str, Any]:
    from calibrators.plots import reliability_png

    bundle = load_bundle(bundle_dir)
    cal_path = Path(calibrators) if calibrators else bundle.calibrators_path
    cs = CalibratorSet.load(cal_path, expected_model_sha256=bundle.onnx_sha256)  # before the inference
    got = collect(bundle, data_root, split, limit, region=region)
    samples = got["samples"]
    report = {
        "command": " ".join(["calidet", *sys.argv[1:]]) if sys.argv and "calidet" in sys.argv[0] else None,
        "bundle": str(bundle_dir),
        "onnx_sha256": bundle.onnx_sha256,
        "data": str(data_root),
        "split": split,
        "frames": got["frames"],
        "seconds": got["seconds"],
        "ap_protocol": "KITTI devkit (kitti_object_eval_python), Car; ap_bev_in_range is not official",
        # camera: the labels cover only the camera image (real KITTI), so detections outside it give no
        # classification sample; all: labelled 360 deg (the simulator)
        "calibration_label_region": got["label_region"],
        **kitti_official(got["results"], bundle.geometry),
        "uncalibrated": CalibratorSet.identity().evaluate(samples),
        "calibrated": cs.evaluate(samples),
        "calibrators": str(cal_path),
    }
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(report, indent=1, default=float))
        write_results(out / "results", got["ids"], got["results"])
        samples.save(out / "samples.npz")
        ident = CalibratorSet.identity()
        reliability_png(
            samples.scores,
            samples.correct,
            ident.pit(samples.mean, samples.variance, samples.target, samples.reg_distance),
            f"uncalibrated: {split}",
            out / "reliability_uncalibrated.png",
        )
        reliability_png(
            cs.calibrate_scores(samples.scores),
            samples.correct,
            cs.pit(samples.mean, samples.variance, samples.target, samples.reg_distance),
            f"calibrated: {split}",
            out / "reliability_calibrated.png",
        )
    return report


def write_results(folder: str | Path, ids: list[str], results: list[tuple]) -> None:
    """``folder/<frame id>.txt`` per frame, one KITTI result line per detection (type Car, truncation
    and occlusion -1, alpha, 2D box, h w l, bottom-centre x y z in the rectified camera frame,
    rotation_y, score): what the KITTI devkit and kitti_object_eval_python read."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for fid, (boxes, scores, *_, calib) in zip(ids, results, strict=True):
        write_labels(folder / f"{fid}.txt", detections_to_objects(boxes, scores, calib))


def summary_line(report: dict[str, Any]) -> dict[str, Any]:
    ap = report["ap_bev"]
    return {
        "frames": report["frames"],
        "ap40": {k: round(v["ap40"], 2) if np.isfinite(v["ap40"]) else None for k, v in ap.items()},
        "ap11": {k: round(v["ap11"], 2) if np.isfinite(v["ap11"]) else None for k, v in ap.items()},
        "ap40_3d": {
            k: round(v["ap40"], 2) if np.isfinite(v["ap40"]) else None for k, v in report["ap_3d"].items()
        },
        "avg_ece_uncalibrated": _finite(report["uncalibrated"]["table"]["avg"]),
        "avg_ece_calibrated": _finite(report["calibrated"]["table"]["avg"]),
        # 2-D ellipses of (x, y) and (x, l) from the served covariance, next to the marginal coverage
        "ellipse_coverage_calibrated": _rounded_tree(report["calibrated"].get("ellipse_coverage", {})),
        "coverage_calibrated": _rounded_tree(
            {
                lvl: {n: cov[n] for n in ("dx", "dy", "log_l") if n in cov}
                for lvl, cov in report["calibrated"].get("coverage", {}).items()
            }
        ),
        "correlation_x_l": _finite(
            report["calibrated"].get("correlation", {}).get("fitted", {}).get("x,l", np.nan)
        ),
    }


def _rounded_tree(d: dict[str, Any], nd: int = 4) -> dict[str, Any]:
    return {
        k: _rounded_tree(v, nd) if isinstance(v, dict) else (round(v, nd) if np.isfinite(v) else None)
        for k, v in d.items()
    }


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None
