"""The one way the core compiles a kernel: numba's ``njit`` without the GIL and with numpy's error model
(no zero-division checks, so loops vectorise), cached on disk where a writable place exists.

numba caches beside the source, then in ``~/.cache``, or in ``NUMBA_CACHE_DIR`` when set (the image sets
it to /tmp). Where none of them can be written (a read-only root filesystem without that variable) numba
refuses to cache at all, so the kernel is then compiled in memory on first use instead (about a second
per kernel per process) rather than failing the import.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from numba import njit

log = logging.getLogger("calidet.jit")


def kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled by numba (lazily, for the argument types it is first called with)."""
    try:
        return njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError as e:  # "cannot cache function ...: no locator available"
        log.warning("numba cannot cache %s (%s): compiling it in memory", fn.__qualname__, e)
        return njit(nogil=True, error_model="numpy")(fn)
