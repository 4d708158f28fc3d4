"""The paper's 1 % refit, many times over: calibrators fitted on random 20-frame draws of nuscenes32
(1 % of 2000), judged on the other frames, for every calibration method.

The detections are computed once through onnxruntime and cached (``--cache``); each draw then fits in
milliseconds, so the spread over draws is measured, not guessed. This is the offline twin of
``benchmarks/recal_nuscenes.py`` (which sends one draw through /v1/recalibrate over HTTP): both run
``CalibratorSet(method).fit`` on the same samples.

    python benchmarks/one_percent.py --data data/nuscenes32 --draws 20 [--seed 1] [--per-variable]

``--per-variable`` adds each column's mean ECE over the draws (cls and the six regressors), to see which
variable dominates the average. ``--seed`` picks another set of draws (seed 0 chose the methods' settings;
seed 1 checks them on draws they were not tuned on).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators import CalibrationSamples, CalibratorSet  # noqa: E402
from calibrators.methods import FIT_METHODS  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.codec import REGRESSORS  # noqa: E402

COLUMNS = ("cls", *REGRESSORS)


def frame_samples(
    bundle_dir: Path, data: Path, cache: Path, threads: int, split: str = "trainval"
) -> list[CalibrationSamples]:
    """Per-frame calibration samples of every frame of ``split``, cached with the frame boundaries."""
    if cache.is_file():
        z = np.load(cache.with_suffix(".bounds.npy"))
        allp = CalibrationSamples.load(cache)
        out, c0, r0 = [], 0, 0
        for nc, nr in z:
            out.append(allp.subset(np.arange(c0, c0 + nc), np.arange(r0, r0 + nr)))
            c0, r0 = c0 + nc, r0 + nr
        return out
    from evaluation.evaluate import collect

    got = collect(load_bundle(bundle_dir), data, split, threads=threads, progress=True)
    parts = got["parts"]
    CalibrationSamples.concat(parts).save(cache)
    np.save(cache.with_suffix(".bounds.npy"), np.array([[p.n_cls, p.n_reg] for p in parts]))
    return parts


def data_tag(data: Path) -> str:
    """A cache name's part for a dataset root (its last folder name, or the one above ``training``)."""
    data = data.resolve()
    return data.parent.name if data.name == "training" else data.name


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default", help="model bundle")
    ap.add_argument("--data", type=Path, required=True, help="the nuscenes32 dataset root")
    ap.add_argument(
        "--cache", type=Path, default=None, help="samples cache (.npz; default runs/one_percent-<sha>.npz)"
    )
    ap.add_argument("--split", default="trainval", help="the frames drawn from (ImageSets/<split>.txt)")
    ap.add_argument("--frames", type=int, default=20, help="frames per draw (20 = 1 %% of 2000)")
    ap.add_argument("--draws", type=int, default=20, help="random draws per method")
    ap.add_argument(
        "--methods", default=",".join(m for m in FIT_METHODS if m != "identity"), help="comma-separated"
    )
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random draws")
    ap.add_argument("--per-variable", action="store_true", help="also print each column's mean ECE")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    sha = load_bundle(args.bundle).onnx_sha256[:12]
    tag = "" if args.split == "trainval" else f"-{data_tag(args.data)}-{args.split}"
    cache = args.cache or ROOT / "runs" / f"one_percent-{sha}{tag}.npz"
    cache.parent.mkdir(parents=True, exist_ok=True)
    parts = frame_samples(args.bundle, args.data, cache, args.threads, args.split)
    rng = np.random.default_rng(args.seed)
    draws = [rng.permutation(len(parts)) for _ in range(args.draws)]
    out: dict[str, dict] = {}
    for method in ["identity", *args.methods.split(",")]:
        eces, cls, n_reg, cols, cover = [], [], [], [], []
        for order in draws:
            fit = CalibrationSamples.concat([parts[i] for i in order[: args.frames]])
            held = CalibrationSamples.concat([parts[i] for i in order[args.frames :]])
            try:
                cs = CalibratorSet.identity() if method == "identity" else CalibratorSet(method).fit(fit)
            except ValueError:
                continue  # a draw with too few matched cars for this method
            ev = cs.evaluate(held)
            t = ev["table"]
            cover.append([ev["coverage"]["0.95"][c] for c in COLUMNS[1:]])
            eces.append(t["avg"])
            cls.append(t["cls"])
            cols.append([t[c] for c in COLUMNS])
            n_reg.append(fit.n_reg)
        out[method] = {
            "avg_ece_mean": float(np.mean(eces)),
            "avg_ece_sd": float(np.std(eces)),
            "avg_ece_median": float(np.median(eces)),
            "score_ece_mean": float(np.mean(cls)),
            "draws": len(eces),
            "matched_cars_per_draw": float(np.mean(n_reg)),
            "ece_mean_per_variable": dict(zip(COLUMNS, np.mean(cols, axis=0).tolist(), strict=True)),
            # 95 % intervals on the held-out frames, mean and worst over the draws
            "coverage95_mean": dict(zip(COLUMNS[1:], np.mean(cover, axis=0).tolist(), strict=True)),
            "coverage95_min": dict(zip(COLUMNS[1:], np.min(cover, axis=0).tolist(), strict=True)),
        }
        r = out[method]
        print(
            f"{method:<22} avg ECE {r['avg_ece_mean']:.4f} +- {r['avg_ece_sd']:.4f} (median {r['avg_ece_median']:.4f}), "
            f"score ECE {r['score_ece_mean']:.4f}, {r['draws']} draws of {args.frames} frames "
            f"({r['matched_cars_per_draw']:.0f} matched cars each)"
        )
        print(
            "    95 % coverage, mean (worst) over the draws: "
            + ", ".join(
                f"{c} {v:.3f} ({r['coverage95_min'][c]:.3f})" for c, v in r["coverage95_mean"].items()
            )
        )
        if args.per_variable:
            print("    " + " ".join(f"{c} {v:.4f}" for c, v in r["ece_mean_per_variable"].items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
