"""The real KITTI frames before and after a refit on half of them through the running service's
/v1/recalibrate (httpx, label_2 + calib files): AP, ECE, 95 % coverage per variable and ECE per distance
band on the other half. The same section `calidet reproduce` writes, for any bundle. ``--both-halves``
also fits the second half and judges the first, and pools the two coverages (twice the cars per figure).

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--real", type=Path, default=ROOT.parent / "shared/data/real/kitti/training")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    ap.add_argument("--both-halves", action="store_true", help="also fit the second half, pool coverage")
    args = ap.parse_args()
    runs = [
        real_refit_over_http(args.bundle, args.real, args.threads, fit_half=h)
        for h in range(2 if args.both_halves else 1)
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    out = runs[0] if len(runs) == 1 else {"halves": runs, "pooled_coverage95": pooled_coverage(runs)}
    (args.out / "real_refit.json").write_text(json.dumps(out, indent=1, default=float))
    md = "\n\n".join("\n".join(real_refit_section(r)).strip() for r in runs) + "\n"
    if len(runs) > 1:
        md += "\n" + pooled_markdown(
            out["pooled_coverage95"], sum(r["eval_samples"]["matched"] for r in runs)
        )
    command = " ".join(["python", "benchmarks/real_refit.py", *sys.argv[1:]])
    (args.out / "README.md").write_text(f"bundle: `{args.bundle}` (command: `{command}`)\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
