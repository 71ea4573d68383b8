"""Compiled per-triangle kernels of the mesh reader (``uberbake.usd_io.read``, docs/reader.md).

``read._Reader.mesh_batch`` reads a batch of meshes as concatenated arrays: points ``P``
(p, 3) float64, ``counts`` (F,) int64 faceVertexCounts, ``idx`` (C,) int32 faceVertexIndices
(local to each mesh), and per-mesh offsets ``poff``, ``foff``, ``coff`` (M + 1,) int64 into
them. The kernels below loop per mesh, per face, per triangle over those arrays (numba, see
``uberbake.jit``), write each output once into arrays the Python caller allocated, and do the
same floating-point operations in the same order as the numpy code they replace, so every
value is identical to the bit:

* cross product ``a x b`` of ``a = p1 - p0``, ``b = p2 - p0`` as ``np.cross``;
* squared lengths as numpy's ``einsum('ij,ij->i', v, v)`` evaluates a 3-vector:
  ``(x*x + z*z) + y*y``;
* per-face sums of triangle cross products as ``np.add.reduceat`` (the first value, plus
  numpy's pairwise sum of the rest), or sequential where the numpy reader summed sequentially;
* unit vectors ``v / |v|`` with a fallback where ``|v| <= 1e-30`` (``read._unit_rows``).

Triangle corners are stored in their final order: fan ``(v0, vk+1, vk+2)``, corners 1 and 2
swapped for ``orientation = leftHanded``, swapped again for a single placement with a
negative determinant (``neg``). Cross products are always those of the fan after the
leftHanded swap only (the object-space orientation), as the numpy reader computed them.
"""
from __future__ import annotations

import numpy as np

from uberbake.jit import kernel

__all__ = ["mesh_stats", "fan_triangulate", "face_normals", "smooth_point_normals", "corner_normals",
           "corner_gather", "flat_gather"]


@kernel
def mesh_stats(P, counts, idx, hole, poff, foff, coff, bad, lo, hi, ntri, uniform, nv, m_lo, m_hi):
    """Per-mesh geometry checks and sizes of meshes m_lo..m_hi of a batch, in one pass.

    P (p, 3) float64; counts (F,) int64; idx (C,) int32; hole (F,) bool (face is a hole);
    poff, foff, coff (M + 1,) int64. Writes, per mesh m: bad[m] (bool: a non-finite point, a
    negative count, counts not summing to the corner count or an index out of [0, n_points));
    lo[m], hi[m] (3,) float64 object-space AABB of all its points (+inf / -inf when none);
    ntri[m] int64 fan triangles of its valid faces (>= 3 vertices, not holes); uniform[m]
    (bool: has faces, all valid, all with the same count); nv[m] int64 its first face's count
    (0 when none). Returns the largest face vertex count of those meshes (int64).
    """
    big = 0
    for m in range(m_lo, m_hi):
        b = False
        l0 = l1 = l2 = np.inf
        h0 = h1 = h2 = -np.inf
        for p in range(poff[m], poff[m + 1]):
            x, y, z = P[p, 0], P[p, 1], P[p, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                b = True
            l0, l1, l2 = min(l0, x), min(l1, y), min(l2, z)
            h0, h1, h2 = max(h0, x), max(h1, y), max(h2, z)
        lo[m, 0], lo[m, 1], lo[m, 2] = l0, l1, l2
        hi[m, 0], hi[m, 1], hi[m, 2] = h0, h1, h2
        s = 0
        nt = 0
        uni = foff[m + 1] > foff[m]
        first = counts[foff[m]] if uni else 0
        for f in range(foff[m], foff[m + 1]):
            c = counts[f]
            if c < 0:
                b = True
            s += c
            if c > big:
                big = c
            if c != first or c < 3 or hole[f]:
                uni = False
            if c >= 3 and not hole[f]:
                nt += c - 2
        if s != coff[m + 1] - coff[m]:
            b = True
        n_p = poff[m + 1] - poff[m]
        for c in range(coff[m], coff[m + 1]):
            i = idx[c]
            if i < 0 or i >= n_p:
                b = True
                break
        bad[m] = b
        ntri[m] = nt
        uniform[m] = uni
        nv[m] = first
    return big


@kernel(inline="always")
def _cross(P, i0, i1, i2):
    """(p1 - p0) x (p2 - p0) of points P[i0], P[i1], P[i2], as np.cross."""
    a0, a1, a2 = P[i1, 0] - P[i0, 0], P[i1, 1] - P[i0, 1], P[i1, 2] - P[i0, 2]
    b0, b1, b2 = P[i2, 0] - P[i0, 0], P[i2, 1] - P[i0, 1], P[i2, 2] - P[i0, 2]
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@kernel
def fan_triangulate(P, idx, counts, hole, poff, foff, coff, left, neg, face_mat, thr,
                    tri, face_l, corner_fv, tri_mat, tcount, dropped, tri_dropped,
                    mode, seq, uniform, buf, fn_raw, store, fac, fac3, three,
                    A, trans_only, simple, used, Wp, lo, hi, m_lo, m_hi, t_lo):
    """Fan-triangulate every valid face of meshes m_lo..m_hi of a batch, drop zero-area
    triangles, and per mesh (while its data is in cache) compute its face normals and its world
    points and bounds.

    P, idx, counts, hole, poff, foff, coff as ``mesh_stats``; left, neg (M,) bool (leftHanded;
    single placement with det < 0); face_mat (F,) int32 material per face; thr (M,) float64: a
    triangle is kept when |cross|^2 > thr[m]. Writes the kept triangles compactly, mesh by mesh,
    face by face: tri (T0, 3) int32 local point ids, face_l (T0,) int32 local face, corner_fv
    (T0, 3) int32 local face-vertex ids, tri_mat (T0,) int32; per mesh tcount (kept triangles),
    dropped (faces that lost every triangle, plus non-hole faces with < 3 vertices) int64 and
    tri_dropped (bool: some triangle of a valid face was dropped).

    Face sums and faceted normals are computed from the kept triangles' cross products face by
    face (mode, seq, buf, fn_raw, store, fac, fac3, three as ``face_normals``; plus0 = the mesh
    is not ``uniform`` (M,) bool or dropped a triangle); for
    ``simple`` meshes ``_mesh_world`` (A, trans_only, used (p,) bool scratch, False in; Wp (p, 3)
    float64, rows of other meshes left as they are; lo, hi (M, 3)).
    Triangles are written from row t_lo on; returns the row after the last one kept (t_lo + the
    number kept). Meshes m_lo..m_hi touch only their own rows of every output (and of ``used``),
    so disjoint mesh ranges can run at once on different threads, each with its own ``buf``.
    """
    T = t_lo
    for m in range(m_lo, m_hi):
        t_start = T
        pb, cb, fb = poff[m], coff[m], foff[m]
        th = thr[m]
        lf, ng = left[m], neg[m]
        mark = simple[m]
        md = mode[m]
        # plus0 is known now for a mesh that is not uniform; a uniform one needs it only if it
        # drops a triangle (then its faceted normals are redone below)
        p0 = not uniform[m]
        nd = 0
        td = False
        c = cb
        for f in range(fb, foff[m + 1]):
            n = counts[f]
            if hole[f]:
                c += n
                continue
            if n < 3:
                nd += 1
                c += n
                continue
            kept = 0
            i0 = idx[c]
            mat = face_mat[f]
            wide = n > 10 and not seq          # buf needed: reduceat over > 8 triangles after the first
            # face sums of the kept cross products, in registers: sequential (s) and numpy's
            # reduceat (first + pairwise sum of the rest; r = the rest summed from 0.0, which is
            # the pairwise sum while the rest has < 8 values; more are summed from buf)
            s0 = s1 = s2 = 0.0
            e0 = e1 = e2 = 0.0
            r0 = r1 = r2 = 0.0
            for k in range(n - 2):
                ca, cc = c + k + 1, c + k + 2
                if lf:
                    ca, cc = cc, ca
                i1, i2 = idx[ca], idx[cc]
                o0, o1, o2 = _cross(P, pb + i0, pb + i1, pb + i2)
                if (o0 * o0 + o2 * o2) + o1 * o1 > th:
                    if ng:
                        i1, i2 = i2, i1
                        ca, cc = cc, ca
                    tri[T, 0], tri[T, 1], tri[T, 2] = i0, i1, i2
                    corner_fv[T, 0], corner_fv[T, 1], corner_fv[T, 2] = c - cb, ca - cb, cc - cb
                    face_l[T] = f - fb
                    tri_mat[T] = mat
                    if mark:
                        used[pb + i0] = True
                        used[pb + i1] = True
                        used[pb + i2] = True
                    if md != 0:
                        if kept == 0:
                            s0, s1, s2 = o0, o1, o2
                            e0, e1, e2 = o0, o1, o2
                        else:
                            s0 += o0
                            s1 += o1
                            s2 += o2
                            r0 += o0
                            r1 += o1
                            r2 += o2
                        if wide:
                            buf[kept, 0], buf[kept, 1], buf[kept, 2] = o0, o1, o2
                    T += 1
                    kept += 1
                else:
                    td = True
            if kept == 0:
                nd += 1
            elif md != 0:
                if not seq and kept > 1:
                    if kept <= 8:
                        s0, s1, s2 = e0 + r0, e1 + r1, e2 + r2
                    else:
                        s0 = buf[0, 0] + _pairwise(buf, 1, kept - 1, 0)
                        s1 = buf[0, 1] + _pairwise(buf, 1, kept - 1, 1)
                        s2 = buf[0, 2] + _pairwise(buf, 1, kept - 1, 2)
                # _face_finish, spelled out: called here (inline="always"), numba wraps its array
                # arguments in reference-count operations that it does not prune and that keep
                # the faces from overlapping (~20% of this kernel on the reader benchmark)
                if md == 1 and p0:
                    s0 += 0.0
                    s1 += 0.0
                    s2 += 0.0
                if store:
                    fn_raw[f, 0], fn_raw[f, 1], fn_raw[f, 2] = s0, s1, s2
                if md == 1:
                    u0, u1, u2 = _unit32(s0, s1, s2)
                    for q in range(T - kept, T):
                        if three:
                            for j in range(3):
                                fac3[q, j, 0], fac3[q, j, 1], fac3[q, j, 2] = u0, u1, u2
                        else:
                            fac[q, 0], fac[q, 1], fac[q, 2] = u0, u1, u2
            c += n
        tcount[m] = T - t_start
        dropped[m] = nd
        tri_dropped[m] = td
        if md == 1 and td and not p0:
            _mesh_face_normals(m, P, tri, face_l, t_start, T, fb, pb, ng, md, seq, True, buf, fn_raw, store,
                               fac, fac3, three)
        if mark:
            _mesh_world(m, P, pb, poff[m + 1], A, trans_only, tri, t_start, T, used, Wp, lo, hi)
    return T


@kernel
def _pairwise_block(buf, lo, n, j):
    """numpy's pairwise sum (``pairwise_sum_DOUBLE``) of buf[lo:lo + n, j] for n <= 128."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += buf[lo + i, j]
        return res
    r0, r1, r2, r3 = buf[lo, j], buf[lo + 1, j], buf[lo + 2, j], buf[lo + 3, j]
    r4, r5, r6, r7 = buf[lo + 4, j], buf[lo + 5, j], buf[lo + 6, j], buf[lo + 7, j]
    i = 8
    while i < n - n % 8:
        r0 += buf[lo + i, j]
        r1 += buf[lo + i + 1, j]
        r2 += buf[lo + i + 2, j]
        r3 += buf[lo + i + 3, j]
        r4 += buf[lo + i + 4, j]
        r5 += buf[lo + i + 5, j]
        r6 += buf[lo + i + 6, j]
        r7 += buf[lo + i + 7, j]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += buf[lo + i, j]
        i += 1
    return res


@kernel
def _pairwise(buf, lo, n, j):
    """numpy's pairwise sum of buf[lo:lo + n, j]: blocks of <= 128 values, larger ranges split
    in two (the first half a multiple of 8) and summed left + right (numpy recurses; here an
    explicit stack, post-order)."""
    if n <= 128:
        return _pairwise_block(buf, lo, n, j)
    slo = np.empty(64, dtype=np.int64)
    sn = np.empty(64, dtype=np.int64)
    sst = np.zeros(64, dtype=np.int8)
    vals = np.empty(64)
    top = 0
    nv = 0
    slo[0], sn[0] = lo, n
    while top >= 0:
        m = sn[top]
        if m <= 128:
            vals[nv] = _pairwise_block(buf, slo[top], m, j)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if sst[top] == 0:
            sst[top] = 1
            slo[top + 1], sn[top + 1], sst[top + 1] = slo[top], n2, 0
            top += 1
        elif sst[top] == 1:
            sst[top] = 2
            slo[top + 1], sn[top + 1], sst[top + 1] = slo[top] + n2, m - n2, 0
            top += 1
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@kernel(inline="always")
def _face_sum(buf, k, seq, plus0, fn_raw, store, f, md, fac, fac3, three, t):
    """Sum the k cross products in buf (one face's kept triangles, in order) as the numpy reader
    did (see ``face_normals``), store the sum at fn_raw[f], and for a faceted mesh (md == 1)
    write its unit vector to the face's triangles t..t + k."""
    if seq:
        s0, s1, s2 = buf[0, 0], buf[0, 1], buf[0, 2]
        for q in range(1, k):
            s0 += buf[q, 0]
            s1 += buf[q, 1]
            s2 += buf[q, 2]
    elif k == 1:
        s0, s1, s2 = buf[0, 0], buf[0, 1], buf[0, 2]
    else:
        s0 = buf[0, 0] + _pairwise(buf, 1, k - 1, 0)
        s1 = buf[0, 1] + _pairwise(buf, 1, k - 1, 1)
        s2 = buf[0, 2] + _pairwise(buf, 1, k - 1, 2)
    _face_finish(s0, s1, s2, plus0, fn_raw, store, f, md, fac, fac3, three, t, k)


@kernel(inline="always")
def _unit32(s0, s1, s2):
    """(s0, s1, s2) / |(s0, s1, s2)| as float32, (0, 0, 1) where the length is <= 1e-30
    (``read._unit_rows``)."""
    nn = np.sqrt((s0 * s0 + s2 * s2) + s1 * s1)
    if nn > 1e-30:
        return np.float32(s0 / nn), np.float32(s1 / nn), np.float32(s2 / nn)
    return np.float32(0.0), np.float32(0.0), np.float32(1.0)


@kernel(inline="always")
def _face_finish(s0, s1, s2, plus0, fn_raw, store, f, md, fac, fac3, three, t, k):
    """A face's summed cross product (s0, s1, s2): optionally + 0.0 (numpy's sum of one row plus
    zeros), stored at fn_raw[f], and for a faceted mesh (md == 1) its unit vector written to the
    face's triangles t..t + k. (``fan_triangulate`` spells this out in its face loop.)"""
    if plus0:
        s0 += 0.0
        s1 += 0.0
        s2 += 0.0
    if store:
        fn_raw[f, 0], fn_raw[f, 1], fn_raw[f, 2] = s0, s1, s2
    if md == 1:
        u0, u1, u2 = _unit32(s0, s1, s2)
        for q in range(t, t + k):
            if three:
                for j in range(3):
                    fac3[q, j, 0], fac3[q, j, 1], fac3[q, j, 2] = u0, u1, u2
            else:
                fac[q, 0], fac[q, 1], fac[q, 2] = u0, u1, u2


@kernel(inline="always")
def _mesh_face_normals(m, P, tri, face_l, t, t_end, fb, pb, ng, md, seq, plus0, buf, fn_raw, store,
                       fac, fac3, three):
    """Face sums and faceted normals of mesh m (triangles t..t_end), cross products recomputed
    from the triangles; see ``face_normals``."""
    while t < t_end:
        f = face_l[t]
        k = 0
        while t + k < t_end and face_l[t + k] == f:
            i0, i1, i2 = tri[t + k, 0], tri[t + k, 1], tri[t + k, 2]
            if ng:
                i1, i2 = i2, i1
            o0, o1, o2 = _cross(P, pb + i0, pb + i1, pb + i2)
            buf[k, 0], buf[k, 1], buf[k, 2] = o0, o1, o2
            k += 1
        _face_sum(buf, k, seq, md == 1 and plus0, fn_raw, store, fb + f, md, fac, fac3, three, t)
        t += k


@kernel
def face_normals(P, tri, face_l, toff, foff, poff, neg, mode, seq, plus0, buf, fn_raw, store,
                 fac, fac3, three):
    """Per-face sums of triangle cross products (faceted and smooth meshes) and faceted normals.

    tri, face_l from ``fan_triangulate``; toff (M + 1,) int64 triangle offsets; mode (M,) int8
    (0 authored normals: skipped, 1 faceted, 2 smooth); seq (bool): sum each face sequentially
    (the numpy reader did so when every face of the batch had one count and nothing was
    dropped), else as np.add.reduceat; plus0 (M,) bool: add +0.0 to the sums (as the numpy
    reader did for faceted meshes that are not all-one-count-and-nothing-dropped; changes only
    the sign of zero); buf (k, 3) float64 scratch, k >= the most triangles of a face. store:
    write the sums to fn_raw (F, 3) float64 (zeros where a face kept no triangle must be there
    already). Faceted meshes get the unit face normal (fallback (0, 0, 1)) as float32 at every
    triangle of the face: in fac (T, 3) or, when ``three``, at each corner of fac3 (T, 3, 3).
    ``fan_triangulate`` does the same per mesh; this batch form is for a batch whose ``seq``
    turned out False after the fact (a uniform batch that dropped a triangle).
    """
    M = len(poff) - 1
    for m in range(M):
        if mode[m] != 0:
            _mesh_face_normals(m, P, tri, face_l, toff[m], toff[m + 1], foff[m], poff[m], neg[m], mode[m], seq,
                               plus0[m], buf, fn_raw, store, fac, fac3, three)


@kernel
def smooth_point_normals(idx, counts, poff, foff, coff, mode, fn_raw, vn):
    """vn (p, 3) float64 (zeros in): per point of each smooth (mode 2) mesh, the sum of the
    face sums ``fn_raw`` of the faces using it, in face-vertex order (as np.bincount)."""
    M = len(poff) - 1
    for m in range(M):
        if mode[m] != 2:
            continue
        pb = poff[m]
        c = coff[m]
        for f in range(foff[m], foff[m + 1]):
            n0, n1, n2 = fn_raw[f, 0], fn_raw[f, 1], fn_raw[f, 2]
            for q in range(c, c + counts[f]):
                p = pb + idx[q]
                vn[p, 0] += n0
                vn[p, 1] += n1
                vn[p, 2] += n2
            c += counts[f]


@kernel
def corner_normals(P, tri, face_l, corner_fv, toff, poff, neg, mode, vn, V, voff, vcls, out):
    """Per-corner unit normals (float32, out (T, 3, 3)) of the smooth (mode 2: point sums
    ``vn``) and authored (mode 0: values V (n, 3) float64 from row voff[m], interpolation class
    vcls[m] 0 vertex/varying, 1 faceVarying, 2 uniform, 3 constant) meshes. A corner whose
    normal has length <= 1e-30 or is not finite takes the triangle's unit normal (fallback
    (0, 0, 1))."""
    M = len(poff) - 1
    for m in range(M):
        md = mode[m]
        if md == 1:
            continue
        pb = poff[m]
        vb = voff[m]
        cl = vcls[m]
        for t in range(toff[m], toff[m + 1]):
            i0, i1, i2 = tri[t, 0], tri[t, 1], tri[t, 2]
            if neg[m]:
                i1, i2 = i2, i1
            o0, o1, o2 = _cross(P, pb + i0, pb + i1, pb + i2)
            nn = np.sqrt((o0 * o0 + o2 * o2) + o1 * o1)
            if nn > 1e-30:
                f0, f1, f2 = o0 / nn, o1 / nn, o2 / nn
            else:
                f0, f1, f2 = 0.0, 0.0, 1.0
            for j in range(3):
                if md == 2:
                    p = pb + tri[t, j]
                    g0, g1, g2 = vn[p, 0], vn[p, 1], vn[p, 2]
                else:
                    if cl == 0:
                        r = vb + tri[t, j]
                    elif cl == 1:
                        r = vb + corner_fv[t, j]
                    elif cl == 2:
                        r = vb + face_l[t]
                    else:
                        r = vb
                    g0, g1, g2 = V[r, 0], V[r, 1], V[r, 2]
                gn = np.sqrt((g0 * g0 + g2 * g2) + g1 * g1)
                if gn > 1e-30 and gn < np.inf:
                    out[t, j, 0], out[t, j, 1], out[t, j, 2] = g0 / gn, g1 / gn, g2 / gn
                else:
                    out[t, j, 0], out[t, j, 1], out[t, j, 2] = f0, f1, f2


@kernel(inline="always")
def _put2(out, o, j, V, r):
    x, y = V[r, 0], V[r, 1]
    out[o, j, 0] = x if np.isfinite(x) else np.float32(0.0)
    out[o, j, 1] = y if np.isfinite(y) else np.float32(0.0)


@kernel
def corner_gather(tri, face_l, corner_fv, toff, ks, V, voff, vcls, out, i_lo, i_hi, o):
    """Per-corner values of one UV primvar over the meshes ks[i_lo:i_hi] (ks (S,) int64,
    ascending): mesh ks[i]'s values are V[voff[i]:voff[i + 1]] (V (n, 2) float32) with
    interpolation class vcls[i] (as ``corner_normals``); its triangles fill out (sum of their
    counts over ks, 3, 2) float32 in order, from row o on (the rows of ks[:i_lo]).
    Non-finite values become 0."""
    for i in range(i_lo, i_hi):
        k = ks[i]
        vb = voff[i]
        cl = vcls[i]
        t0, t1 = toff[k], toff[k + 1]
        if cl == 0:
            for t in range(t0, t1):
                _put2(out, o, 0, V, vb + tri[t, 0])
                _put2(out, o, 1, V, vb + tri[t, 1])
                _put2(out, o, 2, V, vb + tri[t, 2])
                o += 1
        elif cl == 1:
            for t in range(t0, t1):
                _put2(out, o, 0, V, vb + corner_fv[t, 0])
                _put2(out, o, 1, V, vb + corner_fv[t, 1])
                _put2(out, o, 2, V, vb + corner_fv[t, 2])
                o += 1
        else:
            for t in range(t0, t1):
                r = vb + face_l[t] if cl == 2 else vb
                _put2(out, o, 0, V, r)
                _put2(out, o, 1, V, r)
                _put2(out, o, 2, V, r)
                o += 1


@kernel(inline="always")
def _mesh_world(m, P, p0, p1, A, trans_only, tri, t0, t1, used, Wp, lo, hi):
    """World points Wp[p0:p1] of mesh m and lo[m], hi[m], the AABB of those its triangles
    t0..t1 use (``used`` marked by the caller); see ``fan_triangulate``.

    A (M, 4, 4) float64 world_from_object (row vectors); trans_only (bool): every A of the
    batch has an identity linear part, so Wp = p + t (else ((t + p0 A0) + p1 A1) + p2 A2 per
    component, as the numpy reader). lo, hi rows stay as they are when there are no triangles.
    """
    a30, a31, a32 = A[m, 3, 0], A[m, 3, 1], A[m, 3, 2]
    for p in range(p0, p1):
        x, y, z = P[p, 0], P[p, 1], P[p, 2]
        if trans_only:
            Wp[p, 0], Wp[p, 1], Wp[p, 2] = x + a30, y + a31, z + a32
        else:
            for j in range(3):
                Wp[p, j] = ((A[m, 3, j] + x * A[m, 0, j]) + y * A[m, 1, j]) + z * A[m, 2, j]
    if t1 == t0:
        return
    l0 = l1 = l2 = np.inf
    h0 = h1 = h2 = -np.inf
    for p in range(p0, p1):
        if used[p]:
            x, y, z = Wp[p, 0], Wp[p, 1], Wp[p, 2]
            l0, l1, l2 = min(l0, x), min(l1, y), min(l2, z)
            h0, h1, h2 = max(h0, x), max(h1, y), max(h2, z)
    lo[m, 0], lo[m, 1], lo[m, 2] = l0, l1, l2
    hi[m, 0], hi[m, 1], hi[m, 2] = h0, h1, h2


@kernel
def flat_gather(Wp, tri, poff, toff, tri_mat, ks, rec, tv, tmesh, tlocal, tmat, o):
    """Flat ray-tracing rows of consecutive single-placement records: batch mesh ks[i] is
    record rec[i]; its triangles' world corners (Wp[poff + tri]) go to tv (T, 3, 3) float64
    from row o on, with tmesh = rec[i], tlocal = triangle index in the mesh and tmat = tri_mat
    (all int32; their tri_instance rows are 0, which the caller's zeroed array already holds).
    Returns the next free row."""
    for i in range(len(ks)):
        k = ks[i]
        pb = poff[k]
        r = rec[i]
        tb = toff[k]
        for t in range(tb, toff[k + 1]):
            for j in range(3):
                p = pb + tri[t, j]
                tv[o, j, 0], tv[o, j, 1], tv[o, j, 2] = Wp[p, 0], Wp[p, 1], Wp[p, 2]
            tmesh[o] = r
            tlocal[o] = t - tb
            tmat[o] = tri_mat[t]
            o += 1
    return o
