"""The calibration loss (paper Eq. 5), swept: BEV AP and ECE per weight lambda, over several seeds.

One small config (configs/sweep.yaml) trained per (seed, lambda). The loss only acts in phase 2, so each
seed's phase 1 is trained once and every lambda resumes from that checkpoint: the runs of one seed differ
in lambda alone. Each run is exported to an ONNX bundle and scored on kitti64 through onnxruntime:

- BEV AP@0.7 R40 on ``--frames`` eval frames, ground truth outside the 38.4 m grid ignored
  (``ap_bev_in_range``: the grid is a quarter of the default's, so the official figure would mostly count
  cars it cannot see);
- ECE on those frames uncalibrated, and after isotonic regression and temperature scaling fitted on
  ``--frames`` recal frames (the paper's Table II rows).

Every step resumes: rerun the same command after an interruption.

    python benchmarks/lambda_sweep.py --data data/kitti64 --runs runs/sweep --out reports/paper \\
        --lambdas 0 1 5 20 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators import CalibratorSet  # noqa: E402
from calibrators.calset import atomic_write  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.evaluation import kitti_bev_ap  # noqa: E402
from evaluation.evaluate import collect  # noqa: E402
from reproduce.experiments import TABLE_COLUMNS, ece_row  # noqa: E402
from reproduce.report import _table, mean_sd, sweep_gains  # noqa: E402
from reproduce.runs import config_key, ensure_bundle  # noqa: E402
from training.config import CHECKPOINT, TrainConfig  # noqa: E402

ROWS = ("uncalibrated", "isotonic", "temperature")
# Bump when what _score measures changes (2: simulated DontCare boxes are ignored ground truth), so
# cached scores of an older rule are recomputed.
SCORING = 2


def _trained(cfg: TrainConfig, data: Path, out: Path, start_from: Path | None) -> Path:
    """``out``'s finished checkpoint: resumed (or started from ``start_from``'s) until every epoch ran."""
    import torch

    from training.train import train

    ckpt = out / CHECKPOINT
    out.mkdir(parents=True, exist_ok=True)
    if ckpt.is_file():  # a folder of another config (an edited sweep.yaml) is not resumed silently
        saved = TrainConfig.from_dict(
            json.loads(torch.load(ckpt, map_location="cpu", weights_only=True)["config"])
        )
        # a phase-1 checkpoint just copied in holds the phase-1 config
        phase1 = replace(cfg, epochs_attenuated=0, calib_weight=0.0)
        if config_key(saved) not in (config_key(cfg), config_key(phase1) if start_from is not None else None):
            raise RuntimeError(
                f"{ckpt} was trained with another config (key {config_key(saved)}); move it away"
            )
    if not ckpt.is_file() and start_from is not None:
        shutil.copy2(start_from, ckpt)
        shutil.copy2(start_from.parent / "history.json", out / "history.json")
    hist = out / "history.json"
    done = hist.is_file() and len(json.loads(hist.read_text())) >= cfg.total_epochs
    if not done:
        train(cfg, str(data), out, resume=True, progress=False)
    return ckpt


def _score(bundle_dir: Path, data: Path, frames: int, threads: int) -> dict:
    """AP on eval, ECE per Table II row on eval (calibrators fitted on recal)."""
    bd = load_bundle(bundle_dir)
    got = {
        sp: collect(bd, data, sp, limit=frames, threads=threads, progress=False) for sp in ("recal", "eval")
    }
    recal, ev = got["recal"]["samples"], got["eval"]["samples"]
    ap = kitti_bev_ap(got["eval"]["results"], bd.geometry, in_range=True)
    ece: dict[str, dict[str, float] | None] = {"uncalibrated": ece_row(CalibratorSet.identity(), ev)}
    for method in ("isotonic", "temperature"):
        try:
            ece[method] = ece_row(CalibratorSet(method).fit(recal), ev)
        except ValueError as exc:  # a collapsed run leaves too few matched boxes to fit
            print(f"{bundle_dir}: {method} not fitted: {exc}", file=sys.stderr)
            ece[method] = None
    return {
        "ap_bev_in_range": {lvl: ap[lvl]["ap40"] for lvl in ("easy", "moderate", "hard")},
        "ece": ece,
        "samples": {"scored": ev.n_cls, "matched": ev.n_reg},
    }


def report_markdown(res: dict) -> str:
    """The sweep as markdown: mean ± sd over the seeds every lambda has, paired AP gains, every run."""
    runs = res["runs"]
    lam = sorted({r["lambda"] for r in runs})
    L = [
        "# The calibration loss, swept (paper Eq. 5)",
        "",
        f"Config `{res['config']}` ({res['epochs_plain']} plain + {res['epochs_attenuated']} attenuated epochs, "
        f"{res['train_frames']} kitti64 training frames), seeds {', '.join(map(str, res['seeds']))}. "
        f"Scored on the first {res['frames']} kitti64 eval frames (calibrators fitted on the first "
        f"{res['frames']} recal frames). AP: BEV AP@0.7 R40, ground truth outside the "
        f"{res['grid']} grid ignored. "
        "Each seed's phase 1 is shared by its lambdas.",
        "",
        f"Command: `{res['command']}`",
        "",
        "## Mean ± sd over seeds",
        "",
    ]
    seeds, gains = sweep_gains(runs)  # the means pair the seeds every lambda has
    runs_all, runs = runs, [r for r in runs if r["seed"] in seeds]
    rows = []
    for x in lam:
        rs = [r for r in runs if r["lambda"] == x]
        rows.append(
            [
                f"{x:g}",
                *(
                    mean_sd([r["ap_bev_in_range"][lvl] for r in rs], 2)
                    for lvl in ("easy", "moderate", "hard")
                ),
                *(mean_sd([(r["ece"][row] or {}).get("avg") for r in rs]) for row in ROWS),
                mean_sd([r["ece"]["uncalibrated"]["cls"] for r in rs]),
                mean_sd([np.mean([r["ece"]["uncalibrated"][c] for c in TABLE_COLUMNS[1:-1]]) for r in rs]),
            ]
        )
    if not res.get("complete", True):
        L += ["**Partial: the sweep is still running or was interrupted.**", ""]
    L += _table(
        [
            "lambda",
            "AP easy",
            "AP moderate",
            "AP hard",
            "avg ECE uncal.",
            "avg ECE isotonic",
            "avg ECE temp.",
            "score ECE uncal.",
            "regression ECE uncal.",
        ],
        rows,
    )
    if gains:
        L += ["", f"BEV AP moderate against lambda 0 on the same seed ({', '.join(map(str, seeds))}):", ""]
        L += _table(
            ["lambda", *(f"seed {s}" for s in seeds), "mean"],
            [[f"{x:g}", *(f"{g:+.2f}" for g in d), f"{np.mean(d):+.2f}"] for x, d in gains.items()],
        )
    L += ["", "## Every run", ""]
    L += _table(
        ["lambda", "seed", "AP moderate", *(f"ECE {c} uncal." for c in TABLE_COLUMNS), "avg isotonic"],
        [
            [
                f"{r['lambda']:g}",
                str(r["seed"]),
                f"{r['ap_bev_in_range']['moderate']:.2f}",
                *(f"{r['ece']['uncalibrated'][c]:.3f}" for c in TABLE_COLUMNS),
                mean_sd([(r["ece"]["isotonic"] or {}).get("avg")]),
            ]
            for r in sorted(runs_all, key=lambda r: (r["lambda"], r["seed"]))
        ],
    )
    return "\n".join(L) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "sweep.yaml")
    ap.add_argument("--data", type=Path, required=True, help="the kitti64 dataset root")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "sweep", help="run directories")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "paper", help="report directory")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 1.0, 5.0, 20.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--frames", type=int, default=300, help="recal and eval frames scored per run")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads while scoring")
    args = ap.parse_args()

    base = TrainConfig.from_yaml(args.config)
    g = base.geometry
    t0 = time.time()
    res = {
        "config": str(args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT) else args.config),
        "epochs_plain": base.epochs_plain,
        "epochs_attenuated": base.epochs_attenuated,
        "train_frames": base.max_frames,
        "grid": f"{g.x_max - g.x_min:g} m x {g.y_max - g.y_min:g} m",
        "seeds": args.seeds,
        "frames": args.frames,
        "command": "python benchmarks/lambda_sweep.py " + " ".join(sys.argv[1:]),
        "runs": [],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        phase1_cfg = replace(base, seed=seed, epochs_attenuated=0, name=f"{base.name}-seed{seed}-phase1")
        phase1 = _trained(phase1_cfg, args.data, args.runs / f"seed{seed}-phase1", None)
        for lam in args.lambdas:
            cfg = replace(base, seed=seed, calib_weight=lam, name=f"{base.name}-seed{seed}-lambda{lam:g}")
            run_dir = args.runs / f"seed{seed}-lambda{lam:g}"
            ckpt = _trained(cfg, args.data, run_dir, phase1)
            bundle = ensure_bundle(ckpt, run_dir / "bundle")
            sha = load_bundle(bundle).onnx_sha256
            cached = run_dir / "scores.json"
            scores = json.loads(cached.read_text()) if cached.is_file() else {}
            key = {
                "onnx_sha256": sha,
                "frames": args.frames,
                "scoring": SCORING,
                "config_key": config_key(cfg),
            }
            if any(scores.get(k) != v for k, v in key.items()):
                scores = {**key, **_score(bundle, args.data, args.frames, args.threads)}
                atomic_write(cached, json.dumps(scores, indent=1).encode())
            res["runs"].append({"lambda": lam, "seed": seed, **scores})
            res["seconds_this_invocation"] = round(time.time() - t0, 1)
            res["complete"] = len(res["runs"]) == len(args.seeds) * len(args.lambdas)
            atomic_write(args.out / "lambda_sweep.json", json.dumps(res, indent=1).encode())
            atomic_write(args.out / "lambda_sweep.md", report_markdown(res).encode())
            print(
                json.dumps(
                    {
                        "lambda": lam,
                        "seed": seed,
                        "ap_moderate": scores["ap_bev_in_range"]["moderate"],
                        "avg_ece_uncal": scores["ece"]["uncalibrated"]["avg"],
                    }
                ),
                flush=True,
            )
    print(f"wrote {args.out / 'lambda_sweep.md'} in {res['seconds_this_invocation']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
