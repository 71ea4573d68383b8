"""Texel receivers: conservative rasterisation of the atlas, surface attributes, burial.

``rasterize_texels`` turns an ``Atlas`` into one receiver per atlas pixel that any
lightmapped triangle touches (docs/lightmaps.md):

* Every triangle's footprint is rasterised conservatively: a pixel is a texel when
  its square overlaps the triangle (separating-axis test), not only when its centre
  is inside, so bilinear filtering along chart edges never reads an empty pixel.
* Where the centre is outside every overlapping triangle, the receiver is the closest
  point of the triangle to the centre (nudged 0.1 % toward the triangle's centroid).
* When several triangles touch a pixel the one kept is, in order: nearest to the
  centre (0 when the centre is inside), most sub-samples covered, lowest index.
* ``coverage`` is the fraction of a 4x4 grid of sub-samples inside any triangle (a
  touched pixel with no covered sub-sample gets 1/32).
* Buried texels (inside other geometry, e.g. a floor under a wall) are found with
  12 fixed hemisphere rays (mostly back faces seen); those within 2 texel sizes of
  the nearest back face are pushed just outside it, the others (and those still
  buried after the push) are marked ``valid=False``.

All kernels are vectorised: candidates (triangle, pixel) are generated in chunks of
``CHUNK`` over the concatenated bounding boxes, never per triangle.
"""
from __future__ import annotations

import numpy as np

from uberbake.bake.receivers import Atlas, Texels
from uberbake.scene import BakeScene

CHUNK = 1 << 20          # candidate (triangle, pixel) pairs per chunk
SUB = 4                  # SUB x SUB coverage sub-samples per pixel
SNAP_NUDGE = 1e-3        # barycentric pull toward the centroid for snapped receivers
N_BURIAL_RAYS = 12
BURIAL_RANGE = 2.0       # buried texels are pushed at most this many texel sizes
DEFAULT_ALBEDO = 0.5


def _edge_setup(q: np.ndarray):
    """Unit inward edge normals and offsets of (n, 3, 2) pixel-space triangles.

    Returns nrm (n, 3, 2), off (n, 3) with distance(p) = nrm . p + off (>0 inside),
    and valid (n,) bool (non-degenerate).
    """
    area2 = ((q[:, 1, 0] - q[:, 0, 0]) * (q[:, 2, 1] - q[:, 0, 1])
             - (q[:, 1, 1] - q[:, 0, 1]) * (q[:, 2, 0] - q[:, 0, 0]))
    sgn = np.where(area2 >= 0, 1.0, -1.0)
    a = q
    b = np.roll(q, -1, axis=1)
    e = b - a                                                 # edge i: v_i -> v_{i+1}
    ln = np.linalg.norm(e, axis=2)
    valid = (np.abs(area2) > 1e-10) & (ln.min(axis=1) > 1e-9)
    ln = np.maximum(ln, 1e-30)
    nrm = np.stack([-e[..., 1], e[..., 0]], -1) * (sgn[:, None] / ln)[..., None]
    off = -(nrm * a).sum(-1)
    return nrm, off, valid


def _closest_point(q: np.ndarray, p: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """(n, 2) closest point of triangles q (n, 3, 2) to points p (n, 2) (p itself when inside)."""
    best = p.copy()
    best_d = np.full(p.shape[0], np.inf)
    for i in range(3):
        a, b = q[:, i], q[:, (i + 1) % 3]
        e = b - a
        t = ((p - a) * e).sum(1) / np.maximum((e * e).sum(1), 1e-30)
        c = a + np.clip(t, 0.0, 1.0)[:, None] * e
        d = ((p - c) ** 2).sum(1)
        take = (d < best_d) & ~inside
        best[take] = c[take]
        best_d = np.minimum(best_d, d)
    return best


def _barycentrics(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n, 3) barycentrics of p (n, 2) in triangles q (n, 3, 2) (assumed non-degenerate)."""
    v0, v1 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    w = p - q[:, 0]
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    b1 = (w[:, 0] * v1[:, 1] - w[:, 1] * v1[:, 0]) / den
    b2 = (v0[:, 0] * w[:, 1] - v0[:, 1] * w[:, 0]) / den
    return np.stack([1.0 - b1 - b2, b1, b2], 1)


def footprint_candidates(tri_page: np.ndarray, tri_uv_px: np.ndarray, page_sizes: np.ndarray) -> dict:
    """Every (triangle, pixel) pair whose pixel square overlaps the triangle.

    tri_page : (T,) int page (-1 = skip); tri_uv_px : (T, 3, 2) pixel coordinates;
    page_sizes : (P, 2) int (width, height).
    Returns a dict of arrays over the m pairs: 'tri' (m,) int64, 'page', 'x', 'y'
    (m,) int32, 'key' (m,) int64 global pixel id (page offset + y * width + x),
    'dist' (m,) float64 pixel-space distance from the centre to the triangle,
    'mask' (m,) uint16 covered sub-samples, 'bary' (m, 3) float64 barycentrics of
    the receiver point (the centre, or the closest point nudged inward).
    """
    tri_page = np.asarray(tri_page)
    page_sizes = np.asarray(page_sizes, np.int64).reshape(-1, 2)
    page_off = np.concatenate([[0], np.cumsum(page_sizes[:, 0] * page_sizes[:, 1])])
    tris = np.flatnonzero(tri_page >= 0)
    q_all = np.asarray(tri_uv_px, np.float64)[tris]
    nrm_all, off_all, ok = _edge_setup(q_all) if tris.size else (np.zeros((0, 3, 2)), np.zeros((0, 3)), np.zeros(0, bool))
    tris, q_all, nrm_all, off_all = tris[ok], q_all[ok], nrm_all[ok], off_all[ok]
    pg = tri_page[tris].astype(np.int64)
    W, H = page_sizes[pg, 0], page_sizes[pg, 1]
    x0 = np.clip(np.floor(q_all[..., 0].min(1)), 0, W - 1).astype(np.int64)
    y0 = np.clip(np.floor(q_all[..., 1].min(1)), 0, H - 1).astype(np.int64)
    x1 = np.clip(np.ceil(q_all[..., 0].max(1)), x0 + 1, W).astype(np.int64)
    y1 = np.clip(np.ceil(q_all[..., 1].max(1)), y0 + 1, H).astype(np.int64)
    bw = x1 - x0
    n_cand = bw * (y1 - y0)
    cum = np.concatenate([[0], np.cumsum(n_cand)])
    total = int(cum[-1])
    sub = (np.arange(SUB) + 0.5) / SUB - 0.5
    sox, soy = np.meshgrid(sub, sub)
    sox, soy = sox.ravel(), soy.ravel()
    out = {k: [] for k in ("tri", "page", "x", "y", "key", "dist", "mask", "bary")}
    for s in range(0, total, CHUNK):
        k = np.arange(s, min(total, s + CHUNK), dtype=np.int64)
        j = np.searchsorted(cum, k, side="right") - 1              # local triangle
        loc = k - cum[j]
        x = x0[j] + loc % bw[j]
        y = y0[j] + loc // bw[j]
        c = np.stack([x + 0.5, y + 0.5], 1)
        nrm, off = nrm_all[j], off_all[j]
        d = (nrm * c[:, None, :]).sum(-1) + off                    # (n, 3) signed distances
        reach = 0.5 * np.abs(nrm).sum(-1)
        over = (d + reach > 1e-7).all(1)
        j, x, y, c, nrm, d = j[over], x[over], y[over], c[over], nrm[over], d[over]
        mask = np.zeros(j.size, np.uint16)
        for i in range(SUB * SUB):
            din = d + nrm[..., 0] * sox[i] + nrm[..., 1] * soy[i]
            mask |= np.where((din >= 0).all(1), np.uint16(1 << i), np.uint16(0))
        inside = (d >= -1e-9).all(1)
        q = q_all[j]
        p = _closest_point(q, c, inside)
        dist = np.where(inside, 0.0, np.linalg.norm(p - c, axis=1))
        bary = _barycentrics(q, p)
        # Receivers on (or snapped to) a triangle edge are pulled slightly inside:
        # an edge shared with a perpendicular wall lies on that wall's plane, and
        # gather rays starting there would register t=0 back-face hits on it.
        on_edge = ~inside | (bary.min(1) < SNAP_NUDGE / 3)
        bary = np.where(on_edge[:, None], (1 - SNAP_NUDGE) * bary + SNAP_NUDGE / 3, bary)
        bary = np.clip(bary, 0.0, 1.0)
        bary /= bary.sum(1, keepdims=True)
        out["tri"].append(tris[j].astype(np.int64))
        out["page"].append(pg[j].astype(np.int32))
        out["x"].append(x.astype(np.int32))
        out["y"].append(y.astype(np.int32))
        out["key"].append(page_off[pg[j]] + y * W[j] + x)
        out["dist"].append(dist)
        out["mask"].append(mask)
        out["bary"].append(bary)
    empty = {"tri": np.int64, "page": np.int32, "x": np.int32, "y": np.int32, "key": np.int64,
             "dist": np.float64, "mask": np.uint16}
    res = {k: (np.concatenate(v) if v else np.zeros(0, empty[k])) for k, v in out.items() if k != "bary"}
    res["bary"] = np.concatenate(out["bary"]) if out["bary"] else np.zeros((0, 3))
    return res


def _popcount16(m: np.ndarray) -> np.ndarray:
    return np.bitwise_count(np.asarray(m, np.uint16)).astype(np.int64)


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = (n > 1e-20) & np.isfinite(n)
    out = np.where(ok, v / np.where(ok, n, 1.0), 0.0)
    if fallback is not None:
        out = np.where(ok, out, fallback)
    return out


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    return _unit(np.cross(n, a))


def rasterize_texels(scene: BakeScene, atlas: Atlas, *, tracer=None, texture_lookup=None) -> Texels:
    """One receiver per atlas pixel touched by a lightmapped triangle.

    scene : the bake scene the atlas was built for; atlas : from ``build_atlas``.
    tracer : optional ``uberbake.raytrace.RayTracer`` over the scene's triangles for
        the buried-texel check (None = no check, every texel valid).
    texture_lookup : optional callable ``(path, uv (n, 2) float32) -> (n, 3) float32``
        for textured materials (diffuse/emissive texture looked up at the material's
        UV set); without it the constant ``Material.diffuse``/``emissive`` is used.
    Returns ``Texels`` sorted by (page, y, x). Deterministic.
    """
    cand = footprint_candidates(atlas.tri_page, atlas.tri_uv_px, atlas.page_sizes)
    order = np.lexsort((cand["tri"], -_popcount16(cand["mask"]), cand["dist"], cand["key"]))
    key = cand["key"][order]
    first = np.ones(key.size, bool)
    first[1:] = key[1:] != key[:-1]
    starts = np.flatnonzero(first)
    pick = order[starts]
    mask = np.bitwise_or.reduceat(cand["mask"][order], starts) if starts.size else np.zeros(0, np.uint16)
    coverage = np.maximum(_popcount16(mask) / float(SUB * SUB), 1.0 / (2 * SUB * SUB)).astype(np.float32)

    tri = cand["tri"][pick]
    bary = cand["bary"][pick]
    page, x, y = cand["page"][pick], cand["x"][pick], cand["y"][pick]
    n = tri.size
    corners = scene.tri_vertices[tri]                               # (n, 3, 3) float64
    position = np.einsum("nk,nkc->nc", bary, corners)
    geo = _unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))

    normal = _shading_normals(scene, tri, bary, geo)
    flip = (normal * geo).sum(1) < 0
    geo[flip] = -geo[flip]                 # Ng on the side the shading normal receives
    tangent, bitangent = _tangent_frame(corners, atlas.tri_uv_px[tri].astype(np.float64), normal)
    albedo, emission = _materials(scene, tri, bary, texture_lookup)

    valid = np.ones(n, bool)
    if tracer is not None and n:
        q = atlas.tri_uv_px[tri].astype(np.float64)
        e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
        px_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        w_area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        texel_size = np.sqrt(w_area / np.maximum(px_area, 1e-30))
        position, valid = push_out_buried(tracer, position, geo, texel_size)

    index_maps = []
    for p_i, (w, h) in enumerate(np.asarray(atlas.page_sizes).reshape(-1, 2)):
        im = np.full((int(h), int(w)), -1, np.int32)
        on = np.flatnonzero(page == p_i)
        im[y[on], x[on]] = on.astype(np.int32)
        index_maps.append(im)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return Texels(page=page.astype(np.int32), x=x.astype(np.int32), y=y.astype(np.int32),
                  position=position.astype(np.float64), normal=f32(normal), geo_normal=f32(geo),
                  tangent=f32(tangent), bitangent=f32(bitangent), tri=tri.astype(np.int64),
                  bary=f32(bary), albedo=f32(albedo), emission=f32(emission), valid=valid,
                  coverage=coverage, index_maps=tuple(index_maps))


def _shading_normals(scene: BakeScene, tri: np.ndarray, bary: np.ndarray, geo: np.ndarray) -> np.ndarray:
    """(n, 3) unit world shading normals: per-corner object normals interpolated and
    transformed by the instance's inverse transpose (row vectors: n @ inv(M3).T)."""
    out = geo.copy()
    tm = scene.tri_mesh[tri]
    for mi in np.unique(tm):
        j = np.flatnonzero(tm == mi)
        m = scene.meshes[mi]
        inst = scene.tri_instance[tri[j]]
        M3 = m.instances[:, :3, :3]
        det = np.linalg.det(M3)
        safe = np.abs(det) > 1e-300
        inv_t = np.zeros_like(M3)
        inv_t[safe] = np.transpose(np.linalg.inv(M3[safe]), (0, 2, 1))
        n_obj = np.einsum("jk,jkc->jc", bary[j], m.normals[scene.tri_local[tri[j]]].astype(np.float64))
        n_w = np.einsum("jc,jcd->jd", n_obj, inv_t[inst])
        out[j] = _unit(n_w, geo[j])
    return out


def _tangent_frame(corners: np.ndarray, uv_px: np.ndarray, normal: np.ndarray):
    """Tangent = dP/du, bitangent = n x t (sign of dP/dv), with v = -pixel row."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    du1, du2 = uv_px[:, 1, 0] - uv_px[:, 0, 0], uv_px[:, 2, 0] - uv_px[:, 0, 0]
    dv1, dv2 = -(uv_px[:, 1, 1] - uv_px[:, 0, 1]), -(uv_px[:, 2, 1] - uv_px[:, 0, 1])
    det = du1 * dv2 - du2 * dv1
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    t = (e1 * dv2[:, None] - e2 * dv1[:, None]) / det[:, None]
    b = (e2 * du1[:, None] - e1 * du2[:, None]) / det[:, None]
    t = t - normal * (t * normal).sum(1, keepdims=True)
    t = _unit(t, _any_perpendicular(normal))
    bt = np.cross(normal, t)
    sign = np.where((bt * b).sum(1) < 0, -1.0, 1.0)
    return t, bt * sign[:, None]


def _materials(scene: BakeScene, tri: np.ndarray, bary: np.ndarray, texture_lookup):
    n = tri.size
    albedo = np.full((n, 3), DEFAULT_ALBEDO, np.float32)
    emission = np.zeros((n, 3), np.float32)
    mats = scene.materials
    if not mats or n == 0:
        return albedo, emission
    mid = scene.tri_material[tri].astype(np.int64)
    ok = (mid >= 0) & (mid < len(mats))
    diffuse = np.array([np.asarray(m.diffuse, np.float32)[:3] for m in mats], np.float32)
    emissive = np.array([np.asarray(m.emissive, np.float32)[:3] for m in mats], np.float32)
    albedo[ok] = diffuse[mid[ok]]
    emission[ok] = emissive[mid[ok]]
    if texture_lookup is not None:
        for k, m in enumerate(mats):
            for tex, uvname, dst in ((m.diffuse_texture, m.diffuse_uv, albedo),
                                     (m.emissive_texture, m.emissive_uv, emission)):
                if not tex:
                    continue
                j = np.flatnonzero(mid == k)
                if j.size:
                    uv = _texel_uv(scene, tri[j], bary[j], uvname)
                    have = ~np.isnan(uv[:, 0])
                    if have.any():
                        dst[j[have]] = np.asarray(texture_lookup(tex, uv[have].astype(np.float32)), np.float32)
    return albedo, emission


def _texel_uv(scene: BakeScene, tri: np.ndarray, bary: np.ndarray, name: str) -> np.ndarray:
    """(n, 2) UVs of primvar ``name`` at the texels (NaN where the mesh lacks it)."""
    uv = np.full((tri.size, 2), np.nan)
    tm = scene.tri_mesh[tri]
    for mi in np.unique(tm):
        m = scene.meshes[mi]
        if name in m.uv_sets:
            j = np.flatnonzero(tm == mi)
            c = np.asarray(m.uv_sets[name], np.float64)[scene.tri_local[tri[j]]]
            uv[j] = np.einsum("jk,jkc->jc", bary[j], c)
    return uv


def burial_directions(n: int = N_BURIAL_RAYS) -> np.ndarray:
    """(n, 3) fixed unit directions over the +Z hemisphere, uniform in solid angle
    (spherical Fibonacci), from near-grazing to near-normal."""
    k = np.arange(n) + 0.5
    z = 1.0 - k / n
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def buried_mask(tracer, position: np.ndarray, normal: np.ndarray, reach: np.ndarray):
    """Which points look buried inside geometry, and where to push them.

    Casts ``N_BURIAL_RAYS`` fixed hemisphere rays (unbounded) from each point. A point
    is buried when the rays see back faces (dot(dir, Ng_hit) > 0) at least a quarter
    of the time *and* more often than front faces: from inside a closed volume every
    first hit is a back face, from a normal open or indoor spot almost none is.

    position : (n, 3) float64; normal : (n, 3) unit geometric normals;
    reach : (n,) how far a buried point may be pushed.
    Returns buried (n,) bool, pushable (n,) bool (nearest back hit within ``reach``)
    and push (n, 3) float64: that hit moved just outside its face.
    """
    n = position.shape[0]
    local = burial_directions()
    r = local.shape[0]
    t_ax = _any_perpendicular(normal)
    b_ax = np.cross(normal, t_ax)
    dirs = (local[None, :, 0:1] * t_ax[:, None] + local[None, :, 1:2] * b_ax[:, None]
            + local[None, :, 2:3] * normal[:, None])                      # (n, r, 3)
    org = tracer.offset(position, normal)
    o = np.repeat(org, r, axis=0)
    d = dirs.reshape(-1, 3)
    hits = tracer.intersect(o, d)
    ng = hits.ng.astype(np.float64)
    facing = (d * ng).sum(1)
    back = hits.hit & (facing > 0)
    front = hits.hit & (facing <= 0)
    n_back = back.reshape(n, r).sum(1)
    n_front = front.reshape(n, r).sum(1)
    buried = (n_back * 4 >= r) & (n_back > n_front)
    tb = np.where(back, hits.t.astype(np.float64), np.inf).reshape(n, r)
    near = np.argmin(tb, axis=1)
    t_near = tb[np.arange(n), near]
    pushable = np.isfinite(t_near) & (t_near <= reach)
    idx = np.arange(n) * r + near
    ngu = _unit(ng[idx])
    hit_p = o[idx] + d[idx] * np.where(pushable, t_near, 0.0)[:, None]
    push = hit_p + ngu * (tracer.epsilon(hit_p) * 4 + 1e-3 * reach)[:, None]
    return buried, pushable, push


def push_out_buried(tracer, position: np.ndarray, normal: np.ndarray, texel_size: np.ndarray):
    """Move buried texels outside the geometry they are in, or invalidate them.

    A buried texel (``buried_mask``) whose nearest back face is within
    ``BURIAL_RANGE * texel_size`` moves just outside that face and is tested again
    from there; texels still buried, or buried deeper than that, get valid=False
    (their values come from dilation).
    Returns position (n, 3) float64 and valid (n,) bool.
    """
    position = np.asarray(position, np.float64).copy()
    valid = np.ones(position.shape[0], bool)
    reach = BURIAL_RANGE * np.asarray(texel_size, np.float64)
    buried, pushable, push = buried_mask(tracer, position, normal, reach)
    valid[buried & ~pushable] = False
    j = np.flatnonzero(buried & pushable)
    if j.size:
        again, _, _ = buried_mask(tracer, push[j], normal[j], reach[j])
        position[j[~again]] = push[j[~again]]
        valid[j[again]] = False
    return position, valid


def dilate(image: np.ndarray, filled: np.ndarray, iterations: int) -> np.ndarray:
    """Fill empty pixels from the mean of their filled 8-neighbours, ``iterations`` times.

    image : (H, W, C) float; filled : (H, W) bool (True = keep). Filled pixels are
    returned unchanged; pixels with no filled neighbour after all iterations keep
    their input value. Returns a new (H, W, C) array of image's float dtype.
    """
    img = np.array(image, dtype=np.result_type(image.dtype, np.float32), copy=True)
    f = np.asarray(filled, bool).copy()
    H, W = f.shape
    for _ in range(int(iterations)):
        if f.all():
            break
        vals = np.pad(np.where(f[..., None], img, 0.0), ((1, 1), (1, 1), (0, 0)))
        fp = np.pad(f, 1).astype(np.float32)
        acc = np.zeros_like(img, dtype=np.float64)
        cnt = np.zeros((H, W), np.float64)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                acc += vals[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                cnt += fp[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        new = ~f & (cnt > 0)
        if not new.any():
            break
        img[new] = (acc[new] / cnt[new, None]).astype(img.dtype)
        f |= new
    return img


#: Dilation passes of every lightmap page (bake, queries and the runtime alike), so
#: bilinear filtering at chart borders reads the same padding everywhere.
DILATE_ITERATIONS = 4


def scatter_pages(names, values: np.ndarray, page: np.ndarray, x: np.ndarray, y: np.ndarray,
                  valid: np.ndarray, page_shapes, channel_order=None,
                  iterations: int = DILATE_ITERATIONS) -> list:
    """Encoded texels -> dilated lightmap pages.

    names : the C channel names of ``values`` (n, C); page, x, y : (n,) int texel page and
    pixel (column x, row y); valid : (n,) bool texels to write (the rest is filled by
    dilation); page_shapes : list of (H, W); channel_order : names to return (default
    ``names``). Returns a list of dict channel -> (H, W) float32, one per page.
    """
    names = list(names)
    order = list(channel_order) if channel_order is not None else names
    idx = [names.index(n) for n in order]
    values = np.asarray(values, np.float32)
    out = []
    for p, (h, w) in enumerate(page_shapes):
        sel = (page == p) & valid
        img = np.zeros((int(h), int(w), values.shape[1]), np.float32)
        filled = np.zeros((int(h), int(w)), bool)
        img[y[sel], x[sel]] = values[sel]
        filled[y[sel], x[sel]] = True
        img = dilate(img, filled, iterations=iterations)
        out.append({name: np.ascontiguousarray(img[:, :, i], np.float32) for name, i in zip(order, idx)})
    return out
