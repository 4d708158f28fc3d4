"""Per-distance-band coverage of the conformal method against temperature and isotonic: fitted on kitti64
recal and judged on kitti64 eval (with ``--data``), and fitted on 1 % of nuscenes32 (20-frame draws, the
samples cached by ``one_percent.py``) and judged on the other frames.

    python benchmarks/conformal_bands.py [--data data/kitti64] --nuscenes-cache runs/one_percent-<sha>.npz

Per method and level it prints the worst |coverage - level| over x, y, w, l and the three bands, of the
coverage averaged over the draws (what a band's guarantee is about) and, as the spread one refit shows,
the mean over draws of each draw's own worst band.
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

from calibrators import CalibrationSamples, CalibratorSet  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402

METHODS = ("temperature", "isotonic", "conformal")
VARS = ("dx", "dy", "log_w", "log_l")  # x, y, w, l


def band_table(cs: CalibratorSet, held: CalibrationSamples) -> dict[str, dict[str, float]]:
    cov = cs.evaluate(held)["coverage_by_distance"]
    return {lvl: {f"{v} {b}": c for v in VARS for b, c in cov[lvl][v].items()} for lvl in ("0.68", "0.95")}


def worst(tab: dict[str, dict[str, float]]) -> dict[str, float]:
    return {lvl: max(abs(c - float(lvl)) for c in row.values() if np.isfinite(c)) for lvl, row in tab.items()}


def _fmt(d: dict[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:.4f}" for k, v in d.items()) + "}"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default", help="model bundle")
    ap.add_argument("--data", type=Path, default=None, help="kitti64 dataset (its part is skipped without)")
    ap.add_argument("--nuscenes-cache", type=Path, default=None, help="one_percent.py's samples cache")
    ap.add_argument("--draws", type=int, default=40, help="20-frame nuscenes32 draws")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    out: dict = {"kitti64": {}, "nuscenes32_1pct": {}}
    if args.data:
        from evaluation.evaluate import collect

        bundle = load_bundle(args.bundle)
        recal = collect(bundle, args.data, "recal", progress=False)["samples"]
        ev = collect(bundle, args.data, "eval", progress=False)["samples"]
        for m in METHODS:
            tab = band_table(CalibratorSet(m).fit(recal), ev)
            out["kitti64"][m] = {"bands": tab, "worst_abs_error": worst(tab)}
            print(f"kitti64 recal -> eval  {m:<12} worst |coverage - level| per band: {worst(tab)}")
    if args.nuscenes_cache:
        from one_percent import frame_samples

        parts = frame_samples(args.bundle, Path("."), args.nuscenes_cache, 1)
        rng = np.random.default_rng(0)
        draws = [rng.permutation(len(parts)) for _ in range(args.draws)]  # the same draws for every method
        for m in METHODS:
            tabs = []
            for order in draws:
                fit = CalibrationSamples.concat([parts[i] for i in order[:20]])
                held = CalibrationSamples.concat([parts[i] for i in order[20:]])
                tabs.append(band_table(CalibratorSet(m).fit(fit), held))
            mean = {
                lvl: {k: float(np.nanmean([t[lvl][k] for t in tabs])) for k in tabs[0][lvl]}
                for lvl in tabs[0]
            }
            per_draw = {lvl: float(np.mean([worst(t)[lvl] for t in tabs])) for lvl in tabs[0]}
            out["nuscenes32_1pct"][m] = {
                "bands_mean_over_draws": mean,
                "worst_abs_error": worst(mean),
                "worst_abs_error_per_draw_mean": per_draw,
            }
            print(
                f"nuscenes32 1 % -> rest {m:<12} worst |coverage - level| per band: mean of draws "
                f"{_fmt(worst(mean))}; one draw's worst, mean over draws {_fmt(per_draw)}"
            )
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
