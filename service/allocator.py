"""glibc's allocator told to keep freed memory for reuse, once per worker process.

A /v1/detect request allocates and frees a few MB at a time (the body's socket reads, the joined body):
with glibc's default, sliding thresholds such blocks can be handed back to the kernel after each request
and faulted in again by the next (~900 page faults a 1.9 MB request with the body held as read,
BENCHMARKS.md, issue 18). Fixed thresholds keep them: blocks under ``MMAP_THRESHOLD`` come from the
heaps, and a heap is trimmed only once ``TRIM_THRESHOLD`` bytes at its top are free. The cost is resident
memory: the main heap and each thread's arena stay near their own peaks instead of shrinking back.

An operator's own ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` (glibc's environment tunables)
is left alone: either one set means the allocator is theirs to tune."""

from __future__ import annotations

import ctypes
import logging
import os
import platform

log = logging.getLogger("calidet.service")

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
MMAP_THRESHOLD = 32 << 20  # glibc's largest on 64-bit
TRIM_THRESHOLD = 128 << 20
OPERATOR_TUNABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
ON_GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

_done = False


def keep_freed_memory() -> bool:
    """Set the two thresholds (glibc on Linux only, and not where the operator set either); True when
    both are set. Repeated calls do nothing more."""
    global _done
    if _done:
        return True
    if not ON_GLIBC:
        return False
    if any(name in os.environ for name in OPERATOR_TUNABLES):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError) as exc:
        log.warning("glibc's mallopt not found (%s): serving with the allocator's defaults", exc)
        return False
    failed = [
        name
        for name, param, value in (
            ("M_MMAP_THRESHOLD", M_MMAP_THRESHOLD, MMAP_THRESHOLD),
            ("M_TRIM_THRESHOLD", M_TRIM_THRESHOLD, TRIM_THRESHOLD),
        )
        if mallopt(param, value) != 1
    ]
    if failed:
        log.warning("glibc refused %s: the allocator keeps its defaults for it", ", ".join(failed))
    _done = not failed
    return _done
