"""The compiled kernels: where numba can cache them nowhere (a read-only root filesystem), the core
still imports and computes the same results, compiled in memory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

NO_LOCATOR = """
import numba.core.caching as caching
for impl in caching.CacheImpl.__subclasses__():
    impl._locator_classes = []  # no writable place anywhere: numba refuses cache=True
"""
KERNELS = """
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


def _probe(env: dict[str, str], prelude: str = "") -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", prelude + KERNELS],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, **env},
    )  # fmt: skip


def test_a_damaged_or_unwritable_cache_is_passed_over(tmp_path):
    """A cache whose index was cut short (a process killed while writing it), or a disk with no room
    for it: the kernels compile in memory and answer right, with a warning, instead of raising on every
    start (the pod's /tmp outlives a container restart); a cut index is rewritten by that compile."""
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first = _probe(env)
    assert first.returncode == 0 and first.stdout.strip() == "ok", first.stderr
    index = list((tmp_path / "cache").rglob("*.nbi"))
    assert index, "the first run cached nothing"
    for f in index:
        f.write_bytes(b"")
    cut = _probe(env)
    assert cut.returncode == 0 and cut.stdout.strip() == "ok", cut.stderr
    assert "numba's cache of" in cut.stderr and "EOFError" in cut.stderr
    again = _probe(env)  # the cut index was replaced: the next start loads the cache, no warning
    assert again.returncode == 0 and again.stdout.strip() == "ok", again.stderr
    assert "numba's cache of" not in again.stderr, again.stderr
    full = "import errno, numba.core.caching as c\n"
    full += "def no_room(*a, **k):\n    raise OSError(errno.ENOSPC, 'No space left on device')\n"
    full += "c.IndexDataCacheFile.save = no_room\n"
    nospace = _probe({"NUMBA_CACHE_DIR": str(tmp_path / "other")}, full)
    assert nospace.returncode == 0 and nospace.stdout.strip() == "ok", nospace.stderr
    assert "No space left on device" in nospace.stderr


def test_kernels_work_where_numba_cannot_cache():
    run = subprocess.run(
        [sys.executable, "-c", NO_LOCATOR + KERNELS], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "ok"
    assert "numba cannot cache" in run.stderr  # the fallback was taken, and said so


def test_warm_up_compiles_every_kernel_a_request_calls(default_bundle):
    """After the runtime's warm-up (the service's start), a request on a parsed body (a read-only view
    of its bytes) compiles nothing more: its first detection does not pay numba's second or so."""
    from detector import bev, boxes, nms
    from detector.bundle import load_bundle
    from detector.pointio import parse_raw
    from detector.runtime import DetectorRuntime
    from detector.sim.generate import simulate_frame

    rt = DetectorRuntime(load_bundle(default_bundle), threads=1)
    rt.warm_up()
    kernels = (bev._encode_kernel, nms._greedy, boxes._pair_intersections)
    compiled = [list(k.signatures) for k in kernels]
    body = simulate_frame("kitti64", 3, 0).scan.points.tobytes()
    points = parse_raw(body, "kitti")
    assert not points.flags.writeable  # what a request hands the runtime
    dets, _ = rt.detect_batch([points])
    rt.detect_batch([points.copy()])  # and a writable cloud (the CLI's)
    assert len(dets[0]) > 0  # NMS ran on real candidates
    boxes.bev_iou_matrix(dets[0].boxes, dets[0].boxes)  # matching, as a recalibration does
    assert [list(k.signatures) for k in kernels] == compiled
