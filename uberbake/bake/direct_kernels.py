"""Compiled shadow-ray kernels of ``direct.direct_light`` (numba, ``uberbake.jit``).

One receiver chunk of one light is two compiled passes around one Embree call:

1. ``emit_<shape>``: for every (receiver, sample) of the chunk, the light sample
   (direction ``wi`` toward the light, sample point or infinite distance, radiance
   along ``-wi`` with ShapingAPI, solid-angle pdf, validity), the horizon test and
   the ray set-up. Active samples are written compacted, receiver-major, straight
   into the float32 origin / direction / tfar arrays that ``RayTracer.occluded``
   takes, with the per-ray float64 data the second pass needs.
2. ``accumulate``: for the unblocked rays, E (cos+ L / (pdf k)), the SH projection
   (order 0, 1, 2; the coefficient order of ``direct.sh_basis``) and the
   stratification variance of E (``error.strata_variance`` over the same 2 x 2
   block contrasts of ``error.contrast_plan``).

The arithmetic is that of the numpy samplers it replaced (tests/test_direct.py keeps
them as the reference), so results agree to rounding. The samples of a receiver sit on
``sampling.stratified_2d``'s grid; the kernels compute the jitter themselves
(``jit.uniform``: SplitMix64 of the light's stream root, counted by receiver, sample and
dimension; ``_uv``), so results depend neither on the chunking nor on the thread count, and
no thread waits for random numbers drawn in the caller. Sample counts with no near-square
grid use Latin-hypercube uniforms the caller draws.

Common arguments (``n`` receivers of the call, ``m`` of the chunk, ``k`` samples):
points, normals, origins (n, 3) float64; probe (n,) bool; sel (m,) int64 receiver
indices; u (m, k, 2) float64 uniforms when ga = 0, else (0, k, 2) (only its k is read);
root uint64 the light's stream; ga, gb the grid (0, 0: u holds the uniforms); lp (float64) the shape's parameters (layout
in ``direct._light_params``); shp (14,) float64 the radiance and shaping
``[Le0, Le1, Le2, cone?, cutoff, start, focus?, focus, tint0, tint1, tint2, ax0, ax1,
ax2]`` (``direct._shaping_params``; ax = the light's emission axis); ulp, floor: ``RayTracer.epsilon(p) = max(ulp |p|_inf,
floor)``; eps_light: the light's share of how far short of a sample a shadow ray stops
(``_eps_receiver``; 0 for distant and dome lights, whose rays are unbounded). Outputs (at least m k rows): o32, d32 (N, 3) float32, t32 (N,) float32,
ri (N,) int32 chunk receiver, si (N,) int32 sample, wi (N, 3) float64, lw (N, 3)
float64 radiance / (pdf k), cosp (N,) float64 max(cos, 0) (0 for probes). Each emit
kernel returns the number of rays written.
"""
from __future__ import annotations

import math

import numpy as np

from uberbake.embree import occluded_rays
from uberbake.jit import kernel, ray_epsilon, sincos_block, uniform

_PI = math.pi
_INV_2PI = 0.5 / math.pi
_INV_4PI = 0.25 / math.pi
_INV_PI = 1.0 / math.pi
_ONE_MINUS_EPS = float(np.nextafter(1.0, 0.0))
_TFAR_INF = float(np.finfo(np.float32).max / 4)


# -- per-sample helpers ---------------------------------------------------------------------
@kernel
def _radiance(shp, w0, w1, w2):
    """Radiance (3 floats) arriving along -w: Le * shaping factor of emission dir -w."""
    L0, L1, L2 = shp[0], shp[1], shp[2]
    has_cone = shp[3] != 0.0
    has_focus = shp[6] != 0.0
    if not has_cone and not has_focus:
        return L0, L1, L2
    c = -(w0 * shp[11] + w1 * shp[12] + w2 * shp[13])
    if c < -1.0:
        c = -1.0
    elif c > 1.0:
        c = 1.0
    f0 = 1.0
    f1 = 1.0
    f2 = 1.0
    if has_cone:
        cutoff, start = shp[4], shp[5]
        theta = math.acos(c)
        f = 1.0
        if cutoff - start > 0.0:
            x = (theta - start) / (cutoff - start)
            if x < 0.0:
                x = 0.0
            elif x > 1.0:
                x = 1.0
            f = 1.0 - x * x * (3.0 - 2.0 * x)
        if theta > cutoff:
            f = 0.0
        f0 = f
        f1 = f
        f2 = f
    if has_focus:
        ff = abs(c) ** shp[7]
        f0 = f0 * (shp[8] + (1.0 - shp[8]) * ff)
        f1 = f1 * (shp[9] + (1.0 - shp[9]) * ff)
        f2 = f2 * (shp[10] + (1.0 - shp[10]) * ff)
    return L0 * f0, L1 * f1, L2 * f2


@kernel
def _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, has_x, dist, eps_r,
          ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp):
    """Write sample (r, s) as ray c if it is active; return the next free row. has_x: the
    sample is a point at distance dist from the receiver and the ray stops eps_r short of it
    (``_eps_receiver``); else the ray is unbounded."""
    cos = w0 * nx + w1 * ny + w2 * nz
    if not pdf > 0.0:
        return c
    if not (pr or cos > 0.0):
        return c
    if check_L:
        if not (L0 > 0.0 or L1 > 0.0 or L2 > 0.0):
            return c
        if L0 != L0 or L1 != L1 or L2 != L2:
            return c
    o32[c, 0] = ox
    o32[c, 1] = oy
    o32[c, 2] = oz
    d32[c, 0] = w0
    d32[c, 1] = w1
    d32[c, 2] = w2
    if has_x:
        tf = dist - eps_r
        t32[c] = tf if tf > 0.0 else 0.0
    else:
        t32[c] = _TFAR_INF
    ri[c] = r
    si[c] = s
    wi[c, 0] = w0
    wi[c, 1] = w1
    wi[c, 2] = w2
    wgt = 1.0 / (pdf * k)
    lw[c, 0] = L0 * wgt
    lw[c, 1] = L1 * wgt
    lw[c, 2] = L2 * wgt
    cosp[c] = 0.0 if pr else (cos if cos > 0.0 else 0.0)
    return c + 1


@kernel
def _eps_receiver(px, py, pz, ox, oy, oz, ulp, floor, eps_light):
    """How far short of a light sample a shadow ray from origin o (receiver p moved off its
    surface) stops: the light's share eps_light (2 ``RayTracer.epsilon`` of the largest
    coordinate of the light's bounding sphere), the origin's ``epsilon(o)``, and |o - p|, so
    that ``|x - p| - eps_r <= |x - o| - (2 epsilon(x) + epsilon(o))`` for every sample x:
    the ray ends where the per-sample rule would end it, or a hair sooner, and the kernels
    save a square root and the magnitudes per sample."""
    eo = ulp * max(max(abs(ox), abs(oy)), abs(oz))
    if not eo >= floor:
        eo = floor
    d0, d1, d2 = ox - px, oy - py, oz - pz
    return eps_light + eo + math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@kernel
def _faces(w0, w1, w2, nx, ny, nz, pr):
    """Is direction w above the receiver's horizon (always, for a probe)? (``_push``'s test,
    done early so that samples below the horizon skip the rest of their set-up.)"""
    return pr or w0 * nx + w1 * ny + w2 * nz > 0.0


@kernel
def _frame(x, y, z):
    """``sampling.frame_from_normal`` of one unit vector: t, b (3 floats each)."""
    sign = 1.0 if z >= 0.0 else -1.0
    a = -1.0 / (sign + z)
    b_ = x * y * a
    return (1.0 + sign * x * x * a, sign * b_, -sign * x), (b_, sign + y * y * a, -y)


@kernel
def _to_solid(px, py, pz, x0, x1, x2, n0, n1, n2, area_pdf):
    """``_area_to_solid`` for one sample: wi (3), dist, pdf, ok."""
    d0, d1, d2 = x0 - px, x1 - py, x2 - pz
    dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    q = dist if dist > 0.0 else 1.0
    w0, w1, w2 = d0 / q, d1 / q, d2 / q
    cos_l = -(w0 * n0 + w1 * n1 + w2 * n2)
    ok = cos_l > 1e-12 and dist > 0.0
    pdf = area_pdf * dist * dist / cos_l if ok else 0.0
    return w0, w1, w2, dist, pdf, ok


# -- spherical rectangles (Urena et al. 2013, after pbrt-v4; as direct._spherical_rect) -------
@kernel
def _unit3(a0, a1, a2):
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    q = n if n > 0.0 else 1.0
    return a0 / q, a1 / q, a2 / q


@kernel
def _cross_unit(a0, a1, a2, b0, b1, b2):
    return _unit3(a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


@kernel
def _angle(a0, a1, a2, b0, b1, b2):
    """Robust angle between unit vectors a, b."""
    dot = a0 * b0 + a1 * b1 + a2 * b2
    if dot < 0.0:
        s0, s1, s2 = a0 + b0, a1 + b1, a2 + b2
        h = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) / 2.0
        return _PI - 2.0 * math.asin(min(max(h, 0.0), 1.0))
    s0, s1, s2 = b0 - a0, b1 - a1, b2 - a2
    h = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) / 2.0
    return 2.0 * math.asin(min(max(h, 0.0), 1.0))


@kernel
def _srect_setup(px, py, pz, lp):
    """Per-receiver set-up: (x0, x1, y0, y1, z0, flip, ga, gb, b0, b1, omega).

    lp[0:3] corner s, lp[3:6] unit rx, lp[6:9] unit ry, lp[9:12] rz, lp[12] |ex|, lp[13] |ey|.
    """
    dl0, dl1, dl2 = lp[0] - px, lp[1] - py, lp[2] - pz
    x0 = dl0 * lp[3] + dl1 * lp[4] + dl2 * lp[5]
    y0 = dl0 * lp[6] + dl1 * lp[7] + dl2 * lp[8]
    z0 = dl0 * lp[9] + dl1 * lp[10] + dl2 * lp[11]
    flip = z0 > 0.0
    if flip:
        z0 = -z0
    x1, y1 = x0 + lp[12], y0 + lp[13]
    n00, n01, n02 = _cross_unit(x0, y0, z0, x1, y0, z0)          # v00 x v10
    n10, n11, n12 = _cross_unit(x1, y0, z0, x1, y1, z0)          # v10 x v11
    n20, n21, n22 = _cross_unit(x1, y1, z0, x0, y1, z0)          # v11 x v01
    n30, n31, n32 = _cross_unit(x0, y1, z0, x0, y0, z0)          # v01 x v00
    g0 = _angle(-n00, -n01, -n02, n10, n11, n12)
    g1 = _angle(-n10, -n11, -n12, n20, n21, n22)
    g2 = _angle(-n20, -n21, -n22, n30, n31, n32)
    g3 = _angle(-n30, -n31, -n32, n00, n01, n02)
    omega = g0 + g1 + g2 + g3 - 2.0 * _PI
    return x0, x1, y0, y1, z0, flip, g0 + g1 - 2 * _PI, g2 + g3, n02, n22, omega


@kernel
def _srect_dirs(px, py, pz, nx, ny, nz, pr, lp, st, SN, CS, U1, k, W0, W1, W2, DD, OK):
    """The samples s < k of the spherical rectangle seen from receiver p (unit normal n, probe
    pr), given sincos(``_srect_au(st, u0)``) in (SN[s], CS[s]) and the second uniform U1[s]:
    unit direction (W0, W1, W2)[s] toward the sample point, its distance DD[s], and OK[s]
    (the distance is positive and the direction above the horizon, ``_faces``).

    Written so that LLVM vectorises the loop (4 samples per instruction with AVX2): the light's
    and the receiver's constants are read once before it, the outputs are 1-D arrays, and the
    branches are conditional expressions over values computed on both sides, not ``if``
    statements. As a scalar helper called per sample the same arithmetic cost ~31 ns a sample
    (cornell_box's rect light); here ~10, with the same bits (the same operations in the same
    order)."""
    x0, x1, y0, y1, z0, flip, _ga, _gb, b0, b1, _ = st
    l3, l4, l5, l6, l7, l8, l9, l10, l11 = lp[3], lp[4], lp[5], lp[6], lp[7], lp[8], lp[9], lp[10], lp[11]
    zs = -z0 if flip else z0
    top = _ONE_MINUS_EPS
    for s in range(k):
        sin_au, cos_au, u1 = SN[s], CS[s], U1[s]
        fu = (cos_au * b0 - b1) / (sin_au if abs(sin_au) > 1e-300 else 1e-300)
        cu = math.copysign(1.0 / math.sqrt(fu * fu + b0 * b0), fu)
        cu = -top if cu < -top else (top if cu > top else cu)
        xu = -(cu * z0) / math.sqrt(max(1e-300, 1 - cu * cu))
        xu = x0 if xu < x0 else (x1 if xu > x1 else xu)
        dd = math.sqrt(xu * xu + z0 * z0)
        h0 = y0 / math.sqrt(dd * dd + y0 * y0)
        h1 = y1 / math.sqrt(dd * dd + y1 * y1)
        hv = h0 + u1 * (h1 - h0)
        hv2 = hv * hv
        yq = hv * dd / math.sqrt(max(1e-300, 1 - hv2))
        yv = yq if hv2 < 1 - 1e-12 else y1
        d0 = (px + xu * l3 + yv * l6 + zs * l9) - px        # the sample point less p
        d1 = (py + xu * l4 + yv * l7 + zs * l10) - py
        d2 = (pz + xu * l5 + yv * l8 + zs * l11) - pz
        dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        q = dist if dist > 0.0 else 1.0
        w0, w1, w2 = d0 / q, d1 / q, d2 / q
        W0[s], W1[s], W2[s], DD[s] = w0, w1, w2, dist
        OK[s] = (dist > 0.0) & (pr | (w0 * nx + w1 * ny + w2 * nz > 0.0))


@kernel
def _srect_au(st, u0):
    """The spherical rectangle's azimuth-like angle for uniform u0 (its sincos is taken in a
    receiver's vectorised pre-pass, ``jit.sincos_block``)."""
    return u0 * st[6] + (u0 - 1) * st[7]


@kernel
def _uv(u, root, g, k, r, s, ga, gb, ix, iy):
    """Uniforms of sample s of receiver g (row r of the chunk): with a ga x gb grid
    (``sampling.stratified_2d``'s cells, (ix, iy) = (s // gb, s % gb)) the jitter in cell
    (ix, iy) is ``uniform(root, (g k + s) 2 + d)`` for dimension d, computed here; with
    ga = 0, u[r, s] itself (Latin hypercube, drawn by the caller). The caller steps (ix, iy)
    with ``_next_cell`` (no integer division)."""
    if ga == 0:
        return u[r, s, 0], u[r, s, 1]
    c = (g * k + s) * 2
    u0 = (ix + uniform(root, c)) / ga
    u1 = (iy + uniform(root, c + 1)) / gb
    return min(u0, _ONE_MINUS_EPS), min(u1, _ONE_MINUS_EPS)


@kernel
def _next_cell(ix, iy, gb):
    iy += 1
    if iy == gb:
        return ix + 1, 0
    return ix, iy


@kernel
def _azimuth_block(u, root, g, k, r, ga, gb, U0, PHI, SN, CS):
    """The pre-pass of the cone and hemisphere samplers for receiver g (row r): U0[s] = sample
    s's first uniform, (SN[s], CS[s]) = sincos(2 pi u1) of its second (PHI scratch), the
    sines and cosines in a vectorised loop of their own (``jit.sincos_block``)."""
    ix, iy = 0, 0
    for s in range(k):
        U0[s], u1 = _uv(u, root, g, k, r, s, ga, gb, ix, iy)
        ix, iy = _next_cell(ix, iy, gb)
        PHI[s] = 2.0 * _PI * u1
    sincos_block(PHI, k, SN, CS)


@kernel
def strata_u(root, sel, k, ga, gb, out):
    """out (m, k, 2) float64: the grid uniforms ``_uv`` gives receivers sel (m,) with k
    samples on a ga x gb grid (for samplers outside these kernels: textured domes)."""
    for r in range(sel.shape[0]):
        for s in range(k):
            out[r, s, 0], out[r, s, 1] = _uv(out, root, sel[r], k, r, s, ga, gb, s // gb, s % gb)


# -- emit kernels ----------------------------------------------------------------------------
@kernel
def emit_rect(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
              o32, d32, t32, ri, si, wi, lw, cosp):
    """Rect light. lp: [s(3), rx(3), ry(3), rz(3), |ex|, |ey|, ex(3), ey(3), n_emit(3), o(3),
    1/area, ortho, min_omega] (29)."""
    m, k = sel.shape[0], u.shape[1]
    check_L = shp[3] != 0.0 or shp[6] != 0.0
    U0, U1, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    W0, W1, W2, DD, OK = np.empty(k), np.empty(k), np.empty(k), np.empty(k), np.empty(k, np.bool_)
    c = 0
    for r in range(m):
        g = sel[r]
        px, py, pz = points[g, 0], points[g, 1], points[g, 2]
        if not ((px - lp[23]) * lp[20] + (py - lp[24]) * lp[21] + (pz - lp[25]) * lp[22] > 0.0):
            continue                                   # behind the emitting face
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        eps_r = _eps_receiver(px, py, pz, ox, oy, oz, ulp, floor, eps_light)
        spherical = False
        st = _srect_setup(px, py, pz, lp)
        if lp[27] != 0.0:
            spherical = st[10] > lp[28]
        pdf_s = 1.0 / st[10] if st[10] > 0.0 else 0.0
        ix, iy = 0, 0
        for s in range(k):
            U0[s], U1[s] = _uv(u, root, g, k, r, s, ga, gb, ix, iy)
            ix, iy = _next_cell(ix, iy, gb)
            PHI[s] = _srect_au(st, U0[s])
        if spherical:                      # the samples' directions first, in vectorised loops
            sincos_block(PHI, k, SN, CS)
            _srect_dirs(px, py, pz, nx, ny, nz, pr, lp, st, SN, CS, U1, k, W0, W1, W2, DD, OK)
        for s in range(k):
            u0, u1 = U0[s], U1[s]
            if spherical:
                if not OK[s]:
                    continue
                w0, w1, w2, dd = W0[s], W1[s], W2[s], DD[s]
                pdf = pdf_s
            else:
                a, b = u0, u1
                x0 = lp[0] + a * lp[14] + b * lp[17]
                x1 = lp[1] + a * lp[15] + b * lp[18]
                x2 = lp[2] + a * lp[16] + b * lp[19]
                w0, w1, w2, dd, pdf, ok = _to_solid(px, py, pz, x0, x1, x2, lp[20], lp[21], lp[22], lp[26])
                if not ok:
                    continue
            if check_L:
                L0, L1, L2 = _radiance(shp, w0, w1, w2)
            else:
                L0, L1, L2 = shp[0], shp[1], shp[2]
            c = _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, True, dd, eps_r,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_disk(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
              o32, d32, t32, ri, si, wi, lw, cosp):
    """Disk light. lp: [o(3), m3[0] (3), m3[1] (3), n_emit(3), 1/area, radius] (14)."""
    m, k = sel.shape[0], u.shape[1]
    check_L = shp[3] != 0.0 or shp[6] != 0.0
    RAD, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    c = 0
    for r in range(m):
        g = sel[r]
        px, py, pz = points[g, 0], points[g, 1], points[g, 2]
        if not ((px - lp[0]) * lp[9] + (py - lp[1]) * lp[10] + (pz - lp[2]) * lp[11] > 0.0):
            continue
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        eps_r = _eps_receiver(px, py, pz, ox, oy, oz, ulp, floor, eps_light)
        ix, iy = 0, 0
        for s in range(k):
            u0, u1 = _uv(u, root, g, k, r, s, ga, gb, ix, iy)
            ix, iy = _next_cell(ix, iy, gb)
            a = 2.0 * u0 - 1.0                  # concentric map (Shirley-Chiu)
            b = 2.0 * u1 - 1.0
            if abs(a) > abs(b):
                RAD[s] = a
                PHI[s] = (_PI / 4.0) * (b / a)
            else:
                RAD[s] = b
                PHI[s] = _PI / 2.0 - (_PI / 4.0) * (a / b) if b != 0.0 else 0.0
        sincos_block(PHI, k, SN, CS)
        for s in range(k):
            rad, sn, cs = RAD[s], SN[s], CS[s]
            qx = rad * cs * lp[13]
            qy = rad * sn * lp[13]
            x0 = lp[0] + qx * lp[3] + qy * lp[6]
            x1 = lp[1] + qx * lp[4] + qy * lp[7]
            x2 = lp[2] + qx * lp[5] + qy * lp[8]
            w0, w1, w2, dd, pdf, ok = _to_solid(px, py, pz, x0, x1, x2, lp[9], lp[10], lp[11], lp[12])
            if not (ok and _faces(w0, w1, w2, nx, ny, nz, pr)):
                continue
            if check_L:
                L0, L1, L2 = _radiance(shp, w0, w1, w2)
            else:
                L0, L1, L2 = shp[0], shp[1], shp[2]
            c = _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, True, dd, eps_r,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_sphere(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
                o32, d32, t32, ri, si, wi, lw, cosp):
    """Sphere light, uniform cone of the subtended solid angle. lp: [c(3), R] (4)."""
    m, k = sel.shape[0], u.shape[1]
    check_L = shp[3] != 0.0 or shp[6] != 0.0
    R = lp[3]
    U0, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    W, DIST, FACE = np.empty((k, 3)), np.empty(k), np.empty(k, np.bool_)
    c = 0
    for r in range(m):
        g = sel[r]
        px, py, pz = points[g, 0], points[g, 1], points[g, 2]
        dc0, dc1, dc2 = lp[0] - px, lp[1] - py, lp[2] - pz
        d = math.sqrt(dc0 * dc0 + dc1 * dc1 + dc2 * dc2)
        if not d > R * (1.0 + 1e-9):
            continue                                     # inside: it emits outward only
        a0, a1, a2 = dc0 / d, dc1 / d, dc2 / d
        sin2 = (R / d) ** 2
        cos_max = math.sqrt(max(0.0, 1.0 - sin2))
        omc = sin2 / (1.0 + cos_max)
        omc = min(max(omc, 0.0), 2.0)
        if not omc > 0.0:
            continue                                     # a delta: pdf inf, not a valid sample
        pdf = _INV_2PI / omc
        (t0, t1, t2), (b0, b1, b2) = _frame(a0, a1, a2)
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        eps_r = _eps_receiver(px, py, pz, ox, oy, oz, ulp, floor, eps_light)
        _azimuth_block(u, root, g, k, r, ga, gb, U0, PHI, SN, CS)
        for s in range(k):                 # the samples' directions and distances first
            tt = U0[s] * omc
            cos_t = 1.0 - tt
            rr = math.sqrt(max(0.0, tt * (2.0 - tt)))
            lx = rr * CS[s]
            ly = rr * SN[s]
            w0 = lx * t0 + ly * b0 + cos_t * a0
            w1 = lx * t1 + ly * b1 + cos_t * a1
            w2 = lx * t2 + ly * b2 + cos_t * a2
            FACE[s] = _faces(w0, w1, w2, nx, ny, nz, pr)
            sin2_t = lx ** 2 + ly ** 2
            dist = d * cos_t - math.sqrt(max(0.0, R * R - (d * d) * sin2_t))
            W[s, 0], W[s, 1], W[s, 2], DIST[s] = w0, w1, w2, max(dist, 0.0)
        for s in range(k):
            if not FACE[s]:
                continue
            w0, w1, w2, dist = W[s, 0], W[s, 1], W[s, 2], DIST[s]
            if check_L:
                L0, L1, L2 = _radiance(shp, w0, w1, w2)
            else:
                L0, L1, L2 = shp[0], shp[1], shp[2]
            c = _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, True, dist, eps_r,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_cylinder(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
                  o32, d32, t32, ri, si, wi, lw, cosp):
    """Cylinder light (area sampled over the part of the side that faces the receiver).
    lp: [o(3), m3 rows (9), a1(3), a2(3), a1.a1, a1.a2, a2.a2, c02.c02, c02.c01, c01.c01, r,
    length, 2 pi r length] (27), a = inv(m3).T.

    In the light's local frame the side is (x, r cos phi, r sin phi) with outward normal
    (0, cos phi, sin phi), and a receiver at local (qx, q1, q2) = (D cos phi0, D sin phi0)
    across the axis sees exactly the points with D cos(phi - phi0) > r, whatever x is: the arc
    |phi - phi0| < acos(r / D). An affine map keeps which side of a tangent plane a point is
    on, so this holds through any scale or shear in m3. Sampling phi over that arc alone
    (density 1 / (2 acos(r / D)) instead of 1 / (2 pi)) wastes no sample on the back of the
    light (half of them, before) and lowers the variance; receivers with D <= r (inside the
    tube's cross-section) see no emitting point.
    """
    m, k = sel.shape[0], u.shape[1]
    check_L = shp[3] != 0.0 or shp[6] != 0.0
    r_, ln, jac0 = lp[24], lp[25], lp[26]
    U0, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    W, DIST, PDF = np.empty((k, 3)), np.empty(k), np.empty(k)
    c = 0
    for r in range(m):
        g = sel[r]
        px, py, pz = points[g, 0], points[g, 1], points[g, 2]
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        eps_r = _eps_receiver(px, py, pz, ox, oy, oz, ulp, floor, eps_light)
        e0, e1, e2 = px - lp[0], py - lp[1], pz - lp[2]
        q1 = e0 * lp[12] + e1 * lp[13] + e2 * lp[14]         # local coordinates across the axis
        q2 = e0 * lp[15] + e1 * lp[16] + e2 * lp[17]
        dq = math.sqrt(q1 * q1 + q2 * q2)
        if not dq > r_ * (1.0 + 1e-9):
            continue                                     # inside the tube: no side point faces it
        half = math.acos(r_ / dq)                        # the visible arc is phi0 +- half
        phi0 = math.atan2(q2, q1)
        arc_jac0 = jac0 * (half / _PI)                   # 2 pi r ln over the arc's share of 2 pi
        ix, iy = 0, 0
        for s in range(k):
            U0[s], u1 = _uv(u, root, g, k, r, s, ga, gb, ix, iy)
            ix, iy = _next_cell(ix, iy, gb)
            PHI[s] = phi0 + half * (2.0 * u1 - 1.0)
        sincos_block(PHI, k, SN, CS)
        for s in range(k):                 # the samples' geometry in a loop of its own (PDF 0: none)
            xl = (U0[s] - 0.5) * ln
            sp, cp = SN[s], CS[s]
            rc, rs = r_ * cp, r_ * sp
            x0 = lp[0] + xl * lp[3] + rc * lp[6] + rs * lp[9]
            x1 = lp[1] + xl * lp[4] + rc * lp[7] + rs * lp[10]
            x2 = lp[2] + xl * lp[5] + rc * lp[8] + rs * lp[11]
            d0, d1, d2 = x0 - px, x1 - py, x2 - pz           # _to_solid, split at the horizon test
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            q = dist if dist > 0.0 else 1.0
            w0, w1, w2 = d0 / q, d1 / q, d2 / q
            nn = math.sqrt(max(cp * cp * lp[18] + 2.0 * cp * sp * lp[19] + sp * sp * lp[20], 0.0))
            inv_nn = 1.0 / (nn if nn > 0 else 1.0)
            n0 = (cp * lp[12] + sp * lp[15]) * inv_nn
            n1 = (cp * lp[13] + sp * lp[16]) * inv_nn
            n2 = (cp * lp[14] + sp * lp[17]) * inv_nn
            cos_l = -(w0 * n0 + w1 * n1 + w2 * n2)
            jac2 = cp * cp * lp[21] - 2.0 * cp * sp * lp[22] + sp * sp * lp[23]
            jac = arc_jac0 * math.sqrt(max(jac2, 0.0))
            area_pdf = 1.0 / jac if jac > 0 else 0.0
            ok = dist > 0.0 and _faces(w0, w1, w2, nx, ny, nz, pr) and cos_l > 1e-12
            PDF[s] = area_pdf * dist * dist / cos_l if ok else 0.0
            W[s, 0], W[s, 1], W[s, 2], DIST[s] = w0, w1, w2, dist
        for s in range(k):
            pdf = PDF[s]
            if not pdf > 0.0:
                continue
            w0, w1, w2 = W[s, 0], W[s, 1], W[s, 2]
            if check_L:
                L0, L1, L2 = _radiance(shp, w0, w1, w2)
            else:
                L0, L1, L2 = shp[0], shp[1], shp[2]
            c = _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, True, DIST[s], eps_r,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_distant(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
                 o32, d32, t32, ri, si, wi, lw, cosp):
    """Distant light: uniform cone around the unit axis toward the light (a delta when
    1 - cos = 0: the axis, pdf 1). lp: [axis(3), 1 - cos(half angle)] (4)."""
    m, k = sel.shape[0], u.shape[1]
    check_L = shp[3] != 0.0 or shp[6] != 0.0
    a0, a1, a2, omc = lp[0], lp[1], lp[2], lp[3]
    (t0, t1, t2), (b0, b1, b2) = _frame(a0, a1, a2)
    omc = min(max(omc, 0.0), 2.0)
    delta = not omc > 0.0
    pdf = 1.0 if delta else _INV_2PI / omc
    # a receiver whose normal is more than 90 degrees + the half angle from the axis has the
    # whole cone below its horizon: every sample would fail _push's cos > 0 (the margin covers
    # the rounding of the sampled directions), so it is skipped before sampling
    away = -math.sqrt(omc * (2.0 - omc)) - 1e-6 if omc < 1.0 else -2.0
    U0, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    c = 0
    for r in range(m):
        g = sel[r]
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        if not pr and a0 * nx + a1 * ny + a2 * nz < away:
            continue
        if not delta:
            _azimuth_block(u, root, g, k, r, ga, gb, U0, PHI, SN, CS)
        for s in range(k):
            if delta:
                w0, w1, w2 = a0, a1, a2
            else:
                tt = U0[s] * omc
                z = 1.0 - tt
                rr = math.sqrt(max(0.0, tt * (2.0 - tt)))
                lx, ly = rr * CS[s], rr * SN[s]
                w0 = lx * t0 + ly * b0 + z * a0
                w1 = lx * t1 + ly * b1 + z * a1
                w2 = lx * t2 + ly * b2 + z * a2
            if check_L:
                L0, L1, L2 = _radiance(shp, w0, w1, w2)
            else:
                L0, L1, L2 = shp[0], shp[1], shp[2]
            c = _push(c, r, s, w0, w1, w2, pdf, L0, L1, L2, check_L, False, 0.0, 0.0,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_dome(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
              o32, d32, t32, ri, si, wi, lw, cosp):
    """Constant dome: the defensive cosine / uniform hemisphere mixture around the normal
    (``sampling.mixture_hemisphere``), the uniform sphere for probes. lp: [cosine fraction]."""
    m, k = sel.shape[0], u.shape[1]
    f = min(max(lp[0], 0.0), 1.0)
    U0, PHI, SN, CS = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    c = 0
    for r in range(m):
        g = sel[r]
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        ax, ay, az = (0.0, 0.0, 1.0) if pr else (nx, ny, nz)
        (t0, t1, t2), (b0, b1, b2) = _frame(ax, ay, az)
        _azimuth_block(u, root, g, k, r, ga, gb, U0, PHI, SN, CS)
        for s in range(k):
            u0 = U0[s]
            if pr:
                z = 1.0 - 2.0 * u0
                rr = math.sqrt(max(0.0, 1.0 - z * z))
            else:
                if u0 < f:
                    ua = min(u0 / max(f, 1e-300), _ONE_MINUS_EPS)
                    rr = math.sqrt(ua)
                    z = math.sqrt(max(0.0, 1.0 - ua))
                else:
                    ua = min((u0 - f) / max(1.0 - f, 1e-300), _ONE_MINUS_EPS)
                    z = ua
                    rr = math.sqrt(max(0.0, 1.0 - z * z))
            lx, ly = rr * CS[s], rr * SN[s]
            w0 = lx * t0 + ly * b0 + z * ax
            w1 = lx * t1 + ly * b1 + z * ay
            w2 = lx * t2 + ly * b2 + z * az
            if pr:
                pdf = _INV_4PI
            else:
                cw = w0 * ax + w1 * ay + w2 * az
                pdf = f * cw * _INV_PI + (1.0 - f) * _INV_2PI if cw > 0.0 else 0.0
            c = _push(c, r, s, w0, w1, w2, pdf, shp[0], shp[1], shp[2], False, False, 0.0, 0.0,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


@kernel
def emit_given(normals, probe, origins, sel, w_in, L_in, pdf_in, valid_in,
               o32, d32, t32, ri, si, wi, lw, cosp):
    """Samples computed elsewhere (textured domes: numpy importance sampling), infinitely far:
    w_in (m, k, 3) unit dirs, L_in (m, k, 3) radiance, pdf_in (m, k), valid_in (m, k) bool."""
    m, k = pdf_in.shape[0], pdf_in.shape[1]
    c = 0
    for r in range(m):
        g = sel[r]
        ox, oy, oz = origins[g, 0], origins[g, 1], origins[g, 2]
        nx, ny, nz = normals[g, 0], normals[g, 1], normals[g, 2]
        pr = probe[g]
        for s in range(k):
            if not valid_in[r, s]:
                continue
            c = _push(c, r, s, w_in[r, s, 0], w_in[r, s, 1], w_in[r, s, 2], pdf_in[r, s],
                      L_in[r, s, 0], L_in[r, s, 1], L_in[r, s, 2], True, False, 0.0, 0.0,
                      ox, oy, oz, nx, ny, nz, pr, k, o32, d32, t32, ri, si, wi, lw, cosp)
    return c


# -- accumulation ------------------------------------------------------------------------------
@kernel
def _finish_var(var, r, xb, k, idx, mode, norm):
    """Variance of receiver r's mean from its dense samples xb (k, 3); zeroes xb."""
    for ch in range(3):
        if k < 2:
            var[r, ch] = xb[0, ch] ** 2
            continue
        acc = 0.0
        for b in range(idx.shape[0]):
            if mode == 4:           # 2 x 2 grid block: (row contrast) of the column pair
                cb = (xb[idx[b, 0], ch] - xb[idx[b, 2], ch]) - (xb[idx[b, 1], ch] - xb[idx[b, 3], ch])
            elif mode == 5:         # Latin hypercube: consecutive 4s
                cb = (xb[idx[b, 0], ch] - xb[idx[b, 1], ch]) - (xb[idx[b, 2], ch] - xb[idx[b, 3], ch])
            else:                   # pairs
                cb = xb[idx[b, 0], ch] - xb[idx[b, 1], ch]
            acc += cb * cb
        var[r, ch] = acc / norm
    for s in range(k):
        xb[s, 0] = 0.0
        xb[s, 1] = 0.0
        xb[s, 2] = 0.0


@kernel
def accumulate(nrays, blocked, ri, si, wi, lw, cosp, k, sh_order, do_var, idx, mode, norm,
               acc, var, xb):
    """Sums of the unblocked rays into acc (m, 1 + nc, 3) [E, SH...] and var (m, 3).

    blocked (>= nrays,) bool from ``occluded``; ri, si, wi, lw, cosp as the emit kernels
    wrote them (receiver-major); do_var: compute the variance; idx (n_blocks, g) int64,
    mode (4 grid block, 5 Latin hypercube 4s, 2 pairs), norm: ``error.contrast_plan``;
    xb (k, 3) float64 zeroed scratch. acc and var must be zero on entry.
    """
    cur = -1
    for i in range(nrays):
        if blocked[i]:
            continue
        r = ri[i]
        if r != cur:
            if cur >= 0 and do_var:
                _finish_var(var, cur, xb, k, idx, mode, norm)
            cur = r
        l0, l1, l2 = lw[i, 0], lw[i, 1], lw[i, 2]
        cp = cosp[i]
        acc[r, 0, 0] += cp * l0
        acc[r, 0, 1] += cp * l1
        acc[r, 0, 2] += cp * l2
        acc[r, 1, 0] += 0.282095 * l0
        acc[r, 1, 1] += 0.282095 * l1
        acc[r, 1, 2] += 0.282095 * l2
        if sh_order >= 1:
            x, y, z = wi[i, 0], wi[i, 1], wi[i, 2]
            y1 = 0.488603 * y
            y2 = 0.488603 * z
            y3 = 0.488603 * x
            acc[r, 2, 0] += y1 * l0
            acc[r, 2, 1] += y1 * l1
            acc[r, 2, 2] += y1 * l2
            acc[r, 3, 0] += y2 * l0
            acc[r, 3, 1] += y2 * l1
            acc[r, 3, 2] += y2 * l2
            acc[r, 4, 0] += y3 * l0
            acc[r, 4, 1] += y3 * l1
            acc[r, 4, 2] += y3 * l2
            if sh_order >= 2:
                ys = (1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3.0 * z * z - 1.0),
                      1.092548 * x * z, 0.546274 * (x * x - y * y))
                for j in range(5):
                    acc[r, 5 + j, 0] += ys[j] * l0
                    acc[r, 5 + j, 1] += ys[j] * l1
                    acc[r, 5 + j, 2] += ys[j] * l2
        if do_var:
            s = si[i]
            xb[s, 0] = l0 * (cp * k)
            xb[s, 1] = l1 * (cp * k)
            xb[s, 2] = l2 * (cp * k)
    if cur >= 0 and do_var:
        _finish_var(var, cur, xb, k, idx, mode, norm)


_FAR1 = np.full(1, np.float32(_TFAR_INF), np.float32)


@kernel
def occlude_accumulate(c, o32, d32, t32, scene, has_tfar, blocked, ri, si, wi, lw, cosp, k, sh_order, do_var,
                       idx, mode, norm, acc, var, xb):
    """The c shadow rays an emit kernel wrote, through Embree (``embree.occluded_rays``; scene 0:
    nothing blocks), then ``accumulate``, in one compiled call: with the compiled Embree path a
    chunk is two calls (emit, this), with no Python between the trace and the sums. Arguments
    as those kernels; blocked (>= c,) bool scratch; has_tfar: the rays end at t32 (else they
    are unbounded). The result is that of ``RayTracer.occluded`` then ``accumulate``."""
    if scene != 0:
        if has_tfar:
            occluded_rays(scene, o32[:c], d32[:c], t32[:c], 1, blocked[:c])
        else:
            occluded_rays(scene, o32[:c], d32[:c], _FAR1, 0, blocked[:c])
    else:
        for i in range(c):
            blocked[i] = False
    accumulate(c, blocked, ri, si, wi, lw, cosp, k, sh_order, do_var, idx, mode, norm, acc, var, xb)


@kernel
def scatter_add(E, sh, E_var, sel, acc, var, do_var):
    """E[sel] += acc[:, 0]; sh[sel] += acc[:, 1:]; E_var[sel] += var (if do_var); sel unique."""
    nc = sh.shape[1]
    for r in range(sel.shape[0]):
        g = sel[r]
        for ch in range(3):
            E[g, ch] += acc[r, 0, ch]
            if do_var:
                E_var[g, ch] += var[r, ch]
        for j in range(nc):
            for ch in range(3):
                sh[g, j, ch] += acc[r, 1 + j, ch]


@kernel
def cull_bound(points, normals, probe, c, rb, lit):
    """lit &= probe | ((c - points) . normals > -rb): receivers whose hemisphere can see the
    bounding sphere (centre c (3,), radius rb) of a light."""
    for i in range(points.shape[0]):
        if lit[i] and not probe[i]:
            d = ((c[0] - points[i, 0]) * normals[i, 0] + (c[1] - points[i, 1]) * normals[i, 1]
                 + (c[2] - points[i, 2]) * normals[i, 2])
            if not d > -rb:
                lit[i] = False


@kernel
def receivers_setup(points, normals, gn, ulp, floor, probe, origins):
    """``direct_light``'s per-call receiver set-up in one pass, with numpy's arithmetic:
    probe[i] = |normals[i]| < 0.5 (a probe: rows of zeros), origins[i] = points[i] moved
    ``RayTracer.epsilon`` = max(ulp max_j |p_j|, floor) along the unit geometric normal gn[i]
    (0 for a probe, and where |gn[i]| = 0). points, normals, gn (n, 3) float64; probe (n,)
    bool; origins (n, 3) float64."""
    for i in range(points.shape[0]):
        a0, a1, a2 = normals[i, 0], normals[i, 1], normals[i, 2]
        pr = math.sqrt((a0 * a0 + a1 * a1) + a2 * a2) < 0.5
        probe[i] = pr
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        if pr:
            d0 = d1 = d2 = 0.0
        else:
            g0, g1, g2 = gn[i, 0], gn[i, 1], gn[i, 2]
            nn = math.sqrt((g0 * g0 + g1 * g1) + g2 * g2)
            q = nn if nn > 0.0 else 1.0
            d0, d1, d2 = g0 / q, g1 / q, g2 / q
        e = ray_epsilon(p0, p1, p2, ulp, floor)
        origins[i, 0] = p0 + d0 * e
        origins[i, 1] = p1 + d1 * e
        origins[i, 2] = p2 + d2 * e
