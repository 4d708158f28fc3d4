"""The one way the core compiles a kernel: numba's ``njit`` without the GIL and with numpy's error model
(no zero-division checks, so loops vectorise), cached on disk where a writable place exists.

numba caches beside the source, then in ``~/.cache``, or in ``NUMBA_CACHE_DIR`` when set (the image sets
it to /tmp). Where none of them can be written (a read-only root filesystem without that variable) numba
refuses to cache at all, so the kernel is then compiled in memory on first use instead (about a second
per kernel per process) rather than failing the import. A cache that fails later (a full disk, an index
file cut short by a killed process) is passed over the same way: the kernel compiles in memory instead
of the first call raising on every start, and an unreadable index is removed so that the compile's save
writes a good one.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator
from typing import Any

from numba import njit
from numba.core.caching import FunctionCache

log = logging.getLogger("calidet.jit")


class TolerantCache(FunctionCache):
    """numba's on-disk cache of one function, where a failing load means "not cached" (compile) and a
    failing save is skipped, each with a warning: both are best-effort, so whatever a damaged or
    unwritable cache raises there (numba lets it through on Linux) is caught."""

    @contextlib.contextmanager
    def _guard_against_spurious_io_errors(self) -> Iterator[None]:
        try:
            yield
        except Exception as e:  # noqa: BLE001 - an OSError, or a file that reads but does not decode
            log.warning(
                "numba's cache of %s failed (%s: %s): compiled in memory", self._name, type(e).__name__, e
            )
            if not isinstance(e, OSError):  # a file read but not understood: the index removed, so
                with contextlib.suppress(OSError):  # that this compile's save writes a good one
                    os.unlink(self._cache_file._index_path)


def kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled by numba (lazily, for the argument types it is first called with)."""
    try:
        disp = njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError as e:  # "cannot cache function ...: no locator available"
        log.warning("numba cannot cache %s (%s): compiling it in memory", fn.__qualname__, e)
        return njit(nogil=True, error_model="numpy")(fn)
    disp._cache = TolerantCache(disp.py_func)  # numba's own, with the failures above caught
    return disp
