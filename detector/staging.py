"""A command's output written beside its place and moved there only once complete.

``calidet quantize`` removed its ``--out`` before its work (an input dataset or bundle named there was
lost, and so was a previous bundle when the work then failed); ``export`` left a half-new bundle;
``detect --out`` truncated its own bag. Here the old output stays until the new one is whole, and an
output that would replace an input, or a directory that is not a previous output, is refused."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path


def check_not_an_input(out: Path, inputs: Iterable[str | Path | None]) -> None:
    """ValueError when ``out`` is one of ``inputs``, holds one or lies inside one."""
    target = Path(out).resolve()
    for given in inputs:
        if given is None:
            continue
        src = Path(given).resolve()
        if target == src or src.is_relative_to(target) or target.is_relative_to(src):
            raise ValueError(f"--out {out} would overwrite the input {given}")


@contextmanager
def staged_dir(
    out: str | Path, inputs: Iterable[str | Path | None] = (), replaces: Callable[[Path], bool] | None = None
) -> Iterator[Path]:
    """A fresh directory beside ``out`` to build into: on success it takes ``out``'s place (the old one
    removed only then), on failure it is removed and ``out`` is left as it was. ``replaces(out)`` says
    whether an existing, non-empty ``out`` is a previous output that may be replaced."""
    out = Path(out)
    check_not_an_input(out, inputs)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and replaces is not None and not replaces(out):
        raise ValueError(f"--out {out} holds other files: refusing to replace it (name a new directory)")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, old / out.name)
        os.replace(stage, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


@contextmanager
def staged_file(out: str | Path, inputs: Iterable[str | Path | None] = ()) -> Iterator[Path]:
    """A temp file beside ``out``, renamed over it on success and removed on failure."""
    out = Path(out)
    check_not_an_input(out, inputs)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory, not a file")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
