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


class PgServer:
    """A real PostgreSQL server in a temporary directory on a free loopback port, stoppable and
    restartable on the same data (Debian's postgresql binaries; as root they run as nobody, since the
    server refuses root). ``PgServer.available()`` says whether the binaries exist."""

    def __init__(self) -> None:
        import os
        import subprocess
        import tempfile

        from service.launch import free_port

        self.initdb, self.postgres = _pg_bin("initdb"), _pg_bin("postgres")
        # not under pytest's tmp dir: that is private to root, and the server runs as nobody when we are root
        self.root = Path(tempfile.mkdtemp(prefix="calidet-pg-"))
        self.root.chmod(0o755)
        self.data, self.sock = self.root / "data", self.root / "sock"
        self.sock.mkdir()
        self.as_root = os.geteuid() == 0
        if self.as_root:
            os.chown(self.root, 65534, 65534)
            os.chown(self.sock, 65534, 65534)
        self.env = {**os.environ, "LC_ALL": "C"}
        subprocess.run(
            [self.initdb, "-D", str(self.data), "-A", "trust", "-U", "calidet", "--no-sync", "-E", "UTF8"],
            check=True,
            capture_output=True,
            preexec_fn=self._demote,
            env=self.env,
            cwd=self.root,
        )
        self.port = free_port()
        self.url = f"postgresql://calidet@127.0.0.1:{self.port}/postgres"
        self.proc = None

    @staticmethod
    def available() -> bool:
        return bool(_pg_bin("initdb") and _pg_bin("postgres"))

    def _demote(self) -> None:
        import os

        if self.as_root:
            os.setgid(65534)
            os.setuid(65534)

    def start(self, timeout: float = 30.0) -> PgServer:
        import subprocess
        import time

        import psycopg

        self.proc = subprocess.Popen(
            [self.postgres, "-D", str(self.data), "-p", str(self.port), "-k", str(self.sock)]
            + ["-c", "listen_addresses=127.0.0.1", "-c", "fsync=off", "-c", "max_connections=100"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            preexec_fn=self._demote,
            env=self.env,
            cwd=self.root,
        )
        deadline = time.time() + timeout
        while True:
            try:
                psycopg.connect(self.url, connect_timeout=1).close()
                return self
            except psycopg.OperationalError:
                if self.proc.poll() is not None or time.time() > deadline:
                    self.proc.kill()
                    err = self.proc.stderr.read().decode(errors="replace")[-500:]
                    raise RuntimeError(f"PostgreSQL did not start: {err}") from None
                time.sleep(0.2)

    def stop(self) -> None:
        """Fast shutdown: open connections are cut, committed data stays."""
        import signal

        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(15)

    def remove(self) -> None:
        import shutil

        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_url():
    """The session's PostgreSQL server; skips where no server binaries exist."""
    if not PgServer.available():
        pytest.skip("PostgreSQL server binaries not found (apt-get install postgresql)")
    server = PgServer().start()
    yield server.url
    server.remove()


@pytest.fixture
def pg_server():
    """A PostgreSQL server of the test's own, to stop and restart."""
    if not PgServer.available():
        pytest.skip("PostgreSQL server binaries not found (apt-get install postgresql)")
    server = PgServer().start()
    yield server
    server.remove()


@pytest.fixture
def pg_database(postgres_url):
    """A fresh, empty database on the session's server; its URL."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return postgres_url.rsplit("/", 1)[0] + f"/{name}"
