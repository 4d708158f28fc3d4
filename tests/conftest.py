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


def _pg_bin(name: str) -> str | None:
    import glob
    import shutil

    found = shutil.which(name)
    if found:
        return found
    cands = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return cands[-1] if cands else None


@pytest.fixture(scope="session")
def postgres_url(tmp_path_factory):
    """A real PostgreSQL server on a free loopback port for the session (Debian's postgresql binaries; as
    root they run as nobody, since the server refuses root). Skips where no server binaries exist."""
    import os
    import subprocess
    import time

    initdb, postgres = _pg_bin("initdb"), _pg_bin("postgres")
    if not (initdb and postgres):
        pytest.skip("PostgreSQL server binaries not found (apt-get install postgresql)")
    import shutil
    import tempfile

    from service.launch import free_port

    # not under pytest's tmp dir: that is private to root, and the server runs as nobody when we are root
    root = Path(tempfile.mkdtemp(prefix="calidet-pg-"))
    root.chmod(0o755)
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    as_root = os.geteuid() == 0

    def demote():
        if as_root:
            os.setgid(65534)
            os.setuid(65534)

    if as_root:
        os.chown(root, 65534, 65534)
        os.chown(sock, 65534, 65534)
    env = {**os.environ, "LC_ALL": "C"}
    subprocess.run(
        [initdb, "-D", str(data), "-A", "trust", "-U", "calidet", "--no-sync", "-E", "UTF8"],
        check=True,
        capture_output=True,
        preexec_fn=demote,
        env=env,
        cwd=root,
    )
    port = free_port()
    proc = subprocess.Popen(
        [
            postgres,
            "-D",
            str(data),
            "-p",
            str(port),
            "-k",
            str(sock),
            "-c",
            "listen_addresses=127.0.0.1",
            "-c",
            "fsync=off",
            "-c",
            "max_connections=100",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        preexec_fn=demote,
        env=env,
        cwd=root,
    )
    url = f"postgresql://calidet@127.0.0.1:{port}/postgres"
    import psycopg

    deadline = time.time() + 30
    while True:
        try:
            psycopg.connect(url, connect_timeout=1).close()
            break
        except psycopg.OperationalError:
            if proc.poll() is not None or time.time() > deadline:
                proc.kill()
                pytest.skip(f"PostgreSQL did not start: {proc.stderr.read().decode(errors='replace')[-500:]}")
            time.sleep(0.2)
    yield url
    proc.terminate()
    proc.wait(10)
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def pg_database(postgres_url):
    """A fresh, empty database on the session's server; its URL."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return postgres_url.rsplit("/", 1)[0] + f"/{name}"
