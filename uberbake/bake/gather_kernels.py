"""Compiled kernels on either side of the gather rays' Embree call (``transport.build_transport``).

* :func:`gather_rays` turns stratified uniforms into the rays of a chunk of receivers
  (defensive cosine/uniform mixture around the shading normal, geometric-horizon cull),
  their per-ray operator weights (``cos/pdf/N``, ``Y_c/pdf/N``) and origins, in one pass.
* :func:`footprints` maps the hits to their bilinear texel taps (the rules of
  ``transport.TexelLookup``: empty or invalid pixels dropped and the rest renormalised,
  the nearest texel within a radius when none is left), in one pass.

Both are plain loops compiled by numba (``uberbake.jit``): no temporaries, each output
written once. They are deterministic and work on any slice of rays independently, so
the chunking and the thread count never change a result.
"""
from __future__ import annotations

import math

import numpy as np

from uberbake.encode.sh import Y1, Y00, Y2_XY, Y20, Y22
from uberbake.embree import intersect_rays
from uberbake.jit import kernel, ray_epsilon, sincos_block, uniform

__all__ = ["uniform", "gather_rays", "gather_trace", "front_hits", "footprints", "dense_terms", "sky_terms_constant",
           "status_counts", "pad_page", "texel_rows", "receiver_setup"]

_FAR = np.float32(np.finfo(np.float32).max / 4)
_C00, _C1 = np.float32(Y00), np.float32(Y1)
_C2XY, _C20, _C22 = np.float32(Y2_XY), np.float32(Y20), np.float32(Y22)
_ONE_MINUS = np.nextafter(1.0, 0.0)


@kernel
def gather_rays(root, first, grid_a, grid_b, u_given, nrm, gnm, org_pos, tilted, f, sh_order, dirs, org, tfar, w):
    """Rays and operator weights of ``n`` receivers with ``k`` gather rays each.

    root : uint64 seed of the stream; first : global index of receiver 0 of this chunk.
    grid_a, grid_b : with ``grid_a > 0`` the k = a x b samples of a receiver are jittered
        on the a x b grid of ``sampling.stratified_2d`` (sample j in cell (j // b, j % b)),
        the jitter of sample j of receiver ``first + i`` in dimension d being
        ``uniform(root, ((first + i) * k + j) * 2 + d)``; with ``grid_a == 0`` the
        stratified uniforms are given in ``u_given`` (n, k, 2) float64 (Latin hypercube).
    nrm : (n, 3) float64 unit shading normals (rays sample the hemisphere around them).
    gnm : (n, 3) float32 geometric normals (horizon test of ``tilted`` receivers).
    org_pos : (n, 3) float32 ray origins (already offset off the surface).
    tilted : (n,) bool receivers whose shading normal leaves the geometric hemisphere:
        their rays below the geometric horizon get tfar 0 and zero weights.
    f : cosine share of the mixture pdf ``f cos/pi + (1 - f)/(2 pi)``.
    sh_order : 1 or 2.
    Outputs: dirs (n * k, 3) float32, org (n * k, 3) float32, tfar (n * k,) float32,
    w (n, 1 + nc, k) float32 = [cos/pdf/k, Y_0/pdf/k, ...] (non-finite -> 0).
    Returns the number of rays kept (above the horizon).
    """
    n, k = nrm.shape[0], dirs.shape[0] // max(nrm.shape[0], 1)
    inv_k = np.float32(1.0 / k)
    pdf_cos = np.float32(f / np.pi)
    pdf_uni = np.float32((1.0 - f) / (2.0 * np.pi))
    f_div = max(f, 1e-300)
    g_div = max(1.0 - f, 1e-300)
    U0, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    Z, R = np.empty(k, np.float32), np.empty(k, np.float32)
    kept = 0
    for i in range(n):
        nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        sign = 1.0 if nz >= 0.0 else -1.0
        a = -1.0 / (sign + nz)
        b_ = nx * ny * a
        tx, ty, tz = np.float32(1.0 + sign * nx * nx * a), np.float32(sign * b_), np.float32(-sign * nx)
        bx, by, bz = np.float32(b_), np.float32(sign + ny * ny * a), np.float32(-ny)
        nx32, ny32, nz32 = np.float32(nx), np.float32(ny), np.float32(nz)
        tl = tilted[i]
        p = 0                              # cell (p, q) = (j // b, j % b), without divisions
        q = -1
        for j in range(k):                 # uniforms and angles, then their sincos in a loop of
            q += 1                         # its own (vectorised: jit.sincos_block)
            if q == grid_b:
                q = 0
                p += 1
            if grid_a > 0:
                c = ((first + i) * k + j) * 2
                U0[j] = min((p + uniform(root, c)) / grid_a, _ONE_MINUS)
                u1 = min((q + uniform(root, c + 1)) / grid_b, _ONE_MINUS)
            else:
                U0[j] = u_given[i, j, 0]
                u1 = u_given[i, j, 1]
            PHI[j] = 2.0 * np.pi * u1
        sincos_block(PHI, k, SN, CS)
        for j in range(k):                 # the mixture's height and radius, also a loop of its own
            u0 = U0[j]
            if u0 < f:
                ua = np.float32(min(u0 / f_div, _ONE_MINUS))
                Z[j] = np.float32(math.sqrt(np.float32(1.0) - ua))
                R[j] = np.float32(math.sqrt(ua))
            else:
                ua = np.float32(min((u0 - f) / g_div, _ONE_MINUS))
                Z[j] = ua
                R[j] = np.float32(math.sqrt(max(np.float32(0.0), np.float32(1.0) - ua * ua)))
        for j in range(k):
            z, r = Z[j], R[j]
            x = r * np.float32(CS[j])
            y = r * np.float32(SN[j])
            dx = x * tx + y * bx + z * nx32
            dy = x * ty + y * by + z * ny32
            dz = x * tz + y * bz + z * nz32
            r_ = i * k + j
            dirs[r_, 0] = dx
            dirs[r_, 1] = dy
            dirs[r_, 2] = dz
            org[r_, 0] = org_pos[i, 0]
            org[r_, 1] = org_pos[i, 1]
            org[r_, 2] = org_pos[i, 2]
            inv = inv_k / (pdf_cos * z + pdf_uni)
            far = _FAR
            if tl and dx * gnm[i, 0] + dy * gnm[i, 1] + dz * gnm[i, 2] <= np.float32(0.0):
                inv = np.float32(0.0)
                far = np.float32(0.0)
            else:
                kept += 1
            tfar[r_] = far
            if not (abs(inv) < np.inf):
                inv = np.float32(0.0)
            w[i, 0, j] = z * inv
            w[i, 1, j] = _C00 * inv
            y1 = _C1 * inv
            w[i, 2, j] = dy * y1
            w[i, 3, j] = dz * y1
            w[i, 4, j] = dx * y1
            if sh_order >= 2:
                w[i, 5, j] = _C2XY * dx * dy * inv
                w[i, 6, j] = _C2XY * dy * dz * inv
                w[i, 7, j] = _C20 * (np.float32(3.0) * dz * dz - np.float32(1.0)) * inv
                w[i, 8, j] = _C2XY * dx * dz * inv
                w[i, 9, j] = _C22 * (dx * dx - dy * dy) * inv
    return kept


@kernel(inline="always")
def _floor_int(x):
    """floor(x) as an int64 for a finite float32 x of moderate size (the footprint's clamped
    pixel coordinates), inline: ``math.floor`` on a float32 is a call to libm's floorf."""
    i = np.int64(x)                       # truncates toward zero
    return i - 1 if np.float32(i) > x else i


@kernel
def footprints(tri, u, v, ftab, itab, flat, radius, fill, cols, w, status):
    """Bilinear texel taps of hits (``transport.TexelLookup`` rules).

    tri : (m,) int64 triangle index, -1 = no surface (miss, back face); u, v (m,) float32
        barycentrics of corners 1 and 2.
    ftab : (T + 1, >= 8) float32 per triangle [corner 0 px - 0.5 (2), edge 1 (2), edge 2 (2),
        page size - 0.5 (2)]; itab (T + 1, 8) int64 per triangle, columns 4..7 [flat offset of
        its padded page, padded row stride, page height, mapped (0/1)] (``TexelLookup`` passes
        two views of one 64-byte row per triangle: one cache line per hit); flat (P,) int32
        padded pages of texel indices (-1 empty or invalid).
    radius : pixels searched for the nearest texel when no tap is left (0 = none).
    fill : column written for taps without weight.
    Outputs: cols (m, 4) int, w (m, 4) float32 (summing to 1 over the taps, 0 where none),
    status (m,) int8: 0 bilinear, 1 rescued, 2 lost, 3 no lightmapped surface.
    """
    m = tri.shape[0]
    T = ftab.shape[0] - 1
    half = np.float32(0.5)
    one = np.float32(1.0)
    for r in range(m):
        t = tri[r]
        if t < 0:
            t = T
        if itab[t, 7] == 0:
            for c in range(4):
                cols[r, c] = fill
                w[r, c] = np.float32(0.0)
            status[r] = 3
            continue
        uu, vv = u[r], v[r]
        gx = min(max(ftab[t, 0] + uu * ftab[t, 2] + vv * ftab[t, 4], -half), ftab[t, 6])
        gy = min(max(ftab[t, 1] + uu * ftab[t, 3] + vv * ftab[t, 5], -half), ftab[t, 7])
        x0 = _floor_int(gx)
        y0 = _floor_int(gy)
        fx = gx - np.float32(x0)
        fy = gy - np.float32(y0)
        base = itab[t, 4]
        st = itab[t, 5]
        idx = base + (y0 + 1) * st + (x0 + 1)
        c0, c1, c2, c3 = flat[idx], flat[idx + 1], flat[idx + st], flat[idx + st + 1]
        gx1 = one - fx
        gy1 = one - fy
        w0 = gx1 * gy1 if c0 >= 0 else np.float32(0.0)
        w1 = fx * gy1 if c1 >= 0 else np.float32(0.0)
        w2 = gx1 * fy if c2 >= 0 else np.float32(0.0)
        w3 = fx * fy if c3 >= 0 else np.float32(0.0)
        s = w0 + w1 + w2 + w3
        good = s > np.float32(1e-12)
        if good:
            w0, w1, w2, w3 = w0 / s, w1 / s, w2 / s, w3 / s
            status[r] = 0
        else:
            status[r] = 2
        w[r, 0], w[r, 1], w[r, 2], w[r, 3] = w0, w1, w2, w3
        cols[r, 0] = c0 if w0 > 0.0 else fill
        cols[r, 1] = c1 if w1 > 0.0 else fill
        cols[r, 2] = c2 if w2 > 0.0 else fill
        cols[r, 3] = c3 if w3 > 0.0 else fill
        if good or radius <= 0:
            continue
        # nearest non-empty texel within `radius` pixels (first minimum in row-major order)
        px = np.float64(gx + half)
        py = np.float64(gy + half)
        bx = int(math.floor(gx + half))
        by = int(math.floor(gy + half))
        wid = st - 2
        hgt = itab[t, 6]
        best = np.inf
        bc = -1
        for dy in range(-radius, radius + 1):
            yi = by + dy
            for dx in range(-radius, radius + 1):
                xi = bx + dx
                if xi < 0 or yi < 0 or xi >= wid or yi >= hgt:
                    continue
                c = flat[base + (yi + 1) * st + (xi + 1)]
                if c < 0:
                    continue
                d2 = (xi + 0.5 - px) ** 2 + (yi + 0.5 - py) ** 2
                if d2 < best:
                    best = d2
                    bc = c
        if bc >= 0:
            cols[r, 0] = bc
            w[r, 0] = np.float32(1.0)
            status[r] = 1
        else:
            cols[r, 0] = fill
            w[r, 0] = np.float32(0.0)


@kernel
def receiver_setup(pos, nrm, gnm, ulp, floor, org, gnm32, tilted):
    """Per receiver of a chunk, what ``gather_rays`` takes besides the normals (one pass; the
    numpy version was ~30 us of Python per chunk, which holds the GIL):

    org (n, 3) float32 = pos + gnm * eps, eps = max(ulp * max_i |pos_i|, floor) (the tracer's
    ``offset`` with ``epsilon_params()``, the same float64 operations); gnm32 (n, 3) float32
    the geometric normals; tilted (n,) bool: the shading normal leaves the geometric
    hemisphere (nrm . gnm < 1 - 1e-6) and gnm is not zero (a zero row, probes: no horizon
    test). pos, nrm, gnm (n, 3) float64."""
    lim = 1.0 - 1e-6
    for i in range(pos.shape[0]):
        px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
        gx, gy, gz = gnm[i, 0], gnm[i, 1], gnm[i, 2]
        eps = ray_epsilon(px, py, pz, ulp, floor)
        org[i, 0] = np.float32(px + gx * eps)
        org[i, 1] = np.float32(py + gy * eps)
        org[i, 2] = np.float32(pz + gz * eps)
        gnm32[i, 0], gnm32[i, 1], gnm32[i, 2] = np.float32(gx), np.float32(gy), np.float32(gz)
        d = nrm[i, 0] * gx + nrm[i, 1] * gy + nrm[i, 2] * gz
        tilted[i] = d < lim and (abs(gx) + abs(gy) + abs(gz)) > 0.0


@kernel
def pad_page(m, valid, out):
    """One atlas page of ``TexelLookup``'s flat pixel table: out ((h + 2) * (w + 2),) int32 is
    m (h, w) int32 texel indices with a one-pixel border of -1 around it, and -1 where m is
    empty (< 0) or its texel is not valid (valid (n,) bool; an index past it counts as not valid)."""
    h, w = m.shape
    W = w + 2
    for x in range(W):
        out[x] = -1
        out[(h + 1) * W + x] = -1
    for y in range(h):
        row = (y + 1) * W
        out[row] = -1
        out[row + w + 1] = -1
        for x in range(w):
            c = m[y, x]
            out[row + x + 1] = c if c >= 0 and c < valid.shape[0] and valid[c] else -1


@kernel
def texel_rows(tri_page, uv, offs, strides, sizes, dummy, ftab, itab):
    """``TexelLookup``'s one 64-byte row per triangle (``footprints``' ftab / itab): for a
    triangle on page p = tri_page[t] >= 0, ftab[t, :8] = [corner 0 px - 0.5 (2), edge 1 (2),
    edge 2 (2), page size - 0.5 (2)] and itab[t, 4:8] = [offs[p], strides[p], page height, 1];
    for an unmapped triangle and the extra row T (a miss) the pixel maths is 0 clamped to
    -0.5 and the offset that of the dummy block (stride 2, height 0, mapped 0).

    tri_page (T,) int32; uv (T, 3, 2) float32 pixel coordinates of the corners; offs, strides
    (P,) int64; sizes (P, 2) float32 page (width, height); ftab (T + 1, >= 8) float32 and itab
    (T + 1, 8) int64: two views of the same rows. The float32 differences round once, as
    numpy's float32 arithmetic does."""
    T = tri_page.shape[0]
    half = np.float32(0.5)
    for t in range(T + 1):
        p = tri_page[t] if t < T else -1
        if p >= 0:
            x0, y0 = uv[t, 0, 0], uv[t, 0, 1]
            ftab[t, 0] = x0 - half
            ftab[t, 1] = y0 - half
            ftab[t, 2] = uv[t, 1, 0] - x0
            ftab[t, 3] = uv[t, 1, 1] - y0
            ftab[t, 4] = uv[t, 2, 0] - x0
            ftab[t, 5] = uv[t, 2, 1] - y0
            ftab[t, 6] = sizes[p, 0] - half
            ftab[t, 7] = sizes[p, 1] - half
            itab[t, 4] = offs[p]
            itab[t, 5] = strides[p]
            itab[t, 6] = np.int64(sizes[p, 1])
            itab[t, 7] = 1
        else:
            for c in range(6):
                ftab[t, c] = np.float32(0.0)
            ftab[t, 6] = -half
            ftab[t, 7] = -half
            itab[t, 4] = dummy
            itab[t, 5] = 2
            itab[t, 6] = 0
            itab[t, 7] = 0


@kernel
def front_hits(tri, dirs, ng, tfar, out, miss):
    """Keep front-face hits: ``out[r] = tri[r]`` where the ray hit a triangle from its front
    (dot(dir, ng) < 0), else -1; list the traced rays that escaped.

    tri (m,) int64 (-1 = miss), dirs (m, 3) float32, ng (m, 3) float32 unnormalised geometric
    normals, tfar (m,) float32 (0 = not traced: below the horizon). Outputs out (m,) int64 and
    miss (m,) int64, whose first n_miss entries are the escaped rays in ascending order.
    Returns (hits, front hits, n_miss)."""
    n_hit = 0
    n_front = 0
    n_miss = 0
    for r in range(tri.shape[0]):
        t = tri[r]
        o = -1
        if t >= 0:
            n_hit += 1
            if dirs[r, 0] * ng[r, 0] + dirs[r, 1] * ng[r, 1] + dirs[r, 2] * ng[r, 2] < np.float32(0.0):
                n_front += 1
                o = t
        elif tfar[r] > np.float32(0.0):
            miss[n_miss] = r
            n_miss += 1
        out[r] = o
    return n_hit, n_front, n_miss


@kernel
def status_counts(status, out):
    """out[s] += the number of rays with footprint status s (``footprints``: 0..3) in status (m,)
    int8; ``np.bincount`` on an int8 array first converts it to intp (10x slower)."""
    c0 = c1 = c2 = c3 = 0
    for r in range(status.shape[0]):
        s = status[r]
        c0 += s == 0
        c1 += s == 1
        c2 += s == 2
        c3 += s == 3
    out[0] += c0
    out[1] += c1
    out[2] += c2
    out[3] += c3


@kernel
def emissive_hits(tri, emis, rays, L):
    """The rays whose front hit is on an emitting triangle, for ``dense_terms``: tri (m,) int64
    front hits (-1 none), emis (T + 1, 3) float32 radiance per triangle (a row is emitting
    when any value is non-zero, as ``emis.any(axis=1)``). Writes their indices (ascending) to
    rays (m,) int64 and their radiance to L (m, 3) float32; returns how many."""
    c = 0
    for r in range(tri.shape[0]):
        t = tri[r]
        if t < 0:
            continue
        L0, L1, L2 = emis[t, 0], emis[t, 1], emis[t, 2]
        if L0 != 0 or L1 != 0 or L2 != 0:
            rays[c] = r
            L[c, 0], L[c, 1], L[c, 2] = L0, L1, L2
            c += 1
    return c


@kernel
def sky_terms_constant(w, rays, L, blocks, signs, out, con):
    """``dense_terms`` when every ray carries the same radiance L (1, 3) (an untextured sky):
    per receiver the sums ``sum_j w[i, c, j]`` and the contrasts of ``k w[i, 0, j]`` are taken
    once and then scaled by L's three channels, a third of the per-ray work of the general
    loop. The same values up to rounding (L_ch sum_j w_j against sum_j w_j L_ch)."""
    n, C, k = w.shape
    nb = con.shape[1]
    g = blocks.shape[1] if nb else 0
    x = np.zeros(k, np.float64)             # the receiver's k w[i, 0, j] (0 elsewhere)
    S = np.zeros(C, np.float64)             # its weight sums
    L0, L1, L2 = np.float64(L[0, 0]), np.float64(L[0, 1]), np.float64(L[0, 2])
    r = 0
    m = rays.shape[0]
    while r < m:
        i = rays[r] // k
        base = i * k
        end = base + k
        r0 = r
        while r < m and rays[r] < end:
            j = rays[r] - base
            for c in range(C):
                S[c] += np.float64(w[i, c, j])
            x[j] = np.float64(w[i, 0, j]) * k
            r += 1
        for c in range(C):
            out[i, c, 0] += S[c] * L0
            out[i, c, 1] += S[c] * L1
            out[i, c, 2] += S[c] * L2
            S[c] = 0.0
        for b in range(nb):
            sb = 0.0
            for t in range(g):
                sb += signs[t] * x[blocks[b, t]]
            con[i, b, 0] += np.float32(sb * L0)
            con[i, b, 1] += np.float32(sb * L1)
            con[i, b, 2] += np.float32(sb * L2)
        for q in range(r0, r):                # clear what this receiver set
            x[rays[q] - base] = 0.0


@kernel(inline="always")
def _add_contrasts(x, blocks, signs, con, i, rays, r0, r1, base):
    """Add receiver i's block contrasts of its per-ray estimates x (k, 3) to con[i], then
    zero the rows of x its rays ``rays[r0:r1]`` set (``dense_terms``' per-receiver tail)."""
    nb = con.shape[1]
    g = blocks.shape[1] if nb else 0
    for b in range(nb):
        for ch in range(3):
            s = 0.0
            for t in range(g):
                s += signs[t] * x[blocks[b, t], ch]
            con[i, b, ch] += np.float32(s)
    for q in range(r0, r1):
        j = rays[q] - base
        x[j, 0], x[j, 1], x[j, 2] = 0.0, 0.0, 0.0


@kernel
def _dense_terms_l1(w, rays, L, blocks, signs, out, con):
    """``dense_terms`` for L1 SH (C = 5 channels): the receiver's 15 sums held in scalars,
    which the compiler keeps in registers (the general loop's (C, 3) array went through
    memory: 12.5 ns per emissive ray on the furnace). The same operations in the same order
    as the general loop, so the same bits."""
    n, C, k = w.shape
    m = rays.shape[0]
    x = np.zeros((k, 3), np.float64)
    r = 0
    while r < m:
        i = rays[r] // k
        base = i * k
        end = base + k
        r0 = r
        s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = 0.0
        s30 = s31 = s32 = s40 = s41 = s42 = 0.0
        while r < m and rays[r] < end:
            j = rays[r] - base
            L0, L1, L2 = np.float64(L[r, 0]), np.float64(L[r, 1]), np.float64(L[r, 2])
            w0 = np.float64(w[i, 0, j])
            w1 = np.float64(w[i, 1, j])
            w2 = np.float64(w[i, 2, j])
            w3 = np.float64(w[i, 3, j])
            w4 = np.float64(w[i, 4, j])
            s00 += w0 * L0
            s01 += w0 * L1
            s02 += w0 * L2
            s10 += w1 * L0
            s11 += w1 * L1
            s12 += w1 * L2
            s20 += w2 * L0
            s21 += w2 * L1
            s22 += w2 * L2
            s30 += w3 * L0
            s31 += w3 * L1
            s32 += w3 * L2
            s40 += w4 * L0
            s41 += w4 * L1
            s42 += w4 * L2
            wk = w0 * k
            x[j, 0], x[j, 1], x[j, 2] = wk * L0, wk * L1, wk * L2
            r += 1
        out[i, 0, 0] += s00
        out[i, 0, 1] += s01
        out[i, 0, 2] += s02
        out[i, 1, 0] += s10
        out[i, 1, 1] += s11
        out[i, 1, 2] += s12
        out[i, 2, 0] += s20
        out[i, 2, 1] += s21
        out[i, 2, 2] += s22
        out[i, 3, 0] += s30
        out[i, 3, 1] += s31
        out[i, 3, 2] += s32
        out[i, 4, 0] += s40
        out[i, 4, 1] += s41
        out[i, 4, 2] += s42
        _add_contrasts(x, blocks, signs, con, i, rays, r0, r, base)


@kernel
def dense_terms(w, rays, L, blocks, signs, out, con):
    """Add the gather rays' dense radiance terms (emission at hits, sky at misses) to receivers.

    w : (n, C, k) float32 per-ray operator weights (``gather_rays``); rays : (m,) int64 flat
    ray indices (receiver * k + ray) that carry radiance, ascending; L : (m, 3) float32 their
    radiance, or (1, 3): the same radiance for all of them (an untextured sky; summed by
    ``sky_terms_constant``). blocks : (n_blocks, g) int64 and signs (g,) float64 from
    ``error.contrast_plan(k)``. Adds ``sum_j w[i, c, j] L_j`` to out (n, C, 3) float64 and the
    block contrasts of ``k w[i, 0, j] L_j`` (the per-ray irradiance estimates) to con
    (n, n_blocks, 3) float32 (skipped when con has no blocks).
    """
    n, C, k = w.shape
    m = rays.shape[0]
    if L.shape[0] == 1 and m != 1:
        sky_terms_constant(w, rays, L, blocks, signs, out, con)
        return
    if C == 5:
        _dense_terms_l1(w, rays, L, blocks, signs, out, con)
        return
    x = np.zeros((k, 3), np.float64)        # the receiver's per-ray estimates (0 elsewhere)
    loc = np.zeros((C, 3), np.float64)      # its sums, added to out once
    r = 0
    while r < m:
        i = rays[r] // k
        base = i * k
        end = base + k
        r0 = r
        while r < m and rays[r] < end:
            j = rays[r] - base
            L0, L1, L2 = np.float64(L[r, 0]), np.float64(L[r, 1]), np.float64(L[r, 2])
            for c in range(C):
                wc = np.float64(w[i, c, j])
                loc[c, 0] += wc * L0
                loc[c, 1] += wc * L1
                loc[c, 2] += wc * L2
            wk = np.float64(w[i, 0, j]) * k
            x[j, 0], x[j, 1], x[j, 2] = wk * L0, wk * L1, wk * L2
            r += 1
        for c in range(C):
            for ch in range(3):
                out[i, c, ch] += loc[c, ch]
                loc[c, ch] = 0.0
        _add_contrasts(x, blocks, signs, con, i, rays, r0, r, base)


@kernel
def gather_trace(scene, gid, root, first, grid_a, grid_b, u_given, nrm, gnm, org_pos, tilted, f, sh_order, w,
                 ftab, itab, flat, radius, fill, cols, tw, status, tri_s, miss, miss_dirs, sub,
                 sky_L, blocks, signs, sky_acc, sky_con):
    """``gather_rays``, the Embree trace (``embree.intersect_rays``), ``front_hits`` and
    ``footprints`` of a chunk, run sub-batch by sub-batch (about ``sub`` rays, whole receivers)
    so that the rays and hits between them stay in the caches instead of going through
    memory. Arguments as those kernels (scene, gid as ``intersect_rays``; cols, tw, status,
    tri_s (n * k,) the chunk's outputs); miss (n * k,) int64 and miss_dirs (n * k, 3) float32:
    the escaped rays (ascending) and their directions, or both of size 0 (not wanted).
    A constant sky, sky_L (1, 3) float32 (else (0, 3)), is summed here, per sub-batch while its
    weights are in cache: ``sky_terms_constant(w, escaped rays, sky_L, blocks, signs, sky_acc,
    sky_con)`` with sky_acc (n, C, 3) float64 and sky_con (n, n_blocks, 3) float32. Returns
    (kept, hits, front hits, n_miss); every output is what the separate kernels give (they
    are the ones called here; the sums are per receiver, so sub-batches change no bit).

    (The kernels are called per sub-batch, not inlined per ray: a per-ray call of a helper
    that takes arrays pays numba's reference counting on each of them, which measured 3x
    slower for the footprint.)
    """
    n = nrm.shape[0]
    k = w.shape[2]
    B = max(1, sub // max(k, 1))
    m = B * k
    dirs = np.empty((m, 3), np.float32)
    org = np.empty((m, 3), np.float32)
    tfar = np.empty(m, np.float32)
    ht = np.empty(m, np.int64)
    hu = np.empty(m, np.float32)
    hv = np.empty(m, np.float32)
    htt = np.empty(m, np.float32)
    hng = np.empty((m, 3), np.float32)
    lmiss = np.empty(m, np.int64)
    lhc = u_given.shape[0] > 0
    kept = 0
    n_hit = 0
    n_front = 0
    n_miss = 0
    for i0 in range(0, n, B):
        i1 = min(n, i0 + B)
        mm = (i1 - i0) * k
        a = i0 * k
        ug = u_given[i0:i1] if lhc else u_given
        kept += gather_rays(root, first + i0, grid_a, grid_b, ug, nrm[i0:i1], gnm[i0:i1], org_pos[i0:i1],
                            tilted[i0:i1], f, sh_order, dirs[:mm], org[:mm], tfar[:mm], w[i0:i1])
        intersect_rays(scene, org[:mm], dirs[:mm], tfar[:mm], 1, gid, ht[:mm], hu[:mm], hv[:mm], htt[:mm],
                       hng[:mm])
        nh, nf, nm = front_hits(ht[:mm], dirs[:mm], hng[:mm], tfar[:mm], tri_s[a:a + mm], lmiss[:mm])
        footprints(tri_s[a:a + mm], hu[:mm], hv[:mm], ftab, itab, flat, radius, fill, cols[a:a + mm],
                   tw[a:a + mm], status[a:a + mm])
        if sky_L.shape[0] == 1 and nm:
            sky_terms_constant(w[i0:i1], lmiss[:nm], sky_L, blocks, signs, sky_acc[i0:i1], sky_con[i0:i1])
        if miss.shape[0]:
            for x in range(nm):
                r = lmiss[x]
                miss[n_miss + x] = a + r
                miss_dirs[n_miss + x, 0] = dirs[r, 0]
                miss_dirs[n_miss + x, 1] = dirs[r, 1]
                miss_dirs[n_miss + x, 2] = dirs[r, 2]
        n_hit += nh
        n_front += nf
        n_miss += nm
    return kept, n_hit, n_front, n_miss
