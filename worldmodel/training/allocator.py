"""Process-wide tuning of glibc's malloc for training loops: keep freed memory instead of handing it back.

A training step allocates and frees the same few-MB tensors every step. glibc serves blocks over its mmap
threshold (128 KiB, adjusted at run time) with fresh mmap calls and trims the heap top back to the kernel, so
each step page-faults those megabytes in again: thousands of minor faults and milliseconds of system time per
step of the standard work (docs/results.md). A fixed mmap threshold of 32 MiB (glibc's maximum) and a trim threshold of
256 MiB keep them in the heap: the same step then takes a handful of faults. The process holds on to its peak
heap (up to 256 MiB of it free) rather than returning it; blocks over 32 MiB are still mapped and unmapped.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD_BYTES = 32 * 2**20
TRIM_THRESHOLD_BYTES = 256 * 2**20
_done: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the thresholds above once per process (glibc on Linux only; elsewhere a no-op). True if applied."""
    global _done
    if _done is None:
        _done = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                mallopt = libc.mallopt
            except (OSError, AttributeError):  # musl and other libcs have no mallopt
                return False
            _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
                bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _done
