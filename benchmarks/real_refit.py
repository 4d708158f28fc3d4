"""The real KITTI frames before and after a refit on half of them through the running service's
/v1/recalibrate (httpx, label_2 + calib files): AP, ECE, 95 % coverage per variable and ECE per distance
band on the other half. The same section `calidet reproduce` writes, for any bundle. ``--both-halves``
also fits the second half and judges the first, and pools the two coverages (twice the cars per figure).

A bundle fine-tuned on these frames (the shipped default saw all 24) is judged in-sample there: its
residuals are those of frames it trained on. ``--unseen ADAPT_DIR`` measures what a user with new frames
gets instead: each fold model of ``calidet adapt`` (``ADAPT_DIR/fold<k>/bundle``, uncalibrated) serves,
is refitted on half of the frames it never saw and judged on the other half, both ways (4 runs, each
real car judged once per fold it is held out of).

    python benchmarks/real_refit.py --unseen runs/real --out reports/default/real_refit_unseen

    python benchmarks/real_refit.py --bundle models/default --real ../shared/data/real/kitti/training \
        --out reports/default/real_refit
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators.methods import RECOMMENDED  # noqa: E402
from calibrators.metrics import calibration_table, pit_ece  # noqa: E402
from detector.codec import REGRESSORS  # noqa: E402
from reproduce.pipeline import real_refit_over_http  # noqa: E402
from reproduce.report import _table, real_refit_section  # noqa: E402


def pooled_coverage(runs: list[dict]) -> dict[str, dict[str, float]]:
    """Each calibrator row's 95 % coverage over the cars of every run's held-out half together, weighted
    by each half's matched cars (rows matched by position: every run lists the same calibrators in the
    same order). Conditional columns (``yaw|heading``: unflipped cars only) have other denominators and
    are left out."""
    n = np.array([r["eval_samples"]["matched"] for r in runs], dtype=float)
    tables = [list(r["coverage95"].values()) for r in runs]
    out = {}
    for i, name in enumerate(runs[0]["coverage95"]):
        cols = [c for c in tables[0][i] if "|" not in c]
        out[name] = {c: float(np.dot(n, [t[i][c] for t in tables]) / n.sum()) for c in cols}
    return out


def pooled_markdown(pooled: dict[str, dict[str, float]], cars: int) -> str:
    cols = list(next(iter(pooled.values())))
    rows = [[n, *(f"{v[c]:.2f}" for c in cols)] for n, v in pooled.items()]
    head = [f"### Both halves pooled: 95 % coverage over {cars} held-out cars (nominal 0.95)", ""]
    return "\n".join(head + _table(["calibrators", *cols], rows)) + "\n"


def _heading(run: dict) -> str:
    if "fold" not in run:
        return ""
    return f"## Fold {run['fold']} model (fine-tuned on {run['fine_tuned_on']}), on frames it never saw\n\n"


def pooled_ece(runs: list[dict]) -> dict[str, dict[str, float]]:
    """Each calibrator row's Table II ECE over every run's held-out samples together, each sample
    calibrated by its own run's set (rows matched by position, as in :func:`pooled_coverage`). It escapes
    the upward bias of a 10-30-car ECE, but runs whose sets are off in opposite directions cancel in it,
    so :func:`pooled_ece_markdown` prints the runs' own mean beside it."""
    out = {}
    names = [list(r["calibrated"]) for r in runs]
    for i, name in enumerate(names[0]):
        parts = [r["calibrated"][n[i]] for r, n in zip(runs, names, strict=True)]
        out[name] = calibration_table(
            np.concatenate([p["scores"] for p in parts]),
            np.concatenate([p["correct"] for p in parts]),
            np.concatenate([p["pit"] for p in parts]),
            REGRESSORS,
        )
    return out


def runs_mean_ece(runs: list[dict]) -> dict[str, float]:
    """Each calibrator row's avg ECE, as measured within each run, averaged over the runs."""
    names = [list(r["ece"]) for r in runs]
    return {
        name: float(np.mean([r["ece"][n[i]]["avg"] for r, n in zip(runs, names, strict=True)]))
        for i, name in enumerate(names[0])
    }


def noise_floor(cars: list[int], draws: int = 500, seed: int = 0) -> float:
    """The mean regressor ECE a perfectly calibrated regressor scores on runs of these many cars."""
    rng = np.random.default_rng(seed)
    return float(np.mean([np.mean([pit_ece(rng.uniform(size=n)) for _ in range(draws)]) for n in cars]))


def pooled_ece_markdown(
    pooled: dict[str, dict[str, float]],
    scored: int,
    cars: int,
    per_run: dict[str, float] | None = None,
    floor: float | None = None,
) -> str:
    cols = list(next(iter(pooled.values())))
    rows = [
        [n, *(f"{v[c]:.3f}" for c in cols), *([f"{per_run[n]:.3f}"] if per_run else [])]
        for n, v in pooled.items()
    ]
    extra = ["avg, mean of the runs' own"] if per_run else []
    head = [f"### All runs pooled: ECE over {scored} held-out detections, {cars} cars", ""]
    lines = head + _table(["calibrators", *cols, *extra], rows)
    if floor is not None:
        lines += [
            "",
            f"A perfectly calibrated regressor scores ECE {floor:.3f} on average within one of these runs "
            "(its few cars alone), which the runs' own mean carries; the pooled row does not, but runs off "
            "in opposite directions cancel in it.",
        ]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--real", type=Path, default=ROOT.parent / "shared/data/real/kitti/training")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    ap.add_argument("--both-halves", action="store_true", help="also fit the second half, pool coverage")
    ap.add_argument(
        "--unseen",
        type=Path,
        default=None,
        help="calidet adapt's --out: its fold models on their unseen frames",
    )
    ap.add_argument(
        "--methods",
        default="temperature,isotonic,conformal,auto",
        help=f"refit methods, comma-separated (e.g. add {RECOMMENDED})",
    )
    args = ap.parse_args()
    methods = tuple(m for m in args.methods.split(",") if m)
    if args.unseen is not None:
        runs = []
        for fold in json.loads((args.unseen / "adapt.json").read_text())["folds"]:
            bundle = args.unseen / f"fold{fold['fold']}" / "bundle"
            for h in (0, 1):
                run = real_refit_over_http(
                    bundle,
                    args.real,
                    args.threads,
                    methods,
                    fit_half=h,
                    ids=fold["held_out"],
                    keep_calibrated=True,
                )
                runs.append({"fold": fold["fold"], "fine_tuned_on": fold["fine_tuned_on"], **run})
    else:
        runs = [
            real_refit_over_http(args.bundle, args.real, args.threads, methods, fit_half=h)
            for h in range(2 if args.both_halves else 1)
        ]
    args.out.mkdir(parents=True, exist_ok=True)
    ece = pooled_ece(runs) if args.unseen is not None else None
    for r in runs:
        r.pop("calibrated", None)
    out = runs[0] if len(runs) == 1 else {"halves": runs, "pooled_coverage95": pooled_coverage(runs)}
    if ece is not None:
        out["pooled_ece"] = ece
        out["runs_mean_avg_ece"] = runs_mean_ece(runs)
        out["noise_floor_regressor_ece"] = noise_floor([r["eval_samples"]["matched"] for r in runs])
    (args.out / "real_refit.json").write_text(json.dumps(out, indent=1, default=float))
    md = "\n\n".join(_heading(r) + "\n".join(real_refit_section(r)).strip() for r in runs) + "\n"
    if len(runs) > 1:
        md += "\n" + pooled_markdown(
            out["pooled_coverage95"], sum(r["eval_samples"]["matched"] for r in runs)
        )
    if ece is not None:
        md += "\n" + pooled_ece_markdown(
            ece,
            sum(r["eval_samples"]["scored"] for r in runs),
            sum(r["eval_samples"]["matched"] for r in runs),
            runs_mean_ece(runs),
            noise_floor([r["eval_samples"]["matched"] for r in runs]),
        )
    command = " ".join(["python", "benchmarks/real_refit.py", *sys.argv[1:]])
    served = f"the fold models of `{args.unseen}`" if args.unseen is not None else f"`{args.bundle}`"
    (args.out / "README.md").write_text(f"bundle: {served} (command: `{command}`)\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
