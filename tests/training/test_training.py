"""training/: the tiny config trains and its loss falls; overfitting finds the cars; ONNX matches torch;
a 2-process torchrun (gloo) run completes like a 1-process one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from detector.bev import encode_bev  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.decode import decode_output  # noqa: E402
from detector.kitti import KittiDataset  # noqa: E402
from detector.matching import match_detections  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from service.launch import free_port  # noqa: E402
from training.augment import AugmentConfig  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.data import stage_splits  # noqa: E402
from training.export import export_bundle, export_onnx, onnx_torch_parity  # noqa: E402
from training.predict import torch_detect, torch_maps  # noqa: E402
from training.targets import split_cars  # noqa: E402
from training.train import build_model, load_checkpoint, load_init, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_run(sim_kitti, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    summary = train(cfg, str(sim_kitti), out, progress=False)
    return out, summary


def test_tiny_config_trains_and_loss_falls(tiny_run):
    out, summary = tiny_run
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    plain = [h["train_loss"] for h in summary["history"] if h["phase"] == 1]
    assert len(summary["history"]) == cfg.epochs_plain + cfg.epochs_attenuated
    assert len(plain) == cfg.epochs_plain > 1
    # the loss falls (phase 2's attenuated loss is on another scale). An epoch is 4 iterations on augmented
    # frames with a handful of cars: the regression term swings with the cars drawn, the score term falls.
    assert plain[-1]["cls"] < 0.9 * plain[0]["cls"]
    assert min(p["total"] for p in plain[1:]) < plain[0]["total"]
    assert {h["phase"] for h in summary["history"]} == {1, 2}
    assert "val" in summary["history"][-1] and (out / "last.pt").is_file()


def test_resume_continues_from_checkpoint(tiny_run, sim_kitti, tmp_path):
    out, _ = tiny_run
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes((out / "last.pt").read_bytes())
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    done = cfg.epochs_plain + cfg.epochs_attenuated
    cfg.epochs_attenuated += 1
    summary = train(cfg, str(sim_kitti), run, resume=True, progress=False)
    assert [h["epoch"] for h in summary["history"]] == list(range(1, done + 2))
    assert summary["history"][-1]["phase"] == 2


def _cars_in_grid(frame, g) -> np.ndarray:
    cars, _ = split_cars(frame)
    return cars[(cars[:, 0] >= g.x_min) & (cars[:, 0] < g.x_max) & (np.abs(cars[:, 1]) < g.y_max)]


def test_overfit_a_handful_of_frames_then_find_their_cars(sim_kitti, tmp_path):
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "overfit.yaml")
    cfg.augment = AugmentConfig.mirror_only()  # memorising is the point: no rotation, scaling, dropout
    ds = KittiDataset(sim_kitti)
    g = cfg.geometry
    # the frames with the most cars in the small grid, as a split of a staged root (not the first frames:
    # how many cars those hold is up to the simulator)
    ids = ds.frame_ids(cfg.train_split)
    busy = sorted(ids, key=lambda fid: -len(_cars_in_grid(ds.read(fid), g)))[: cfg.max_frames]
    root = stage_splits(sim_kitti, {"busy": busy}, tmp_path / "stage")
    cfg.train_split = "busy"
    train(cfg, root, tmp_path / "run", progress=False)
    model, cfg, norm, _ = load_checkpoint(tmp_path / "run" / "last.pt")
    found = total = 0
    for fid in busy:
        f = ds.read(fid)
        cars = _cars_in_grid(f, g)
        det = torch_detect(model, f.points, g, norm, cfg.decode).above(0.5)
        m = match_detections(det.boxes, det.scores, cars, None, 0.5)
        found += int(m.true_positive.sum())
        total += len(cars)
    assert total >= 2 and found >= 0.8 * total, (found, total)


def test_onnx_matches_torch_and_decodes_the_same(tmp_path, real_data):
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():  # a non-trivial head so the decoder has boxes to compare
        model.score.bias.fill_(0.0)
    export_onnx(model, cfg.geometry.input_shape, tmp_path / "m.onnx")
    rng = np.random.default_rng(0)
    rand = (rng.random((2, *cfg.geometry.input_shape)) < 0.05).astype(np.float32)
    assert onnx_torch_parity(model, tmp_path / "m.onnx", rand) < 1e-4
    frame = KittiDataset(real_data / "kitti").read("000002")
    bev = encode_bev(frame.points, cfg.geometry)[None]
    assert onnx_torch_parity(model, tmp_path / "m.onnx", bev) < 1e-4
    import onnxruntime as ort

    from detector.decode import Normalisation

    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    o_score, o_reg, o_lv = sess.run(None, {"bev": bev})
    t_score, t_reg, t_lv = torch_maps(model, bev)
    norm = Normalisation()
    a = decode_output(o_score[0, 0], o_reg[0], o_lv[0], cfg.geometry, norm, cfg.decode)
    b = decode_output(t_score[0, 0], t_reg[0], t_lv[0], cfg.geometry, norm, cfg.decode)
    assert len(a) > 0 and len(a) == len(b)
    np.testing.assert_allclose(a.boxes, b.boxes, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a.variance, b.variance, rtol=1e-3)


def test_export_bundle_runs_through_runtime(tiny_run, sim_kitti, tmp_path):
    out, _ = tiny_run
    info = export_bundle(out / "last.pt", tmp_path / "bundle", str(sim_kitti), "val")
    bundle = load_bundle(tmp_path / "bundle")
    assert (
        bundle.onnx_sha256 == info["onnx_sha256"]
        and bundle.geometry == TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml").geometry
    )
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert set(manifest) >= {"geometry", "normalisation", "decode", "class_names", "onnx_sha256", "training"}
    rt = DetectorRuntime(bundle)
    score, reg, logvar = rt.infer(np.zeros((3, *bundle.geometry.input_shape), np.float32))
    assert score.shape[0] == 3 and reg.shape[1] == 6  # dynamic batch axis
    (tmp_path / "bundle" / "detector.onnx").write_bytes(b"tampered")
    with pytest.raises(ValueError, match="sha256"):
        load_bundle(tmp_path / "bundle")


def test_torchrun_two_processes_gloo(sim_kitti, tmp_path, tiny_run):
    _, one = tiny_run
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(free_port()),
        "-m",
        "calidet",
        "train",
        "--config",
        str(ROOT / "configs" / "tiny.yaml"),
        "--data",
        str(sim_kitti),
        "--out",
        str(tmp_path),
        "--quiet",
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env=env, timeout=300, cwd=ROOT, stdin=subprocess.DEVNULL
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = json.loads((tmp_path / "summary.json").read_text())
    assert two["world_size"] == 2
    assert len(two["history"]) == len(one["history"])
    assert [h["phase"] for h in two["history"]] == [h["phase"] for h in one["history"]]
    assert set(two["history"][-1]["val"]) == set(one["history"][-1]["val"])


def test_init_fine_tunes_from_a_checkpoint_on_real_frames(tiny_run, sim_kitti, real_data, tmp_path):
    out, _ = tiny_run
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    model = build_model(cfg)
    norm, lineage = load_init(cfg, out / "last.pt", model)
    assert norm.to_dict() == ckpt["normalisation"]
    (src,) = json.loads(lineage)  # the tiny run had no lineage of its own
    assert src["config"] == json.loads(ckpt["config"]) and src["history"] == json.loads(ckpt["history"])
    assert cfg.decode == TrainConfig.from_dict(json.loads(ckpt["config"])).decode
    for k, v in model.state_dict().items():
        assert torch.equal(v, ckpt["model"][k]), k
    with pytest.raises(ValueError, match="width"):
        load_init(TrainConfig.from_dict({**cfg.to_dict(), "width": 0.5}), out / "last.pt", build_model(cfg))

    ft = cfg.to_dict() | {
        "train_split": "dev[:4]",
        "val_split": "dev[-2:]",
        "val_frames": 2,
        "max_frames": None,
        "epochs_plain": 0,
        "epochs_attenuated": 1,
        "label_fov": "camera",
        "mix_ratio": 0.5,
    }
    (tmp_path / "ft.yaml").write_text(json.dumps(ft))  # JSON is YAML
    from calidet.cli import main

    args = ["train", "--config", str(tmp_path / "ft.yaml"), "--data", str(real_data / "kitti")]
    args += ["--out", str(tmp_path / "run"), "--init", str(out / "last.pt"), "--mix-data", str(sim_kitti)]
    assert main([*args, "--quiet"]) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["normalisation"] == ckpt["normalisation"]  # the checkpoint's encodings, not re-estimated
    (h,) = summary["history"]
    assert h["phase"] == 2 and h["iterations"] == 3 and "val" in h  # (4 real + 2 simulated) / batch 2
    # the fine-tuned checkpoint records what it was initialised from, and a bundle carries it
    from training.export import export_bundle
    from training.train import checkpoint_lineage

    assert [r["checkpoint"] for r in checkpoint_lineage(tmp_path / "run" / "last.pt")] == [
        str(out / "last.pt")
    ]
    export_bundle(tmp_path / "run" / "last.pt", tmp_path / "bundle")
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert manifest["training"]["initialised_from"][0]["history"] == json.loads(ckpt["history"])
    staged = KittiDataset(tmp_path / "run" / "splits")
    assert staged.frame_ids("dev_m2_") == sorted(KittiDataset(real_data / "kitti").frame_ids("dev"))[-2:]


def test_the_architecture_comes_from_the_registry():
    from training.model import ARCHITECTURES

    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    assert cfg.arch in ARCHITECTURES and type(build_model(cfg)).__name__ == "PIXOR"
    with pytest.raises(ValueError, match="unknown architecture 'voxelnet'"):
        build_model(TrainConfig.from_dict({**cfg.to_dict(), "arch": "voxelnet"}))


def test_every_shipped_config_loads_and_the_fine_tune_ablations_differ_in_one_piece():
    """configs/*.yaml all parse into TrainConfig (a typo fails here, not hours into a run); each fine-tune
    ablation is configs/finetune-real.yaml with one piece changed: augmentation off, or ground-truth
    sampling on; the reflectance pair changes only the input channel."""
    import dataclasses

    cfgs = {p.stem: TrainConfig.from_yaml(p) for p in sorted((ROOT / "configs").glob("*.yaml"))}
    assert {"default", "finetune-real", "finetune-real-noaug", "finetune-real-gtsample"} <= set(cfgs)
    base = dataclasses.asdict(cfgs["finetune-real"])
    for name, piece in (("finetune-real-noaug", "enabled"), ("finetune-real-gtsample", "gt_sampling")):
        other = dataclasses.asdict(cfgs[name])
        assert {k for k in base if base[k] != other[k]} == {"name", "augment"}, name
        assert {k for k in base["augment"] if base["augment"][k] != other["augment"][k]} == {piece}, name
    # the pre-training's augmentation ablation: the default with augmentation switched off as a whole
    a, b = dataclasses.asdict(cfgs["default"]), dataclasses.asdict(cfgs["default-noaug"])
    assert {k for k in a if a[k] != b[k]} == {"name", "augment"}
    assert {k for k in a["augment"] if a["augment"][k] != b["augment"][k]} == {"enabled"}
    assert b["augment"]["enabled"] is False
    # the input-channel ablation: a pre-training and its fine-tune, each its base with reflectance input
    for name, of in (("default-reflectance", "default"), ("finetune-real-reflectance", "finetune-real")):
        a, b = dataclasses.asdict(cfgs[of]), dataclasses.asdict(cfgs[name])
        assert {k for k in a if a[k] != b[k]} == {"name", "geometry"}, name
        assert {k for k in a["geometry"] if a["geometry"][k] != b["geometry"][k]} == {"intensity_channel"}
        assert (a["geometry"]["intensity_channel"], b["geometry"]["intensity_channel"]) == (
            "density",
            "reflectance",
        )


def test_train_resume_says_when_it_starts_afresh_and_refuses_another_config(
    tiny_run, sim_kitti, tmp_path, capsys
):
    from calidet.cli import main

    out, _ = tiny_run
    tiny = ROOT / "configs" / "tiny.yaml"
    run = tmp_path / "run"
    base = ["train", "--data", str(sim_kitti), "--out", str(run), "--resume", "--quiet"]
    zero = ["--epochs-plain", "0", "--epochs-attenuated", "0"]  # no epoch: only the start is exercised
    assert main([*base, "--config", str(tiny), *zero]) == 0
    assert f"no {run / 'last.pt'} to resume, training from the start" in capsys.readouterr().err
    (run / "last.pt").write_bytes((out / "last.pt").read_bytes())
    other = tmp_path / "other.yaml"
    other.write_text(tiny.read_text() + "\nseed: 7\nlr: 0.5\n")
    assert main([*base, "--config", str(other), *zero]) == 2
    err = capsys.readouterr().err
    assert "trained with another lr, seed" in err and len(err.strip().splitlines()) == 1
    # the same config with another number of epochs resumes (lengthening a run is what --resume is for)
    assert main([*base, "--config", str(tiny), "--epochs-plain", "1", "--epochs-attenuated", "1"]) == 0
    assert "to resume" not in capsys.readouterr().err


@pytest.mark.parametrize(
    "name", ["default.yaml", "default-gtsample.yaml", "calib.yaml", "default-noaug.yaml"]
)
def test_per_epoch_validation_frames_are_disjoint_from_the_eval_split(name):
    """The reports score kitti64's eval split; validation read val[:100], half of them eval frames, and
    recipe choices were made on validation AP (review). The simulated configs validate on recal."""
    from detector.sim.generate import split_ids

    cfg = TrainConfig.from_yaml(ROOT / "configs" / name)
    splits = split_ids(3000)  # data/kitti64 as scripts/make_default_model.sh writes it
    validated = splits[cfg.val_split][: cfg.val_frames]
    assert len(validated) == cfg.val_frames and not set(validated) & set(splits["eval"])
    assert not set(validated) & set(splits[cfg.train_split])


def test_train_resume_may_validate_on_another_split_and_the_history_says_which(tiny_run):
    import dataclasses

    from training.adapt import TRAIN_RESUME_FREE, check_resumable

    out, summary = tiny_run
    cfg = TrainConfig.from_yaml(ROOT / "configs" / "tiny.yaml")
    check_resumable(dataclasses.replace(cfg, val_split="recal"), out, None, TRAIN_RESUME_FREE)
    with pytest.raises(ValueError, match="another lr"):
        check_resumable(dataclasses.replace(cfg, lr=0.5), out, None, TRAIN_RESUME_FREE)
    validated = [h["val"]["split"] for h in summary["history"] if "val" in h]
    assert validated and set(validated) == {cfg.val_split}
