"""The one place that compiles per-ray kernels (numba).

DESIGN.md section 4 keeps Python out of the per-ray loop by batching rays as numpy
arrays. That holds for Embree, but the numpy work around each batch (sampling
directions, mapping hits to texel footprints, summing shadow rays) costs several
full passes over the batch, each allocating temporaries: measured at 2-4x the
Embree time per ray (docs/bake-benchmark.md). The kernels that sit on either side
of an Embree call are therefore compiled with numba: one pass per ray, no
temporaries. numba is made for exactly this (loops over numpy arrays, compiled
by LLVM), so nothing is reimplemented (docs/dependencies.md).

Rules for a kernel:

* ``@kernel`` only: ``cache=True`` (compiled once per machine, stored next to the
  module, or in numba's user cache when the package folder is read-only),
  ``nogil=True`` (the ray kernels run chunks on ``raytrace.ordered_map`` threads),
  ``error_model="numpy"`` (a division by zero gives inf/nan as in numpy, which the
  caller guards, instead of raising), no ``fastmath``: the result is deterministic
  and does not depend on the thread count or chunking.
* Arguments are numpy arrays and scalars with the dtypes the docstring states;
  the Python wrapper next to the kernel converts and allocates the outputs.
* Random numbers are drawn by numpy generators in the caller (the streams stay
  those of the numpy code); kernels only transform them.

``numba`` is imported only by modules that hold kernels (the bake), not by
``import uberbake``, so ``uberbake inspect`` does not pay its import (~0.3 s).
"""
from __future__ import annotations

import numba

__all__ = ["kernel"]

_OPTIONS = dict(cache=True, nogil=True, error_model="numpy", fastmath=False, boundscheck=False)


def kernel(fn=None, **options):
    """``numba.njit`` with the project's options (see the module docstring)."""
    opts = {**_OPTIONS, **options}
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)
