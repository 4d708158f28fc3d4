"""``calidet evaluate | modelcard | quantize``: torch-free tools over a model bundle."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from detector.cliargs import positive_int


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_bundle, summary_line

    report = evaluate_bundle(
        args.bundle, args.data, args.split, args.out, args.limit, args.calibrators, args.label_region
    )
    print(json.dumps(summary_line(report), indent=1, default=float))
    return 0


def _pairs(items: list[str], option: str, sep: str = "=") -> dict[str, str]:
    """``NAME=VALUE`` options as a dict; ValueError naming the option for one without the separator."""
    out = {}
    for item in items:
        name, found, value = item.partition(sep)
        if not found or not name:
            raise ValueError(f"{option} {item!r}: expected NAME{sep}VALUE")
        out[name] = value
    return out


def _modelcard(args: argparse.Namespace) -> int:
    from .modelcard import write_model_card

    reports = _pairs(args.report, "--report")
    commands = {str(i): c for i, c in enumerate(args.commands or [])}
    stages = {}
    for name, paths in _pairs(args.stage, "--stage").items():
        real, sim = _pairs([paths], "--stage", ",").popitem()
        stages[name] = (real, sim)
    try:
        card = write_model_card(
            args.bundle,
            reports,
            commands,
            args.note,
            pretrain_history=args.pretrain_history,
            adapt_report=args.adapt,
            stages=stages,
            calibration_note=args.calibration_note,
            refits=_pairs(args.refit, "--refit"),
            ablations=_pairs(args.fine_tune_ablation, "--fine-tune-ablation"),
        )
    except (KeyError, TypeError, AttributeError, IndexError) as exc:  # a JSON file of another shape
        raise ValueError(
            f"a report, history or adapt file given is not what calidet writes ({type(exc).__name__}: {exc})"
        ) from None
    print(card)
    return 0


def _quantize(args: argparse.Namespace) -> int:
    from .quantize import quantize_bundle

    info = quantize_bundle(
        args.bundle,
        args.out,
        args.data,
        range_frames=args.range_frames,
        limit=args.limit,
        float_heads=not args.int8_heads,
    )
    print(json.dumps(info, indent=1, default=float))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from detector.evaluation import LABEL_REGIONS

    p = sub.add_parser("evaluate", help="BEV AP and calibration of a bundle on a split (onnxruntime)")
    p.add_argument("--bundle", type=Path, required=True, help="model bundle")
    p.add_argument("--data", type=Path, required=True, help="a KITTI-format dataset root")
    p.add_argument("--split", default="eval", help="ImageSets split (e.g. eval, dev)")
    p.add_argument("--out", type=Path, default=None, help="report directory (metrics.json, results/)")
    p.add_argument("--limit", type=positive_int, default=None, help="only the first N frames")
    p.add_argument("--calibrators", type=Path, default=None, help="another calibrators.json for this model")
    p.add_argument(
        "--label-region",
        choices=LABEL_REGIONS,
        default="auto",
        help="where the labels exist: camera (real KITTI: detections outside the image give no score "
        "sample), all, or auto (camera when >= 20 labels and none outside the image)",
    )
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("modelcard", help="write a bundle's README.md from its manifest and evaluate reports")
    p.add_argument("--bundle", type=Path, required=True, help="the bundle whose README.md is written")
    p.add_argument("--report", action="append", default=[], help="NAME=path/to/metrics.json (repeatable)")
    p.add_argument(
        "--command",
        dest="commands",  # not "command": the subcommand's own name lives there (error messages use it)
        action="append",
        default=[],
        help="a command that made a figure (repeatable)",
    )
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
    p.add_argument(
        "--refit",
        action="append",
        default=[],
        help="NAME=real_refit.json of benchmarks/real_refit.py: a refit on real frames (repeatable)",
    )
    p.add_argument(
        "--fine-tune-ablation",
        action="append",
        default=[],
        help="NAME=adapt.json of calidet adapt: a row of the out-of-fold fine-tune table (repeatable)",
    )
    p.set_defaults(func=_modelcard)

    p = sub.add_parser(
        "quantize", help="an int8 copy of a bundle, calibrators refitted through it (no torch)"
    )
    p.add_argument("--bundle", type=Path, required=True, help="the fp32 bundle")
    p.add_argument("--out", type=Path, required=True, help="the int8 bundle to write")
    p.add_argument("--data", type=Path, required=True, help="train frames set the ranges, recal refits")
    p.add_argument("--range-frames", type=int, default=32, help="train frames that set the activation ranges")
    p.add_argument("--limit", type=positive_int, default=None, help="use only the first N recal frames")
    p.add_argument(
        "--int8-heads",
        action="store_true",
        help="quantise the output heads too (default: they stay float, as scores, boxes and variances need)",
    )
    p.set_defaults(func=_quantize)
