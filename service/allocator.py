"""glibc's allocator told to keep freed memory for reuse, once per worker process.

A /v1/detect request allocates and frees ~4 MB a time (the body's socket reads, the joined body): with
glibc's default, sliding thresholds the freed blocks are handed back to the kernel and the next request
faults every page in again (~900 page faults, ~1 ms of a request's event loop, BENCHMARKS.md, issue 18).
Fixed thresholds keep them: blocks under ``MMAP_THRESHOLD`` come from the heap, and the heap is trimmed
only once ``TRIM_THRESHOLD`` bytes at its top are free. The cost is resident memory that stays at the
process's peak instead of shrinking back after it."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger("calidet.service")

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
MMAP_THRESHOLD = 32 << 20  # glibc's largest (64-bit)
TRIM_THRESHOLD = 128 << 20

_done = False


def keep_freed_memory() -> bool:
    """Set the two thresholds (glibc on Linux only; elsewhere nothing). True when they are set."""
    global _done
    if _done:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        ok = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok
    except (OSError, AttributeError) as exc:
        log.warning("could not tune glibc's allocator (%s); serving with its defaults", exc)
        return False
    _done = ok
    return ok
