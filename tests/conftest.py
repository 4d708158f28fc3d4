from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not (REAL / "kitti" / "training" / "velodyne").is_dir():
        pytest.skip(f"real sample data not found at {REAL} (../shared/data/real is absent)")
    return REAL


@pytest.fixture(scope="session")
def sim_kitti(tmp_path_factory) -> Path:
    """A small simulated kitti64 dataset written through the CLI code path."""
    from detector.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("sim_kitti64")
    generate_dataset("kitti64", 10, 7, out, workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def default_bundle() -> Path:
    """The shipped model bundle (or CALIDET_TEST_BUNDLE while one is being trained)."""
    import os

    path = Path(os.environ.get("CALIDET_TEST_BUNDLE", ROOT / "models" / "default"))
    if not (path / "manifest.json").is_file():
        pytest.fail(f"no model bundle at {path}: the default model ships in models/default/")
    return path


@pytest.fixture
def unwritable():
    """``with unwritable(dir):`` makes a directory tree refuse new files (chattr +i as root, where the
    permission bits do not stop writes; chmod otherwise) and restores it afterwards."""
    import contextlib
    import os
    import shutil
    import subprocess

    @contextlib.contextmanager
    def freeze(root: Path):
        dirs = [root, *(p for p in root.rglob("*") if p.is_dir())]
        if os.geteuid() == 0:
            if shutil.which("chattr") is None:
                pytest.skip("running as root without chattr: cannot make a directory unwritable")
            if subprocess.run(["chattr", "+i", *map(str, dirs)], capture_output=True).returncode != 0:
                pytest.skip("chattr +i is not permitted here")
            try:
                yield
            finally:
                subprocess.run(["chattr", "-i", *map(str, dirs)], check=True)
        else:
            modes = {d: d.stat().st_mode for d in dirs}
            for d in dirs:
                d.chmod(0o555)
            try:
                yield
            finally:
                for d, m in modes.items():
                    d.chmod(m)

    return freeze
