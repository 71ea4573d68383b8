"""Compiled kernels of the global light grid's build (``global_grid``).

* :func:`visibility_rays` writes the visibility masks' shadow rays of a chunk of tets (one ray
  from each corner probe to each lattice sample) straight as the float32 arrays Embree takes,
  where numpy made four (rays, 3) float64 temporaries and two float32 copies;
* :func:`visibility_masks` packs the rays' answers into one uint64 bit mask per (tet, corner).

The floating-point operations are numpy's, in numpy's order (``np.linalg.norm`` of a 3-vector
sums ``(x*x + y*y) + z*z``; no fastmath, no FMA), so the rays and masks are the numpy
version's to the bit (``tests/test_global_grid.py``).
"""
from __future__ import annotations

import numpy as np

from uberbake.jit import kernel

__all__ = ["visibility_rays", "visibility_masks"]


@kernel
def visibility_rays(corners, samples, o, d, tfar):
    """Rays of tets (b,): corners (b, 4, 3) float64, samples (b, K, 3) float64 their lattice
    points. Ray (t * 4 + i) * K + k starts at corner i and ends just short of sample k:
    o = corner, d = v / max(|v|, 1e-300), tfar = |v| (1 - 1e-6) with v = sample - corner,
    written to o, d (b * 4 * K, 3) and tfar (b * 4 * K,) float32."""
    b, K = samples.shape[0], samples.shape[1]
    r = 0
    for t in range(b):
        for i in range(4):
            cx, cy, cz = corners[t, i, 0], corners[t, i, 1], corners[t, i, 2]
            ox, oy, oz = np.float32(cx), np.float32(cy), np.float32(cz)
            for k in range(K):
                vx = samples[t, k, 0] - cx
                vy = samples[t, k, 1] - cy
                vz = samples[t, k, 2] - cz
                L = np.sqrt((vx * vx + vy * vy) + vz * vz)
                m = max(L, 1e-300)
                o[r, 0], o[r, 1], o[r, 2] = ox, oy, oz
                d[r, 0], d[r, 1], d[r, 2] = np.float32(vx / m), np.float32(vy / m), np.float32(vz / m)
                tfar[r] = np.float32(L * (1.0 - 1e-6))
                r += 1


@kernel
def visibility_masks(occluded, out):
    """out (b, 4) uint64: bit k of [t, i] set iff ray (t * 4 + i) * K + k of ``visibility_rays``
    is not occluded (occluded (b * 4 * K,) bool)."""
    b = out.shape[0]
    K = occluded.shape[0] // max(4 * b, 1)
    r = 0
    for t in range(b):
        for i in range(4):
            m = np.uint64(0)
            for k in range(K):
                if not occluded[r]:
                    m |= np.uint64(1) << np.uint64(k)
                r += 1
            out[t, i] = m
