"""Coverage of the served covariance's 2-D ellipses: (x, y) and (x, l) at 68 / 95 %, with the fitted
correlations and without (diagonal), next to the marginal dx / log_l coverage, and the fitted x-l
correlation. Two settings, both judged on frames the fit never saw:

- nuscenes32 after the paper's 1 % refit: ``CalibratorSet(method).fit`` on random 20-frame draws (the
  path /v1/recalibrate takes), evaluated on the other 1980 frames (samples cached by
  benchmarks/one_percent.py's ``frame_samples``);
- the real KITTI dev frames, out of fold: the samples ``calidet adapt`` collected from models that did not
  see their frame, fitted on one fold and evaluated on the other, both ways (benchmarks/real_methods.py).

    python benchmarks/covariance_coverage.py --data data/nuscenes32 --adapt runs/real --draws 20 \
        --json reports/default/covariance_coverage.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from one_percent import frame_samples  # noqa: E402
from real_methods import fold_samples  # noqa: E402

from calibrators import CalibrationSamples, CalibratorSet  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402

LEVELS = ("0.68", "0.95")
PAIRS = ("x,y", "x,l")


def figures(ev: dict) -> dict[str, float]:
    """The flat figures of one evaluation: ellipse coverage (with / without correlation), marginal
    coverage of dx and log_l, fitted and observed x-l correlation."""
    out: dict[str, float] = {}
    for lvl in LEVELS:
        for pair in PAIRS:
            out[f"ellipse_{lvl}_{pair}"] = ev["ellipse_coverage"][lvl][pair]
            out[f"diagonal_{lvl}_{pair}"] = ev["ellipse_coverage_independent"][lvl][pair]
        for n in ("dx", "dy", "log_l"):
            out[f"marginal_{lvl}_{n}"] = ev["coverage"][lvl][n]
    out["fitted_corr_x,l"] = ev["correlation"]["fitted"]["x,l"]
    out["observed_corr_x,l"] = ev["correlation"]["observed"]["x,l"]
    out["fitted_corr_x,y"] = ev["correlation"]["fitted"]["x,y"]
    return out


def summarise(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {
        k: {"mean": float(np.mean([r[k] for r in rows])), "sd": float(np.std([r[k] for r in rows]))}
        for k in rows[0]
    }


def one_percent(parts: list[CalibrationSamples], method: str, frames: int, draws: int) -> dict:
    rng = np.random.default_rng(0)
    rows, n_fit = [], []
    for _ in range(draws):
        order = rng.permutation(len(parts))
        fit = CalibrationSamples.concat([parts[i] for i in order[:frames]])
        held = CalibrationSamples.concat([parts[i] for i in order[frames:]])
        rows.append(figures(CalibratorSet(method).fit(fit).evaluate(held)))
        n_fit.append(fit.n_reg)
    return {"draws": draws, "matched_cars_per_fit": float(np.mean(n_fit)), **summarise(rows)}


def real_cross_fit(adapt: Path, method: str) -> dict:
    folds = fold_samples(adapt)
    rows = [figures(CalibratorSet(method).fit(folds[k]).evaluate(folds[1 - k])) for k in range(2)]
    n_held = sum(f.n_reg for f in folds)
    return {"folds": [f.n_reg for f in folds], "matched_cars_judged": n_held, **summarise(rows)}


def table(name: str, res: dict) -> list[str]:
    def f(key: str) -> str:
        return f"{res[key]['mean']:.3f} ± {res[key]['sd']:.3f}"

    lines = [f"{name}"]
    for lvl in LEVELS:
        lines.append(
            f"  {lvl}: ellipse x,y {f(f'ellipse_{lvl}_x,y')} (diagonal {f(f'diagonal_{lvl}_x,y')}), "
            f"x,l {f(f'ellipse_{lvl}_x,l')} (diagonal {f(f'diagonal_{lvl}_x,l')}); marginal dx "
            f"{f(f'marginal_{lvl}_dx')}, dy {f(f'marginal_{lvl}_dy')}, log_l {f(f'marginal_{lvl}_log_l')}"
        )
    lines.append(
        f"  fitted correlation x,l {f('fitted_corr_x,l')} (observed on the held-out "
        f"{f('observed_corr_x,l')}), x,y {f('fitted_corr_x,y')}"
    )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default", help="model bundle")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "nuscenes32", help="nuscenes32 root")
    ap.add_argument("--adapt", type=Path, default=ROOT / "runs" / "real", help="calidet adapt's --out")
    ap.add_argument("--frames", type=int, default=20, help="frames per 1 %% draw")
    ap.add_argument("--draws", type=int, default=20, help="random 1 %% draws per method")
    ap.add_argument("--methods", default="auto,temperature,isotonic", help="comma-separated")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads (first run only)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    sha = load_bundle(args.bundle).onnx_sha256
    cache = ROOT / "runs" / f"one_percent-{sha[:12]}.npz"
    parts = frame_samples(args.bundle, args.data, cache, args.threads)
    out: dict = {"bundle": str(args.bundle), "onnx_sha256": sha, "nuscenes32_1pct": {}, "real_kitti_oof": {}}
    for method in args.methods.split(","):
        res = one_percent(parts, method, args.frames, args.draws)
        out["nuscenes32_1pct"][method] = res
        print("\n".join(table(f"nuscenes32, 1 % refit ({method}, {res['draws']} draws)", res)))
    if (args.adapt / "oof_samples.npz").is_file():
        for method in args.methods.split(","):
            res = real_cross_fit(args.adapt, method)
            out["real_kitti_oof"][method] = res
            print("\n".join(table(f"real KITTI out of fold, cross-fit ({method}, {res['folds']})", res)))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
