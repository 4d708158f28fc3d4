"""The model card (``README.md`` in a bundle), written from the manifest and ``calidet evaluate`` reports,
so every figure in it comes from a file a command wrote."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from detector.codec import REGRESSORS

COLS = ("cls", *REGRESSORS, "avg")


def _f(v: Any, nd: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and v != v) else f"{float(v):.{nd}f}"


def write_model_card(
    bundle: str | Path,
    reports: dict[str, str | Path],
    commands: dict[str, str],
    notes: list[str] | None = None,
) -> Path:
    bundle = Path(bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    cfg = m["training"]["config"]
    hist = m["training"]["history"]
    secs = sum(h.get("epoch_seconds", 0.0) for h in hist)
    g = m["geometry"]
    lines = [
        f"# Model card: {m['name']}",
        "",
        "PIXOR with variance heads (Feng et al. 2019) for **Car** in bird's-eye view, exported to ONNX.",
        "",
        "## Model",
        f"- Input: BEV {g['x_min']}..{g['x_max']} m (x) x {g['y_min']}..{g['y_max']} m (y), z {g['z_min']}..{g['z_max']} m,"
        f" {g['resolution']} m cells, {g['z_resolution']} m height slices + mean reflectance; output at 1/{g['downsample']}.",
        f"- Width {cfg['width']}, bottleneck blocks {cfg['blocks']} per stage, {m['model']['parameters']:,} parameters,"
        f" ONNX sha256 `{m['onnx_sha256'][:16]}...`.",
        "- Heads: score (sigmoid), six regressor means `[cos_yaw, sin_yaw, dx, dy, log_w, log_l]` and their log-variances.",
        "",
        "## Training",
        f"- Data: synthetic kitti64 world, split `{cfg['train_split']}` (see the commands below).",
        f"- Schedule: {cfg['epochs_plain']} epochs plain smooth-L1 regression at lr {cfg['lr']}, then"
        f" {cfg['epochs_attenuated']} epochs loss attenuation (paper Eq. 1) at lr {cfg['lr_attenuated']}; SGD momentum"
        f" {cfg['momentum']}, batch {cfg['batch_size']}, focal loss for the score, calibration-loss weight {cfg['calib_weight']}.",
        f"- Trained {len(hist)} epochs in {secs / 60:.1f} min on this 2-core CPU (torch eager, 2 threads).",
        *(f"- {n}" for n in notes or []),
        "",
        "| epoch | phase | train loss | val AP mod. (R40) | val avg. ECE |",
        "|---|---|---|---|---|",
    ]
    for h in hist:
        v = h.get("val", {})
        lines.append(
            f"| {h['epoch']} | {h['phase']} | {_f(h['train_loss']['total'])} | "
            f"{_f(v.get('ap', {}).get('moderate', {}).get('ap40'), 2)} | {_f(v.get('ece', {}).get('avg'))} |"
        )
    lines += ["", "(val: the first frames of the val split, the torch model, after each epoch.)", ""]
    for name, path in reports.items():
        r = json.loads(Path(path).read_text())
        ap = r["ap_bev"]
        lines += [
            f"## {name}: `{r['split']}` split of `{r['data']}`, {r['frames']} frames",
            "",
            "BEV AP, Car, IoU 0.7 (onnxruntime, the service's path):",
            "",
            "| | easy | moderate | hard |",
            "|---|---|---|---|",
            f"| AP R40 | {_f(ap['easy']['ap40'], 2)} | {_f(ap['moderate']['ap40'], 2)} | {_f(ap['hard']['ap40'], 2)} |",
            f"| AP R11 | {_f(ap['easy']['ap11'], 2)} | {_f(ap['moderate']['ap11'], 2)} | {_f(ap['hard']['ap11'], 2)} |",
            f"| cars counted | {ap['easy']['n_gt']} | {ap['moderate']['n_gt']} | {ap['hard']['n_gt']} |",
            "",
            f"ECE ({r['uncalibrated']['n_cls']} scored detections, {r['uncalibrated']['n_reg']} matched boxes);"
            " calibrators fitted on the kitti64 recal split:",
            "",
            "| | " + " | ".join(COLS) + " |",
            "|---|" + "---|" * len(COLS),
        ]
        for tag in ("uncalibrated", "calibrated"):
            t = r[tag]["table"]
            lines.append(f"| {tag} | " + " | ".join(_f(t.get(c)) for c in COLS) + " |")
        cov_u, cov_c = (
            r["uncalibrated"]["coverage"].get("0.95", {}),
            r["calibrated"]["coverage"].get("0.95", {}),
        )
        lines += [
            "",
            "95 % interval coverage (nominal 0.95): "
            + ", ".join(f"{n} {_f(cov_u.get(n), 2)} -> {_f(cov_c.get(n), 2)}" for n in REGRESSORS),
            "",
        ]
    lines += ["## How every figure here was made", "", "```bash"]
    lines += [c for c in commands.values()]
    lines += ["```", ""]
    path = bundle / "README.md"
    path.write_text("\n".join(lines))
    return path
