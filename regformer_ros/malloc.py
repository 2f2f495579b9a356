"""A fixed mmap threshold for glibc's malloc, so that the memory of freed scans goes back.

Every scan brings arrays of a few MB (its points, their float64 copies, small_gicp's clouds)
that live for a few scans. glibc serves an allocation above its mmap threshold (128 KiB at
start) with its own mapping, returned on free, but raises the threshold to the size of each
such block freed (up to 32 MiB): from then on those arrays come from the heap, whose freed
space fragments and is not returned. The tracking lane alone over real KITTI raw scans, 1800
scans on one thread: RSS 326 -> 2001 MB and still growing with the dynamic threshold; flat at
about 700 MB (after its first 300 scans) with the threshold fixed at 256 KiB (``mallopt``
disables the adjustment). A 30-minute soak of the node grew 745 -> 2370 MB before
(docs/reliability/soak_lanes_30min).

Applied once, on import of ``regformer_ros``, unless the user set ``MALLOC_MMAP_THRESHOLD_``
(glibc reads that itself). Not glibc (musl, macOS): nothing happens.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

#: bytes; allocations above it get their own mapping (returned to the system on free)
MMAP_THRESHOLD = 256 * 1024
_M_MMAP_THRESHOLD = -3          # glibc's mallopt parameter number


def fix_mmap_threshold(threshold: int = MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold (``mallopt``) -> whether it was set."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False                 # the user's own setting, which glibc applied
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(ctypes.c_int(_M_MMAP_THRESHOLD), ctypes.c_int(int(threshold))))
