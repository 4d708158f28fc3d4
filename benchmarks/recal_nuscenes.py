"""Full-scale domain-shift check: refit the calibrators on 1 % of a nuscenes32 set through the running
service's /v1/recalibrate (httpx, label_2 + calib files), then compare the bundle's kitti64 calibrators
(version 0) and the refitted ones on the other 99 %. Prints the held-out ECE table and the time taken.

    python benchmarks/recal_nuscenes.py --data data/nuscenes32 [--fraction 0.01] [--method temperature]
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

from calibrators import CalibrationSamples, CalibratorSet, samples_from_detections  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.evaluation import calibration_gt  # noqa: E402
from detector.kitti import KittiDataset  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from service.launch import ServiceProcess, kitti_recalibration_files  # noqa: E402
from service.store import FileStore  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--fraction", type=float, default=0.01)
    ap.add_argument("--methods", default="temperature,isotonic,auto", help="comma-separated, one refit each")
    ap.add_argument("--limit", type=int, default=None, help="evaluate on at most N of the other frames")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = KittiDataset(args.data)
    ids = ds.frame_ids()
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(ids))
    k = max(1, int(round(args.fraction * len(ids))))
    fit_ids = [ids[i] for i in order[:k]]
    rest = [ids[i] for i in order[k:]][: args.limit]
    files = kitti_recalibration_files(ds.root, fit_ids)
    methods = args.methods.split(",")
    refits, bodies, seconds = {}, {}, {}
    with tempfile.TemporaryDirectory() as state:
        with ServiceProcess(args.bundle, Path(state), threads="2") as svc:
            for method in methods:
                t = time.perf_counter()
                r = httpx.post(
                    svc.url + "/v1/recalibrate",
                    files=files,
                    data={"method": method, "holdout": "0", "force": "true"},
                    headers={"Authorization": "Bearer test-token"},
                    timeout=600,
                )
                seconds[method] = time.perf_counter() - t
                r.raise_for_status()
                bodies[method] = r.json()
        bundle = load_bundle(args.bundle)
        store = FileStore(Path(state), bundle.onnx_sha256, bundle.calibrators_path)
        old = store.get(0).calibrators
        for method in methods:
            refits[method] = store.get(bodies[method]["version"]).calibrators
    rt = DetectorRuntime(bundle, threads=2)
    parts = []
    for fid in rest:
        f = ds.read(fid)
        d = rt.detect(f.points)
        gb, gi = calibration_gt(f.objects, f.boxes)
        parts.append(samples_from_detections(d, gb, gi))
    held = CalibrationSamples.concat(parts)
    rows = {
        "uncalibrated": CalibratorSet.identity().evaluate(held)["table"],
        "kitti64 recal (version 0)": old.evaluate(held)["table"],
    }
    for method, cs in refits.items():
        rows[f"nuscenes32 {100 * args.fraction:g} % over HTTP, {method} ({cs.chosen_['dx']} on dx)"] = (
            cs.evaluate(held)["table"]
        )
    body = bodies[methods[0]]
    print(
        f"refit on {len(fit_ids)} frames ({body['n_fit']['cls']} scored, {body['n_fit']['reg']} matched); "
        f"/v1/recalibrate took "
        + ", ".join(f"{m} {t:.1f} s" for m, t in seconds.items())
        + f"; evaluated on {len(rest)} other frames ({held.n_cls} scored, {held.n_reg} matched)"
    )
    cols = list(next(iter(rows.values())))
    print("| method | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, t in rows.items():
        print(f"| {name} | " + " | ".join(f"{t[c]:.3f}" for c in cols) + " |")
    print(json.dumps({"recalibrate_seconds": seconds, "rows": rows}))


if __name__ == "__main__":
    main()
