"""Large write-once buffers on small pages.

numpy asks Linux for transparent huge pages (``madvise(MADV_HUGEPAGE)``) on every array of
4 MiB or more. Where the kernel must find and clear a fresh 2 MiB page on the first write,
that first touch can cost several times what 4 KiB pages cost: on the Firecracker VMs this
project is built and tested on, writing a fresh 457 MB buffer took 0.7-1.2 s on huge pages
against 0.19-0.24 s on small ones, each in a fresh process (``docs/transport.md``, "Buffers").
Huge pages win only when some are at hand already (right after another process freed them:
~0.07 s), which a bake's one large allocation rarely meets.

The bake's largest allocation is the transport operator (``transport.build_transport``:
52 bytes per gather ray, written once by the gather kernel, then only streamed through in
order by the bounces), which gains nothing from huge pages: :func:`empty` gives its arrays of
32 MiB or more private anonymous memory on 4 KiB pages (smaller ones are reused from malloc's
heap, already touched, and stay ``np.empty``). ``UBERBAKE_HUGEPAGES=1`` restores numpy's
behaviour.
"""
from __future__ import annotations

import math
import mmap
import os

import numpy as np

__all__ = ["empty", "SMALL_PAGES_MIN"]

# glibc serves allocations below its largest mmap threshold (32 MiB on 64-bit) from its heap once
# one of that size has been freed, so repeated ones reuse memory already touched; from 32 MiB up
# every allocation is a fresh mapping whose first writes fault, and only those go to small pages
SMALL_PAGES_MIN = 32 << 20


def _use_small_pages() -> bool:
    return os.environ.get("UBERBAKE_HUGEPAGES", "").strip() not in ("1", "true", "yes") and \
        hasattr(mmap, "MAP_PRIVATE") and hasattr(mmap, "MAP_ANONYMOUS")


def empty(shape, dtype) -> np.ndarray:
    """``np.empty(shape, dtype)`` (C order, writable, uninitialised contents), on 4 KiB pages of
    its own mapping when it is ``SMALL_PAGES_MIN`` bytes or more (returned to the system when
    the last view of it goes). Elsewhere (no ``MAP_PRIVATE``, or ``UBERBAKE_HUGEPAGES=1``) it
    is ``np.empty``."""
    dt = np.dtype(dtype)
    shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(s) for s in shape)
    nbytes = math.prod(shape) * dt.itemsize          # (Python ints: no overflow; ~1 us, np.prod ~5)
    if nbytes < SMALL_PAGES_MIN or not _use_small_pages():
        return np.empty(shape, dt)
    m = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    return np.frombuffer(m, dt).reshape(shape)
