"""The /v1/detect hot path stage by stage, the code it replaced against the code now, in one interleaved
run on the shipped bundle (in-process, no HTTP; the same inputs for both; the results checked equal):
parse (the finiteness check), BEV encoding (+ the stack into a batch, + the in-range count), decode +
NMS, the answer's dicts (rounding), the raw-score cutoff. The replaced code is the reference copies kept
in tests/service/test_hot_path.py.

    python benchmarks/bench_hot_path.py [--frames 3] [--reps 30]
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators import CalibratorSet  # noqa: E402
from detector import decode as decode_mod  # noqa: E402
from detector.bev import BatchBuffers, BEVEncoder, encode_bev  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.pointio import parse_raw  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402
from service.engine import Engine  # noqa: E402
from tests.service.test_hot_path import frame_reference, in_range_reference, nms_reference  # noqa: E402


def finish_reference(points: np.ndarray) -> np.ndarray:
    """pointio._finish as it was: the per-row finiteness test on every cloud."""
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError("non-finite")
    return np.ascontiguousarray(points, dtype=np.float32)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--frames", type=int, default=3, help="kitti64 simulated frames")
    ap.add_argument("--reps", type=int, default=30, help="timed calls per stage, variant and frame")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    bundle = load_bundle(args.bundle)
    geom = bundle.geometry
    cs = CalibratorSet.load(bundle.calibrators_path, expected_model_sha256=bundle.onnx_sha256)
    rt = DetectorRuntime(bundle, threads=2)
    store = type("S", (), {"active": lambda self: None})()
    engine = Engine(bundle, rt, store)
    enc, bufs = BEVEncoder(geom), BatchBuffers(geom.input_shape)
    levels = (0.68, 0.95)
    stages: dict[str, dict[str, dict]] = {}  # stage -> variant -> thunk
    sizes = []
    for fi in range(args.frames):
        pts = simulate_frame("kitti64", 0, fi).scan.points
        body = pts.tobytes()
        sizes.append(len(pts))
        raw = np.frombuffer(body, "<f4").reshape(-1, 4)

        def bev_new(pts=pts, check=False):
            batch, dirty = bufs.take(1)
            was, dirty[0] = dirty[0], True
            n, dirty[0] = enc.encode(pts, batch[0], was)
            out = (batch[0].copy(), n) if check else n
            bufs.give(batch, dirty)
            return out

        def bev_old(pts=pts):
            return np.stack([encode_bev(pts, geom)])[0], in_range_reference(pts, geom)

        a, b = bev_new(check=True), bev_old()
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
        score, reg, logvar = rt.infer(encode_bev(pts, geom)[None])
        for thr in (0.1, 0.0):
            cut = cs.raw_score_cutoff(thr)

            def dec(nms, thr=thr, cut=cut, score=score, reg=reg, logvar=logvar):
                plain = decode_mod.rotated_nms
                decode_mod.rotated_nms = nms
                try:
                    return decode_mod.decode_output(
                        score[0, 0], reg[0], logvar[0], geom, bundle.normalisation, bundle.decode, cut
                    )
                finally:
                    decode_mod.rotated_nms = plain

            det = dec(decode_mod.rotated_nms)
            assert np.array_equal(det.boxes, dec(nms_reference).boxes)
            new_frame = engine._frame(det, cs, thr, levels)[0]
            assert json.dumps(new_frame) == json.dumps(frame_reference(det, cs, thr, levels))
            key = f"frame {fi}, threshold {thr:g}"
            stages.setdefault("decode + NMS", {})[key] = {
                "before": lambda dec=dec: dec(nms_reference),
                "after": lambda dec=dec: dec(decode_mod.rotated_nms),
                "n": len(det),
            }
            stages.setdefault("calibration + answer dicts", {})[key] = {
                "before": lambda det=det, thr=thr: frame_reference(det, cs, thr, levels),
                "after": lambda det=det, thr=thr: engine._frame(det, cs, thr, levels),
                "n": len(det),
            }
        key = f"frame {fi}"
        stages.setdefault("parse (finiteness check)", {})[key] = {
            "before": lambda raw=raw: finish_reference(raw),
            "after": lambda body=body: parse_raw(body, "kitti", "body", 400_000),
        }
        stages.setdefault("BEV + batch + in-range count", {})[key] = {"before": bev_old, "after": bev_new}
        stages.setdefault("parse + BEV", {})[key] = {
            "before": lambda raw=raw: bev_old(finish_reference(raw)),
            "after": lambda body=body: bev_new(parse_raw(body, "kitti", "body", 400_000)),
        }
    stages["raw-score cutoff"] = {
        "threshold 0.1": {
            "before": lambda: cs.raw_score_cutoff(0.1),
            "after": lambda: engine.raw_score_cutoff(0, cs, True, 0.1),
        }
    }
    rng = random.Random(args.seed)
    got: dict[tuple[str, str, str], list[float]] = {}
    for _ in range(args.reps // 5):
        for stage, cases in stages.items():
            for key, case in cases.items():
                order = ["before", "after"]
                rng.shuffle(order)
                for variant in order:
                    f = case[variant]
                    f()  # the first call after a switch is not counted
                    for _ in range(5):
                        t = time.perf_counter()
                        f()
                        got.setdefault((stage, key, variant), []).append((time.perf_counter() - t) * 1e3)
    print(f"kitti64 frames of {', '.join(str(n) for n in sizes)} points; medians of {args.reps} calls, ms")
    print("| stage | case | before | after | after / before |")
    print("|---|---|---|---|---|")
    for stage, cases in stages.items():
        for key, case in cases.items():
            b = statistics.median(got[(stage, key, "before")])
            a = statistics.median(got[(stage, key, "after")])
            extra = f" ({case['n']} detections)" if "n" in case else ""
            print(f"| {stage} | {key}{extra} | {b:.3f} | {a:.3f} | {a / b:.2f} |")


if __name__ == "__main__":
    main()
