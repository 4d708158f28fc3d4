"""service/allocator.py: with glibc's thresholds fixed, a request's worth of fresh body buffers reuses
freed pages instead of faulting them in again on every request."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from service.allocator import ON_GLIBC

ROOT = Path(__file__).resolve().parents[2]

# What a request's body does: eight socket reads kept until they are joined, all of it freed after.
PROBE = """
import resource, sys
from service.allocator import keep_freed_memory
if sys.argv[1] == "tuned":
    assert keep_freed_memory()
reads = [bytes([i]) * 256_000 for i in range(7)] + [b"z" * 79_278]
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    b"".join([r[:-1] + b"!" for r in reads])
f0 = faults()
for _ in range(40):
    held = [r[:-1] + b"!" for r in reads]
    body = b"".join(held)
    del held, body
print((faults() - f0) / 40)
"""


def _faults_per_request(mode: str) -> float:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], cwd=ROOT, capture_output=True, text=True, check=True, timeout=60
    )
    return float(out.stdout.strip())


@pytest.mark.skipif(not ON_GLIBC, reason="glibc's allocator only")
def test_fresh_body_buffers_stop_faulting_once_the_allocator_keeps_freed_memory():
    default, tuned = _faults_per_request("default"), _faults_per_request("tuned")
    assert tuned < 20, (default, tuned)  # ~1.9 MB a request would be ~460 pages at the least
    if default > 200:  # glibc's sliding thresholds hand the pages back (this machine: ~900 a request)
        assert tuned < default / 10, (default, tuned)


def _minor_faults(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[7])


@pytest.mark.skipif(not ON_GLIBC, reason="glibc's allocator only")
def test_the_served_worker_keeps_its_freed_memory(default_bundle, tmp_path):
    """End to end: the worker's lifespan fixes the thresholds, so a 1.9 MB point cloud a request (held as
    read, then joined) faults no pages in after the first few requests; with glibc's defaults this body
    handling faulted ~925 pages a request."""
    from detector.sim.generate import simulate_frame
    from service.launch import ServiceProcess
    from service.loadgen import KeepAliveClient

    body = simulate_frame("kitti64", 0, 0).scan.points.tobytes()
    with ServiceProcess(default_bundle, tmp_path / "state", threads="2") as svc:
        client = KeepAliveClient(svc.url)
        for _ in range(5):
            assert client.post("/v1/detect", body, "application/octet-stream").status == 200
        before = _minor_faults(svc.proc.pid)
        for _ in range(20):
            assert client.post("/v1/detect", body, "application/octet-stream").status == 200
        per_request = (_minor_faults(svc.proc.pid) - before) / 20
        client.close()
    assert per_request < 50, per_request
