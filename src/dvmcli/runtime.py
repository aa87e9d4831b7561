"""Process settings for CPU inference: how the C allocator treats the networks' buffers.

A forward pass allocates and frees many buffers of 1-30 MB (feature maps, the rows of
points that ALIKED's descriptors and LightGlue's layers read). glibc serves such blocks
with fresh ``mmap`` pages or hands freed heap memory back to the system, so the next
pass faults every page in again: on ALIKED's descriptor reads that took 3-4x the
arithmetic (docs/experiments/cascade.md, "The allocator"). :func:`tune_allocator` keeps freed blocks
for reuse instead. The CLI and its worker processes call it at start; a library user
may call it once too (it changes this process's allocator, so the library never does
it on its own).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "tune_allocator"]

# Blocks up to this size come from the heap (glibc's own ceiling for the setting on 64-bit).
MMAP_THRESHOLD = 32 << 20
# Free memory at the top of the heap is returned to the system only beyond this.
TRIM_THRESHOLD = 256 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, from glibc's malloc.h


def tune_allocator() -> bool:
    """Keep freed blocks of up to :data:`MMAP_THRESHOLD` bytes for reuse and return heap memory
    to the system only beyond :data:`TRIM_THRESHOLD` free (glibc's ``mallopt``). True if
    applied; False where the C library is not glibc (nothing changes there)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    heap = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    return heap and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
