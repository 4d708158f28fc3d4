"""``calidet train | export | adapt``: the commands that need torch (imported when they run)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from calibrators.methods import FIT_METHODS
from detector.cliargs import positive_int


def _train(args: argparse.Namespace) -> int:
    from .config import TrainConfig
    from .train import train

    cfg = TrainConfig.from_yaml(args.config)
    if args.epochs_plain is not None:
        cfg.epochs_plain = args.epochs_plain
    if args.epochs_attenuated is not None:
        cfg.epochs_attenuated = args.epochs_attenuated
    if args.mix_data is not None:
        cfg.mix_data = str(args.mix_data)
    if args.resume:
        from .adapt import TRAIN_RESUME_FREE, check_resumable
        from .config import CHECKPOINT

        if (args.out / CHECKPOINT).is_file():
            check_resumable(cfg, args.out, args.init, TRAIN_RESUME_FREE)
        else:  # scripts pass --resume on every run, the first included: said, not refused
            print(
                f"calidet train: no {args.out / CHECKPOINT} to resume, training from the start",
                file=sys.stderr,
            )
    summary = train(
        cfg, str(args.data), args.out, resume=args.resume, progress=not args.quiet, init=args.init
    )
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    last = summary["history"][-1] if summary["history"] else {}
    print(
        json.dumps(
            {
                "out": str(args.out),
                "train_seconds": round(summary["train_seconds"], 1),
                "epochs": len(summary["history"]),
                "last": last.get("val", {}).get("ap"),
            },
            default=float,
        )
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from .export import export_bundle

    info = export_bundle(
        args.checkpoint,
        args.out,
        str(args.data) if args.data else None,
        args.recal_split,
        args.method,
        args.name,
        args.limit,
        args.samples,
        args.cross_fit,
    )
    print(json.dumps(info, indent=1, default=float))
    return 0


def _adapt(args: argparse.Namespace) -> int:
    from .adapt import adapt

    report = adapt(
        args.config,
        args.init,
        str(args.real),
        args.out,
        mix_data=str(args.mix_data) if args.mix_data else None,
        method=args.method,
        progress=not args.quiet,
        final=not args.folds_only,
        seed=args.seed,
    )
    oof = report["out_of_fold"]
    print(
        json.dumps(
            {
                "out": str(args.out),
                "shipped_checkpoint": report["shipped_checkpoint"],
                "out_of_fold_ap_bev": oof["ap_bev"],
                "cross_fitted_avg_ece": {
                    k: v["calibrated"]["table"]["avg"] for k, v in report["cross_fitted_calibration"].items()
                },
            },
            default=float,
        )
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train PIXOR with variance heads (runs under torchrun too)")
    p.add_argument("--config", type=Path, required=True, help="training config (configs/*.yaml)")
    p.add_argument("--data", type=Path, required=True, help="KITTI-format dataset root")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, history)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--init",
        type=Path,
        default=None,
        help="fine-tune: start from this checkpoint's weights, normalisation and decoding (fresh optimizer)",
    )
    p.add_argument(
        "--mix-data", type=Path, default=None, help="dataset mixed into each epoch (config mix_data)"
    )
    p.add_argument("--epochs-plain", type=int, default=None, help="override the config's phase-1 epochs")
    p.add_argument("--epochs-attenuated", type=int, default=None, help="override the phase-2 epochs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_train)

    p = sub.add_parser("export", help="export a checkpoint to a model bundle (ONNX + manifest + calibrators)")
    p.add_argument("--checkpoint", type=Path, required=True, help="a training checkpoint (last.pt)")
    p.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    p.add_argument("--data", type=Path, help="dataset whose recal split fits the calibrators")
    p.add_argument("--recal-split", default=None, help="split of --data whose samples fit the calibrators")
    p.add_argument(
        "--method", choices=FIT_METHODS, default="auto", help="calibration method (see calidet calibrate fit)"
    )
    p.add_argument("--name", default=None, help="bundle name (default: the config's)")
    p.add_argument("--limit", type=positive_int, default=None, help="use only the first N recal frames")
    p.add_argument(
        "--samples", type=Path, default=None, help="fit the calibrators on these samples (.npz) instead"
    )
    p.add_argument(
        "--cross-fit",
        type=Path,
        default=None,
        help="calidet adapt's adapt.json: keep a fitted calibrator only where its cross-fit beat none",
    )
    p.set_defaults(func=_export)

    p = sub.add_parser(
        "adapt",
        help="fine-tune on real KITTI frames: 2-fold cross-fitted AP and calibration, then on all frames",
    )
    p.add_argument(
        "--config", type=Path, default=Path("configs/finetune-real.yaml"), help="the fine-tuning config"
    )
    p.add_argument("--init", type=Path, required=True, help="the simulation-pretrained checkpoint")
    p.add_argument("--real", type=Path, required=True, help="KITTI root with ImageSets/dev.txt")
    p.add_argument("--out", type=Path, required=True, help="adaptation directory (folds, all, adapt.json)")
    p.add_argument("--mix-data", type=Path, default=None, help="simulated frames mixed into each epoch")
    p.add_argument(
        "--method", choices=FIT_METHODS, default="auto", help="calibration method of the cross-fit"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--folds-only",
        action="store_true",
        help="stop after the cross-fitted folds (no fine-tune on all frames)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="replace the config's seed (a repeat measures noise)"
    )
    p.set_defaults(func=_adapt)
