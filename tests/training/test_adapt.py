"""calidet adapt: cross-fitted fine-tunes on real KITTI frames, out-of-fold measurement, shipped fit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from training.adapt import make_folds

ROOT = Path(__file__).resolve().parents[2]


def test_folds_partition_the_sorted_ids_and_never_train_on_their_held_block():
    from training.data import parse_split

    ids = [f"{i:06d}" for i in (7, 3, 11, 1, 5)]
    folds = make_folds(ids, 2)
    held = [i for f in folds for i in f.held]
    assert sorted(held) == sorted(ids) and len(held) == len(set(held))
    for f in folds:
        name, sl = parse_split(f.train_spec)
        trained = sorted(ids)[sl]
        assert name == "dev" and not set(trained) & set(f.held)
        assert sorted(trained + f.held) == sorted(ids)
        held_name, held_sl = parse_split(f.held_spec)
        assert sorted(ids)[held_sl] == f.held
    with pytest.raises(ValueError):
        make_folds(ids, 3)


def test_adapt_end_to_end_on_real_frames(sim_kitti, real_data, tmp_path):
    from calibrators import CalibrationSamples, CalibratorSet
    from detector.bundle import load_bundle
    from training.adapt import adapt
    from training.config import TrainConfig
    from training.export import export_bundle
    from training.train import train

    pre = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    pre.max_frames, pre.epochs_plain, pre.epochs_attenuated, pre.val_frames = 4, 1, 0, 0
    train(pre, str(sim_kitti), tmp_path / "pre", progress=False)

    ft = yaml.safe_load((ROOT / "configs" / "finetune-real.yaml").read_text())
    tiny = yaml.safe_load((ROOT / "configs" / "tiny.yaml").read_text())
    ft.update({k: tiny[k] for k in ("geometry", "width", "blocks")})
    ft.update(epochs_attenuated=1, max_frames=4, val_frames=2, workers=0, mix_ratio=0.0)
    cfg_path = tmp_path / "ft.yaml"
    cfg_path.write_text(yaml.safe_dump(ft))

    real = str(real_data / "kitti")
    # an ablation's run: the folds and their out-of-fold figures, no fine-tune on all frames
    folds_only = adapt(
        cfg_path, tmp_path / "pre" / "last.pt", real, tmp_path / "adapt", progress=False, final=False, seed=3
    )
    assert folds_only["shipped_checkpoint"] is None and folds_only["shipped_model_saw"] is None
    assert folds_only["config"]["seed"] == 3
    assert not (tmp_path / "adapt" / "all").exists()
    assert folds_only["out_of_fold"]["ap_bev"]["moderate"]["n_gt"] > 0
    # the same folds under another seed are not resumed: they would report the seed-3 run's figures
    with pytest.raises(ValueError, match="another seed"):
        adapt(cfg_path, tmp_path / "pre" / "last.pt", real, tmp_path / "adapt", progress=False)
    # the full run under the same config resumes the finished folds and adds the shipped fine-tune
    report = adapt(cfg_path, tmp_path / "pre" / "last.pt", real, tmp_path / "adapt", progress=False, seed=3)
    assert report["init"] == str(tmp_path / "pre" / "last.pt") and len(report["init_sha256"]) == 64
    assert report["out_of_fold"]["ap_bev"] == folds_only["out_of_fold"]["ap_bev"]

    ids = report["frames"]
    assert len(ids) == 24
    held = [i for f in report["folds"] for i in f["held_out"]]
    assert sorted(held) == ids  # every real frame predicted once, by the model that did not see it
    oof = report["out_of_fold"]
    assert oof["ap_bev"]["moderate"]["n_gt"] > 0 and "ap_3d" in oof
    assert set(report["cross_fitted_calibration"]) == {"fit_fold0", "fit_fold1"}
    on_disk = json.loads((tmp_path / "adapt" / "adapt.json").read_text())
    assert on_disk["shipped_model_saw"] == ids

    samples = CalibrationSamples.load(tmp_path / "adapt" / "oof_samples.npz")
    assert samples.n_cls == oof["uncalibrated"]["n_cls"]
    # the shipped bundle: its calibrators are fitted on the out-of-fold samples and bound to it
    info = export_bundle(
        report["shipped_checkpoint"], tmp_path / "bundle", samples=tmp_path / "adapt" / "oof_samples.npz"
    )
    bundle = load_bundle(tmp_path / "bundle")
    cs = CalibratorSet.load(bundle.calibrators_path, expected_model_sha256=bundle.onnx_sha256)
    if samples.n_cls >= 2 and samples.n_reg >= 2:
        assert cs.n_samples_ == info["n_samples"] and cs.n_samples_["cls"] == samples.n_cls


def test_cross_fit_evaluates_each_fit_on_the_other_fold_only():
    from calibrators.synthetic import miscalibrated_samples
    from training.adapt import cross_fit

    a = [miscalibrated_samples(300, seed=s) for s in (0, 1)]
    b = [miscalibrated_samples(300, seed=s) for s in (2, 3)]
    out = cross_fit([a, b], "temperature")
    for k, (fit, held) in enumerate(((a, b), (b, a))):
        got = out[f"fit_fold{k}"]
        assert got["n_fit"]["cls"] == sum(s.n_cls for s in fit)
        assert got["calibrated"]["n_cls"] == sum(s.n_cls for s in held)
        # the synthetic samples are miscalibrated: a fit on one fold fixes the other
        assert got["calibrated"]["table"]["avg"] < got["uncalibrated"]["table"]["avg"]
    assert "skipped" in cross_fit([a[:0], b], "temperature")["fit_fold0"]


def test_cross_fit_choice_keeps_a_fit_only_where_it_beat_none_on_held_out_frames():
    from calibrators.calset import PARTS
    from training.adapt import cross_fit_choice

    cols = ("cls", "cos_yaw", "sin_yaw", "dx", "dy", "log_w", "log_l")
    uncal = dict.fromkeys(cols, 0.1)
    fold0 = {"uncalibrated": {"table": uncal}, "calibrated": {"table": {**uncal, "cls": 0.02, "dx": 0.3}}}
    fold1 = {"uncalibrated": {"table": uncal}, "calibrated": {"table": {**uncal, "cls": 0.04, "dx": 0.05}}}
    got = cross_fit_choice({"cross_fitted_calibration": {"fit_fold0": fold0, "fit_fold1": fold1}})
    assert set(got) == set(PARTS)
    assert got["score"] is True  # better in both folds
    assert got["dx"] is False  # better in one, much worse in the other: the mean decides
    assert not any(got[p] for p in PARTS if p not in ("score", "dx"))  # ties keep none
    # the heading pair together, by its summed ECE (the shipped default's folds: cos 0.198 -> 0.199,
    # sin 0.100 -> 0.085 took sin_yaw alone, beside an uncalibrated heading)
    yaw = {**uncal, "cos_yaw": 0.101, "sin_yaw": 0.085}
    fold = {"uncalibrated": {"table": uncal}, "calibrated": {"table": yaw}}
    got = cross_fit_choice({"cross_fitted_calibration": {"fit_fold0": fold}})
    assert got["cos_yaw"] is got["sin_yaw"] is True


def test_check_resumable_names_what_differs_and_lets_speed_settings_differ(tmp_path):
    import dataclasses

    import torch

    from training.adapt import check_resumable
    from training.config import TrainConfig

    cfg = TrainConfig.from_yaml(ROOT / "configs" / "finetune-real.yaml")
    lineage = [{"checkpoint": "runs/default/last.pt", "config": {}, "history": []}]
    torch.save({"config": json.dumps(cfg.to_dict()), "pretrained": json.dumps(lineage)}, tmp_path / "last.pt")
    check_resumable(cfg, tmp_path, "runs/default/last.pt")  # the same run
    check_resumable(dataclasses.replace(cfg, threads=8, workers=0), tmp_path, "runs/default/last.pt")
    check_resumable(cfg, tmp_path / "fresh", "elsewhere.pt")  # nothing on disk: nothing to check
    with pytest.raises(ValueError, match=r"init \(runs/default/last.pt\)"):
        check_resumable(cfg, tmp_path, "runs/other/last.pt")
    with pytest.raises(ValueError, match="another lr_attenuated, seed"):
        check_resumable(
            dataclasses.replace(cfg, seed=1, lr_attenuated=0.001), tmp_path, "runs/default/last.pt"
        )
