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


INPUT_CHANNEL = {
    "reflectance": "mean reflectance",
    "density": "point density (log-count; no reflectance)",
    "none": "no intensity channel",
}


def _history_table(hist: list[dict], caption: str) -> list[str]:
    lines = [
        "| epoch | phase | train loss | val AP mod. (R40) | val avg. ECE |",
        "|---|---|---|---|---|",
    ]
    for h in hist:
        v = h.get("val", {})
        lines.append(
            f"| {h['epoch']} | {h['phase']} | {_f(h['train_loss']['total'])} | "
            f"{_f(v.get('ap', {}).get('moderate', {}).get('ap40'), 2)} | {_f(v.get('ece', {}).get('avg'))} |"
        )
    return [*lines, "", caption, ""]


def _stage_rows(stages: dict[str, tuple[str | Path, str | Path]]) -> list[str]:
    """The recipe table: each stage's real and simulated BEV AP (official protocol) and avg ECE."""
    lines = [
        "| stage | real dev BEV AP mod. R40 | real avg ECE uncal. -> cal. | kitti64 eval BEV AP mod. R40 |",
        "|---|---|---|---|",
    ]
    for name, (real, sim) in stages.items():
        r = json.loads(Path(real).read_text())
        k = json.loads(Path(sim).read_text())
        lines.append(
            f"| {name} | {_f(r['ap_bev']['moderate']['ap40'], 2)} ({r['frames']} frames) | "
            f"{_f(r['uncalibrated']['table']['avg'])} -> {_f(r['calibrated']['table']['avg'])} | "
            f"{_f(k['ap_bev']['moderate']['ap40'], 2)} ({k['frames']} frames) |"
        )
    return [*lines, ""]


def _adapt_section(a: dict[str, Any]) -> list[str]:
    """Out-of-fold AP and cross-fitted calibration of ``calidet adapt`` on the real frames."""
    oof = a["out_of_fold"]
    lines = [
        "## Real KITTI: out-of-fold (cross-fitted) figures",
        "",
        f"{len(a['frames'])} real frames (`{a['real_root']}`, ImageSets/dev.txt). Two fine-tunes, each on one half"
        " of the sorted ids, each predicting the other half: every detection below comes from a model that"
        " did not see its frame. The shipped model is the same fine-tune on all of them.",
        "",
        "| folds | fine-tuned on | predicted |",
        "|---|---|---|",
        *(f"| {f['fold']} | `{f['fine_tuned_on']}` | {', '.join(f['held_out'])} |" for f in a["folds"]),
        "",
        "Official KITTI protocol, Car, pooled out-of-fold detections:",
        "",
        "| | easy | moderate | hard |",
        "|---|---|---|---|",
    ]
    for key, label in (
        ("ap_bev", "BEV AP@0.7 R40"),
        ("ap_3d", "3D AP@0.7 R40"),
        ("ap_bev_iou05", "BEV AP@0.5 R40"),
    ):
        ap = oof[key]
        lines.append(
            f"| {label} | " + " | ".join(_f(ap[d]["ap40"], 2) for d in ("easy", "moderate", "hard")) + " |"
        )
    ap = oof["ap_bev"]
    lines += [
        f"| cars counted | {ap['easy']['n_gt']} | {ap['moderate']['n_gt']} | {ap['hard']['n_gt']} |",
        "",
        "Calibration, cross-fitted: calibrators fitted (`CalibratorSet.fit`, as `/v1/recalibrate`) on one"
        " half's out-of-fold samples, evaluated on the other half's:",
        "",
        "| fitted on -> evaluated on | n fit (cls / reg) | avg ECE uncal. -> cal. | 95 % coverage dx, dy, log_w, log_l |",
        "|---|---|---|---|",
    ]
    for name, c in a["cross_fitted_calibration"].items():
        if "skipped" in c:
            lines.append(f"| {name} | {c['skipped']} | | |")
            continue
        cov = c["calibrated"]["coverage"].get("0.95", {})
        lines.append(
            f"| {name} -> other half | {c['n_fit']['cls']} / {c['n_fit']['reg']} | "
            f"{_f(c['uncalibrated']['table']['avg'])} -> {_f(c['calibrated']['table']['avg'])} | "
            + ", ".join(_f(cov.get(n), 2) for n in ("dx", "dy", "log_w", "log_l"))
            + " |"
        )
    return [*lines, ""]


def _ablation_rows(ablations: dict[str, str | Path]) -> list[str]:
    """Fine-tune recipes side by side, each by its ``calidet adapt`` report: out-of-fold official AP on the
    real frames and the cross-fitted calibration (the same measurement for every row)."""
    lines = [
        "## The real fine-tune, piece by piece (out of fold)",
        "",
        "Each row is a `calidet adapt` run (two cross-fitted folds) from the pre-trained checkpoint its label"
        " names: its pooled out-of-fold detections by the official protocol, and each fold's calibrators"
        " judged on the other fold. One run per row: the fine-tune's own seed noise is not in it.",
        "",
        "| fine-tune | BEV AP@0.7 R40 easy / mod. / hard | mod. per fold | BEV AP@0.5 mod. | cross-fitted avg ECE per fold |",
        "|---|---|---|---|---|",
    ]
    for name, path in ablations.items():
        a = json.loads(Path(path).read_text())
        oof = a["out_of_fold"]
        ap = " / ".join(_f(oof["ap_bev"][d]["ap40"], 2) for d in ("easy", "moderate", "hard"))
        folds = " / ".join(_f(f["ap_bev"]["moderate"]["ap40"], 2) for f in a["folds"])
        ece = " / ".join(
            "skipped" if "skipped" in c else _f(c["calibrated"]["table"]["avg"])
            for c in a["cross_fitted_calibration"].values()
        )
        lines.append(
            f"| {name} | {ap} | {folds} | {_f(oof['ap_bev_iou05']['moderate']['ap40'], 2)} | {ece} |"
        )
    return [*lines, ""]


def _refit_section(name: str, doc: dict[str, Any]) -> list[str]:
    """A refit over /v1/recalibrate on real frames, judged on others (``benchmarks/real_refit.py``'s JSON):
    avg ECE and 95 % coverage pooled over its runs, rows in the order the runs list them."""
    if "halves" not in doc or "pooled_ece" not in doc:
        raise ValueError(
            f"refit report {name!r}: no pooled figures (a single run; real_refit.py --both-halves or --unseen)"
        )
    runs = [r for r in doc["halves"] if "skipped" not in r]
    skipped = len(doc["halves"]) - len(runs)
    cars = sum(r["eval_samples"]["matched"] for r in runs)
    floor = doc.get("noise_floor_regressor_ece", {})
    within = doc.get("runs_mean_regressor_ece", {})
    lines = [
        f"## A refit on real frames: {name}",
        "",
        f"{len(runs)} runs{f' ({skipped} skipped: too few cars to fit)' if skipped else ''}, {cars} held-out"
        " cars in all; each run refitted over `/v1/recalibrate` on"
        f" {len(runs[0]['fit_frames'])} real frames and judged on {len(runs[0]['eval_frames'])} others."
        f" A perfectly calibrated regressor scores {_f(floor.get('per_run'))} within a run and"
        f" {_f(floor.get('pooled'))} pooled, from the few cars alone.",
        "",
        "| calibrators | avg ECE, pooled | regressors' ECE within a run | 95 % coverage x / y / l / w, pooled |",
        "|---|---|---|---|",
    ]
    for (label, ece), cover in zip(doc["pooled_ece"].items(), doc["pooled_coverage95"].values(), strict=True):
        cov = " / ".join(_f(cover.get(k), 2) for k in ("x", "y", "l", "w"))
        lines.append(f"| {label} | {_f(ece.get('avg'))} | {_f(within.get(label))} | {cov} |")
    return [*lines, ""]


def write_model_card(
    bundle: str | Path,
    reports: dict[str, str | Path],
    commands: dict[str, str],
    notes: list[str] | None = None,
    pretrain_history: str | Path | None = None,
    adapt_report: str | Path | None = None,
    stages: dict[str, tuple[str | Path, str | Path]] | None = None,
    calibration_note: str = "calibrators fitted on the kitti64 recal split",
    refits: dict[str, str | Path] | None = None,
    ablations: dict[str, str | Path] | None = None,
) -> Path:
    bundle = Path(bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    cfg = m["training"]["config"]
    hist = m["training"]["history"]
    lineage = m["training"].get("initialised_from") or []
    if pretrain_history:
        pre = json.loads(Path(pretrain_history).read_text())
    else:  # the bundle's own record of the run it was fine-tuned from
        pre = lineage[0]["history"] if lineage else []
    secs = sum(h.get("epoch_seconds", 0.0) for h in [*pre, *hist])
    g = m["geometry"]
    channel = INPUT_CHANNEL.get(g.get("intensity_channel", "reflectance"), g.get("intensity_channel"))
    lines = [
        f"# Model card: {m['name']}",
        "",
        "PIXOR with variance heads (Feng et al. 2019) for **Car** in bird's-eye view, exported to ONNX.",
        "",
        "## Model",
        f"- Input: BEV {g['x_min']}..{g['x_max']} m (x) x {g['y_min']}..{g['y_max']} m (y), z {g['z_min']}..{g['z_max']} m,"
        f" {g['resolution']} m cells, {g['z_resolution']} m height slices + {channel}; output at 1/{g['downsample']}.",
        f"- Width {cfg['width']}, bottleneck blocks {cfg['blocks']} per stage, {m['model']['parameters']:,} parameters,"
        f" ONNX sha256 `{m['onnx_sha256'][:16]}...`.",
        "- Heads: score (sigmoid), six regressor means `[cos_yaw, sin_yaw, dx, dy, log_w, log_l]` and their log-variances.",
        "",
        "## Training",
        *(
            [f"- Pre-training: synthetic kitti64 world, {len(pre)} epochs (table below), then fine-tuning."]
            if pre
            else []
        ),
        f"- Data{' (fine-tune)' if pre else ''}: split `{cfg['train_split']}` (see the commands below)"
        + (f", label region `{cfg.get('label_fov', 'all')}`." if pre else "."),
        f"- Schedule: {cfg['epochs_plain']} epochs plain smooth-L1 regression at lr {cfg['lr']}, then"
        f" {cfg['epochs_attenuated']} epochs loss attenuation (paper Eq. 1) at lr {cfg['lr_attenuated']}; SGD momentum"
        f" {cfg['momentum']}, batch {cfg['batch_size']}, focal loss for the score, calibration-loss weight {cfg['calib_weight']}.",
        f"- Trained {len(pre) + len(hist)} epochs in {secs / 60:.1f} min on this 2-core CPU (torch eager,"
        f" {cfg.get('threads', 2)} thread(s)).",
        *(f"- {n}" for n in notes or []),
        "",
    ]
    if pre:
        lines += _history_table(pre, "(pre-training; val: the first frames of the kitti64 val split, torch.)")
    lines += _history_table(
        hist, "(val: the first frames of the val split, the torch model, after each epoch.)"
    )
    if stages:
        lines += ["## The recipe, stage by stage", "", *_stage_rows(stages)]
    if adapt_report:
        lines += _adapt_section(json.loads(Path(adapt_report).read_text()))
    if ablations:
        lines += _ablation_rows(ablations)
    for name, path in (refits or {}).items():
        lines += _refit_section(name, json.loads(Path(path).read_text()))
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
            f" {calibration_note}:",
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
