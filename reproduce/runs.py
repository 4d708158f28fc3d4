"""Trained runs keyed by their configuration: ``calidet reproduce`` reuses a finished run whose config
matches, resumes an unfinished one, or trains it; and exports each run once to an ONNX bundle."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from training.config import CHECKPOINT, TrainConfig

# Fields that do not change what a run learns (its label, data-loader processes, torch threads) or that
# training derives from the data itself (decode's box_z / box_h).
_NOT_KEYED = ("name", "workers", "threads", "decode")


def config_key(cfg: TrainConfig) -> str:
    """A short hash of everything in the config that shapes the trained weights."""
    d = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_KEYED}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def same_schedule(a: TrainConfig, b: TrainConfig) -> list[str]:
    """Config fields in which two runs differ, other than their name and calibration-loss weight."""
    da, db = a.to_dict(), b.to_dict()
    return sorted(k for k in da if k not in (*_NOT_KEYED, "calib_weight") and da[k] != db[k])


def _checkpoint_info(path: Path) -> tuple[str, int] | None:
    """(config key, finished epochs) of a checkpoint, or None if it is unreadable."""
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # our own run directories
        cfg = TrainConfig.from_dict(json.loads(ckpt["config"]))
        return config_key(cfg), len(json.loads(ckpt["history"]))
    except Exception:  # noqa: BLE001 - a half-written or foreign file is simply not a match
        return None


def find_run(cfg: TrainConfig, runs_dir: Path) -> tuple[Path | None, bool]:
    """The run directory for ``cfg`` under ``runs_dir`` and whether it has finished every epoch.

    A finished run wins over an unfinished one; among unfinished ones the furthest along.
    """
    key, best, best_epochs = config_key(cfg), None, -1
    for ckpt in sorted(runs_dir.glob(f"*/{CHECKPOINT}")):
        info = _checkpoint_info(ckpt)
        if info is None or info[0] != key:
            continue
        if info[1] > best_epochs:
            best, best_epochs = ckpt.parent, info[1]
    return best, best is not None and best_epochs >= cfg.total_epochs


def ensure_run(cfg: TrainConfig, data_root: Path, runs_dir: Path, log=print) -> tuple[Path, str]:
    """A finished checkpoint for ``cfg``: reused, resumed or trained. Returns (path, what happened)."""
    from training.train import train

    run, done = find_run(cfg, runs_dir)
    if done:
        log(f"reusing run {run} (config {config_key(cfg)})")
        return run / CHECKPOINT, "reused"
    out = run or runs_dir / f"{cfg.name}-{config_key(cfg)}"
    log(f"{'resuming' if run else 'training'} run {out} (config {config_key(cfg)})")
    train(cfg, str(data_root), out, resume=True, progress=False)
    return out / CHECKPOINT, "resumed" if run else "trained"


def ensure_bundle(checkpoint: Path, out: Path) -> Path:
    """The checkpoint exported to ``out`` (ONNX + manifest, identity calibrators); re-exported only
    when the checkpoint is newer than the bundle."""
    from training.export import export_bundle

    manifest = out / "manifest.json"
    if not manifest.is_file() or manifest.stat().st_mtime < checkpoint.stat().st_mtime:
        export_bundle(checkpoint, out)
    return out
