"""The real KITTI frames before and after a refit on half of them through the running service's
/v1/recalibrate (httpx, label_2 + calib files): AP, ECE, 95 % coverage per variable and ECE per distance
band on the other half. The same section `calidet reproduce` writes, for any bundle. ``--both-halves``
also fits the second half and judges the first, and pools the two coverages and ECEs (twice the cars
per figure).

A bundle fine-tuned on these frames (the shipped default saw all 24) is judged in-sample there: its
residuals are those of frames it trained on. ``--unseen ADAPT_DIR`` measures what a user with new frames
gets instead: each fold model of ``calidet adapt`` (``ADAPT_DIR/fold<k>/bundle``, uncalibrated) serves,
is refitted on half of the frames it never saw and judged on the other half, both ways (4 runs, each
real car judged once, by the fold model that never saw its frame). A run whose fit half the service
refuses (too few cars) is recorded as skipped.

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


def _counted(runs: list[dict]) -> list[dict]:
    """The runs with at least one matched car held out (a run without any has no coverage or ECE)."""
    return [r for r in runs if r["eval_samples"]["matched"] > 0]


def _by_position(runs: list[dict], key: str) -> list[tuple[str, list[dict]]]:
    """Each calibrator row of ``run[key]``, matched across the runs by position (every run lists the same
    calibrators in the same order; names may differ in their frame counts): (run 0's name, each run's)."""
    tables = [list(r[key].values()) for r in runs]
    return [(name, [t[i] for t in tables]) for i, name in enumerate(runs[0][key])]


def pooled_coverage(runs: list[dict]) -> dict[str, dict[str, float]]:
    """Each calibrator row's 95 % coverage over the cars of every run's held-out half together, weighted
    by each half's matched cars (rows matched by position: every run lists the same calibrators in the
    same order). Conditional columns (``yaw|heading``: unflipped cars only) have other denominators and
    are left out, and so are runs without a matched car."""
    runs = _counted(runs)
    n = np.array([r["eval_samples"]["matched"] for r in runs], dtype=float)
    out = {}
    for name, per_run in _by_position(runs, "coverage95"):
        cols = [c for c in per_run[0] if "|" not in c]
        out[name] = {c: float(np.dot(n, [t[c] for t in per_run]) / n.sum()) for c in cols}
    return out


def pooled_markdown(pooled: dict[str, dict[str, float]], cars: int, what: str = "Both halves") -> str:
    cols = list(next(iter(pooled.values())))
    rows = [[n, *(f"{v[c]:.2f}" for c in cols)] for n, v in pooled.items()]
    head = [f"### {what} pooled: 95 % coverage over {cars} held-out cars (nominal 0.95)", ""]
    return "\n".join(head + _table(["calibrators", *cols], rows)) + "\n"


def _heading(run: dict) -> str:
    if "fold" not in run:
        return ""
    half = "first" if run["fit_half"] == 0 else "second"
    return (
        f"## Fold {run['fold']} model (fine-tuned on {run['fine_tuned_on']}), on frames it never saw: "
        f"refit on the {half} half\n\n"
    )


def _row_key(name: str) -> str:
    """A calibrator row's name without its frame count, which differs between runs of odd halves."""
    return name.split(" on ")[0] if " refit on " in name else name


def check_calibrated(run: dict) -> None:
    """The arrays kept for pooling give each row the ECE the run itself reported (else pooling them
    would pool something else)."""
    for name, part in run["calibrated"].items():
        got = calibration_table(part["scores"], part["correct"], part["pit"], REGRESSORS)
        want = run["ece"][name]
        if not all(np.isclose(got[c], want[c], equal_nan=True) for c in want):
            raise RuntimeError(f"row {name!r}: kept samples give ECE {got} but the run reported {want}")


def pooled_ece(runs: list[dict]) -> dict[str, dict[str, float]]:
    """Each calibrator row's Table II ECE over every run's held-out samples together, each sample
    calibrated by its own run's set (rows matched by position, as in :func:`pooled_coverage`). Its
    small-sample bias is that of all the cars together (see :func:`noise_floor`), not of one run's; but
    runs whose sets are off in opposite directions cancel in it, so the report prints the runs' own
    mean beside it."""
    out = {}
    for name, parts in _by_position(runs, "calibrated"):
        out[_row_key(name)] = calibration_table(
            np.concatenate([p["scores"] for p in parts]),
            np.concatenate([p["correct"] for p in parts]),
            np.concatenate([p["pit"] for p in parts]).reshape(-1, len(REGRESSORS)),
            REGRESSORS,
        )
    return out


def runs_mean_ece(runs: list[dict], columns: tuple[str, ...] | None = None) -> dict[str, float]:
    """Each calibrator row's ECE as measured within each run (over ``columns``: the regressors' mean if
    given, else the avg column), averaged over the runs with a matched car."""

    def one(row: dict) -> float:
        return float(np.mean([row[c] for c in columns])) if columns else float(row["avg"])

    return {
        _row_key(name): float(np.mean([one(row) for row in per_run]))
        for name, per_run in _by_position(_counted(runs), "ece")
    }


def noise_floor(cars: list[int], draws: int = 500, seed: int = 0) -> float:
    """The regressor ECE a perfectly calibrated regressor scores on ``n`` cars (uniform PITs), averaged
    over draws and over the runs' car counts (runs without a car left out)."""
    rng = np.random.default_rng(seed)
    cars = [n for n in cars if n > 0]
    return float(np.mean([np.mean([pit_ece(rng.uniform(size=n)) for _ in range(draws)]) for n in cars]))


def pooled_ece_markdown(
    pooled: dict[str, dict[str, float]],
    scored: int,
    cars: int,
    per_run: dict[str, float] | None = None,
    floors: tuple[float, float] | None = None,
) -> str:
    """The pooled table, with the runs' own regressor ECE mean beside it (``per_run``) and the noise
    floors of a perfectly calibrated regressor within one run and over the pool (``floors``)."""
    cols = list(next(iter(pooled.values())))
    reg = [c for c in cols if c in REGRESSORS]
    rows = [
        [
            n,
            *(f"{v[c]:.3f}" for c in cols),
            f"{np.mean([v[c] for c in reg]):.3f}",
            *([f"{per_run[n]:.3f}"] if per_run else []),
        ]
        for n, v in pooled.items()
    ]
    extra = ["regressors' mean", *(["regressors' mean within each run, averaged"] if per_run else [])]
    head = [f"### All runs pooled: ECE over {scored} held-out detections, {cars} cars", ""]
    lines = head + _table(["calibrators", *cols, *extra], rows)
    if floors is not None:
        lines += [
            "",
            f"A perfectly calibrated regressor scores ECE {floors[0]:.3f} within one of these runs on "
            f"average and {floors[1]:.3f} over the pool, from its few cars alone: read the last two columns "
            "against those. Runs whose calibrators are off in opposite directions cancel in the pooled "
            "figures, not in the runs' own.",
        ]
    return "\n".join(lines) + "\n"


def unseen_runs(adapt_dir: Path, real: Path, threads: int, methods: tuple[str, ...]) -> list[dict]:
    """Each fold model of ``adapt_dir`` refitted on one half of the frames it never saw (its
    ``held_out``) and judged on the other, both ways; a run the service refuses is recorded as skipped."""
    runs = []
    for fold in json.loads((adapt_dir / "adapt.json").read_text())["folds"]:
        bundle = adapt_dir / f"fold{fold['fold']}" / "bundle"
        for h in (0, 1):
            about = {"fold": fold["fold"], "fine_tuned_on": fold["fine_tuned_on"], "fit_half": h}
            try:
                run = real_refit_over_http(
                    bundle, real, threads, methods, fit_half=h, ids=fold["held_out"], keep_calibrated=True
                )
            except RuntimeError as exc:
                if "answered 422" not in str(exc):  # only the service refusing the fit half is a skip
                    raise
                runs.append({**about, "skipped": str(exc)})
                continue
            check_calibrated(run)
            runs.append({**about, **run})
    return runs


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
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if args.unseen is not None:
        every = unseen_runs(args.unseen, args.real, args.threads, methods)
        runs = [r for r in every if "skipped" not in r]
        if not runs:
            raise SystemExit(f"every run was skipped: {[r['skipped'] for r in every]}")
    else:
        every = runs = [
            real_refit_over_http(
                args.bundle, args.real, args.threads, methods, fit_half=h, keep_calibrated=True
            )
            for h in range(2 if args.both_halves else 1)
        ]
        for r in runs:
            check_calibrated(r)
    args.out.mkdir(parents=True, exist_ok=True)
    ece = pooled_ece(runs) if len(runs) > 1 else None
    for r in runs:
        r.pop("calibrated", None)
    matched = [r["eval_samples"]["matched"] for r in runs]
    out = runs[0] if len(every) == 1 else {"halves": every, "pooled_coverage95": pooled_coverage(runs)}
    if ece is not None:
        out["pooled_ece"] = ece
        out["runs_mean_regressor_ece"] = runs_mean_ece(runs, REGRESSORS)
        out["noise_floor_regressor_ece"] = {
            "per_run": noise_floor(matched),
            "pooled": noise_floor([sum(matched)]),
        }
    (args.out / "real_refit.json").write_text(json.dumps(out, indent=1, default=float))
    md = "\n\n".join(_heading(r) + "\n".join(real_refit_section(r)).strip() for r in runs) + "\n"
    for r in every:
        if "skipped" in r:
            md += f"\nFold {r['fold']}, refit on half {r['fit_half']}: skipped ({r['skipped']})\n"
    if len(runs) > 1:
        what = "All runs" if args.unseen is not None else "Both halves"
        md += "\n" + pooled_markdown(out["pooled_coverage95"], sum(matched), what)
    if ece is not None:
        md += "\n" + pooled_ece_markdown(
            ece,
            sum(r["eval_samples"]["scored"] for r in runs),
            sum(matched),
            out["runs_mean_regressor_ece"],
            (out["noise_floor_regressor_ece"]["per_run"], out["noise_floor_regressor_ece"]["pooled"]),
        )
    command = " ".join(["python", "benchmarks/real_refit.py", *sys.argv[1:]])
    served = f"the fold models of `{args.unseen}`" if args.unseen is not None else f"`{args.bundle}`"
    (args.out / "README.md").write_text(f"bundle: {served} (command: `{command}`)\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
