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
  ``nogil=True`` (the ray kernels and the reader run pieces on ``threads.ordered_map`` threads),
  ``error_model="numpy"`` (a division by zero gives inf/nan as in numpy, which the
  caller guards, instead of raising), no ``fastmath``: the result is deterministic
  and does not depend on the thread count or chunking.
* Arguments are numpy arrays and scalars with the dtypes the docstring states;
  the Python wrapper next to the kernel converts and allocates the outputs.
* Random numbers: a kernel computes its jitter itself with ``uniform(root, counter)``
  (SplitMix64, counter-based: a uniform depends only on the stream's root and on which
  receiver, sample and dimension it is for), so the chunking and the thread count never
  change it and no thread waits for a caller to draw. The caller draws only the roots, and
  the Latin-hypercube strata (shuffled per receiver) that a counter cannot express cheaply.

``numba`` is imported only by modules that hold kernels (the bake), not by
``import uberbake``, so ``uberbake inspect`` does not pay its import (~0.3 s).

Cache invalidation: numba checks a cached kernel against its own source file only, so a kernel
that calls one in another module (``gather_kernels.gather_trace`` calls
``embree.intersect_rays``; most call ``sincos`` here) would keep the callee's old machine code
after that module changes, silently or as a crash (seen in the fourth session). On import this
module hashes the sources of every kernel module (``KERNEL_MODULES``, with numba's version) and,
when the hash differs from the one stored beside the caches, drops the caches of all of them at
once. A read-only install (numba then caches per user) is left to numba's own per-file check:
reinstalling rewrites every file.
"""
from __future__ import annotations

import glob
import hashlib
import math
import os

import numba
import numpy as np

__all__ = ["kernel", "sincos", "sincos_block", "uniform", "zero_non_finite", "ray_epsilon"]

_OPTIONS = dict(cache=True, nogil=True, error_model="numpy", fastmath=False, boundscheck=False)

# every module that defines kernels, relative to the package (tests/test_embree.py checks the list)
KERNEL_MODULES = ("jit.py", "embree.py", "bake/gather_kernels.py", "bake/direct_kernels.py", "bake/operator_kernels.py",
                  "usd_io/read_kernels.py", "probes/probe_kernels.py")
_STAMP = "uberbake-kernels.stamp"


def _drop_stale_caches() -> bool:
    """Drop the in-tree numba caches of every kernel module when any of their sources (or
    numba) changed since they were written (module docstring). Returns whether it dropped."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256(numba.__version__.encode())
    try:
        for rel in KERNEL_MODULES:
            with open(os.path.join(root, rel), "rb") as f:
                h.update(rel.encode() + b"\0" + f.read())
    except OSError:
        return False
    stamp = h.hexdigest()
    marker = os.path.join(root, "__pycache__", _STAMP)
    try:
        with open(marker) as f:
            if f.read().strip() == stamp:
                return False
    except OSError:
        pass
    try:
        for rel in KERNEL_MODULES:
            mod = os.path.splitext(os.path.basename(rel))[0]
            for f in glob.glob(os.path.join(root, os.path.dirname(rel), "__pycache__", mod + ".*.nb[ic]")):
                os.remove(f)
        os.makedirs(os.path.dirname(marker), exist_ok=True)
        tmp = f"{marker}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(stamp)
        os.replace(tmp, marker)
    except OSError:                 # read-only install: numba's own per-file check applies
        return False
    return True


_DROPPED = _drop_stale_caches()      # once per process, before any kernel is loaded


def kernel(fn=None, **options):
    """``numba.njit`` with the project's options (see the module docstring)."""
    opts = {**_OPTIONS, **options}
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)


# -- shared kernel math ---------------------------------------------------------------
# pi/2 in two parts (Cody-Waite): the high part has 32 significant bits, so q * _PIO2_HI is
# exact for the quadrant counts of the angles here (|x| < 2^20).
_PIO2_HI = 1.5707963267341256
_PIO2_LO = 6.077100506506192e-11
_TWO_OVER_PI = 0.6366197723675814
# Taylor coefficients of sin and cos on [-pi/4, pi/4] (truncation error < 5e-17)
_S3, _S5, _S7, _S9, _S11, _S13, _S15 = (-1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800,
                                        1 / 6227020800, -1 / 1307674368000)
_C2, _C4, _C6, _C8, _C10, _C12, _C14, _C16 = (-1 / 2, 1 / 24, -1 / 720, 1 / 40320, -1 / 3628800,
                                              1 / 479001600, -1 / 87178291200, 1 / 20922789888000)


@kernel
def sincos(x):
    """(sin x, cos x) for |x| < ~1e5, within a few 1e-16 of libm's.

    libm's sin and cos cost ~13 ns each in a kernel here, most of a light sample; this
    shares one range reduction (quadrant q, x - q pi/2 in two parts) and two short
    polynomials between them and selects the quadrant without branches.
    """
    q = math.floor(x * _TWO_OVER_PI + 0.5)
    r = (x - q * _PIO2_HI) - q * _PIO2_LO
    z = r * r
    sn = r + r * z * (_S3 + z * (_S5 + z * (_S7 + z * (_S9 + z * (_S11 + z * (_S13 + z * _S15))))))
    cs = 1.0 + z * (_C2 + z * (_C4 + z * (_C6 + z * (_C8 + z * (_C10 + z * (_C12 + z * (_C14 + z * _C16)))))))
    iq = np.int64(q) & 3
    odd = iq & 1
    s_ = cs if odd else sn
    c_ = sn if odd else cs
    s_sign = 1.0 - 2.0 * (iq >> 1)
    c_sign = 1.0 - 2.0 * ((iq + 1) >> 1 & 1)
    return s_ * s_sign, c_ * c_sign


@kernel
def sincos_block(phi, k, sn, cs):
    """sn[s], cs[s] = sincos(phi[s]) for s < k: one receiver's angles in a loop of its own.

    Inside a sample loop that pushes rays conditionally, ``sincos`` cost ~14 ns a sample (its
    polynomials are one long dependency chain the loop's other work cannot hide); in a loop
    with nothing else LLVM vectorises it (measured: emit_distant 27 -> 15 ns a sample, the
    same bits). The emit kernels and the gather rays therefore take a receiver's uniforms and
    angles first (scalar), then their sines and cosines here, then sample."""
    for s in range(k):
        sn[s], cs[s] = sincos(phi[s])


@kernel(inline="always")
def ray_epsilon(x, y, z, ulp, floor):
    """``RayTracer.epsilon`` of the point (x, y, z) for kernels that offset ray origins:
    max(ulp * max(|x|, |y|, |z|), floor) with ``(ulp, floor) = tracer.epsilon_params()``, the
    same float64 operations as numpy's (a NaN coordinate gives NaN, as np.max / np.maximum)."""
    m = abs(x)
    ay, az = abs(y), abs(z)
    if not m >= ay:
        m = ay
    if not m >= az:
        m = az
    e = ulp * m
    return e if (e >= floor or e != e) else floor


@kernel
def zero_non_finite(a):
    """Every NaN and +-inf of the flat (1-D) array a set to 0, in place (as
    ``np.nan_to_num(a, copy=False, nan=0, posinf=0, neginf=0)``, in one pass)."""
    zero = a.dtype.type(0)
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            a[i] = zero


# -- counter-based uniforms ---------------------------------------------------------
# (SplitMix64's constants; prefixed: _S11 above is a sine coefficient)
_SM_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_SM_M1 = np.uint64(0xBF58476D1CE4E5B9)
_SM_M2 = np.uint64(0x94D049BB133111EB)
_SM_30, _SM_27, _SM_31, _SM_11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_SM_UNIT = 2.0 ** -53


@kernel
def uniform(root, counter):
    """A float64 uniform in [0, 1): output ``counter`` of SplitMix64 seeded with ``root``
    (Steele et al. 2014; the mix of ``root + (counter + 1) * golden``), so any uniform of a
    stream is computed on its own and the chunking of receivers never changes it (the gather
    rays' and the shadow rays' jitter: ``gather_kernels``, ``direct_kernels``)."""
    z = np.uint64(root) + (np.uint64(counter) + np.uint64(1)) * _SM_GOLDEN
    z = (z ^ (z >> _SM_30)) * _SM_M1
    z = (z ^ (z >> _SM_27)) * _SM_M2
    z = z ^ (z >> _SM_31)
    return np.float64(z >> _SM_11) * _SM_UNIT
