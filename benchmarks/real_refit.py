"""The real KITTI frames before and after a refit on half of them through the running service's
/v1/recalibrate (httpx, label_2 + calib files): AP, ECE, 95 % coverage per variable and ECE per distance
band on the other half. The same section `calidet reproduce` writes, for any bundle.

    python benchmarks/real_refit.py --bundle models/default --real ../shared/data/real/kitti/training \
        --out reports/default/real_refit
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reproduce.pipeline import real_refit_over_http  # noqa: E402
from reproduce.report import real_refit_section  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--real", type=Path, default=ROOT.parent / "shared/data/real/kitti/training")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    res = real_refit_over_http(args.bundle, args.real, args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_refit.json").write_text(json.dumps(res, indent=1, default=float))
    md = "\n".join(real_refit_section(res)).strip() + "\n"
    (args.out / "README.md").write_text(f"bundle: `{args.bundle}`\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
