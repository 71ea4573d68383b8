"""Door light sets: the light that flows through a door's opening, with path guiding.

DESIGN.md section 5; docs/doors.md has the derivation, the assumptions and the
measured figures. A door is a dynamic set whose weight is its opening amount:

    L = L_B + w * S_door,   w in [0, 1]

with the base L_B baked with every door closed (leaf geometry present) and every
dynamic light set off. Assumptions (the paper's):

* S_door = L(open) - L(closed) over the base's sources (base lights, emission,
  sky). Light bouncing off the *closed* leaf is ignored (it is not subtracted),
  so a path contributes exactly when its closed-state segment is blocked by the
  leaf; the *open* state has no leaf at all (the open leaf's shadow leaks, see
  ``extra_blockers`` to measure it). Every other door stays closed.
* Only the closed and the fully opened states are baked; w is linear.

Components of S_door at a texel receiver:

1. **Direct through the door.** Directions are sampled uniformly in solid angle
   over the door's sampling box (opening box united with the leaf's bounds:
   every face the receiver sees from outside, or from inside when the receiver
   lies in the box, is picked in proportion to its solid angle, then sampled
   with spherical-rectangle sampling). A ray counts only when its closed-state
   closest hit is a leaf triangle; it is then traced again with the OPEN tracer
   and carries what lies beyond: the base solution's outgoing radiance at the
   hit (bilinear texel taps of ``base_L_out``) plus the hit surface's emission,
   or the sky on escape. The base lights' direct light through the door is
   ``direct_light(open) - direct_light(closed)`` with identical random streams:
   the two estimates share every sample and differ exactly by the shadow rays
   that only the leaf blocks, so the difference is >= 0 and carries no extra
   variance from the shared samples. Receivers inside the box (its jambs, on
   the boundary) and the whole unguided mode (``guided=False``) gather with the
   transport's hemisphere sampler instead, with the same closed-leaf/open rule.
2. **One bounce, guided.** Door-lit texels reflect ``albedo/pi * E1``; receivers
   gather it with the OPEN tracer. *Shadow photons* leave the opening's faces
   along directions weighted by the radiance flowing through (backward rays into
   the opening: the same closed-leaf/open-trace rule as 1, plus the base lights'
   open-minus-closed irradiance at the photon origins, sent along the direction
   from the light), land on texels and are binned into clusters (voxel cell x
   dominant normal axis) of reflected flux. A receiver's share q of cluster score
   lying on the other side of the opening's plane is light that can only come
   through the opening: ``guide_fraction * q`` of its gather rays are aimed at the
   opening (spherical-rectangle sampling of its entrance on the receiver's side and of
   its mid-plane, half each), optionally
   ``cluster_share`` of the rest at cones around its best same-side clusters, and
   the others use the transport's defensive hemisphere mixture. Receivers with
   q = 0 (door light from their own side only) cost what unguided ones cost. All
   rays are weighted by the balance heuristic 1 / (k sum_l a_l p_l) with every pdf
   exact, so the estimator is unbiased whatever the guide.
3. **Further bounces** (``settings.max_bounces - 1`` of them) through the base
   transport operator (closed-door gather rays: documented approximation),
   with the leaf texels' light zeroed, restricted to the door's receivers.

Random numbers come from the ``rng`` argument only (seeds for each stage are
drawn from it up front). Kernels are vectorised over rays; the only Python
loops run over chunks, box faces, clusters or lights.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from uberbake import sampling

LUMA = np.array([0.2126, 0.7152, 0.0722])
_CHUNK_RAYS = 1 << 18            # rays per traced batch
_GUIDE_EVAL = 1 << 23            # rays x clusters per guide-pdf block
_MIN_SPHERICAL = 1e-4            # faces with smaller solid angle use area sampling
MAX_CLUSTERS = 64

__all__ = ["DoorBase", "DoorContribution", "bake_door", "prepare_base", "base_light_ids",
           "door_sampling_box", "swung_leaf"]


def _noop(*_a, **_k):
    pass


# -- data -------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DoorBase:
    """What a door bake needs from the base bake (all doors closed, dynamic sets off).

    tracer_closed : RayTracer over the shadow-casting triangles, leaves included.
    atlas, texels : receivers.Atlas / receivers.Texels of the base bake.
    transport : transport.Transport of the base gather rays (texel receivers).
    base_L_out : (n_texels, 3) float64 base outgoing reflected radiance (BounceResult.L_out).
    light_ids : non-dome base lights whose direct light is baked (shadow-ray sampled).
    runtime_light_ids : non-dome base lights with direct = runtime: their light
        through the door bounces but its direct part is not stored.
    sky : callable ``sky(dirs (m,3)) -> (m,3)`` radiance of escaping rays, or None.
    sky_stored : False when the dome's direct light is run time (then only its
        bounces through the door are stored).
    shadow_tracers : {light id: RayTracer} closed-state tracers of lights with a
        shadow link (the open ones are derived per door).
    """

    tracer_closed: object
    atlas: object
    texels: object
    transport: object
    base_L_out: np.ndarray
    light_ids: tuple = ()
    runtime_light_ids: tuple = ()
    sky: Callable | None = None
    sky_stored: bool = True
    shadow_tracers: dict = field(default_factory=dict)
    reach: dict = field(default_factory=dict, repr=False)   # light id -> culling.light_reach box
    _lit: list = field(default_factory=list, repr=False)     # memo of has_surface_light

    def has_surface_light(self, scene) -> bool:
        """Whether a ray through an opening can bring back any base light of its own: some
        texel's ``base_L_out``, a triangle's emission or a sky is non-zero. Exact (no
        sampling), computed once."""
        if not self._lit:
            sky = self.sky
            dark_sky = sky is None or (hasattr(sky, "radiance") and not np.any(np.asarray(sky.radiance)))
            self._lit.append(bool(np.any(self.base_L_out)) or bool(np.any(_tri_emission(scene)))
                             or not dark_sky)
        return self._lit[0]

    def passes_no_light(self, scene, lo, hi) -> bool:
        """True when the base has nothing that could flow through the box (lo, hi): no
        surface light (`has_surface_light`) and no base light, baked or run time, whose
        reach box meets it. S_door is then exactly zero, and its bake traces nothing.
        This is the usual case of a level whose every light is in a dynamic set: a door
        carries the base's light only (docs/doors.md)."""
        if self.has_surface_light(scene):
            return False
        ids = tuple(self.light_ids) + tuple(self.runtime_light_ids)
        return not self.lights_reaching(scene, ids, lo, hi)

    def lights_reaching(self, scene, ids, lo, hi) -> list:
        """The lights of ``ids`` whose direct light can reach the box (lo, hi): those whose
        reach box (``culling.light_reach`` on the closed tracer, cached per light) meets it.
        Light can only pass a door through its opening, and a light whose rays do not reach
        the opening's box (leaf included) cannot send light through it; distant lights are
        never culled."""
        from uberbake.bake.culling import light_reach

        pad = 1e-3 * float(np.linalg.norm(np.asarray(hi) - np.asarray(lo))) + 1e-9
        out = []
        for li in ids:
            if li not in self.reach:
                self.reach[li] = light_reach(scene.lights[li], self.tracer_closed)
            box = self.reach[li]
            if box is None or bool(np.all((box[0] <= hi + pad) & (box[1] >= lo - pad))):
                out.append(li)
        return out


@dataclass(frozen=True, eq=False)
class DoorContribution:
    """A door's sparse contribution S_door (stored where non-zero).

    receivers : (k,) int64 texel indices, increasing.
    E : (k, 3) float64 irradiance along the texel normal (>= 0, finite).
    sh : (k, nc, 3) float64 incident-radiance SH, world directions, coefficient
        order [Y00, Y1-1 (y), Y10 (z), Y11 (x), (band 2)], as the pipeline.
    stats : dict: rays (total traced), rays_direct, rays_lights, rays_photons,
        rays_gather, n_direct_receivers, n_bounce_receivers, n_photons_landed,
        n_clusters, energy_direct / energy_bounce / energy_further (luminance sums
        of the stored components), energy_dropped_further (bounces >= 2 landing
        outside the receivers), t_* seconds.
    """

    receivers: np.ndarray
    E: np.ndarray
    sh: np.ndarray
    stats: dict


# -- helpers ------------------------------------------------------------------------------
def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1))


def base_light_ids(scene) -> tuple[tuple, tuple]:
    """(baked, runtime) non-dome lights that belong to the base: in no dynamic light set."""
    dyn = set()
    for ls in scene.light_sets:
        if ls.dynamic:
            dyn.update(int(i) for i in ls.lights)
    baked, runtime = [], []
    for i, l in enumerate(scene.lights):
        if l.kind == "dome" or i in dyn:
            continue
        (baked if l.direct == "baked" else runtime).append(i)
    return tuple(baked), tuple(runtime)


def _tri_emission(scene) -> np.ndarray:
    """(T + 1, 3) float64 emitted radiance per flat triangle (last row 0)."""
    table = np.zeros((len(scene.materials) + 1, 3))
    for i, m in enumerate(scene.materials):
        table[i] = np.asarray(m.emissive, np.float64).reshape(3)
    idx = np.asarray(scene.tri_material, np.int64)
    return np.vstack([table[np.where(idx >= 0, idx, len(scene.materials))], np.zeros((1, 3))])


def door_sampling_box(scene, door) -> tuple[np.ndarray, np.ndarray]:
    """World AABB (lo (3,), hi (3,)) float64: the opening box united with the leaf's bounds."""
    lo = np.minimum(np.asarray(door.opening_min, np.float64), np.asarray(door.opening_max, np.float64))
    hi = np.maximum(np.asarray(door.opening_min, np.float64), np.asarray(door.opening_max, np.float64))
    leaf = np.isin(scene.tri_mesh, np.asarray(door.leaf_meshes, np.int64))
    if leaf.any():
        v = scene.tri_vertices[leaf].reshape(-1, 3)
        lo = np.minimum(lo, v.min(0))
        hi = np.maximum(hi, v.max(0))
    pad = 1e-5 * max(float(np.linalg.norm(hi - lo)), 1e-9)
    return lo - pad, hi + pad


def _box_faces(lo, hi):
    """Six faces (corner s (6,3), edge ex (6,3), edge ey (6,3), outward normal n (6,3), area (6,))."""
    s, ex, ey, nn = [], [], [], []
    d = hi - lo
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            c = lo.copy()
            c[axis] = hi[axis] if side else lo[axis]
            e1 = np.zeros(3); e1[a] = d[a]
            e2 = np.zeros(3); e2[b] = d[b]
            n = np.zeros(3); n[axis] = 1.0 if side else -1.0
            s.append(c); ex.append(e1); ey.append(e2); nn.append(n)
    s, ex, ey, nn = (np.array(x) for x in (s, ex, ey, nn))
    area = np.linalg.norm(np.cross(ex, ey), axis=1)
    return s, ex, ey, nn, area


def swung_leaf(scene, door, degrees: float = 90.0, hinge: str = "min") -> np.ndarray:
    """(t, 3, 3) float64 the leaf's triangles rotated about a vertical hinge edge.

    The door schema carries no hinge, so this is for measuring the leak only: the
    hinge is the vertical (scene up axis) edge of the leaf bounds at the low
    ('min') or high ('max') end of the opening's widest horizontal axis.
    """
    leaf = np.isin(scene.tri_mesh, np.asarray(door.leaf_meshes, np.int64))
    tv = scene.tri_vertices[leaf]
    if tv.size == 0:
        return np.zeros((0, 3, 3))
    up = {"X": 0, "Y": 1, "Z": 2}.get(str(scene.up_axis).upper(), 1)
    v = tv.reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    horiz = [a for a in range(3) if a != up]
    wide = max(horiz, key=lambda a: hi[a] - lo[a])
    pivot = (lo + hi) / 2.0
    pivot[wide] = lo[wide] if hinge == "min" else hi[wide]
    th = np.radians(degrees)
    c, s = np.cos(th), np.sin(th)
    R = np.eye(3)
    a, b = [k for k in range(3) if k != up]
    R[a, a], R[a, b], R[b, a], R[b, b] = c, -s, s, c
    return ((v - pivot) @ R.T + pivot).reshape(-1, 3, 3)


class _Scene:
    """Per-door ray-tracing state: closed/open tracers, leaf mask, radiance lookups."""

    def __init__(self, scene, door, base, extra_blockers):
        from uberbake.bake.transport import TexelLookup
        from uberbake.raytrace import RayTracer

        self.T = scene.n_triangles
        casters = np.array([m.casts_shadows for m in scene.meshes], bool)
        leaf_mesh = np.zeros(len(scene.meshes), bool)
        leaf_mesh[np.asarray(door.leaf_meshes, np.int64)] = True
        self.leaf_tri = np.append(leaf_mesh[scene.tri_mesh], False)     # row T = "no triangle"
        include = (casters & ~leaf_mesh)[scene.tri_mesh]
        tv = scene.tri_vertices
        extra = np.zeros((0, 3, 3)) if extra_blockers is None else np.asarray(extra_blockers, np.float64)
        if extra.size:
            tv = np.concatenate([tv, extra.reshape(-1, 3, 3)])
            include = np.concatenate([include, np.ones(extra.shape[0], bool)])
        self.closed = base.tracer_closed
        self.open = RayTracer(tv, include=include, diagonal=scene.diagonal)
        self.open_shadow = {}
        for i, tr in (base.shadow_tracers or {}).items():
            link = scene.lights[i].shadow_link
            link = np.ones(len(scene.meshes), bool) if link is None else np.asarray(link, bool)
            inc = (link & casters & ~leaf_mesh)[scene.tri_mesh]
            if extra.size:
                inc = np.concatenate([inc, np.ones(extra.shape[0], bool)])
            self.open_shadow[i] = RayTracer(tv, include=inc, diagonal=scene.diagonal)
        self.lookup = TexelLookup(base.atlas, base.texels)
        self.emission = _tri_emission(scene)
        self.sky = base.sky
        self.n_tex = int(base.texels.n)

    def texel_value(self, hits, dirs, L_tex, *, emission: bool, sky: bool):
        """(m, 3) radiance along -dirs at open-state hits (front faces only).

        L_tex : (n_texels, 3) float64 texel outgoing radiance (bilinear taps).
        Hits on ``extra_blockers`` absorb; back faces reflect and emit nothing;
        misses give sky(dir) when ``sky`` (0 otherwise). Returns (value (m,3),
        surface part (m,3), sky part (m,3)).
        """
        tri = hits.tri
        m = tri.shape[0]
        hit = tri >= 0
        scene_hit = hit & (tri < self.T)
        front = scene_hit & (np.einsum("ij,ij->i", np.asarray(dirs, np.float64), hits.ng.astype(np.float64)) < 0)
        tri_s = np.where(front, tri, -1)
        cols, w, _ = self.lookup.footprint(tri_s, hits.u, hits.v)
        Lp = np.vstack([np.asarray(L_tex, np.float64).reshape(-1, 3), np.zeros((1, 3))])
        surf = np.einsum("mk,mkc->mc", w.astype(np.float64), Lp[np.where(cols >= 0, cols, self.n_tex)])
        if emission:
            surf += self.emission[np.where(front, tri, self.T)]
        skyv = np.zeros((m, 3))
        if sky and self.sky is not None:
            mi = np.flatnonzero(~hit)
            if mi.size:
                skyv[mi] = np.asarray(self.sky(np.asarray(dirs)[mi]), np.float64).reshape(-1, 3)
        return surf, skyv, front, cols, w


# -- box sampling ------------------------------------------------------------------------
def _box_solid_angles(p, faces, lo, hi):
    """Per-receiver face solid angles (n, 6) float64 of the faces it sees (0 otherwise)."""
    from uberbake.bake.direct import _spherical_rect

    s, ex, ey, nn, area = faces
    n = p.shape[0]
    tol = 1e-9 * max(float(np.linalg.norm(hi - lo)), 1e-12)
    inside = np.all((p >= lo - tol) & (p <= hi + tol), axis=1)
    centre = s + 0.5 * (ex + ey)
    om = np.zeros((n, 6))
    u0 = np.full((n, 1, 2), 0.5)
    for f in range(6):
        side = ((p - centre[f]) @ nn[f])
        sees = np.where(inside, side < -tol, side > tol)
        idx = np.flatnonzero(sees)
        if idx.size == 0:
            continue
        _, _, omega = _spherical_rect(p[idx], s[f], ex[f], ey[f], u0[idx])
        omega = np.where(np.isfinite(omega) & (omega > 0), omega, 0.0)
        # area-sampling solid angle estimate as a floor (tiny faces lose digits)
        d = centre[f] - p[idx]
        dd = np.maximum((d * d).sum(1), 1e-300)
        approx = area[f] * np.abs(d @ nn[f]) / dd ** 1.5
        om[idx, f] = np.where(omega > _MIN_SPHERICAL, omega, np.minimum(approx, 2 * np.pi))
    return om


def _sample_box(p, om, faces, k, rng):
    """k directions per receiver, uniform-ish in the box's solid angle.

    p (n,3); om (n,6) from _box_solid_angles. Returns wi (n,k,3) unit, pdf (n,k)
    solid-angle pdf (0 = invalid sample).
    """
    from uberbake.bake.direct import _spherical_rect

    s, ex, ey, nn, area = faces
    n = p.shape[0]
    tot = om.sum(1)
    P = om / np.where(tot > 0, tot, 1.0)[:, None]
    cdf = np.cumsum(P, axis=1)
    u = sampling.stratified_2d(n, k, rng)
    us = rng.random((n, k))                     # face choice (independent of the 2-D strata)
    face = np.minimum((us[..., None] >= cdf[:, None, :]).sum(-1), 5)
    wi = np.zeros((n, k, 3))
    pdf = np.zeros((n, k))
    for f in range(6):
        ri, si = np.nonzero((face == f) & (P[:, f:f + 1] > 0))
        if ri.size == 0:
            continue
        pp = p[ri]
        uu = u[ri, si][:, None, :]
        sph = om[ri, f] > _MIN_SPHERICAL
        x = np.empty((ri.size, 3))
        pf = np.empty(ri.size)
        if sph.any():
            # the spherical set-up once per (receiver, face): pack the face's slots per row
            j = np.flatnonzero(sph)
            rows, row_of = np.unique(ri[j], return_inverse=True)
            sel = np.zeros((n, k), bool)
            sel[ri[j], si[j]] = True
            rank = (np.cumsum(sel, axis=1) - 1)[ri[j], si[j]]
            cnt = sel[rows].sum(1)
            U = np.full((rows.size, int(cnt.max()), 2), 0.5)
            U[row_of, rank] = uu[j, 0]
            pts, pdf_s, omega = _spherical_rect(p[rows], s[f], ex[f], ey[f], U)
            x[j] = pts[row_of, rank]
            pdf_r = np.where(np.isfinite(pdf_s) & (omega > 0), pdf_s, 0.0)
            pf[j] = pdf_r[row_of]
        if (~sph).any():
            j = np.flatnonzero(~sph)
            xa = s[f] + uu[j, 0, 0:1] * ex[f] + uu[j, 0, 1:2] * ey[f]
            d = xa - pp[j]
            dd = np.linalg.norm(d, axis=1)
            c = np.abs(d @ nn[f]) / np.maximum(dd, 1e-300)
            x[j] = xa
            pf[j] = np.where(c > 1e-9, dd * dd / (area[f] * np.maximum(c, 1e-9)), 0.0)
        d = x - pp
        w = _unit(d)
        wi[ri, si] = w
        pdf[ri, si] = P[ri, f] * pf
    pdf = np.where(np.isfinite(pdf), pdf, 0.0)
    return wi, pdf


def _accumulate(rows, c, Y, vals, m):
    """Per-receiver sums of ray contributions, one pass.

    rows (r,) int sorted receiver index of each ray (in [0, m)); c (r,) float64
    cos x weight; Y (r, nc) float64 SH basis x weight; vals: list of (r, 3) float64
    radiances. Returns a list of (E (m, 3), H (m, nc, 3)) float64, one per vals entry.
    """
    nc = Y.shape[1]
    V = np.empty((rows.size, len(vals), 1 + nc, 3))
    for i, v in enumerate(vals):
        V[:, i, 0] = c[:, None] * v
        V[:, i, 1:] = Y[:, :, None] * v[:, None, :]
    out = np.zeros((m, len(vals), 1 + nc, 3))
    if rows.size:
        start = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        out[rows[start]] = np.add.reduceat(V, start, axis=0)
    return [(out[:, i, 0], out[:, i, 1:]) for i in range(len(vals))]


# -- component 1: direct through the door -----------------------------------------------
def _direct_through(ds, base, recv, faces, lo, hi, k, rng, nc, sh_order, progress):
    """Irradiance and SH at receivers ``recv`` from what lies beyond the opening.

    Returns E_surf (r,3) (base L_out + emission beyond), E_sky (r,3), SH_surf,
    SH_sky (r,nc,3), rays.
    """
    from uberbake.encode.sh import sh_basis

    tex = base.texels
    r = recv.size
    E_s = np.zeros((r, 3)); E_k = np.zeros((r, 3))
    H_s = np.zeros((r, nc, 3)); H_k = np.zeros((r, nc, 3))
    rays = 0
    step = max(1, _CHUNK_RAYS // k)
    for a in range(0, r, step):
        b = min(r, a + step)
        idx = recv[a:b]
        p = tex.position[idx].astype(np.float64)
        nrm = tex.normal[idx].astype(np.float64)
        gn = tex.geo_normal[idx].astype(np.float64)
        om = _box_solid_angles(p, faces, lo, hi)
        wi, pdf = _sample_box(p, om, faces, k, rng)
        cos = np.einsum("nkj,nj->nk", wi, nrm)
        ok = (pdf > 0) & (cos > 0) & (np.einsum("nkj,nj->nk", wi, gn) > 0)
        ri, si = np.nonzero(ok)
        if ri.size == 0:
            continue
        org = ds.closed.offset(p, gn)[ri]
        d = wi[ri, si]
        hc = ds.closed.intersect(org, d)
        rays += ri.size
        through = ds.leaf_tri[np.where(hc.tri >= 0, hc.tri, ds.T)]
        j = np.flatnonzero(through)
        if j.size == 0:
            continue
        ho = ds.open.intersect(org[j], d[j])
        rays += j.size
        surf, skyv, _, _, _ = ds.texel_value(ho, d[j], base.base_L_out, emission=True, sky=True)
        rr, ss = ri[j], si[j]
        wgt = 1.0 / (pdf[rr, ss] * k)
        Y = sh_basis(d[j], sh_order) * wgt[:, None]                     # (m, nc)
        c = cos[rr, ss] * wgt
        (es, hs), (ek, hk) = _accumulate(rr, c, Y, [surf, skyv], b - a)
        E_s[a:b] += es; H_s[a:b] += hs; E_k[a:b] += ek; H_k[a:b] += hk
        progress("door direct", b, r)
    return E_s, E_k, H_s, H_k, rays


def _direct_gather(ds, base, recv, k, rng, nc, sh_order, cosine_fraction, progress):
    """Unguided component 1: what lies beyond the opening, by plain hemisphere gathering.

    The transport's own sampler (defensive mixture p = f cos/pi + (1-f)/(2 pi),
    f = ``cosine_fraction``, stratified) from every receiver in ``recv``: a ray counts
    when its closed-state closest hit is a leaf triangle and then carries what the
    open state sees (the rule of ``_direct_through``), weighted 1/(k p). Same target
    and same returns as ``_direct_through``: E_surf (r,3), E_sky (r,3), SH_surf,
    SH_sky (r,nc,3) float64, rays. This is what a baker without the door's box does.
    """
    from uberbake.bake.transport import _gather_dirs
    from uberbake.encode.sh import sh_basis

    tex = base.texels
    r = recv.size
    E_s = np.zeros((r, 3)); E_k = np.zeros((r, 3))
    H_s = np.zeros((r, nc, 3)); H_k = np.zeros((r, nc, 3))
    rays = 0
    step = max(1, _CHUNK_RAYS // k)
    for a in range(0, r, step):
        b = min(r, a + step)
        idx = recv[a:b]
        p = tex.position[idx].astype(np.float64)
        nrm = tex.normal[idx].astype(np.float64)
        gn = tex.geo_normal[idx].astype(np.float64)
        dirs, cos, pdf = _gather_dirs(nrm, k, rng, cosine_fraction)           # float32
        ok = (pdf > 0) & (cos > 0) & (np.einsum("nkj,nj->nk", dirs, gn.astype(np.float32)) > 0)
        ri, si = np.nonzero(ok)
        if ri.size == 0:
            continue
        org = ds.closed.offset(p, gn)[ri]
        d = dirs[ri, si]
        hc = ds.closed.intersect(org, d)
        rays += ri.size
        j = np.flatnonzero(ds.leaf_tri[np.where(hc.tri >= 0, hc.tri, ds.T)])
        if j.size == 0:
            continue
        dj = _unit(d[j].astype(np.float64))
        ho = ds.open.intersect(org[j], dj)
        rays += j.size
        surf, skyv, _, _, _ = ds.texel_value(ho, dj, base.base_L_out, emission=True, sky=True)
        rr, ss = ri[j], si[j]
        wgt = 1.0 / (k * pdf[rr, ss].astype(np.float64))
        c = np.einsum("mj,mj->m", dj, nrm[rr]) * wgt
        Y = sh_basis(dj, sh_order) * wgt[:, None]
        (es, hs), (ek, hk) = _accumulate(rr, c, Y, [surf, skyv], b - a)
        E_s[a:b] += es; H_s[a:b] += hs; E_k[a:b] += ek; H_k[a:b] += hk
        progress("door direct", b, r)
    return E_s, E_k, H_s, H_k, rays


def _lights_through(scene, ds, base, ids, points, normals, geo, receiver_mesh, n_samples, seed, sh_order):
    """Open-minus-closed direct light of lights ``ids`` (same random streams): (E, sh, rays)."""
    from uberbake.bake.direct import direct_light

    nc = (sh_order + 1) ** 2
    n = points.shape[0]
    if not ids or n == 0:
        return np.zeros((n, 3)), np.zeros((n, nc, 3)), 0
    kw = dict(n_samples=n_samples, sh_order=sh_order, geo_normals=geo, include_dome=False)
    do = direct_light(scene.lights, ids, ds.open, points, normals, receiver_mesh, rng=np.random.default_rng(seed),
                      shadow_tracers=ds.open_shadow, **kw)
    dc = direct_light(scene.lights, ids, ds.closed, points, normals, receiver_mesh,
                      rng=np.random.default_rng(seed), shadow_tracers=base.shadow_tracers or {}, **kw)
    E = np.maximum(do.E - dc.E, 0.0)
    sh = do.sh - dc.sh
    return E, sh, do.rays + dc.rays


# -- photons and the guide ---------------------------------------------------------------
@dataclass(frozen=True)
class _Clusters:
    centre: np.ndarray     # (K, 3)
    radius: np.ndarray     # (K,)
    normal: np.ndarray     # (K, 3)
    flux: np.ndarray       # (K,) reflected luminance flux


def _shoot_photons(scene, ds, base, faces, n_photons, rng, light_ids, n_light_samples, box):
    """Shadow photons from the opening: landing points and reflected flux.

    Returns (pos (m,3), normal (m,3), flux (m,) luminance, rays, flow) where flow is
    the luminance flux through the opening (W-equivalent, both directions).
    """

    s, ex, ey, nn, area = faces
    A = float(area.sum())
    M = int(n_photons)
    if M <= 0 or A <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0, 0.0
    f = np.minimum(np.searchsorted(np.cumsum(area) / A, rng.random(M), side="right"), 5)
    uv = rng.random((M, 2))
    x = s[f] + uv[:, 0:1] * ex[f] + uv[:, 1:2] * ey[f]
    loc, _ = sampling.cosine_hemisphere(rng.random((M, 2)))
    w = _unit(sampling.to_world(loc, nn[f]))
    eps = 1e-4 * float(np.linalg.norm(s[0] - (s[1] + ex[1] + ey[1]))) + ds.closed.epsilon(x)
    org = x - nn[f] * eps[:, None]
    rays = 0
    # radiance flowing through: backward rays, counted when the closed leaf blocks them
    hc = ds.closed.intersect(org, -w)
    rays += M
    thr = np.flatnonzero(ds.leaf_tri[np.where(hc.tri >= 0, hc.tri, ds.T)])
    srcs_o, srcs_w, srcs_phi = [], [], []
    if thr.size:
        ho = ds.open.intersect(org[thr], -w[thr])
        rays += thr.size
        surf, skyv, _, _, _ = ds.texel_value(ho, -w[thr], base.base_L_out, emission=True, sky=True)
        phi = (surf + skyv) @ LUMA * np.pi * A / M
        srcs_o.append(org[thr]); srcs_w.append(w[thr]); srcs_phi.append(phi)
    # base lights through the opening: one photon per origin and light, sent along
    # the direction from the light (a guide only: exact for small lights)
    reaching = set(base.lights_reaching(scene, light_ids, *box))
    for li in light_ids:
        nrm = -nn[f]
        seed = _seed(rng)                 # drawn for every light: culling keeps the others' streams
        if li not in reaching:
            continue
        E, _, r = _lights_through(scene, ds, base, [li], org, nrm, nrm, np.full(M, -1),
                                  n_light_samples, seed, 0)
        rays += r
        lum = E @ LUMA
        j = np.flatnonzero(lum > 0)
        if j.size == 0:
            continue
        L = scene.lights[li]
        m = np.asarray(L.world_from_light, np.float64)
        if L.kind == "distant":
            dl = np.broadcast_to(-_unit(m[2, :3]), (j.size, 3)).copy()
        else:
            dl = _unit(org[j] - m[3, :3])
        good = (dl * nn[f][j]).sum(1) > 0
        j, dl = j[good], dl[good]
        srcs_o.append(org[j]); srcs_w.append(dl); srcs_phi.append(lum[j] * A / M)
    if not srcs_o:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), rays, 0.0
    o = np.concatenate(srcs_o); d = np.concatenate(srcs_w); phi = np.concatenate(srcs_phi)
    flow = float(phi.sum())
    h = ds.open.intersect(o, d)
    rays += o.shape[0]
    alb = np.asarray(base.texels.albedo, np.float64)
    _, _, front, cols, wts = ds.texel_value(h, d, np.zeros((ds.n_tex, 3)), emission=False, sky=False)
    ap = np.vstack([alb, np.zeros((1, 3))])
    rho = np.einsum("mk,mkc->mc", wts.astype(np.float64), ap[np.where(cols >= 0, cols, ds.n_tex)]) @ LUMA
    keep = front & (cols.max(1) >= 0) & (rho > 0) & (phi > 0)
    pos = o[keep] + d[keep] * h.t[keep, None].astype(np.float64)
    ng = _unit(h.ng[keep].astype(np.float64))
    return pos, ng, phi[keep] * rho[keep], rays, flow


def _cluster(pos, nrm, flux, cell: float) -> _Clusters:
    """Bin photon landings by (voxel of size ``cell``, dominant normal axis and sign)."""
    if pos.shape[0] == 0:
        z = np.zeros((0, 3))
        return _Clusters(z, np.zeros(0), z, np.zeros(0))
    vox = np.floor(pos / cell).astype(np.int64)
    ax = np.argmax(np.abs(nrm), axis=1)
    sg = (nrm[np.arange(nrm.shape[0]), ax] > 0).astype(np.int64)
    key = np.concatenate([vox, (ax * 2 + sg)[:, None]], axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    K = int(inv.max()) + 1
    F = np.bincount(inv, flux, minlength=K)
    Fs = np.where(F > 0, F, 1.0)
    c = np.stack([np.bincount(inv, flux * pos[:, i], minlength=K) for i in range(3)], 1) / Fs[:, None]
    nm = _unit(np.stack([np.bincount(inv, flux * nrm[:, i], minlength=K) for i in range(3)], 1))
    dist = np.linalg.norm(pos - c[inv], axis=1)
    rad = np.zeros(K)
    np.maximum.at(rad, inv, dist)
    rad = np.maximum(rad, 0.25 * cell)
    order = np.argsort(-F)
    cum = np.cumsum(F[order]) / max(F.sum(), 1e-300)
    nkeep = min(MAX_CLUSTERS, int(np.searchsorted(cum, 0.995)) + 1)
    sel = order[:nkeep]
    sel = sel[F[sel] > 0]
    return _Clusters(c[sel], rad[sel] * 1.05, nm[sel], F[sel])


def _texel_area(scene, atlas, texels) -> np.ndarray:
    """(n,) float64 world area of each texel: coverage x (world area / atlas pixel area
    of its triangle); 1 / texels_per_unit^2 where the triangle's pixel area is degenerate."""
    tri = np.asarray(texels.tri, np.int64)
    v = np.asarray(scene.tri_vertices, np.float64)[tri]
    wa = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    uv = np.asarray(atlas.tri_uv_px, np.float64)[tri]
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    pa = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    tpu = max(float(atlas.texels_per_unit), 1e-12)
    per_px = np.where(pa > 1e-9, wa / np.where(pa > 1e-9, pa, 1.0), 1.0 / (tpu * tpu))
    return np.asarray(texels.coverage, np.float64) * per_px


def _radiance_clusters(pos, nrm, L1, area, cell: float) -> _Clusters:
    """Clusters of the door-lit texels' reflected flux (no rays).

    pos (n,3), nrm (n,3) float64 texel points and normals; L1 (n,3) float64 their
    outgoing radiance (albedo/pi * door-direct E); area (n,) float64 world areas.
    Flux per texel = luminance(L1) * pi * area (a Lambertian emitter's exitance x
    area), binned as the photons are (``_cluster``).
    """
    flux = np.maximum(L1 @ LUMA, 0.0) * np.pi * np.maximum(area, 0.0)
    j = np.flatnonzero(flux > 0)
    return _cluster(pos[j], nrm[j], flux[j], cell)


def _merge_clusters(a: _Clusters, b: _Clusters, wa: float = 0.5) -> _Clusters:
    """Both clusters sets, fluxes weighted wa and 1 - wa (a guide only)."""
    return _Clusters(np.concatenate([a.centre, b.centre]), np.concatenate([a.radius, b.radius]),
                     np.concatenate([a.normal, b.normal]), np.concatenate([wa * a.flux, (1.0 - wa) * b.flux]))


def _guide_weights(p, nrm, cl: _Clusters, box, top: int = 8):
    """Per-receiver guide: its ``top`` best same-side clusters, plus the opening.

    Clusters on the other side of the opening's plane (its thinnest axis) are
    reachable only through the opening, so their score goes to an "opening"
    lobe (directions uniform in the opening box's solid angle) instead of cones
    aimed through the wall. The score ~ flux * cos_receiver * (0.2 + cos_cluster)
    / d^2 is the cluster's contribution up to visibility; any choice keeps the
    estimator unbiased (the pdfs are evaluated exactly).
    Returns P (n, J) cluster selection probabilities (rows sum to 1, or 0), omc
    (n, J) cone 1 - cos_max, axes (n, J, 3), q_box (n,) probability of the
    opening lobe.
    """
    lo, hi = box
    ax = int(np.argmin(hi - lo))
    c0 = 0.5 * (lo[ax] + hi[ax])
    d = cl.centre[None, :, :] - p[:, None, :]
    dist = np.linalg.norm(d, axis=2)
    w = d / np.where(dist > 0, dist, 1.0)[..., None]
    cos_r = np.einsum("nkj,nj->nk", w, nrm)
    cos_c = -np.einsum("nkj,kj->nk", w, cl.normal)
    far = dist > cl.radius[None, :] * 1.001
    sin2 = np.where(far, (cl.radius[None, :] / np.where(far, dist, 1.0)) ** 2, 1.0)
    omc = sin2 / (1.0 + np.sqrt(np.maximum(0.0, 1.0 - sin2)))
    score = cl.flux[None, :] * np.maximum(cos_r + np.sqrt(sin2), 0.0) * (0.2 + np.maximum(cos_c, 0.0)) \
        / np.maximum(dist * dist, 1e-300)
    score = np.where(far, score, 0.0)
    other = (np.sign(p[:, ax] - c0)[:, None] * np.sign(cl.centre[:, ax] - c0)[None, :]) < 0
    s_box = np.where(other, score, 0.0).sum(1)
    score = np.where(other, 0.0, score)
    K = score.shape[1]
    if K > top:
        j = np.argpartition(-score, top - 1, axis=1)[:, :top]
        rows = np.arange(score.shape[0])[:, None]
        score, omc, w, far = score[rows, j], omc[rows, j], w[rows, j], far[rows, j]
    tot = score.sum(1)
    P = score / np.where(tot > 0, tot, 1.0)[:, None]
    q_box = s_box / np.where(s_box + tot > 0, s_box + tot, 1.0)
    return P, np.where(far & (P > 0), omc, 0.0), w, q_box


def _guide_pdf(dirs, P, omc, axes):
    """Solid-angle pdf (n, k) of the cluster-cone mixture at dirs (n, k, 3)."""
    n, k = dirs.shape[:2]
    K = P.shape[1]
    out = np.zeros((n, k))
    if K == 0:
        return out
    dens = np.where(omc > 0, P / (2 * np.pi * np.where(omc > 0, omc, 1.0)), 0.0)   # (n, K)
    step = max(1, _GUIDE_EVAL // max(k * K, 1))
    for a in range(0, n, step):
        b = min(n, a + step)
        c = np.einsum("nkj,nqj->nkq", dirs[a:b], axes[a:b])                         # (r, k, K)
        inside = (1.0 - c) <= omc[a:b, None, :]
        out[a:b] = np.where(inside, dens[a:b, None, :], 0.0).sum(-1)
    return out


# -- component 2: one guided bounce ------------------------------------------------------
_PHI = 0.6180339887498949        # golden-ratio stride of the per-slot lobe choice
_ENTRANCE_SHARE = 0.5            # share of the opening lobe aimed at the receiver-side entrance; the rest
#                                  at the mid-plane (docs/doors.md: 0.5 is within 1.2x of the best of both)


def _opening_rect(lo, hi, plane: str = "mid"):
    """A rectangle across the box's thinnest axis: its mid-plane (``plane='mid'``) or
    its face at the low / high end of that axis (``'lo'`` / ``'hi'``: the opening's
    entrance on a receiver's side, which every ray into the tunnel crosses).

    Returns (s (3,) corner, ex (3,), ey (3,) edges, n (3,) unit normal, axis int).
    """
    ax = int(np.argmin(hi - lo))
    a, b = (ax + 1) % 3, (ax + 2) % 3
    s = np.asarray(lo, np.float64).copy()
    s[ax] = {"mid": 0.5 * (lo[ax] + hi[ax]), "lo": lo[ax], "hi": hi[ax]}[plane]
    ex = np.zeros(3); ex[a] = hi[a] - lo[a]
    ey = np.zeros(3); ey[b] = hi[b] - lo[b]
    n = np.zeros(3); n[ax] = 1.0
    return s, ex, ey, n, ax


def _rect_solid_angle(p, rect):
    """(n,) float64 solid angle of the rectangle ``rect`` seen from points p (n, 3)."""
    from uberbake.bake.direct import _spherical_rect

    s, ex, ey, nn, _ = rect
    if p.shape[0] == 0:
        return np.zeros(0)
    _, _, om = _spherical_rect(p, s, ex, ey, np.full((p.shape[0], 1, 2), 0.5))
    return np.where(np.isfinite(om) & (om > 0), om, 0.0)


def _rect_pdf(p, dirs, rect, omega):
    """Solid-angle pdf (n, k) of ``_sample_rect`` at unit dirs (n, k, 3) from p (n, 3).

    omega (n,) from _rect_solid_angle: uniform in solid angle (1/omega) where
    omega > _MIN_SPHERICAL, area sampling (t^2 / (A |cos|)) below; 0 off the rectangle.
    """
    s, ex, ey, nn, _ = rect
    A = float(np.linalg.norm(np.cross(ex, ey)))
    dn = dirs @ nn                                                        # (n, k)
    h = (s - p) @ nn                                                      # (n,)
    ok = np.abs(dn) > 1e-12
    t = np.where(ok, h[:, None] / np.where(ok, dn, 1.0), -1.0)
    rel = p - s
    ex2, ey2 = float(ex @ ex), float(ey @ ey)
    ua = ((rel @ ex)[:, None] + t * (dirs @ ex)) / ex2
    ub = ((rel @ ey)[:, None] + t * (dirs @ ey)) / ey2
    hit = ok & (t > 0) & (ua >= 0) & (ua <= 1) & (ub >= 0) & (ub <= 1)
    sph = (omega > _MIN_SPHERICAL)[:, None]
    inv = np.where(omega > 0, 1.0 / np.where(omega > 0, omega, 1.0), 0.0)[:, None]
    area = t * t / (A * np.maximum(np.abs(dn), 1e-12))
    return np.where(hit, np.where(sph, inv, area), 0.0)


def _sample_rect(p, u, sel, rect, omega):
    """Directions toward the rectangle for the selected slots.

    p (n, 3) receivers; u (n, k, 2) uniforms; sel (n, k) bool slots to sample;
    omega (n,) from _rect_solid_angle. Spherical-rectangle sampling where
    omega > _MIN_SPHERICAL (its per-receiver set-up done once per receiver: the
    selected slots are packed into an (rows, max count) block), area sampling
    elsewhere; the pdf is ``_rect_pdf``. Returns (ri, si, dirs (m, 3) float64 unit)
    for the m selected slots.
    """
    from uberbake.bake.direct import _spherical_rect

    s, ex, ey, nn, _ = rect
    ri, si = np.nonzero(sel)
    x = s + u[ri, si, 0:1] * ex + u[ri, si, 1:2] * ey                    # area samples
    sph_row = omega > _MIN_SPHERICAL
    use = sph_row[ri]
    if use.any():
        rank = np.cumsum(sel, axis=1) - 1                                 # slot's rank among its row's picks
        rows, row_of = np.unique(ri[use], return_inverse=True)
        cnt = sel[rows].sum(1)
        U = np.full((rows.size, int(cnt.max()), 2), 0.5)
        rk = rank[ri[use], si[use]]
        U[row_of, rk] = u[ri[use], si[use]]
        pts, _, _ = _spherical_rect(p[rows], s, ex, ey, U)
        x[use] = pts[row_of, rk]
    return ri, si, _unit(x - p[ri])


def _opening_share(p, nrm, cl: _Clusters, box):
    """(n,) float64 share of each receiver's photon-cluster score lying on the other
    side of the opening's plane (light that can only arrive through the opening).

    Score ~ flux * max(cos_receiver + sin_cone, 0) * (0.2 + cos_cluster) / d^2, the
    cluster's contribution up to visibility (as in ``_guide_weights``).
    """
    lo, hi = box
    ax = int(np.argmin(hi - lo))
    c0 = 0.5 * (lo[ax] + hi[ax])
    n = p.shape[0]
    K = cl.flux.size
    if K == 0 or n == 0:
        return np.zeros(n)
    d = cl.centre[None, :, :] - p[:, None, :]
    dist2 = np.einsum("nkj,nkj->nk", d, d)
    dist = np.sqrt(dist2)
    inv = 1.0 / np.where(dist > 0, dist, 1.0)
    cos_r = np.einsum("nkj,nj->nk", d, nrm) * inv
    cos_c = -np.einsum("nkj,kj->nk", d, cl.normal) * inv
    far = dist > cl.radius[None, :] * 1.001
    sin_c = np.where(far, cl.radius[None, :] * inv, 1.0)
    score = cl.flux[None, :] * np.maximum(cos_r + sin_c, 0.0) * (0.2 + np.maximum(cos_c, 0.0)) \
        / np.maximum(dist2, 1e-300)
    score = np.where(far, score, 0.0)
    other = (np.sign(p[:, ax] - c0)[:, None] * np.sign(cl.centre[:, ax] - c0)[None, :]) < 0
    tot = score.sum(1)
    s_box = np.where(other, score, 0.0).sum(1)
    return np.where(tot > 0, s_box / np.where(tot > 0, tot, 1.0), 0.0)


def _bounce(ds, base, recv, L1, cl, box, faces, k, guided, guide_fraction, cluster_share, rng, nc, sh_order,
            cosine_fraction, progress):
    """Gather ``L1`` (n_texels,3) texel radiance at receivers through the open scene.

    Guided: every receiver's k rays are split between three lobes by a per-slot
    choice that is independent of the ray (slot j takes lobe by frac(j * phi + u_r)
    against cumulative shares, u_r uniform per receiver, so slot j is in each lobe
    with exactly that lobe's share):

    * the opening, share a_b = guide_fraction * q (q from ``_opening_share``):
      spherical-rectangle sampling of the box face on the receiver's side of the
      opening's mid-plane (the entrance every ray into the tunnel crosses, so the
      tunnel's near-half walls are in the lobe) for ``_ENTRANCE_SHARE`` of it, and of
      the mid-plane (tighter around what lies beyond) for the rest;
    * photon-cluster cones with share a_c = guide_fraction * (1 - q) * cluster_share
      (only receivers with a_c > 0 pay for the cone pdf);
    * the transport's defensive hemisphere mixture p_h with the rest (>= 1 - guide_fraction).

    Every ray is weighted by 1 / (k (a_b p_b + a_c p_c + a_h p_h)), the balance
    heuristic with all pdfs exact, so the estimate is unbiased for any shares.
    Receivers with q = 0 and no cones (most of the lit side) cost what an unguided
    receiver costs. All lobes share one stratified (n, k, 2) uniform array: the
    lobe of a slot is independent of its uniforms, so each lobe's samples sum to
    an unbiased estimate of its part.
    Returns E (r, 3), H (r, nc, 3), rays.
    """
    from uberbake.encode.sh import sh_basis

    tex = base.texels
    r = recv.size
    E = np.zeros((r, 3))
    H = np.zeros((r, nc, 3))
    rays = 0
    K = cl.flux.size
    use_guide = guided and K > 0 and guide_fraction > 0
    gf = float(np.clip(guide_fraction, 0.0, 1.0))
    lo, hi = box
    # the opening lobe aims at the box face on the receiver's own side (the opening's
    # entrance there): light from beyond it, the whole tunnel (jambs, lintel, sill) included,
    # can only arrive through it. The mid-plane missed the tunnel's near half, lit by its
    # far half's texels through bilinear taps (docs/doors.md, far side)
    rects = (_opening_rect(lo, hi, "lo"), _opening_rect(lo, hi, "hi"), _opening_rect(lo, hi, "mid"))
    ax_o = rects[0][4]
    c_o = 0.5 * (lo[ax_o] + hi[ax_o])
    slot = (np.arange(k) * _PHI) % 1.0
    step = max(1, _CHUNK_RAYS // k)
    for a in range(0, r, step):
        b = min(r, a + step)
        idx = recv[a:b]
        p = tex.position[idx].astype(np.float64)
        nrm = tex.normal[idx].astype(np.float64)
        gn = tex.geo_normal[idx].astype(np.float64)
        m = b - a
        u = sampling.stratified_2d(m, k, rng)
        dl, _ = sampling.mixture_hemisphere(u, cosine_fraction)
        dirs = _unit(sampling.to_world(dl, nrm[:, None, :]))                    # (m, k, 3)
        a_b = np.zeros(m)
        a_c = np.zeros(m)
        rows_c = np.zeros(0, np.int64)
        gb = rows_c
        if use_guide:
            q = _opening_share(p, nrm, cl, box)
            hi_side = p[:, ax_o] > c_o                                         # which entrance
            inside = np.all((p >= lo) & (p <= hi), axis=1)
            # omega (m, 3) per rect; frac (m, 3): the opening lobe's split between them.
            # Receivers inside the box keep a_b = 0 (aiming them at the mid-plane was measured
            # worse than the hemisphere: docs/doors.md)
            omega = np.zeros((m, 3))
            frac = np.zeros((m, 3))
            sees = np.zeros(m, bool)
            for r_, rect in enumerate(rects):
                j = np.flatnonzero(~inside & ((hi_side if r_ == 1 else ~hi_side) if r_ < 2 else True))
                if j.size == 0:
                    continue
                omega[j, r_] = _rect_solid_angle(p[j], rect)
                if r_ < 2:                                   # the entrance: is it above the horizon?
                    cn = np.stack([rect[0], rect[0] + rect[1], rect[0] + rect[2], rect[0] + rect[1] + rect[2]])
                    sees[j] = (np.einsum("ncj,nj->nc", cn[None] - p[j, None], nrm[j]) > 0).any(1)
            ent = np.where(hi_side, 1, 0)
            rr_ = np.arange(m)
            frac[rr_, ent] = np.where(omega[:, 2] > 0, _ENTRANCE_SHARE, 1.0)
            frac[:, 2] = 1.0 - frac[rr_, ent]
            a_b = np.where((omega[rr_, ent] > 0) & ~inside & sees, gf * q, 0.0)
            if cluster_share > 0:
                a_c = gf * (1.0 - q) * float(cluster_share)
            v = (slot[None, :] + rng.random((m, 1))) % 1.0                     # (m, k)
            in_b = v < a_b[:, None]
            in_c = (~in_b) & (v < (a_b + a_c)[:, None])
            gb = np.flatnonzero(a_b > 0)
            cum = np.cumsum(frac, axis=1) * a_b[:, None]                       # (m, 3)
            gbs = []
            for r_, rect in enumerate(rects):
                g_ = gb[frac[gb, r_] > 0]
                gbs.append(g_)
                if g_.size:
                    lo_v = cum[g_, r_ - 1, None] if r_ else 0.0
                    pick = in_b[g_] & (v[g_] >= lo_v) & (v[g_] < cum[g_, r_, None])
                    ri, si, db = _sample_rect(p[g_], u[g_], pick, rect, omega[g_, r_])
                    dirs[g_[ri], si] = db
            rows_c = np.flatnonzero(a_c > 0)
            if rows_c.size:
                P, omc, axes, _ = _guide_weights(p[rows_c], nrm[rows_c], cl, box)
                has_c = P.sum(1) > 0
                a_c[rows_c[~has_c]] = 0.0
                in_c[rows_c[~has_c]] = False
                lc, sc = np.nonzero(in_c[rows_c])
                if lc.size:
                    cdf = np.cumsum(P[lc], axis=1)
                    pick = np.minimum((rng.random((lc.size, 1)) >= cdf).sum(1), P.shape[1] - 1)
                    uu = u[rows_c[lc], sc]
                    o = omc[lc, pick]
                    loc, _ = sampling.uniform_cone(uu, 1.0 - o, one_minus_cos_max=o)
                    dirs[rows_c[lc], sc] = _unit(sampling.to_world(loc, axes[lc, pick]))
        cos = np.einsum("nkj,nj->nk", dirs, nrm)
        a_h = 1.0 - a_b - a_c
        mix = a_h[:, None] * sampling.mixture_pdf(cos, cosine_fraction)
        if use_guide and gb.size:
            for r_, (g_, rect) in enumerate(zip(gbs, rects)):
                if g_.size:
                    mix[g_] += (a_b[g_] * frac[g_, r_])[:, None] * _rect_pdf(p[g_], dirs[g_], rect, omega[g_, r_])
        if rows_c.size:
            live = rows_c[a_c[rows_c] > 0]
            if live.size:
                sel = np.searchsorted(rows_c, live)
                mix[live] += a_c[live, None] * _guide_pdf(dirs[live], P[sel], omc[sel], axes[sel])
        denom = k * mix
        ok = (denom > 0) & (cos > 0) & (np.einsum("nkj,nj->nk", dirs, gn) > 0)
        ri, si = np.nonzero(ok)
        if ri.size == 0:
            continue
        org = ds.open.offset(p, gn)[ri]
        d = dirs[ri, si]
        h = ds.open.intersect(org, d)
        rays += ri.size
        surf, _, _, _, _ = ds.texel_value(h, d, L1, emission=False, sky=False)
        wgt = 1.0 / denom[ri, si]
        c = cos[ri, si] * wgt
        Y = sh_basis(d, sh_order) * wgt[:, None]
        ((eb, hb),) = _accumulate(ri, c, Y, [surf], m)
        E[a:b] += eb
        H[a:b] += hb
        progress("door bounce", b, r)
    return E, H, rays


# -- the bake ---------------------------------------------------------------------------------
def bake_door(scene, door_index: int, *, base: DoorBase, settings, rng: np.random.Generator,
              guided: bool = True, progress=None, n_direct: int | None = None, n_gather: int | None = None,
              n_photons: int | None = None, guide_fraction: float = 0.9, cluster_share: float = 0.0,
              cull_fraction: float | None = None, cluster_size: float | None = None,
              extra_blockers: np.ndarray | None = None, cosine_fraction: float = 0.75,
              guide_source: str = "radiance") -> DoorContribution:
    """Bake door ``scene.doors[door_index]``'s contribution S_door over the closed base.

    Parameters
    ----------
    scene : BakeScene. base : DoorBase (``prepare_base`` or the pipeline's pieces).
    settings : BakeSettings (gather_samples, light_samples, max_bounces, sh_order).
    rng : np.random.Generator; stage seeds are drawn from it up front.
    guided : True: the door's direct light by sampling its box, and the bounce's
        gather rays steered by the guide clusters. False: the unguided door bake a
        plain baker does, the transport's defensive hemisphere mixture for every ray
        of both (same targets, same closed-leaf/open-trace rule, no photons).
    guide_source : the guided bounce's clusters: 'photons' (shadow photons from
        the box), 'radiance' (the direct pass's own door-lit texel radiance, no
        rays; the default: in both test scenes it gives the same per-receiver opening
        shares as the photons, without their rays) or 'both' (half the weight each).
    n_direct : component-1 rays per receiver (guided: toward the box; unguided:
        hemisphere gather rays; default settings.gather_samples).
    n_gather : bounce gather rays per receiver (default settings.gather_samples).
    n_photons : shadow photons (default 8 per direct receiver, at least 2^14).
    guide_fraction : share of a receiver's gather rays aimed at the opening when
        all of its photon-cluster score lies beyond the opening's plane; a receiver
        with share q of its score there aims guide_fraction * q of them (0..1; the
        rest use the defensive hemisphere mixture, which keeps every weight bounded).
    cluster_share : share of the remaining guide rays, guide_fraction * (1 - q),
        aimed at cones around the receiver's best same-side photon clusters.
        Default 0: the cones cost more than they save (docs/doors.md).
    cull_fraction : receivers whose solid angle of the opening box is below
        pi * cull_fraction (irradiance bound below cull_fraction of a hemisphere of
        the brightest radiance seen through it), and bounce receivers whose
        photon-cluster bound is below cull_fraction of the brightest door-direct
        irradiance, are skipped. Default 0.1 * door.receiver_threshold.
    cluster_size : photon cluster cell (default a quarter of the opening's largest side).
    extra_blockers : (m, 3, 3) float triangles that block (absorb) in the open state
        only, e.g. ``swung_leaf(scene, door)`` to measure the leak.
    progress : optional ``progress(stage, done, total)``.

    Returns DoorContribution (receivers with E > 0 in the culled region).
    Bounces: max_bounces = 0 gives the direct part only, 1 adds the guided bounce,
    more add max_bounces - 1 transport bounces.
    """
    progress = progress or _noop
    t_all = time.perf_counter()
    door = scene.doors[door_index]
    tex = base.texels
    n_tex = tex.n
    sh_order = int(settings.sh_order)
    nc = (sh_order + 1) ** 2
    k_d = int(n_direct or settings.gather_samples)
    k_g = int(n_gather or settings.gather_samples)
    cull = 0.1 * float(door.receiver_threshold) if cull_fraction is None else float(cull_fraction)
    seeds = [_seed(rng) for _ in range(4)]
    st = dict(rays=0)

    t0 = time.perf_counter()
    lo, hi = door_sampling_box(scene, door)
    if base.passes_no_light(scene, lo, hi):
        # nothing of the base can flow through: S_door is exactly zero (no rays)
        st.update({k: 0 for k in ("rays_direct", "rays_lights", "rays_photons", "rays_gather",
                                  "n_direct_receivers", "n_direct_gathered", "n_bounce_receivers",
                                  "n_photons_landed", "n_clusters", "receivers_considered")})
        st.update({k: 0.0 for k in ("energy_direct", "energy_bounce", "energy_further",
                                    "energy_dropped_further", "t_setup", "t_direct", "t_lights",
                                    "t_photons", "t_bounce", "t_further")})
        st["no_base_light"] = True
        st["t_total"] = time.perf_counter() - t_all
        return DoorContribution(receivers=np.zeros(0, np.int64), E=np.zeros((0, 3)), sh=np.zeros((0, nc, 3)),
                                stats=st)
    st["no_base_light"] = False
    ds = _Scene(scene, door, base, extra_blockers)
    faces = _box_faces(lo, hi)
    st["t_setup"] = time.perf_counter() - t0

    # receivers: valid, lightmapped, not on a leaf
    recv_mesh = scene.tri_mesh[np.asarray(tex.tri, np.int64)]
    cand = np.asarray(tex.valid, bool) & ~np.isin(recv_mesh, np.asarray(door.leaf_meshes, np.int64))
    pos = tex.position.astype(np.float64)
    nrm = tex.normal.astype(np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    inside = np.all((pos >= lo) & (pos <= hi), axis=1)
    facing = inside | (np.einsum("nkj,nj->nk", corners[None] - pos[:, None], nrm).max(1) > 0)
    c_idx = np.flatnonzero(cand & facing)
    om = _box_solid_angles(pos[c_idx], faces, lo, hi).sum(1) if c_idx.size else np.zeros(0)
    recv1 = c_idx[om >= np.pi * cull]
    st["n_direct_receivers"] = int(recv1.size)

    # 1. direct through the door
    t0 = time.perf_counter()
    drng = np.random.default_rng(seeds[0])
    # receivers inside the box (the opening's jambs, lintel and sill, on its boundary) see
    # it over their whole hemisphere: box sampling would be uniform over the sphere there,
    # worse than the hemisphere sampler, so they gather (unbiased either way)
    box_in = np.all((pos[recv1] >= lo) & (pos[recv1] <= hi), axis=1) if guided else np.ones(recv1.size, bool)
    E_s, E_k = np.zeros((recv1.size, 3)), np.zeros((recv1.size, 3))
    H_s, H_k = np.zeros((recv1.size, nc, 3)), np.zeros((recv1.size, nc, 3))
    r = 0
    for sel, fn in ((~box_in, "box"), (box_in, "gather")):
        if not sel.any():
            continue
        if fn == "box":
            out = _direct_through(ds, base, recv1[sel], faces, lo, hi, k_d, drng, nc, sh_order, progress)
        else:
            out = _direct_gather(ds, base, recv1[sel], k_d, drng, nc, sh_order, cosine_fraction, progress)
        E_s[sel], E_k[sel], H_s[sel], H_k[sel] = out[:4]
        r += out[4]
    st["n_direct_gathered"] = int(box_in.sum())
    st["rays_direct"] = r
    st["t_direct"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    args = (pos[recv1], nrm[recv1], tex.geo_normal[recv1].astype(np.float64), recv_mesh[recv1],
            int(settings.light_samples))
    E_lb, H_lb, r1 = _lights_through(scene, ds, base, base.lights_reaching(scene, base.light_ids, lo, hi),
                                     *args, seeds[1], sh_order)
    E_lr, _, r2 = _lights_through(scene, ds, base, base.lights_reaching(scene, base.runtime_light_ids, lo, hi),
                                  *args, seeds[1] + 1, sh_order)
    st["rays_lights"] = r1 + r2
    st["t_lights"] = time.perf_counter() - t0
    E1_src = np.zeros((n_tex, 3))          # what door-lit texels reflect (incl. run-time direct)
    E1_src[recv1] = E_s + E_k + E_lb + E_lr
    E1 = np.zeros((n_tex, 3))              # what is stored
    E1[recv1] = E_s + E_lb + (E_k if base.sky_stored else 0.0)
    H1 = np.zeros((n_tex, nc, 3))
    H1[recv1] = H_s + H_lb[:, :nc] + (H_k if base.sky_stored else 0.0)

    E_tot = E1.copy()
    H_tot = H1.copy()
    region = np.zeros(n_tex, bool)
    region[recv1] = True
    albedo = np.asarray(tex.albedo, np.float64)
    st.update(rays_photons=0, rays_gather=0, n_bounce_receivers=0, n_photons_landed=0, n_clusters=0,
              energy_bounce=0.0, energy_further=0.0, energy_dropped_further=0.0, t_photons=0.0, t_bounce=0.0,
              t_further=0.0)
    if guide_source not in ("photons", "radiance", "both"):
        raise ValueError(f"guide_source must be 'photons', 'radiance' or 'both', not {guide_source!r}")
    if int(settings.max_bounces) >= 1 and E1_src.any():
        L1 = albedo / np.pi * E1_src
        cell = float(cluster_size) if cluster_size else 0.25 * float((hi - lo).max())
        # clusters of the door-lit texels' own reflected flux (no rays): the bounce
        # receivers' bound in both modes, and a guide source
        t0 = time.perf_counter()
        rcl = _radiance_clusters(pos, nrm, L1, _texel_area(scene, base.atlas, tex), cell)
        st["t_clusters"] = time.perf_counter() - t0
        cl = rcl
        if guided and guide_source != "radiance":
            # photons -> clusters (the guide)
            t0 = time.perf_counter()
            prng = np.random.default_rng(seeds[2])
            M = int(n_photons) if n_photons is not None else max(1 << 14, 8 * max(int(recv1.size), 1))
            ppos, pn, pflux, r, flow = _shoot_photons(scene, ds, base, faces, M, prng,
                                                      tuple(base.light_ids) + tuple(base.runtime_light_ids),
                                                      max(1, int(settings.light_samples) // 8), (lo, hi))
            pcl = _cluster(ppos, pn, pflux, cell)
            cl = pcl if guide_source == "photons" else _merge_clusters(pcl, rcl)
            st.update(rays_photons=r, n_photons_landed=int(ppos.shape[0]), photon_flow=flow,
                      t_photons=time.perf_counter() - t0)
        st["n_clusters"] = int(cl.flux.size)
        # bounce receivers: the texel-cluster flux bound above cull * brightest direct
        e_ref = float((E1_src @ LUMA).max())
        cand2 = np.flatnonzero(cand)
        if rcl.flux.size:
            bound = np.zeros(cand2.size)
            step = max(1, _GUIDE_EVAL // max(rcl.flux.size, 1))
            for a in range(0, cand2.size, step):
                pp = pos[cand2[a:a + step]]
                d = np.linalg.norm(rcl.centre[None] - pp[:, None], axis=2)
                dd = np.maximum(d - rcl.radius[None], 0.0)
                with np.errstate(divide="ignore", over="ignore"):
                    bound[a:a + step] = np.where(dd > 0, rcl.flux[None] / (np.pi * np.maximum(dd, 1e-300) ** 2),
                                                 np.inf).sum(1)
            # cluster fluxes are luminance W; E bound in luminance, vs the door's direct peak
            keep2 = bound >= cull * e_ref
        else:
            keep2 = np.zeros(cand2.size, bool)
        recv2 = np.union1d(cand2[keep2], recv1)
        st["n_bounce_receivers"] = int(recv2.size)
        t0 = time.perf_counter()
        E2, H2, r = _bounce(ds, base, recv2, L1, cl, (lo, hi), faces, k_g, guided, guide_fraction, cluster_share,
                            np.random.default_rng(seeds[3]),
                            nc, sh_order, cosine_fraction, progress)
        st["rays_gather"] = r
        st["t_bounce"] = time.perf_counter() - t0
        E_tot[recv2] += E2
        H_tot[recv2] += H2
        region[recv2] = True
        st["energy_bounce"] = float((E2 @ LUMA).sum())
        # 3. further bounces through the base (closed) operator, leaf light zeroed
        t0 = time.perf_counter()
        tr = base.transport
        leaf_tex = np.isin(recv_mesh, np.asarray(door.leaf_meshes, np.int64))
        Bk = np.zeros((n_tex, 3))
        Bk[recv2] = E2
        acc_src = np.zeros((n_tex, 3))
        further = np.zeros((n_tex, 3))
        for _ in range(max(0, int(settings.max_bounces) - 1)):
            Bk[leaf_tex] = 0.0
            acc_src += Bk
            Bk = np.nan_to_num(tr.apply(albedo / np.pi * Bk, 0)[:, 0], nan=0.0, posinf=0.0, neginf=0.0)
            further += Bk
            if float(Bk.sum()) <= settings.bounce_tolerance * max(float(acc_src.sum()), 1e-300):
                break
        if acc_src.any() and settings.max_bounces > 1:
            Hf = np.nan_to_num(tr.apply(albedo / np.pi * acc_src, slice(1, None)), nan=0.0, posinf=0.0, neginf=0.0)
            ncf = min(nc, Hf.shape[1])
            H_tot[region, :ncf] += Hf[region, :ncf]
        E_tot[region] += further[region]
        st["energy_further"] = float((further[region] @ LUMA).sum())
        st["energy_dropped_further"] = float((np.maximum(further[~region], 0) @ LUMA).sum())
        st["t_further"] = time.perf_counter() - t0

    E_tot = np.maximum(np.nan_to_num(E_tot, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    H_tot = np.nan_to_num(H_tot, nan=0.0, posinf=0.0, neginf=0.0)
    out = np.flatnonzero(region & (E_tot.max(1) > 0))
    st["energy_direct"] = float((E1[recv1] @ LUMA).sum())
    st["rays"] = int(st["rays_direct"] + st["rays_lights"] + st["rays_photons"] + st["rays_gather"])
    st["receivers_considered"] = int(cand.sum())
    st["t_total"] = time.perf_counter() - t_all
    return DoorContribution(receivers=out.astype(np.int64), E=E_tot[out], sh=H_tot[out], stats=st)


# -- a base bake for tests, benchmarks and tools -----------------------------------------------
def prepare_base(scene, settings, *, rng: np.random.Generator | None = None, progress=None) -> DoorBase:
    """Bake the closed-door base (dynamic sets off) and return what door bakes need.

    Same steps as ``pipeline.bake_scene`` (atlas, texels, gather transport with
    the dome as sky, base lights by shadow rays, bounces), kept here so that a
    door can be baked without the full pipeline; the pipeline should build a
    DoorBase from its own pieces instead.
    """
    from uberbake.bake.direct import direct_light, sky_source
    from uberbake.bake.pipeline import _shadow_tracers
    from uberbake.bake.texels import rasterize_texels
    from uberbake.bake.transport import build_transport
    from uberbake.bake.unwrap import build_atlas
    from uberbake.raytrace import RayTracer

    progress = progress or _noop
    if rng is None:
        rng = np.random.default_rng(np.random.SeedSequence(settings.seed))
    g_rng, l_rng = np.random.default_rng(_seed(rng)), np.random.default_rng(_seed(rng))
    atlas = build_atlas(scene, settings, progress=progress)
    casters = np.array([m.casts_shadows for m in scene.meshes], bool)
    tracer = RayTracer(scene.tri_vertices, include=casters[scene.tri_mesh], diagonal=scene.diagonal)
    texels = rasterize_texels(scene, atlas, tracer=tracer)
    baked, runtime = base_light_ids(scene)
    dyn = set()
    for ls in scene.light_sets:
        if ls.dynamic:
            dyn.update(ls.lights)
    domes = [l for i, l in enumerate(scene.lights) if l.kind == "dome" and i not in dyn]
    sky = sky_source(domes)
    transport = build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                                n_rays=settings.gather_samples, rng=g_rng, sky=sky, sh_order=settings.sh_order,
                                progress=progress)
    shadow = _shadow_tracers(scene, tracer, list(baked) + list(runtime))
    E0 = transport.emission_E + transport.sky_E
    ids = list(baked) + list(runtime)
    if ids:
        d = direct_light(scene.lights, ids, tracer, texels.position, texels.normal, scene.tri_mesh[texels.tri],
                         n_samples=settings.light_samples, rng=l_rng, shadow_tracers=shadow,
                         sh_order=settings.sh_order, geo_normals=texels.geo_normal, include_dome=False)
        E0 = E0 + d.E
    rho_pi = np.asarray(texels.albedo, np.float64) / np.pi
    total = E0.copy()
    bounce = E0
    for _ in range(int(settings.max_bounces)):
        bounce = np.nan_to_num(transport.apply(rho_pi * bounce, 0)[:, 0])
        total += bounce
        if float(bounce.sum()) <= settings.bounce_tolerance * max(float(total.sum()), 1e-300):
            break
    dome_stored = all(l.direct == "baked" for l in domes)
    return DoorBase(tracer_closed=tracer, atlas=atlas, texels=texels, transport=transport,
                    base_L_out=rho_pi * total, light_ids=tuple(baked), runtime_light_ids=tuple(runtime),
                    sky=sky, sky_stored=dome_stored, shadow_tracers=shadow)
