"""Compiled kernels that apply the transport operator (``transport.Transport``) after the trace.

The operator is ``B`` (one row per gather ray: four bilinear texel taps, padded with
the zero column ``n_texels``) followed by the per-receiver ray weights ``ray_w``
(n_receivers, C, N). Every bounce of the base, of each light set and of each door
applies it, so on a level with many sets these products are most of the bake after
the trace (docs/transport.md "Applying the operator").

* :func:`apply_taps` computes ``out[r, c] = sum_j w[r, c, j] * sum_t tw[ray, t] * L[taps[ray, t]]``
  for any receivers in one pass, where scipy's ``B @ L`` followed by a batched
  ``np.matmul`` made two (and a (rays, 3) temporary). The tap sum is float32 in tap
  order, as scipy's ``csr_matvecs`` does it; the ray sum is float64.
* :func:`apply_csr_rows` does the same for the probe operator (any number of taps a ray,
  SH weights per ray), where scipy's row selection ``B[rows]`` copied the rows and
  ``np.einsum`` took most of the light sets' probe bounces.
* :func:`sorted_tap_rows` builds the probe operator's CSR arrays
  from the gather's footprints, the same bits as scipy's COO -> CSR with summed duplicates.
* :func:`mark_rows_seeing` marks the receivers with a ray tapping any of some texels,
  reading the transposed operator's index arrays in place (scipy's ``BT[texels]``
  copied the selected rows, values included, before the marks were set).
  :func:`mark_rows_tapping` marks the same receivers walking the operator forward,
  each receiver's taps until the first one on a marked texel: when the texels are most
  of the level nearly every receiver stops after a few taps, where the transposed walk
  reads every tap on them.

Plain loops compiled by numba (``uberbake.jit``); a receiver's result depends on its
own rows only, so the chunking and the thread count never change it.
"""
from __future__ import annotations

import numpy as np

from uberbake.jit import kernel

__all__ = ["apply_csr_rows", "apply_taps", "mark_rows_seeing", "mark_rows_tapping", "sorted_tap_rows"]


@kernel
def apply_taps(taps, tap_w, L, w, rows, out):
    """Receivers ``rows`` of the operator applied to texel radiance ``L``.

    taps, tap_w : (n_rays_total, 4) int32/int64, float32: ``B``'s columns and values
        (receiver r's rays are rows r*N .. r*N + N - 1).
    L : (n_texels + 1, 3) float32 radiance (last row zero).
    w : (n_receivers, C', N) float32 ray weights of the selected channels.
    rows : (m,) int64 receivers; out : (m, C', 3) float64, written.
    """
    C = w.shape[1]
    N = w.shape[2]
    for i in range(rows.shape[0]):
        r = rows[i]
        for c in range(C):
            for k in range(3):
                out[i, c, k] = 0.0
        base = r * N
        for j in range(N):
            ray = base + j
            a0 = tap_w[ray, 0] * L[taps[ray, 0], 0]
            a1 = tap_w[ray, 0] * L[taps[ray, 0], 1]
            a2 = tap_w[ray, 0] * L[taps[ray, 0], 2]
            for t in range(1, 4):
                col = taps[ray, t]
                tw = tap_w[ray, t]
                a0 += tw * L[col, 0]
                a1 += tw * L[col, 1]
                a2 += tw * L[col, 2]
            if a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
                continue
            for c in range(C):
                wc = float(w[r, c, j])
                out[i, c, 0] += wc * a0
                out[i, c, 1] += wc * a1
                out[i, c, 2] += wc * a2


@kernel
def mark_rows_seeing(indptr, indices, texels, n_rays, mark):
    """``mark[ray // n_rays] = True`` for every ray of the transposed operator's rows ``texels``.

    indptr, indices : the (n_texels + 1, n_rays_total) CSR matrix ``B.T``'s arrays.
    texels : (m,) int64 rows; n_rays : gather rays per receiver; mark : (n_receivers,) bool.
    """
    # the quotient by a multiplication and one correction: an integer division per entry
    # (tens of cycles) was most of the time when a set's region is the whole level
    inv = 1.0 / n_rays
    for i in range(texels.shape[0]):
        t = texels[i]
        for p in range(indptr[t], indptr[t + 1]):
            ray = indices[p]
            q = int(ray * inv)
            if q * n_rays > ray:
                q -= 1
            elif (q + 1) * n_rays <= ray:
                q += 1
            mark[q] = True


@kernel
def mark_rows_tapping(indices, in_texels, taps_per_row, mark):
    """``mark[r] = True`` for every receiver r with a tap on a texel where ``in_texels`` is True.

    indices : (n_receivers * taps_per_row,) ``B.indices`` (receiver r's taps are
    ``indices[r * taps_per_row:(r + 1) * taps_per_row]``); in_texels : (n_texels + 1,) bool;
    mark : (n_receivers,) bool. The same receivers as :func:`mark_rows_seeing` on those texels.
    """
    n = mark.shape[0]
    for r in range(n):
        if mark[r]:
            continue
        base = r * taps_per_row
        for p in range(base, base + taps_per_row):
            if in_texels[indices[p]]:
                mark[r] = True
                break



@kernel
def apply_csr_rows(indptr, indices, data, Y, L, probes, n_rays, out):
    """Probes ``probes`` of the probe operator (``probe_sets.ProbeOperator``) applied to ``L``.

    indptr, indices, data : ``B``'s csr arrays (row = probe * n_rays + ray, any number of taps,
        float32 values); Y : (n_rays_total, C) float32 SH weights per ray; L : (n_texels, 3)
        float32 radiance; probes : (k,) int64; out : (k, C, 3) float64, written with
        ``out[i, c] = sum_j Y[ray_j, c] * sum_t B[ray_j, t] L[t]`` over the probe's rays.
    The tap sum is float32 in entry order (scipy's ``csr_matvecs``), the ray sum float64.
    """
    C = Y.shape[1]
    for i in range(probes.shape[0]):
        p = probes[i]
        for c in range(C):
            for k in range(3):
                out[i, c, k] = 0.0
        for j in range(n_rays):
            ray = p * n_rays + j
            a, b = indptr[ray], indptr[ray + 1]
            if a == b:
                continue
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            a2 = np.float32(0.0)
            for t in range(a, b):
                col = indices[t]
                v = data[t]
                a0 += v * L[col, 0]
                a1 += v * L[col, 1]
                a2 += v * L[col, 2]
            if a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
                continue
            for c in range(C):
                y = np.float64(Y[ray, c])
                out[i, c, 0] += y * a0
                out[i, c, 1] += y * a1
                out[i, c, 2] += y * a2



@kernel
def sorted_tap_rows(cols, w, r0, cnt, indptr, indices, data, fill):
    """Rows ``r0 ..`` of a probe operator's CSR arrays, from one chunk of ray footprints.

    cols (m, 4) int32 texel taps (-1 none), w (m, 4) float32/float64 their weights. Row r0 + i
    keeps the taps with ``cols >= 0`` and ``w > 0`` as float32, in tap order, sorted by column
    with a stable insertion sort, equal columns summed one after the other in float32: what
    scipy's COO -> CSR conversion and ``sum_duplicates`` make of them (its per-row
    ``std::sort`` is an insertion sort below 17 entries, and it sums duplicates sequentially),
    so the same bits. ``fill`` False: writes the row's entry count to cnt[r0 + i]; True: writes
    its entries to indices / data from indptr[r0 + i] (two passes, so no (R, 4) scratch).
    """
    sc = np.empty(4, indices.dtype)
    sw = np.empty(4, np.float32)
    for i in range(cols.shape[0]):
        n = 0
        for t in range(4):
            c = cols[i, t]
            if c >= 0 and w[i, t] > 0:
                x = np.float32(w[i, t])
                q = n                       # insert after every column <= c (stable)
                while q > 0 and sc[q - 1] > c:
                    sc[q] = sc[q - 1]
                    sw[q] = sw[q - 1]
                    q -= 1
                sc[q] = c
                sw[q] = x
                n += 1
        k = 0                               # sum runs of equal columns, in order
        q = 0
        while q < n:
            c = sc[q]
            x = sw[q]
            q += 1
            while q < n and sc[q] == c:
                x += sw[q]
                q += 1
            sc[k] = c
            sw[k] = x
            k += 1
        r = r0 + i
        if fill:
            p = indptr[r]
            for q in range(k):
                indices[p + q] = sc[q]
                data[p + q] = sw[q]
        else:
            cnt[r] = k
