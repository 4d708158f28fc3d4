"""The model card is written from files: the manifest, evaluate reports, the adapt report."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from evaluation.modelcard import write_model_card

ROOT = Path(__file__).resolve().parents[2]


PREV = ROOT / "reports" / "previous"


def _adapt_report(real: dict) -> dict:
    cal = {
        "table": {"avg": 0.04},
        "coverage": {"0.95": {"dx": 0.93, "dy": 0.95, "log_w": 0.97, "log_l": 0.91}},
    }
    return {
        "real_root": "../shared/data/real/kitti",
        "frames": ["000000", "000001"],
        "folds": [
            {"fold": 0, "fine_tuned_on": "dev[1:]", "held_out": ["000000"]},
            {"fold": 1, "fine_tuned_on": "dev[:1]", "held_out": ["000001"]},
        ],
        "out_of_fold": {k: real[k] for k in ("ap_bev", "ap_3d", "ap_bev_iou05")},
        "cross_fitted_calibration": {
            "fit_fold0": {
                "n_fit": {"cls": 40, "reg": 12},
                "uncalibrated": {"table": {"avg": 0.2}},
                "calibrated": cal,
            },
            "fit_fold1": {"skipped": "too few samples: fit 1/0"},
        },
    }


def test_model_card_from_manifest_reports_and_adapt(tmp_path):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    shutil.copy(ROOT / "models" / "default" / "manifest.json", bundle / "manifest.json")
    real = json.loads((PREV / "real_dev" / "metrics.json").read_text())
    (tmp_path / "adapt.json").write_text(json.dumps(_adapt_report(real)))
    hist = json.loads((bundle / "manifest.json").read_text())["training"]["history"]
    (tmp_path / "history.json").write_text(json.dumps(hist[:2]))
    path = write_model_card(
        bundle,
        {"real frames": PREV / "real_dev" / "metrics.json"},
        {"0": "calidet evaluate ..."},
        pretrain_history=tmp_path / "history.json",
        adapt_report=tmp_path / "adapt.json",
        stages={"previous": (PREV / "real_dev" / "metrics.json", PREV / "kitti64_eval" / "metrics.json")},
        calibration_note="fitted on the test's samples",
    )
    text = path.read_text()
    moderate = real["ap_bev"]["moderate"]["ap40"]
    sim = json.loads((PREV / "kitti64_eval" / "metrics.json").read_text())["ap_bev"]["moderate"]["ap40"]
    assert f"| previous | {moderate:.2f} (24 frames) |" in text and f"{sim:.2f} (300 frames)" in text
    assert "## Real KITTI: out-of-fold (cross-fitted) figures" in text
    assert "| fit_fold0 -> other half | 40 / 12 | 0.200 -> 0.040 | 0.93, 0.95, 0.97, 0.91 |" in text
    assert "too few samples: fit 1/0" in text
    from evaluation.modelcard import INPUT_CHANNEL

    g = json.loads((bundle / "manifest.json").read_text())["geometry"]
    assert "fitted on the test's samples:" in text
    assert INPUT_CHANNEL[g.get("intensity_channel", "reflectance")] in text
    first = hist[0]
    row = f"| {first['epoch']} | {first['phase']} | {first['train_loss']['total']:.3f} |"
    assert text.count(row) >= 2  # in the given pre-training history and in the bundle's own


def test_model_card_renders_a_real_refit_report(tmp_path):
    """``--refit``: benchmarks/real_refit.py's pooled figures, one row per calibrator, in the order the
    report lists them (the ECE and coverage tables name their rows differently)."""
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    shutil.copy(ROOT / "models" / "default" / "manifest.json", bundle / "manifest.json")
    source = ROOT / "reports" / "default" / "real_refit_pretrained" / "real_refit.json"
    doc = json.loads(source.read_text())
    path = write_model_card(bundle, {}, {}, refits={"the pre-trained checkpoint": source})
    text = path.read_text()
    assert "## A refit on real frames: the pre-trained checkpoint" in text
    cars = sum(r["eval_samples"]["matched"] for r in doc["halves"])
    assert f"{len(doc['halves'])} runs, {cars} held-out cars" in text
    label = "affine+smoothed-isotonic+conformal refit"
    ece = doc["pooled_ece"][label]["avg"]
    cover = list(doc["pooled_coverage95"].values())[list(doc["pooled_ece"]).index(label)]
    row = f"| {label} | {ece:.3f} | {doc['runs_mean_regressor_ece'][label]:.3f} | " + " / ".join(
        f"{cover[k]:.2f}" for k in ("x", "y", "l", "w")
    )
    assert row in text


def test_model_card_refit_section_counts_skipped_runs_and_refuses_a_single_run(tmp_path):
    import pytest

    bundle = tmp_path / "bundle"
    bundle.mkdir()
    shutil.copy(ROOT / "models" / "default" / "manifest.json", bundle / "manifest.json")
    doc = json.loads((ROOT / "reports" / "default" / "real_refit_unseen" / "real_refit.json").read_text())
    doc["halves"].append({"fold": 1, "fine_tuned_on": "dev[:12]", "fit_half": 1, "skipped": "too few cars"})
    (tmp_path / "skipped.json").write_text(json.dumps(doc))
    text = write_model_card(bundle, {}, {}, refits={"unseen": tmp_path / "skipped.json"}).read_text()
    assert f"{len(doc['halves']) - 1} runs (1 skipped: too few cars to fit)" in text
    (tmp_path / "single.json").write_text(json.dumps(doc["halves"][0]))
    with pytest.raises(ValueError, match="no pooled figures"):
        write_model_card(bundle, {}, {}, refits={"single": tmp_path / "single.json"})


def test_model_card_lays_fine_tune_ablations_side_by_side(tmp_path):
    """``--fine-tune-ablation``: one row per calidet adapt report, from its own out-of-fold figures."""
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    shutil.copy(ROOT / "models" / "default" / "manifest.json", bundle / "manifest.json")
    runs = ROOT / "reports" / "ablation-gtsample-finetune"
    text = write_model_card(
        bundle,
        {},
        {},
        ablations={"shipped recipe": runs / "baseline_adapt.json", "+ gt sampling": runs / "adapt.json"},
    ).read_text()
    assert "## The real fine-tune, piece by piece (out of fold)" in text
    for name, file in (("shipped recipe", "baseline_adapt.json"), ("+ gt sampling", "adapt.json")):
        a = json.loads((runs / file).read_text())
        ap = a["out_of_fold"]["ap_bev"]
        folds = " / ".join(f"{f['ap_bev']['moderate']['ap40']:.2f}" for f in a["folds"])
        easy, mod, hard = (f"{ap[d]['ap40']:.2f}" for d in ("easy", "moderate", "hard"))
        iou05 = f"{a['out_of_fold']['ap_bev_iou05']['moderate']['ap40']:.2f}"
        ece = " / ".join(
            f"{c['calibrated']['table']['avg']:.3f}" for c in a["cross_fitted_calibration"].values()
        )
        assert f"| {name} | {easy} / {mod} / {hard} | {folds} | {iou05} | {ece} |" in text
    assert text.index("| shipped recipe |") < text.index("| + gt sampling |")
