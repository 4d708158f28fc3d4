"""Prints the BEV encoder's speed-up over a per-point loop on a 120 k-point frame, and the simulator's
frames per second per core. Figures are ratios and rates measured in this one run."""

from __future__ import annotations

import argparse
import time

import numpy as np

from detector.bev import encode_bev, encode_bev_naive
from detector.geometry import BEVGeometry
from detector.sim.generate import simulate_frame


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    argparse.ArgumentParser(description=__doc__).parse_args()  # no options: --help says what it measures
    geom = BEVGeometry()
    frame = simulate_frame("kitti64", 0, 0)
    pts = frame.scan.points
    rng = np.random.default_rng(0)
    while len(pts) < 120_000:
        pts = np.concatenate([pts, pts[rng.integers(0, len(pts), 120_000 - len(pts))]])
    pts = pts[:120_000]
    fast = best_of(lambda: encode_bev(pts, geom), 10)
    slow = best_of(lambda: encode_bev_naive(pts, geom), 1)
    assert np.allclose(encode_bev(pts, geom), encode_bev_naive(pts, geom))
    print(
        f"BEV encode, 120000 points, grid {geom.input_shape}: vectorised {fast * 1e3:.1f} ms, "
        f"per-point loop {slow * 1e3:.0f} ms, speed-up {slow / fast:.0f}x"
    )
    for profile in ("kitti64", "nuscenes32"):
        n = 8
        t = time.perf_counter()
        for i in range(n):
            simulate_frame(profile, 1, i)
        dt = time.perf_counter() - t
        print(f"simulator {profile}: {n / dt:.2f} frames/s on one core")


if __name__ == "__main__":
    main()
