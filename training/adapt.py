"""Few-shot real adaptation: fine-tune the simulation-pretrained model on real KITTI frames, measured by
cross-fitting so that no figure comes from a frame its model has seen.

The labelled real frames (``ImageSets/dev.txt`` of a KITTI root, ids sorted) are cut into ``folds``
contiguous blocks. For each fold, a model is fine-tuned on the other blocks and run on its own block
(out-of-fold detections). The pooled out-of-fold detections give the official AP of the procedure; the
calibrators are measured the same way (fitted on one fold's out-of-fold samples, evaluated on another's),
through the same ``CalibratorSet(method).fit`` that ``/v1/recalibrate`` runs. The shipped model is then
fine-tuned on every frame, and its real-domain calibrators are fitted on all out-of-fold samples: a model
on frames it has not seen behaves like the shipped one on a user's frames, not like it on its own.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from calibrators import CalibrationSamples, CalibratorSet
from detector.bundle import load_bundle
from detector.evaluation import kitti_official
from detector.kitti import KittiDataset
from evaluation.evaluate import collect

from .config import CHECKPOINT, TrainConfig
from .export import export_bundle
from .train import train

SPLIT = "dev"


@dataclass(frozen=True)
class Fold:
    """One block of the sorted real ids: fine-tune on ``train_spec``, predict ``held``."""

    index: int
    train_spec: str  # a split spec of training/data.py (``dev[a:b]``)
    held_spec: str
    held: list[str]


def make_folds(ids: list[str], folds: int) -> list[Fold]:
    """Contiguous blocks of the sorted ids; with two folds each one trains on the other block."""
    if folds != 2:
        raise ValueError("folds: only 2 is supported (a fine-tune split must be one contiguous slice)")
    ids = sorted(ids)
    if len(ids) < 2:
        raise ValueError(f"{len(ids)} real frames: need at least 2 for cross-fitting")
    half = len(ids) // 2
    return [
        Fold(0, f"{SPLIT}[{half}:]", f"{SPLIT}[:{half}]", ids[:half]),
        Fold(1, f"{SPLIT}[:{half}]", f"{SPLIT}[{half}:]", ids[half:]),
    ]


# what may differ when a fine-tune resumes: decoding comes from the checkpoint, threads and loader
# workers change the speed only
RESUME_FREE = frozenset({"decode", "threads", "workers"})
# ``calidet train --resume`` may also lengthen a run (more epochs, a later decay) or validate otherwise
TRAIN_RESUME_FREE = RESUME_FREE | {
    "epochs_plain",
    "epochs_attenuated",
    "lr_decay_epochs",
    "val_split",
    "val_frames",
}


def check_resumable(
    run: TrainConfig, out: Path, init: str | Path | None, free: frozenset[str] = RESUME_FREE
) -> None:
    """Refuse to resume ``OUT/last.pt`` when it was started under another config or init: a repeat with
    another seed or an ablation in the same directory would silently return the old run's figures.
    ``free``: the config keys that may differ."""
    import torch

    path = out / CHECKPOINT
    if not path.is_file():
        return
    ckpt = torch.load(path, map_location="cpu", weights_only=True)  # our own checkpoint
    stored, want = json.loads(ckpt["config"]), run.to_dict()
    differ = sorted(k for k in set(stored) | set(want) if k not in free and stored.get(k) != want.get(k))
    lineage = json.loads(ckpt.get("pretrained", "[]"))
    if lineage and init is not None and lineage[0].get("checkpoint") != str(init):
        differ.append(f"init ({lineage[0].get('checkpoint')})")
    if differ:
        raise ValueError(
            f"{path} was trained with another {', '.join(differ)}: resuming it would report that run's "
            "figures; give this run its own --out"
        )


def _fine_tune(
    cfg: TrainConfig, real_root: str, out: Path, init: str, train_spec: str, val_spec: str, progress: bool
) -> Path:
    run = replace(cfg, train_split=train_spec, val_split=val_spec, recal_split=val_spec)
    check_resumable(run, out, init)
    train(run, real_root, out, resume=True, progress=progress, init=init)
    return out / CHECKPOINT


def _predict(
    checkpoint: Path, out: Path, real_root: str, ids: list[str], progress: bool, region: str = "camera"
) -> dict[str, Any]:
    """Out-of-fold detections and calibration samples of ``ids`` through the onnxruntime path; real
    KITTI labels exist only in the camera image (``region``)."""
    export_bundle(checkpoint, out)  # identity calibrators: only the detector is used here
    return collect(load_bundle(out), real_root, None, ids=ids, progress=progress, region=region)


def cross_fit(parts: list[list[CalibrationSamples]], method: str) -> dict[str, Any]:
    """Fit on each fold's out-of-fold samples, evaluate on every other fold's."""
    out: dict[str, Any] = {}
    for k, fit_parts in enumerate(parts):
        fit = CalibrationSamples.concat(fit_parts)
        held = CalibrationSamples.concat([s for j, p in enumerate(parts) if j != k for s in p])
        if fit.n_cls < 2 or fit.n_reg < 2 or held.n_cls == 0 or held.n_reg == 0:
            out[f"fit_fold{k}"] = {"skipped": f"too few samples: fit {fit.n_cls}/{fit.n_reg}"}
            continue
        cs = CalibratorSet(method).fit(fit)
        out[f"fit_fold{k}"] = {
            "chosen": cs.chosen_,
            "n_fit": {"cls": fit.n_cls, "reg": fit.n_reg},
            "uncalibrated": CalibratorSet.identity().evaluate(held),
            "calibrated": cs.evaluate(held),
        }
    return out


def adapt(
    finetune_config: str | Path,
    init: str | Path,
    real_root: str,
    out: str | Path,
    mix_data: str | None = None,
    folds: int = 2,
    method: str = "auto",
    progress: bool = True,
    final: bool = True,
    seed: int | None = None,
) -> dict[str, Any]:
    """Cross-fitted fine-tunes and measurement, then the fine-tune on every real frame.

    Writes ``OUT/adapt.json`` and ``OUT/oof_samples.npz`` (the out-of-fold samples the shipped
    calibrators are fitted on); the shipped checkpoint is ``OUT/all/last.pt``. Each run resumes.
    ``final=False`` stops after the folds (an ablation needs only the out-of-fold figures); ``seed``
    replaces the config's (a repeat of the same recipe measures the fine-tune's own noise)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig.from_yaml(finetune_config)
    if mix_data:
        cfg.mix_data = mix_data
    if seed is not None:
        cfg.seed = seed
    ids = sorted(KittiDataset(real_root).frame_ids(SPLIT))
    geom = cfg.geometry
    results, parts, per_fold = [], [], []
    for fold in make_folds(ids, folds):
        where = out / f"fold{fold.index}"
        ckpt = _fine_tune(cfg, real_root, where, str(init), fold.train_spec, fold.held_spec, progress)
        region = "camera" if cfg.label_fov == "camera" else "auto"
        got = _predict(ckpt, where / "bundle", real_root, fold.held, progress, region)
        results.extend(got["results"])
        parts.append(got["parts"])
        per_fold.append(
            {
                "fold": fold.index,
                "fine_tuned_on": fold.train_spec,
                "held_out": fold.held,
                **kitti_official(got["results"], geom),
            }
        )
    oof = CalibrationSamples.concat([s for p in parts for s in p])
    oof.save(out / "oof_samples.npz")
    shipped = _fine_tune(cfg, real_root, out / "all", str(init), SPLIT, SPLIT, progress) if final else None
    report = {
        "real_root": str(real_root),
        "frames": ids,
        "folds": per_fold,
        "out_of_fold": {
            "note": "every detection from a model that did not see its frame",
            **kitti_official(results, geom),
            "uncalibrated": CalibratorSet.identity().evaluate(oof),
        },
        "cross_fitted_calibration": cross_fit(parts, method),
        "init": str(init),
        "init_sha256": hashlib.sha256(Path(init).read_bytes()).hexdigest(),
        "shipped_checkpoint": str(shipped) if shipped else None,
        "shipped_model_saw": ids if shipped else None,
        "config": cfg.to_dict(),
    }
    (out / "adapt.json").write_text(json.dumps(report, indent=1, default=float))
    return report


def fit_real_calibrators(samples_path: str | Path, model_sha256: str, method: str = "auto") -> CalibratorSet:
    """The shipped real-domain calibrators: ``CalibratorSet(method).fit`` (the fit of /v1/recalibrate) on
    the out-of-fold samples, bound to the shipped model."""
    return CalibratorSet(method).fit(CalibrationSamples.load(samples_path), model_sha256=model_sha256)


def cross_fit_choice(report: dict[str, Any]) -> dict[str, bool]:
    """Per calibrator part, whether the cross-fitted calibrators beat none on held-out real frames (ECE
    averaged over the folds): the same per-variable judgement ``/v1/recalibrate`` makes on its hold-out."""
    from calibrators.calset import HEADING_PAIR, PARTS, TABLE_COLUMN, heading_pair_better

    folds = [c for c in report["cross_fitted_calibration"].values() if "skipped" not in c]
    if not folds:
        return dict.fromkeys(PARTS, True)

    def mean(tag: str) -> dict[str, float]:
        return {
            col: sum(float(c[tag]["table"][col]) for c in folds) / len(folds) for col in TABLE_COLUMN.values()
        }

    none, fitted = mean("uncalibrated"), mean("calibrated")
    pair = heading_pair_better(none, fitted)  # the heading's two regressors together, as combine needs
    return {p: pair if p in HEADING_PAIR else fitted[TABLE_COLUMN[p]] < none[TABLE_COLUMN[p]] for p in PARTS}
