"""The real service in a subprocess (``calidet serve``: uvicorn on a free loopback port), for the
integration tests, the benchmarks and ``calidet reproduce``, which talk to it over HTTP."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def kitti_recalibration_files(root: Path, frame_ids: list[str]) -> list[tuple[str, tuple[str, bytes]]]:
    """The multipart fields of /v1/recalibrate for frames of a KITTI-format dataset: each frame's
    velodyne .bin with its label_2 and calib files."""
    files = []
    for fid in frame_ids:
        files.append(("frames", (f"{fid}.bin", (root / "velodyne" / f"{fid}.bin").read_bytes())))
        files.append(("label_2", (f"{fid}.txt", (root / "label_2" / f"{fid}.txt").read_bytes())))
        files.append(("calib", (f"{fid}.txt", (root / "calib" / f"{fid}.txt").read_bytes())))
    return files


class ServiceProcess:
    def __init__(
        self,
        bundle: Path,
        state_dir: Path,
        token: str | None = "test-token",
        workers: int = 1,
        root: Path = ROOT,
        **env: str,
    ) -> None:
        """``root``: the source tree the service runs from (another checkout, e.g. a git worktree of an
        older commit, for before / after benchmarks)."""
        self.port = free_port()
        self.root = Path(root)
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "CALIDET_BUNDLE": str(Path(bundle).resolve()),  # the service runs in another directory
            "CALIDET_STATE_DIR": str(Path(state_dir).resolve()),
            "CALIDET_THREADS": "1",
            "PYTHONPATH": str(root),
            **{f"CALIDET_{k.upper()}": v for k, v in env.items()},
        }
        self.env.pop("CALIDET_ADMIN_TOKEN", None)
        self.env.pop("PROMETHEUS_MULTIPROC_DIR", None)  # calidet serve makes a fresh one per start
        if token:
            self.env["CALIDET_ADMIN_TOKEN"] = token
        self.workers = workers
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> ServiceProcess:
        cmd = [
            sys.executable,
            "-m",
            "calidet",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            str(self.workers),
            "--log-level",
            "warning",
        ]
        self.proc = subprocess.Popen(
            cmd,
            env=self.env,
            cwd=self.root,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"service exited: {self.proc.stdout.read().decode(errors='replace')[-3000:]}"
                )
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError("service did not become ready")

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
