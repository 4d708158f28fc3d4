"""The training loop: phase 1 plain regression loss, phase 2 loss attenuation (optionally + calibration
loss), per-epoch validation (loss, AP, ECE), checkpoints, resume, and data-parallel runs under torchrun."""

from __future__ import annotations

import json
import os
import random
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler

from calibrators import CalibrationSamples, CalibratorSet, samples_from_detections
from detector.decode import Normalisation
from detector.evaluation import calibration_gt, kitti_bev_ap, outside_image
from detector.kitti import KittiDataset

from .config import CHECKPOINT, TrainConfig
from .data import BEVDataset, RandomFrames, stage_splits, staged_name
from .losses import detection_loss
from .model import PIXOR, build_network
from .predict import torch_detect


def _seed_all(seed: int) -> None:
    """Fixed seeds: data-loader workers derive theirs from torch's generator (augmentation uses torch RNG)."""
    random.seed(seed)
    torch.manual_seed(seed)


def build_model(cfg: TrainConfig) -> PIXOR:
    """The network ``cfg.arch`` names (training.model.ARCHITECTURES), sized by the config."""
    return build_network(cfg.arch, cfg.geometry.channels, cfg.width, cfg.blocks)


def validate(model: PIXOR, cfg: TrainConfig, data_root: str, norm: Normalisation) -> dict[str, Any]:
    """AP and uncalibrated calibration table on the first ``val_frames`` of the val split."""
    ds = KittiDataset(data_root)
    ids = ds.frame_ids(cfg.val_split)[: cfg.val_frames]
    results, parts = [], []
    dy_sq = []
    for fid in ids:
        f = ds.read(fid)
        det = torch_detect(model, f.points, cfg.geometry, norm, cfg.decode)
        results.append((det.boxes, det.scores, f.objects, f.boxes, f.calib))  # official protocol
        gt_b, gt_i = calibration_gt(f.objects, f.boxes)
        off = outside_image(det.boxes, f.calib) if cfg.label_fov == "camera" else None
        s = samples_from_detections(det, gt_b, gt_i, det_ignore=off)
        parts.append(s)
        dy_sq.append((s.target[:, 3] - s.mean[:, 3]) ** 2)
    samples = CalibrationSamples.concat(parts)
    ap = kitti_bev_ap(results, cfg.geometry)
    table = CalibratorSet.identity().evaluate(samples)["table"] if samples.n_reg > 1 else {}
    dy = np.concatenate(dy_sq) if dy_sq else np.zeros(0)
    return {"ap": ap, "ece": table, "n_reg": samples.n_reg, "dy_l2": float(dy.mean()) if len(dy) else None}


def _dataset(cfg: TrainConfig, root: str, split: str, label_fov: str, limit: int | None) -> BEVDataset:
    return BEVDataset(
        root,
        split,
        cfg.geometry,
        augment=cfg.augment,
        limit=limit,
        label_fov=label_fov,
        image_width=cfg.fov_image_width,
    )


def load_init(cfg: TrainConfig, path: str | Path, model: PIXOR) -> tuple[Normalisation, str]:
    """Fine-tuning: the weights of checkpoint ``path`` into ``model``; ``cfg.decode`` and the returned
    normalisation become the checkpoint's, so its encodings stay identical. The grid and architecture
    must match (a different grid would mean different inputs). Also returns the lineage to record: the
    source's config and history (and its own lineage), as JSON."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    src = TrainConfig.from_dict(json.loads(ckpt["config"]))
    for key in ("geometry", "width", "blocks"):
        if getattr(src, key) != getattr(cfg, key):
            raise ValueError(
                f"--init {path}: its {key} {getattr(src, key)} differs from the config's {getattr(cfg, key)}"
            )
    model.load_state_dict(ckpt["model"])
    cfg.decode = src.decode
    lineage = [
        {
            "checkpoint": str(path),
            "config": json.loads(ckpt["config"]),
            "history": json.loads(ckpt["history"]),
        },
        *json.loads(ckpt.get("pretrained", "[]")),
    ]
    return Normalisation.from_dict(ckpt["normalisation"]), json.dumps(lineage)


def _validation_root(cfg: TrainConfig, data_root: str, out: Path) -> tuple[TrainConfig, str]:
    """The config and root :func:`validate` reads: a sliced ``val_split`` (``dev[16:]``) is staged as a
    plain split of a linked root under ``OUT/splits`` (also usable by ``calidet export --data``)."""
    specs = {staged_name(s): s for s in (cfg.train_split, cfg.val_split, cfg.recal_split) if "[" in s}
    if not specs:
        return cfg, data_root
    specs[staged_name(cfg.val_split)] = cfg.val_split
    root = stage_splits(data_root, specs, out / "splits")
    return replace(cfg, val_split=staged_name(cfg.val_split)), root


@dataclass
class _Start:
    """Where a run begins: its first epoch, history, normalisation and the runs it was initialised from."""

    epoch: int
    history: list[dict[str, Any]]
    norm: Normalisation
    pretrained: str  # JSON list, newest first


def _distributed() -> tuple[int, int, torch.device]:
    """(world size, rank, device) of this process under torchrun (1, 0, cpu-or-cuda:0 without)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(
        f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    )
    return world, rank, device


def _start(
    cfg: TrainConfig, model, opt, train_ds, out: Path, resume: bool, init, device: torch.device
) -> _Start:
    """Resume from ``OUT/last.pt``, else initialise from ``init``, else from the data's statistics."""
    ckpt_path = out / CHECKPOINT
    if resume and ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, map_location=device, weights_only=True)  # our own checkpoint
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        cfg.decode = TrainConfig.from_dict(json.loads(ckpt["config"])).decode
        return _Start(
            int(ckpt["epoch"]) + 1,
            json.loads(ckpt["history"]),
            Normalisation.from_dict(ckpt["normalisation"]),
            ckpt.get("pretrained", "[]"),
        )
    if init is not None:
        norm, pretrained = load_init(cfg, init, model)
        return _Start(0, [], norm, pretrained)
    norm, box_z, box_h = train_ds.estimate_statistics()
    if box_z is not None:
        cfg.decode = replace(cfg.decode, box_z=round(box_z, 3), box_h=round(box_h, 3))
    return _Start(0, [], norm, "[]")


def _loader(cfg: TrainConfig, data: Dataset, world: int, rank: int) -> tuple[DataLoader, Any]:
    sampler = DistributedSampler(data, world, rank, shuffle=True, seed=cfg.seed) if world > 1 else None
    loader = DataLoader(
        data,
        batch_size=cfg.batch_size,
        shuffle=sampler is None,
        sampler=sampler,
        num_workers=cfg.workers,
        drop_last=True,
        persistent_workers=cfg.workers > 0,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    return loader, sampler


def _train_epoch(
    cfg: TrainConfig, net, model, opt, loader, epoch: int, device: torch.device, show: bool
) -> dict[str, Any]:
    """One pass over the loader (warm-up in the first epoch); the epoch's history entry without ``val``."""
    from tqdm import tqdm

    phase = 1 if epoch < cfg.epochs_plain else 2
    for g in opt.param_groups:
        g["lr"] = cfg.learning_rate(epoch)
    net.train()
    sums = {"total": 0.0, "cls": 0.0, "reg": 0.0, "calib": 0.0}
    n = 0
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.total_epochs} phase {phase}", disable=not show)
    t_epoch = time.time()
    for step, (bev, cls_t, ignore, reg_t) in enumerate(bar):
        if epoch == 0 and step < cfg.warmup_iters:  # linear warm-up (to phase 2's rate when it starts)
            for g in opt.param_groups:
                g["lr"] = cfg.learning_rate(epoch) * (step + 1) / cfg.warmup_iters
        bev, cls_t, ignore, reg_t = (t.to(device) for t in (bev, cls_t, ignore, reg_t))
        score, reg, logvar = net(bev)
        parts = detection_loss(
            score, reg, logvar, cls_t, ignore, reg_t, phase, cfg.calib_weight if phase == 2 else 0.0
        )
        opt.zero_grad(set_to_none=True)
        parts.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        for k in sums:
            sums[k] += float(getattr(parts, k).detach())
        n += 1
        bar.set_postfix(
            loss=f"{sums['total'] / n:.3f}", cls=f"{sums['cls'] / n:.3f}", reg=f"{sums['reg'] / n:.3f}"
        )
    return {
        "epoch": epoch + 1,
        "phase": phase,
        "train_loss": {k: v / max(n, 1) for k, v in sums.items()},
        "epoch_seconds": time.time() - t_epoch,
        "iterations": n,
    }


def _save(out: Path, cfg: TrainConfig, model, opt, epoch: int, start: _Start) -> None:
    """The resumable checkpoint (atomically replaced), then history.json."""
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": epoch,
            "normalisation": start.norm.to_dict(),
            "config": json.dumps(cfg.to_dict()),
            "history": json.dumps(start.history),
            "pretrained": start.pretrained,
        },
        out / f".{CHECKPOINT}.tmp",
    )
    os.replace(out / f".{CHECKPOINT}.tmp", out / CHECKPOINT)
    (out / "history.json").write_text(json.dumps(start.history, indent=1))


def train(
    cfg: TrainConfig,
    data_root: str,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    init: str | Path | None = None,
) -> dict:
    """Train, validating and checkpointing after every epoch; returns the history.

    ``init``: start from that checkpoint's weights, normalisation and decoding (fine-tuning) with a fresh
    optimizer; ``resume`` from ``OUT/last.pt`` takes precedence. ``cfg.mix_data``: each epoch also draws
    ``mix_ratio`` x (training frames) random frames of that dataset's ``mix_split`` (all labelled)."""
    out = Path(out)
    world, rank, device = _distributed()
    torch.set_num_threads(max(1, cfg.threads // world))
    _seed_all(cfg.seed + rank)
    main_proc = rank == 0
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)

    train_ds = _dataset(cfg, data_root, cfg.train_split, cfg.label_fov, cfg.max_frames)
    mix = cfg.mix_data and cfg.mix_ratio > 0
    mix_ds = _dataset(cfg, cfg.mix_data, cfg.mix_split, "all", None) if mix else None
    model = build_model(cfg).to(device)
    opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    start = _start(cfg, model, opt, train_ds, out, resume, init, device)
    train_ds.norm = start.norm
    data: Dataset = train_ds
    if mix_ds is not None:
        mix_ds.norm = start.norm
        data = ConcatDataset([train_ds, RandomFrames(mix_ds, max(1, round(cfg.mix_ratio * len(train_ds))))])
    val_cfg, val_root = _validation_root(cfg, data_root, out) if main_proc else (cfg, data_root)
    loader, sampler = _loader(cfg, data, world, rank)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    t_start = time.time()
    for epoch in range(start.epoch, cfg.total_epochs):
        if sampler is not None:
            sampler.set_epoch(epoch)
        entry = _train_epoch(cfg, net, model, opt, loader, epoch, device, progress and main_proc)
        if main_proc:
            if cfg.val_frames > 0:
                entry["val"] = validate(model, val_cfg, val_root, start.norm)
                entry["val"]["split"] = cfg.val_split  # a resumed run may validate on another split
            start.history.append(entry)
            _save(out, cfg, model, opt, epoch, start)
            if progress:
                v = entry.get("val", {})
                print(
                    json.dumps(
                        {
                            "epoch": epoch + 1,
                            "loss": entry["train_loss"]["total"],
                            "ap_moderate": v.get("ap", {}).get("moderate", {}).get("ap40"),
                            "avg_ece": v.get("ece", {}).get("avg"),
                        }
                    ),
                    flush=True,
                )
        if world > 1:
            dist.barrier()
    summary = {
        "history": start.history,
        "train_seconds": time.time() - t_start,
        "world_size": world,
        "normalisation": start.norm.to_dict(),
    }
    if main_proc:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if world > 1:
        dist.destroy_process_group()
    return summary


def checkpoint_lineage(path: str | Path) -> list[dict]:
    """The runs a checkpoint was fine-tuned from (config and history each), newest first; [] if none."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    return json.loads(ckpt.get("pretrained", "[]"))


def load_checkpoint(path: str | Path) -> tuple[PIXOR, TrainConfig, Normalisation, list]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    cfg = TrainConfig.from_dict(json.loads(ckpt["config"]))
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, cfg, Normalisation.from_dict(ckpt["normalisation"]), json.loads(ckpt["history"])
