"""How a worker process's C allocator keeps the memory numpy frees (glibc, Linux).

A capture allocates and frees many arrays of 0.1 to 30 MB (a trial's markers, its
frames of rotations, the QC page's canvases). glibc serves a block larger than its
mmap threshold with a fresh mapping and unmaps it when freed; the next such array
then takes a page fault for every 4 KiB it touches, and the kernel zeroes each page.
By default glibc raises that threshold as it sees large blocks freed, up to 32 MiB,
but any explicit setting of it or of the trim threshold stops that growth. Dask's
nanny sets ``MALLOC_TRIM_THRESHOLD_=65536`` in every worker it starts, which pins the
threshold at 128 KiB: measured on a 12 s trial, 171,000 page faults and 265 ms of
kernel time per capture, against 1,300 faults and 55 ms with the thresholds below.

Setting them again from inside the process (``mallopt``) works whatever started it:
a local cluster, ``dask worker`` on another host, a process pool or this process. The
memory stays with the process for its next capture; at most ``TRIM_THRESHOLD_BYTES``
free at the top of the heap is kept before it goes back to the system.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# From glibc's <malloc.h>.
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# glibc's own ceiling for the threshold it grows by itself (64-bit), and twice that
# for trimming, as glibc pairs them.
MMAP_THRESHOLD_BYTES = 32 * 2**20
TRIM_THRESHOLD_BYTES = 2 * MMAP_THRESHOLD_BYTES

_applied: bool | None = None


def keep_freed_memory_for_reuse() -> bool:
    """Set this process's glibc thresholds (once); True when they are in force.

    False where there is no glibc (another system or C library): the allocator is
    then left as it is, which only costs time.
    """
    global _applied
    if _applied is None:
        _applied = _set_thresholds()
    return _applied


def _set_thresholds() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 on an error.
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
