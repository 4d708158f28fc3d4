"""``calidet train | export | evaluate``. torch is imported by train and export only."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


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


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_bundle, summary_line

    report = evaluate_bundle(args.bundle, args.data, args.split, args.out, args.limit, args.calibrators)
    print(json.dumps(summary_line(report), indent=1, default=float))
    return 0


def _modelcard(args: argparse.Namespace) -> int:
    from .modelcard import write_model_card

    reports = dict(item.split("=", 1) for item in args.report)
    commands = {str(i): c for i, c in enumerate(args.command or [])}
    stages = {}
    for item in args.stage:
        name, paths = item.split("=", 1)
        real, sim = paths.split(",", 1)
        stages[name] = (real, sim)
    print(
        write_model_card(
            args.bundle,
            reports,
            commands,
            args.note,
            pretrain_history=args.pretrain_history,
            adapt_report=args.adapt,
            stages=stages,
            calibration_note=args.calibration_note,
        )
    )
    return 0


def _quantize(args: argparse.Namespace) -> int:
    from .quantize import quantize_bundle

    info = quantize_bundle(args.bundle, args.out, args.data, range_frames=args.range_frames, limit=args.limit)
    print(json.dumps(info, indent=1, default=float))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    import sys

    from .paper.pipeline import ReproduceOptions, reproduce

    opts = ReproduceOptions(out=args.out, quick=args.quick, train=not args.no_train, seeds=args.seeds)
    for name in ("baseline", "calib", "kitti", "nuscenes", "runs", "real"):
        if getattr(args, name) is not None:
            setattr(opts, name, getattr(args, name))
    opts.fraction = args.fraction
    opts.log = lambda msg: print(msg, file=sys.stderr, flush=True)
    res = reproduce(opts)
    print(
        json.dumps(
            {"out": str(args.out), "seconds": res["seconds"]["total"], "table1": res["table1"]}, default=float
        )
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "quantize", help="an int8 copy of a bundle, calibrators refitted through it (no torch)"
    )
    p.add_argument("--bundle", type=Path, required=True, help="the fp32 bundle")
    p.add_argument("--out", type=Path, required=True, help="the int8 bundle to write")
    p.add_argument("--data", type=Path, required=True, help="train frames set the ranges, recal refits")
    p.add_argument("--range-frames", type=int, default=32, help="train frames that set the activation ranges")
    p.add_argument("--limit", type=int, default=None, help="use only the first N recal frames")
    p.set_defaults(func=_quantize)

    p = sub.add_parser(
        "reproduce", help="the paper's tables and figures on the synthetic domains (reports/paper)"
    )
    p.add_argument("--out", type=Path, default=Path("reports/paper"), help="report directory")
    p.add_argument("--quick", action="store_true", help="smoke test: tiny configs on a few simulated frames")
    p.add_argument(
        "--baseline", type=Path, default=None, help="config of the baseline (default configs/default.yaml)"
    )
    p.add_argument(
        "--calib", type=Path, default=None, help="its calibration-loss twin (default configs/calib.yaml)"
    )
    p.add_argument("--kitti", type=Path, default=None, help="kitti64 dataset (default data/kitti64)")
    p.add_argument("--nuscenes", type=Path, default=None, help="nuscenes32 dataset (default data/nuscenes32)")
    p.add_argument("--runs", type=Path, default=None, help="where runs are found and trained (default runs/)")
    p.add_argument("--real", type=Path, default=None, help="real KITTI frames with labels")
    p.add_argument("--fraction", type=float, default=0.01, help="share of nuscenes32 refitted over HTTP")
    p.add_argument("--seeds", type=int, default=10, help="draws per recalibration-set size (Fig. 6)")
    p.add_argument("--no-train", action="store_true", help="fail instead of training a missing run")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("modelcard", help="write a bundle's README.md from its manifest and evaluate reports")
    p.add_argument("--bundle", type=Path, required=True, help="the bundle whose README.md is written")
    p.add_argument("--report", action="append", default=[], help="NAME=path/to/metrics.json (repeatable)")
    p.add_argument("--command", action="append", default=[], help="a command that made a figure (repeatable)")
    p.add_argument("--note", action="append", default=[], help="a line for the training section (repeatable)")
    p.add_argument("--pretrain-history", type=Path, default=None, help="history.json of the pre-training run")
    p.add_argument("--adapt", type=Path, default=None, help="adapt.json of calidet adapt (real frames)")
    p.add_argument(
        "--stage",
        action="append",
        default=[],
        help="NAME=real_metrics.json,sim_metrics.json: a row of the recipe table (repeatable)",
    )
    p.add_argument(
        "--calibration-note",
        default="calibrators fitted on the kitti64 recal split",
        help="what data fitted the shipped calibrators",
    )
    p.set_defaults(func=_modelcard)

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
    p.add_argument("--method", default="auto", help="calibration method (see calidet calibrate fit)")
    p.add_argument("--name", default=None, help="bundle name (default: the config's)")
    p.add_argument("--limit", type=int, default=None, help="use only the first N recal frames")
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
    p.add_argument("--method", default="auto", help="calibration method of the cross-fit")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_adapt)

    p = sub.add_parser("evaluate", help="BEV AP and calibration of a bundle on a split (onnxruntime)")
    p.add_argument("--bundle", type=Path, required=True, help="model bundle")
    p.add_argument("--data", type=Path, required=True, help="a KITTI-format dataset root")
    p.add_argument("--split", default="eval", help="ImageSets split (e.g. eval, dev)")
    p.add_argument("--out", type=Path, default=None, help="report directory (metrics.json, results/)")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames")
    p.add_argument("--calibrators", type=Path, default=None, help="another calibrators.json for this model")
    p.set_defaults(func=_evaluate)
