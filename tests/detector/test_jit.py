"""The compiled kernels: where numba can cache them nowhere (a read-only root filesystem), the core
still imports and computes the same results, compiled in memory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import numba.core.caching as caching
for impl in caching.CacheImpl.__subclasses__():
    impl._locator_classes = []  # no writable place anywhere: numba refuses cache=True
import numpy as np
from detector.bev import BEVEncoder, encode_bev
from detector.geometry import BEVGeometry
from detector.nms import rotated_nms
g = BEVGeometry(x_max=20.0, y_min=-10.0, y_max=10.0)
pts = np.random.default_rng(0).uniform([-1, -11, -3, 0], [21, 11, 1.5, 1], (5000, 4)).astype(np.float32)
out = np.zeros(g.input_shape, np.float32)
BEVEncoder(g).encode(pts, out, None)
assert np.array_equal(out, encode_bev(pts, g))
boxes = np.array([[0.0, 0, 0, 4, 2, 1, 0], [0.5, 0, 0, 4, 2, 1, 0], [9.0, 0, 0, 4, 2, 1, 0]])
assert rotated_nms(boxes, np.array([0.9, 0.8, 0.7])).tolist() == [0, 2]
print("ok")
"""


def test_kernels_work_where_numba_cannot_cache():
    run = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "ok"
    assert "numba cannot cache" in run.stderr  # the fallback was taken, and said so


def test_warm_up_compiles_every_kernel_a_request_calls(default_bundle):
    """After the runtime's warm-up (the service's start), a request on a parsed body (a read-only view
    of its bytes) compiles nothing more: its first detection does not pay numba's second or so."""
    from detector import bev, nms
    from detector.bundle import load_bundle
    from detector.pointio import parse_raw
    from detector.runtime import DetectorRuntime
    from detector.sim.generate import simulate_frame

    rt = DetectorRuntime(load_bundle(default_bundle), threads=1)
    rt.warm_up()
    kernels = (bev._encode_kernel, nms._greedy)
    compiled = [list(k.signatures) for k in kernels]
    body = simulate_frame("kitti64", 3, 0).scan.points.tobytes()
    points = parse_raw(body, "kitti")
    assert not points.flags.writeable  # what a request hands the runtime
    dets, _ = rt.detect_batch([points])
    rt.detect_batch([points.copy()])  # and a writable cloud (the CLI's)
    assert len(dets[0]) > 0  # NMS ran on real candidates
    assert [list(k.signatures) for k in kernels] == compiled
