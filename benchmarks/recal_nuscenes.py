"""The 1 % nuscenes32 refit over HTTP: 20 frames (1 % of trainval) with their KITTI label_2 and calib
files posted to a real service's /v1/recalibrate, once per method and draw; each stored version is read
back over HTTP (``/v1/calibration/versions/{v}/calibrators``) and judged on the other 1980 frames against
the uncalibrated detector and the bundle's own calibrators (version 0: kitti64 recal or real frames, whatever the bundle shipped with).

    python benchmarks/recal_nuscenes.py --data data/nuscenes32 [--methods affine+smoothed-isotonic,auto]
        [--draws 20] [--seed 0]

``--methods``: any of ``calibrators.methods.FIT_METHODS`` (default: the recommended method for a small
batch and ``auto``). The draws are those of ``benchmarks/one_percent.py --seed S`` (the first 20 frames of
each permutation of trainval), and so is the judging: the other frames' samples come from that
benchmark's cache of this bundle (``runs/one_percent-<sha>.npz``, built here if missing, 2.5 min). Besides
the HTTP figure each row gives the offline ``CalibratorSet(method).fit`` on the cached samples of the same
20 frames: the two agree when the service computed the same samples.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from one_percent import frame_samples  # noqa: E402

from calibrators import CalibrationSamples, CalibratorSet  # noqa: E402
from calibrators.methods import AUTO, RECOMMENDED, check_fit_method  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.kitti import KittiDataset  # noqa: E402
from service.launch import ServiceProcess, kitti_recalibration_files  # noqa: E402

AUTH = {"Authorization": "Bearer test-token"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--data", type=Path, required=True, help="the nuscenes32 dataset root")
    ap.add_argument("--frames", type=int, default=20, help="frames per refit (20 = 1 %% of trainval)")
    ap.add_argument("--methods", default=f"{RECOMMENDED},{AUTO}", help="comma-separated, one refit each")
    ap.add_argument("--draws", type=int, default=1, help="random draws of the fit frames")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draws (as benchmarks/one_percent.py)")
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        help="also write the results here (reports/paper/recal_nuscenes.json: calidet reproduce adds them)",
    )
    args = ap.parse_args()
    try:
        methods = [check_fit_method(m) for m in args.methods.split(",")]
    except ValueError as exc:
        ap.error(str(exc))
    bundle = load_bundle(args.bundle)
    ds = KittiDataset(args.data)
    ids = ds.frame_ids("trainval")  # the order of frame_samples' parts
    parts = frame_samples(
        args.bundle, args.data, ROOT / "runs" / f"one_percent-{bundle.onnx_sha256[:12]}.npz", 2
    )
    rng = np.random.default_rng(args.seed)
    draws = [rng.permutation(len(ids)) for _ in range(args.draws)]
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    base: dict[str, list[float]] = {"uncalibrated": [], "bundle calibrators (version 0)": []}
    seconds: dict[str, list[float]] = {m: [] for m in methods}
    with tempfile.TemporaryDirectory() as state:
        with ServiceProcess(args.bundle, Path(state), threads="2") as svc:
            v0 = CalibratorSet.from_dict(httpx.get(svc.url + "/v1/calibration/versions/0/calibrators").json())
            for d, order in enumerate(draws):
                fit_idx, rest = order[: args.frames], order[args.frames :]
                held = CalibrationSamples.concat([parts[i] for i in rest])
                fit_cached = CalibrationSamples.concat([parts[i] for i in fit_idx])
                base["uncalibrated"].append(CalibratorSet.identity().evaluate(held)["table"]["avg"])
                base["bundle calibrators (version 0)"].append(v0.evaluate(held)["table"]["avg"])
                files = kitti_recalibration_files(ds.root, [ids[i] for i in fit_idx])
                for method in methods:
                    t = time.perf_counter()
                    r = httpx.post(
                        svc.url + "/v1/recalibrate",
                        files=files,
                        data={"method": method, "holdout": "0", "force": "true"},
                        headers=AUTH,
                        timeout=600,
                    )
                    seconds[method].append(time.perf_counter() - t)
                    r.raise_for_status()
                    body = r.json()
                    doc = httpx.get(svc.url + f"/v1/calibration/versions/{body['version']}/calibrators")
                    cs = CalibratorSet.from_dict(doc.raise_for_status().json())
                    table = cs.evaluate(held)["table"]
                    offline = CalibratorSet(method).fit(fit_cached).evaluate(held)["table"]
                    rows[method].append(
                        {
                            "draw": d,
                            "n_fit": body["n_fit"],
                            "n_held": {"cls": held.n_cls, "reg": held.n_reg},
                            "chosen": body["chosen"],
                            "http": table,
                            "offline_avg": offline["avg"],
                        }
                    )
                    print(
                        f"draw {d}: {method:<26} avg ECE {table['avg']:.4f} (offline {offline['avg']:.4f}) "
                        f"on {held.n_reg} held-out cars; "
                        f"fit {body['n_fit']['reg']} cars, {seconds[method][-1]:.1f} s",
                        flush=True,
                    )
    print(
        f"\n{args.draws} draw(s) of {args.frames} frames over HTTP, judged on the other {len(ids) - args.frames} each"
    )
    print(
        "| method | avg ECE (mean ± sd over draws) | draws <= 0.02 | score ECE | offline fit, same samples "
        "| /v1/recalibrate |"
    )
    print("|---|---|---|---|---|---|")
    for name, v in base.items():
        print(f"| {name} | {np.mean(v):.4f} | | | | |")
    out: dict = {
        "command": "python benchmarks/recal_nuscenes.py " + " ".join(sys.argv[1:]),
        "bundle": {"name": bundle.name, "onnx_sha256": bundle.onnx_sha256},
        "fit_frames": args.frames,
        "held_frames": len(ids) - args.frames,
        "draws": args.draws,
        "seed": args.seed,
        "base": base,
        "methods": {},
    }
    for method, rs in rows.items():
        avg = [r["http"]["avg"] for r in rs]
        cls = [r["http"]["cls"] for r in rs]
        off = [r["offline_avg"] for r in rs]
        print(
            f"| {method} | {np.mean(avg):.4f} ± {np.std(avg):.4f} | {sum(a <= 0.02 for a in avg)} of {len(avg)} "
            f"| {np.mean(cls):.4f} | {np.mean(off):.4f} | "
            f"{np.mean(seconds[method]):.1f} s |"
        )
        out["methods"][method] = {"avg_ece": avg, "seconds": seconds[method], "draws": rs}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
