"""``calidet reproduce``: the paper's experiments, figures and report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _reproduce(args: argparse.Namespace) -> int:
    import sys

    from .pipeline import ReproduceOptions, reproduce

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
