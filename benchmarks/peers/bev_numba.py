"""The BEV pass as a numba kernel (one loop over the points, one over the cells), against the numpy
BEVEncoder the service ships, same frame, interleaved; the tensors checked equal. Numba is not a
calidet dependency: run it with an interpreter that has it, calidet's tree and packages on the path:

    python -m venv /tmp/nb && /tmp/nb/bin/pip install numba==0.68.1
    /tmp/nb/bin/python benchmarks/peers/bev_numba.py --site .venv/lib/python3.11/site-packages
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--site", type=Path, help="calidet's site-packages, appended to the path")
    ap.add_argument("--reps", type=int, default=100)
    args = ap.parse_args()
    sys.path.append(str(ROOT))
    if args.site:
        sys.path.append(str(args.site.resolve()))
    import numba
    import numpy as np

    from detector.bev import BEVEncoder, encode_bev
    from detector.bundle import load_bundle
    from detector.sim.generate import simulate_frame

    g = load_bundle(ROOT / "models" / "default").geometry
    pts = simulate_frame("kitti64", 0, 0).scan.points
    f32 = np.float32

    @numba.njit(boundscheck=False)
    def kernel(p, flat, prev, n_prev, dirty, lut, lo, hi, res, zres, nx, ny, nz):  # noqa: ANN001, ANN202
        for i in range(n_prev):  # the cells the previous frame set
            flat[prev[i]] = 0.0
        counts = np.zeros(nx * ny, np.int32)
        n_set = 0
        in_range = 0
        for i in range(p.shape[0]):
            x, y, z = p[i, 0], p[i, 1], p[i, 2]
            if lo[0] <= x < hi[0] and lo[1] <= y < hi[1] and lo[2] <= z < hi[2]:
                in_range += 1
            fx, fy, fz = (x - lo[0]) / res, (y - lo[1]) / res, (z - lo[2]) / zres
            if 0 <= fx < nx and 0 <= fy < ny and 0 <= fz < nz:
                c = int(fx) * ny + int(fy)
                k = int(fz) * nx * ny + c
                if flat[k] == 0.0:
                    flat[k] = 1.0
                    dirty[n_set] = k
                    n_set += 1
                counts[c] += 1
        top = lut.shape[0] - 1
        base = nz * nx * ny
        for c in range(nx * ny):
            flat[base + c] = lut[min(counts[c], top)]
        return in_range, n_set

    enc = BEVEncoder(g)
    lo = np.array([g.x_min, g.y_min, g.z_min], f32)
    hi = np.array([g.x_max, g.y_max, g.z_max], f32)
    out = np.zeros(g.input_shape, f32)
    bufs = [np.zeros(len(pts), np.int64), np.zeros(len(pts), np.int64)]  # cells set: last frame's, this one's
    consts = (enc._density, lo, hi, f32(g.resolution), f32(g.z_resolution), g.nx, g.ny, g.n_slices)
    t0 = time.perf_counter()
    in_range, n_set = kernel(pts, out.reshape(-1), bufs[1], 0, bufs[0], *consts)
    print(f"numba {numba.__version__}: first call (JIT compile) {time.perf_counter() - t0:.2f} s")
    ref = np.zeros(g.input_shape, f32)
    ref_n, _ = enc.encode(pts, ref, None)
    assert np.array_equal(out, encode_bev(pts, g)) and in_range == ref_n

    def nb() -> None:
        nonlocal n_set
        bufs.reverse()
        _, n_set = kernel(pts, out.reshape(-1), bufs[1], n_set, bufs[0], *consts)

    flat_prev = None

    def npy() -> None:
        nonlocal flat_prev
        _, flat_prev = enc.encode(pts, ref, True if flat_prev is None else flat_prev)

    res: dict[str, list[float]] = {"numba kernel": [], "numpy BEVEncoder": []}
    for _ in range(args.reps // 10):
        for name, f in (("numba kernel", nb), ("numpy BEVEncoder", npy)):
            f()
            for _ in range(10):
                t = time.perf_counter()
                f()
                res[name].append((time.perf_counter() - t) * 1e3)
    for name, xs in res.items():
        print(f"{name}: median {statistics.median(xs):.3f} ms ({len(pts)} points)")
    assert np.array_equal(out, ref), "the reused tensors differ"


if __name__ == "__main__":
    main()
