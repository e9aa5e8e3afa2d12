"""The process's heap under glibc: a fixed mmap threshold, so that freed tensors go back.

glibc's malloc serves a block of at least its mmap threshold with its own mmap and unmaps it
on free; smaller blocks come from the heap, which keeps what is freed. By default the
threshold moves up (to at most 32 MiB) each time such a block is freed, after which the
network's activations of a large pair (tens of MiB each, allocated and freed layer after
layer) come from the heap, which then fragments and grows: the peak resident memory of one
forward pass varies from run to run and grows far faster than the correspondences. A fixed
threshold (mallopt M_MMAP_THRESHOLD, which also ends the moving) keeps the peak at what the
tensors need. `python -m mgnet_hloc.benchmark --memory` measures it.
"""

from __future__ import annotations

import ctypes
import os
import sys

M_MMAP_THRESHOLD = -3  # mallopt's parameter number (malloc.h)
MMAP_THRESHOLD_BYTES = 1 << 20


def fix_mmap_threshold() -> bool:
    """Serve blocks of MMAP_THRESHOLD_BYTES and more by mmap from now on, on Linux with glibc,
    unless the user set MALLOC_MMAP_THRESHOLD_ (glibc's own variable for it). Whether it was set."""
    if not sys.platform.startswith("linux") or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # another C library (musl): its allocator does not move a threshold
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
