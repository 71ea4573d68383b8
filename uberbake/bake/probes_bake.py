"""Light the probe volumes: local light grids (LLG) and global light grids (GLG).

docs/probe-volumes.md has the full story and the measured figures. In short:

* **What a probe stores**: radiance SH, L1, ``(p, 4, 3)`` (the convention of
  `uberbake.encode.sh`), of the light arriving over the whole sphere:
  direct light of the *stored* lights (``lights_base``; `direct_light` with zero
  normals = probe receivers) + emission of the surfaces the gather rays hit +
  the sky on escaping rays (when the sky is stored) + the reflected light of
  the surfaces they hit. LLG probes also store gradients ``(p, 4, 3, 3)``
  fitted with `uberbake.probes.local_grid.fit_gradients` (least squares over the
  axis neighbours; no analytic gather derivative).
* **Reflected light at a gather hit**: on a lightmapped surface, the texels'
  outgoing radiance ``texel_L_out`` (albedo/pi * E_total of the texel solve,
  through the same bilinear footprint `TexelLookup.footprint` the transport
  uses); on a ``localGrid`` prop, ``albedo/pi * E_grid(hit, n_hit)`` from the
  probes themselves (`uberbake.probes.query.evaluate_probes`, on-surface side
  rule); on anything else (``none``/``globalGrid`` meshes, back faces) nothing,
  as in the transport. Emission counts at every front-face hit.
* **Props in the bake (coupling).** The lightmap transport gives rays that hit a
  ``localGrid`` prop its emission only. The coupling is a fixed-point iteration:

  1. the texel solve without prop reflection -> ``texel_L_out`` (the caller);
  2. gather every probe once per outer iteration (same rays every time: the
     directions come from fixed seeds); rays that hit props take their light
     from the current probe SH, iterated to a fixed point (``inner``: it
     converges like rho * the props' share of the probes' sphere);
  3. **texel correction gather**: every valid texel that can see a prop's
     bounding sphere (solid angle >= ``omega_min``) shoots ``corr_rays`` rays
     uniformly into that sphere's cone (into the hemisphere when inside it);
     rays whose first hit is a front face of *that* prop bring
     ``albedo/pi * E_grid``: an unbiased estimate of exactly the term the
     transport dropped. Hits are recorded once; only E_grid changes later;
  4. re-solve the texel bounces with that correction as an extra source
     (`solve_bounces`, sparse products only) -> a new ``texel_L_out``; back to 2.

  ``couple_iterations`` outer rounds (default 2; stops early when the
  correction changes by less than ``couple_tolerance``). Approximations: the
  prop's radiance is L1 irradiance of probes near (not on) its surface;
  texel-prop pairs below ``omega_min`` are skipped (relative error below
  ``omega_min / pi`` when the prop is no brighter than the texel's surroundings);
  the residual after K rounds shrinks like (rho_t rho_p F)^K.
* **Determinism**: one 63-bit root per ray family is drawn from ``rng``; probes
  and texels are grouped in blocks of `RNG_BLOCK`, block b drawing from
  ``SeedSequence(root, spawn_key=(b,))``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from uberbake.bake.transport import RNG_BLOCK, TexelLookup
from uberbake.encode.sh import sh_basis
from uberbake.probes.query import evaluate_probes

__all__ = ["ProbeBake", "GlobalInfo", "bake_probes", "ProbeRadiance", "needs_probes", "DEFAULT_OMEGA_MIN",
           "check_probe_volumes"]

#: Texel-prop pairs whose bounding-sphere solid angle is below this (sr) get no correction rays.
DEFAULT_OMEGA_MIN = 1e-3
_CHUNK_RAYS = 1 << 18
_INNER_MAX = 32
_INNER_TOL = 1e-5
_DEFAULT_ALBEDO = 0.5     # uberbake.bake.texels.DEFAULT_ALBEDO


def _noop(*_a, **_k):
    pass


@dataclass(frozen=True)
class GlobalInfo:
    """What a global grid serves: the UberProbeVolume path and its world bounds (3,) float64."""

    path: str
    bounds_min: np.ndarray
    bounds_max: np.ndarray


@dataclass
class ProbeBake:
    """Lit probe grids.

    local : list of (LocalGrid, sh (p, 4, 3) float64, grad (p, 4, 3, 3) float64).
    global_ : list of (GlobalGrid, sh (p, 4, 3) float64).
    global_info : list of GlobalInfo, parallel to ``global_``.
    stats : dict of counts, rays and timings (see `bake_probes`).
    texel_E_corr : (n_texels, 3) float64 irradiance the texels receive from the light
        reflected by ``localGrid`` props (final round), or None (no props / no transport).
    texel_sh_corr : (n_texels, nc, 3) float64 the same as incident-radiance SH, or None.
    texel_bounces : BounceResult of the texel solve re-run with ``texel_E_corr`` as an
        extra source (its E_total and L_out replace the caller's), or None.
    operator : `uberbake.bake.probe_sets.ProbeOperator` (texel outgoing radiance ->
        probe SH through the gather rays), recorded with ``record_operator``; else None.
    prop_records : with ``record_operator``: the gather rays whose front hit is a
        ``localGrid`` prop (dict probe (k,), Yw (k, 4), points, normals, albedo (k, 3)),
        so a set's probes can take the light its own probe field reflects off props.
    positions : (P, 3) float64 every probe, local grids then global grids (flat order).
    receiver_mesh : (P,) int64 mesh each probe serves for light links (-1 none).
    """

    local: list = field(default_factory=list)
    global_: list = field(default_factory=list)
    global_info: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    texel_E_corr: np.ndarray | None = None
    texel_sh_corr: np.ndarray | None = None
    texel_bounces: object | None = None
    operator: object | None = None
    prop_records: dict | None = None
    positions: np.ndarray | None = None
    receiver_mesh: np.ndarray | None = None

    @property
    def empty(self) -> bool:
        return not self.local and not self.global_

    @property
    def n_local_probes(self) -> int:
        return int(sum(g.n_probes for g, _, _ in self.local))

    @property
    def n_global_probes(self) -> int:
        return int(sum(g.n_probes for g, _ in self.global_))


def needs_probes(scene) -> bool:
    """True when the scene asks for any probe: a probe volume or a ``localGrid`` mesh."""
    return bool(scene.probe_volumes) or any(m.receive == "localGrid" for m in scene.meshes)


def check_probe_volumes(scene, *, max_probes: int | None = None) -> dict:
    """Validate the probe volumes before anything is built; cheap (no rays, no per-probe arrays).

    Raises BakeInputError naming the volume prim for: zero or negative size (global
    and untargeted local volumes), a local lattice over ``MAX_LATTICE_SITES``, a
    volume whose probe estimate exceeds ``max_probes`` (default
    `uberbake.probes.global_grid.MAX_PROBES`), or all volumes together over it.
    Returns dict path -> estimated probes.
    """
    from uberbake.errors import BakeInputError
    from uberbake.probes.global_grid import MAX_PROBES, budget_message, check_volume_size, estimate_global_probes
    from uberbake.probes.local_grid import MAX_LATTICE_SITES, estimate_local_probes, local_grid_jobs

    budget = MAX_PROBES if max_probes is None else int(max_probes)
    est = {}
    vols = {v.path: v for v in scene.probe_volumes}
    for job in local_grid_jobs(scene, scene.probe_volumes):
        n, sites = estimate_local_probes(job)
        vol = vols.get(job["path"])
        if sites > MAX_LATTICE_SITES:
            raise BakeInputError(f"the local probe grid would span {sites:,} lattice sites (limit "
                                 f"{MAX_LATTICE_SITES:,}); " + budget_message(n, budget, vol).split(": ", 1)[1],
                                 prim=job["path"])
        if n > budget:
            raise BakeInputError(budget_message(n, budget, vol), prim=job["path"])
        est[job["path"]] = n
    for v in scene.probe_volumes:
        if v.kind != "global":
            continue
        check_volume_size(v)
        n = estimate_global_probes(scene, v)
        if n > budget:
            raise BakeInputError(budget_message(n, budget, v), prim=v.path)
        est[v.path] = n
    total = sum(est.values())
    if total > budget:
        big = max(est, key=est.get)
        raise BakeInputError(f"the probe volumes together would create about {total:,} probes, over the budget "
                             f"of {budget:,} (largest: {big}, about {est[big]:,}): raise their spacing or "
                             f"shrink their bounds", prim=big)
    return est


# -- per-triangle tables and the radiance of a gather hit ------------------------------------------
class ProbeRadiance:
    """Radiance arriving along rays, from texels, emission, sky and probe-lit props.

    scene : BakeScene; atlas, texels : the lightmap receivers (may be None when the
    scene has no lightmaps: then only emission, sky and props count).
    texel_L_out : (n_texels, 3) float outgoing reflected radiance of the texels.
    sky : callable dirs (m, 3) float32 -> (m, 3) radiance, or None.

    ``base(hits, dirs)`` -> (L (r, 3) float64 radiance without the props' reflection,
    L_sky (r, 3) the sky part of it, prop (r,) bool rays whose front hit is a
    probe-lit prop); ``prop_points(hits, dirs, origins)`` -> hit points and unit
    normals (facing the ray) and albedo of those rays.
    """

    def __init__(self, scene, atlas, texels, texel_L_out, sky=None):
        T = scene.n_triangles
        mats = scene.materials
        diff = np.full((len(mats) + 1, 3), _DEFAULT_ALBEDO, np.float64)
        emis = np.zeros((len(mats) + 1, 3), np.float64)
        for i, m in enumerate(mats):
            diff[i] = np.asarray(m.diffuse, np.float64).reshape(3)
            emis[i] = np.asarray(m.emissive, np.float64).reshape(3)
        mi = np.asarray(scene.tri_material, np.int64)
        mi = np.where(mi >= 0, mi, len(mats))
        self.tri_albedo = np.vstack([diff[mi], np.zeros((1, 3))])          # (T + 1, 3); row T: none
        self.tri_emission = np.vstack([emis[mi], np.zeros((1, 3))])
        recv = np.array([m.receive for m in scene.meshes] + ["none"], dtype=object)
        tm = np.asarray(scene.tri_mesh, np.int64)
        mapped = np.zeros(T, bool) if atlas is None else (np.asarray(atlas.tri_page) >= 0)
        self.tri_prop = np.append((recv[tm] == "localGrid") & ~mapped, False)
        self.n_triangles = T
        self.sky = sky
        self.lookup = None
        self.texel_L = None
        if atlas is not None and texels is not None and texels.n:
            self.lookup = TexelLookup(atlas, texels)
            self.set_texel_L(texel_L_out)

    def set_texel_L(self, texel_L_out):
        if self.lookup is None:
            return
        L = np.zeros((self.lookup.n_texels + 1, 3), np.float64)
        if texel_L_out is not None:
            L[:-1] = np.asarray(texel_L_out, np.float64).reshape(-1, 3)
        self.texel_L = np.where(np.isfinite(L), L, 0.0)

    def base(self, hits, dirs, *, taps: list | None = None):
        """See the class docstring. ``taps``: a list that receives (cols (r, 4) int32, w (r, 4)
        float32), the rays' bilinear texel footprints (cols -1: no texel), when given."""
        tri = np.asarray(hits.tri, np.int64)
        hit = tri >= 0
        front = hit & (np.einsum("ij,ij->i", np.asarray(dirs, np.float64), hits.ng.astype(np.float64)) < 0)
        ts = np.where(front, tri, self.n_triangles)
        L = self.tri_emission[ts].copy()
        if self.lookup is not None:
            cols, w, _ = self.lookup.footprint(np.where(front, tri, -1), hits.u, hits.v)
            c = np.where(cols >= 0, cols, self.lookup.n_texels)
            L += np.einsum("rk,rkc->rc", w.astype(np.float64), self.texel_L[c])
            if taps is not None:
                taps.append((cols, w))
        L_sky = np.zeros_like(L)
        if self.sky is not None:
            miss = np.flatnonzero(~hit)
            if miss.size:
                L_sky[miss] = np.asarray(self.sky(np.asarray(dirs, np.float32)[miss]), np.float64).reshape(-1, 3)
        L_sky = np.where(np.isfinite(L_sky), L_sky, 0.0)
        return L + L_sky, L_sky, self.tri_prop[ts]

    def prop_points(self, hits, dirs, origins, sel):
        """Hit points (k, 3), unit normals facing the ray (k, 3) and albedo (k, 3) of rays ``sel``."""
        d = np.asarray(dirs, np.float64)[sel]
        t = hits.t[sel].astype(np.float64)
        pts = np.asarray(origins, np.float64)[sel] + d * t[:, None]
        ng = hits.ng[sel].astype(np.float64)
        ng = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-30)
        return pts, ng, self.tri_albedo[hits.tri[sel]]


class _Field:
    """The current probe state, answering the outgoing light of props at points."""

    def __init__(self, local, global_, global_bounds):
        self.local, self.global_, self.bounds = local, global_, global_bounds

    def outgoing(self, points, normals, albedo):
        if points.shape[0] == 0:
            return np.zeros((0, 3))
        E, _ = evaluate_probes(self.local, self.global_, self.bounds, points, normals, on_surface=True)
        return albedo / np.pi * E


# -- gathers -------------------------------------------------------------------------------------
def _sphere_dirs(n, N, root, b0):
    from uberbake.sampling import stratified_2d, uniform_sphere

    out = np.empty((n, N, 3))
    for s in range(0, n, RNG_BLOCK):
        e = min(n, s + RNG_BLOCK)
        brng = np.random.default_rng(np.random.SeedSequence(root, spawn_key=((b0 + s) // RNG_BLOCK,)))
        out[s:e] = uniform_sphere(stratified_2d(e - s, N, brng))[0]
    return out


def _gather_probes(tracer, positions, N, root, radiance: ProbeRadiance, want_records: bool,
                   operator: list | None = None):
    """One gather over all probes: base radiance SH, sky SH, and (optionally) prop-hit records.

    Returns base (p, 4, 3), sky (p, 4, 3), records dict (probe (k,), Yw (k, 4),
    points (k, 3), normals (k, 3), albedo (k, 3)) or None, rays traced.
    ``operator``: a list that receives, per chunk, (first ray id, cols (r, 4) int32,
    w (r, 4) float32, Yw (r, 4)) for `uberbake.bake.probe_sets.ProbeOperator`.
    """
    p = positions.shape[0]
    base = np.zeros((p, 4, 3))
    sky = np.zeros((p, 4, 3))
    recs = {k: [] for k in ("probe", "Yw", "points", "normals", "albedo")}
    chunk = RNG_BLOCK * max(1, _CHUNK_RAYS // (N * RNG_BLOCK))
    w = 4.0 * np.pi / N
    rays = 0
    for s in range(0, p, chunk):
        e = min(p, s + chunk)
        d = _sphere_dirs(e - s, N, root, s).reshape(-1, 3)
        o = np.repeat(positions[s:e], N, axis=0)
        hits = tracer.intersect(o, d)
        rays += d.shape[0]
        taps = [] if operator is not None else None
        L, Ls, prop = radiance.base(hits, d, taps=taps)
        Y = sh_basis(d, 1) * w                                             # (r, 4)
        if taps:
            operator.append((s * N, taps[0][0], taps[0][1], Y.astype(np.float32)))
        base[s:e] = np.einsum("rj,rc->rjc", Y, L).reshape(e - s, N, 4, 3).sum(1)
        if radiance.sky is not None:
            sky[s:e] = np.einsum("rj,rc->rjc", Y, Ls).reshape(e - s, N, 4, 3).sum(1)
        if want_records and prop.any():
            sel = np.flatnonzero(prop)
            pts, nrm, alb = radiance.prop_points(hits, d, o, sel)
            recs["probe"].append(s + sel // N)
            recs["Yw"].append(Y[sel])
            recs["points"].append(pts)
            recs["normals"].append(nrm)
            recs["albedo"].append(alb)
    if not want_records:
        return base, sky, None, rays
    cat = {k: (np.concatenate(v) if v else None) for k, v in recs.items()}
    if cat["probe"] is None:
        cat = dict(probe=np.zeros(0, np.int64), Yw=np.zeros((0, 4)), points=np.zeros((0, 3)),
                   normals=np.zeros((0, 3)), albedo=np.zeros((0, 3)))
    return base, sky, cat, rays


def _accumulate(index, weights, L, n):
    """(n, nc, 3): sum over records r of weights[r, c] * L[r] into row index[r]."""
    nc = weights.shape[1]
    out = np.zeros((n, nc, 3))
    if index.size == 0:
        return out
    for c in range(nc):
        for ch in range(3):
            out[:, c, ch] = np.bincount(index, weights[:, c] * L[:, ch], minlength=n)
    return out


def _prop_spheres(scene, radiance, local_grids):
    """Per local grid: (tri mask (T,), centre (3,), radius, reach origins (k, 3)) of the prop
    triangles it lights (None where it lights none)."""
    tv = np.asarray(scene.tri_vertices, np.float64).reshape(-1, 3, 3)
    prop = radiance.tri_prop[:-1]
    owner = np.full(tv.shape[0], -1, np.int64)
    cen = tv.mean(1)
    tm = np.asarray(scene.tri_mesh)
    for g, grid in enumerate(local_grids):
        cand = np.flatnonzero(prop & (owner < 0))
        if grid.meshes:
            cand = cand[np.isin(tm[cand], np.asarray(grid.meshes))]
        if cand.size:
            owner[cand[grid.covers(cen[cand])]] = g
    out = []
    for g in range(len(local_grids)):
        m = owner == g
        if not m.any():
            out.append(None)
            continue
        v = tv[m].reshape(-1, 3)
        lo, hi = v.min(0), v.max(0)
        radius = 0.5 * float(np.linalg.norm(hi - lo))
        # reach origins: up to _REACH_ORIGINS triangle centroids, nudged off the surface
        ids = np.flatnonzero(m)
        ids = ids[np.linspace(0, ids.size - 1, min(ids.size, _REACH_ORIGINS)).astype(np.int64)]
        t = tv[ids]
        ng = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        ng /= np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-300)
        origins = t.mean(1) + ng * max(1e-4 * radius, 1e-9)
        out.append((m, 0.5 * (lo + hi), radius, origins))
    return out


#: rays and origins of each prop's reach box (`uberbake.bake.culling.reach_box`)
_REACH_RAYS = 32768
_REACH_ORIGINS = 8


def _texel_correction_records(tracer, texels, spheres, k, root, sh_order, omega_min, radiance):
    """Trace the correction rays of every (texel, prop) pair that passes the cull.

    Returns dict texel (m,), w (m, 1 + nc) [cos/pdf/k, Y_c/pdf/k], points, normals, albedo,
    plus counts.
    """
    from uberbake.bake.culling import in_box, reach_box
    from uberbake.sampling import frame_from_normal, stratified_2d, uniform_cone

    pos = np.asarray(texels.position, np.float64)
    nrm = np.asarray(texels.normal, np.float64)
    gnm = np.asarray(texels.geo_normal, np.float64)
    valid = np.asarray(texels.valid, bool)
    recs = {k_: [] for k_ in ("texel", "w", "points", "normals", "albedo")}
    pairs = 0
    rays = 0
    for g, sph in enumerate(spheres):
        if sph is None:
            continue
        mask, c, r, origins = sph
        # only texels in the box the prop's surface can see (its room, through openings):
        # without it every texel of a level paired with every prop (O(texels x props))
        box = reach_box(tracer, origins, c, 0.0, _REACH_RAYS)   # no ball: the prop group spans a room
        rays += box[2]
        # every per-texel quantity below is computed on the texels in the box only (a pass over
        # the level's texels per prop group would be O(texels x props) again)
        nid = np.flatnonzero(valid & in_box(pos, box))
        v = c - pos[nid]
        dist = np.linalg.norm(v, axis=1)
        facing = (v * gnm[nid]).sum(1) > -r
        inside = dist <= r * (1.0 + 1e-9)
        s2 = np.where(inside, 1.0, (r / np.maximum(dist, 1e-300)) ** 2)
        cos_max = np.where(inside, 0.0, np.sqrt(np.maximum(0.0, 1.0 - s2)))
        omc = np.where(inside, 1.0, s2 / (1.0 + cos_max))
        omega = 2.0 * np.pi * omc
        loc = np.flatnonzero(facing & (omega >= omega_min))
        sel = nid[loc]
        pairs += sel.size
        axis = np.where(inside[:, None], gnm[nid], v / np.maximum(dist, 1e-300)[:, None])
        step = max(RNG_BLOCK, RNG_BLOCK * (_CHUNK_RAYS // (k * RNG_BLOCK)))
        for s in range(0, sel.size, step):
            ids = sel[s:s + step]
            li = loc[s:s + step]
            u = np.empty((ids.size, k, 2))
            for b in range(0, ids.size, RNG_BLOCK):
                brng = np.random.default_rng(np.random.SeedSequence(root, spawn_key=(g, (s + b) // RNG_BLOCK)))
                u[b:b + RNG_BLOCK] = stratified_2d(min(RNG_BLOCK, ids.size - b), k, brng)
            dl, pdf = uniform_cone(u, cos_max[li][:, None], one_minus_cos_max=omc[li][:, None])
            t_, b_ = frame_from_normal(axis[li])
            a = axis[li]
            d = (dl[..., 0:1] * t_[:, None] + dl[..., 1:2] * b_[:, None] + dl[..., 2:3] * a[:, None])
            above = np.einsum("nkj,nj->nk", d, gnm[ids]) > 0
            cos = np.maximum(np.einsum("nkj,nj->nk", d, nrm[ids]), 0.0)
            o = np.repeat(tracer.offset(pos[ids], gnm[ids]), k, axis=0)
            df = d.reshape(-1, 3)
            hits = tracer.intersect(o, df)
            rays += df.shape[0]
            tri = hits.tri
            front = (tri >= 0) & (np.einsum("ij,ij->i", df, hits.ng.astype(np.float64)) < 0)
            own = front & above.ravel()
            own[own] = mask[tri[own]]
            hit = np.flatnonzero(own)
            if hit.size == 0:
                continue
            inv = 1.0 / (pdf.reshape(-1)[hit] * k)
            Y = sh_basis(df[hit], sh_order)
            wts = np.concatenate([(cos.reshape(-1)[hit] * inv)[:, None], Y * inv[:, None]], 1)
            pts, nn, alb = radiance.prop_points(hits, df, o, hit)
            recs["texel"].append(ids[hit // k])
            recs["w"].append(wts)
            recs["points"].append(pts)
            recs["normals"].append(nn)
            recs["albedo"].append(alb)
    nc = (sh_order + 1) ** 2
    if recs["texel"]:
        out = {k_: np.concatenate(v_) for k_, v_ in recs.items()}
    else:
        out = dict(texel=np.zeros(0, np.int64), w=np.zeros((0, 1 + nc)), points=np.zeros((0, 3)),
                   normals=np.zeros((0, 3)), albedo=np.zeros((0, 3)))
    out["pairs"], out["rays"] = pairs, rays
    return out


# -- the bake ------------------------------------------------------------------------------------
def bake_probes(scene, settings, *, tracer, atlas, texels, texel_L_out, lights_base, sky, rng,
                lights_runtime=(), store_sky: bool = True, transport=None, texel_direct_E=None,
                shadow_tracers=None, n_rays: int | None = None, corr_rays: int | None = None,
                couple_iterations: int = 2, couple_tolerance: float = 1e-3,
                omega_min: float = DEFAULT_OMEGA_MIN, max_probes: int | None = None,
                record_operator: bool = False, progress=None) -> ProbeBake:
    """Build and light the probe grids the scene asks for.

    Parameters
    ----------
    scene : BakeScene. settings : BakeSettings (gather_samples, light_samples,
        max_bounces, bounce_tolerance, sh_order).
    tracer : RayTracer over the shadow-casting triangles (global triangle ids).
    atlas, texels : the lightmap's Atlas and Texels (None when nothing is lightmapped).
    texel_L_out : (n_texels, 3) float texels' outgoing reflected radiance
        (``BounceResult.L_out`` of the texel solve: runtime lights' light included).
    lights_base : light indices whose direct light the probes store (the baked lights).
    sky : callable dirs (m, 3) float32 -> (m, 3) dome radiance on escaping rays, or None.
    rng : np.random.Generator (grid building and ray seeds).
    lights_runtime : light indices whose direct light is not stored but lights the
        props (their reflection is baked), like the lightmap's runtime lights.
    store_sky : store the sky seen directly by probes (False: dome light is runtime).
    transport : the texels' Transport; with ``texel_direct_E`` (n_texels, 3), the
        direct irradiance the caller passed to solve_bounces, it enables the
        coupling with ``localGrid`` props (module docstring). None: no coupling.
    shadow_tracers : per-light tracers (shadow links), as for direct_light.
    n_rays : gather rays per probe (default settings.gather_samples).
    corr_rays : texel correction rays per (texel, prop) pair (default gather_samples / 2, >= 16).
    couple_iterations, couple_tolerance : outer rounds of the coupling and its stop test.
    omega_min : solid angle (sr) below which a texel-prop pair is skipped.
    max_probes : probe budget (default `uberbake.probes.global_grid.MAX_PROBES`); bad volumes
        raise BakeInputError before anything is built (`check_probe_volumes`).
    record_operator : keep the first gather's texel footprints as a
        `uberbake.bake.probe_sets.ProbeOperator` (``ProbeBake.operator``) so dynamic
        light sets and doors can light the probes (about 50 bytes per gather ray).
    progress : ``progress(stage, done, total)`` with stage "probes".

    Returns
    -------
    ProbeBake. ``stats``: n_local_grids, n_local_probes, n_global_grids, n_global_probes,
    n_tets, rays_gather, rays_direct, rays_correction, correction_pairs, rounds,
    inner_iterations, correction_change, t_build, t_light, t_correction.
    """
    from uberbake.bake.transport import solve_bounces
    from uberbake.probes.global_grid import MAX_PROBES, build_global_grid
    from uberbake.probes.local_grid import build_local_grids, fit_gradients

    progress = progress or _noop
    stats = dict(n_local_grids=0, n_local_probes=0, n_global_grids=0, n_global_probes=0, n_tets=0,
                 rays_gather=0, rays_direct=0, rays_correction=0, correction_pairs=0, rounds=0,
                 inner_iterations=0, correction_change=0.0, t_build=0.0, t_light=0.0, t_correction=0.0)
    if not needs_probes(scene):
        return ProbeBake(stats=stats)
    check_probe_volumes(scene, max_probes=max_probes)
    t0 = time.perf_counter()
    progress("probes", 0, 3)
    build_rng, light_rng = rng.spawn(2)
    root_gather = int(rng.integers(0, 2**63 - 1))
    root_corr = int(rng.integers(0, 2**63 - 1))

    local_grids = build_local_grids(scene, scene.probe_volumes, tracer, rng=build_rng)
    local_grids = [g for g in local_grids if g.n_probes > 0]
    gvols = [v for v in scene.probe_volumes if v.kind == "global"]
    global_grids, global_info = [], []
    for v in gvols:
        gg = build_global_grid(scene, v, tracer, rng=build_rng, max_probes=max_probes or MAX_PROBES)
        global_grids.append(gg)
        global_info.append(GlobalInfo(v.path, np.asarray(v.bounds_min, np.float64).copy(),
                                      np.asarray(v.bounds_max, np.float64).copy()))
    stats.update(n_local_grids=len(local_grids), n_local_probes=int(sum(g.n_probes for g in local_grids)),
                 n_global_grids=len(global_grids), n_global_probes=int(sum(g.n_probes for g in global_grids)),
                 n_tets=int(sum(g.tets.shape[0] for g in global_grids)))
    stats["t_build"] = time.perf_counter() - t0
    progress("probes", 1, 3)
    if not local_grids and not global_grids:
        return ProbeBake(stats=stats)

    # flat probe list: local grids, then global grids
    sets = [(g.positions, (g.meshes[0] if g.meshes else -1)) for g in local_grids] + \
           [(g.positions, -1) for g in global_grids]
    sizes = [s[0].shape[0] for s in sets]
    offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    positions = np.concatenate([s[0] for s in sets]).astype(np.float64)
    recv_mesh = np.concatenate([np.full(n, m, np.int64) for (_, m), n in zip(sets, sizes)])
    P = positions.shape[0]
    zeros = np.zeros_like(positions)

    t1 = time.perf_counter()
    D_store = np.zeros((P, 4, 3))
    D_rt = np.zeros((P, 4, 3))
    for ids, acc in ((list(lights_base), D_store), (list(lights_runtime), D_rt)):
        ids = [i for i in ids if scene.lights[i].kind != "dome"]
        if not ids:
            continue
        from uberbake.bake.culling import direct_culled

        _, dsh, drays, _, _ = direct_culled(scene.lights, ids, tracer, positions, zeros, recv_mesh,
                                         n_samples=settings.light_samples, rng=light_rng,
                                         shadow_tracers=shadow_tracers, sh_order=1)
        acc += dsh[:, :4]
        stats["rays_direct"] += int(drays)

    N = int(n_rays or settings.gather_samples)
    radiance = ProbeRadiance(scene, atlas, texels, texel_L_out, sky)
    has_props = bool(local_grids) and bool(radiance.tri_prop.any())
    couple = has_props and transport is not None and texel_direct_E is not None and texels is not None
    bounds = [(gi.bounds_min, gi.bounds_max) for gi in global_info]

    def split(sh_all):
        loc = []
        for i, g in enumerate(local_grids):
            s = sh_all[offs[i]:offs[i + 1]]
            loc.append((g, s, fit_gradients(g, s)))
        glo = [(g, sh_all[offs[len(local_grids) + j]:offs[len(local_grids) + j + 1]])
               for j, g in enumerate(global_grids)]
        return loc, glo

    state = dict(records=None, SH=None, sky=None)
    op_chunks = [] if (record_operator and radiance.lookup is not None) else None

    def light():
        """Gather every probe with the current texel light; iterate the props to a fixed point."""
        first = state["records"] is None
        base, sky_sh, rec, r = _gather_probes(tracer, positions, N, root_gather, radiance, first,
                                              op_chunks if first else None)
        stats["rays_gather"] += r
        if rec is not None:
            state["records"] = rec
        recs = state["records"]
        base_full = base + D_store + D_rt
        SH = base_full if state["SH"] is None else state["SH"]
        if recs["probe"].size == 0:
            SH = base_full
        for _ in range(_INNER_MAX if recs["probe"].size else 0):
            loc, glo = split(SH)
            Lp = _Field(loc, glo, bounds).outgoing(recs["points"], recs["normals"], recs["albedo"])
            new = base_full + _accumulate(recs["probe"], recs["Yw"], Lp, P)
            change = float(np.abs(new - SH).sum()) / max(float(np.abs(new).sum()), 1e-300)
            SH = new
            stats["inner_iterations"] += 1
            if change < _INNER_TOL:
                break
        state["SH"], state["sky"] = SH, sky_sh

    result = ProbeBake(local=[], global_=[], global_info=global_info, stats=stats,
                       positions=positions, receiver_mesh=recv_mesh)
    light()
    if op_chunks is not None:
        from uberbake.bake.probe_sets import ProbeOperator

        result.operator = ProbeOperator.from_chunks(op_chunks, n_probes=P, n_rays=N,
                                                    n_texels=radiance.lookup.n_texels)
        op_chunks.clear()
        stats["operator_bytes"] = int(result.operator.nbytes)
    corr = None
    E_prev = None
    for rnd in range(int(couple_iterations) if couple else 0):
        t2 = time.perf_counter()
        if corr is None:
            k = int(corr_rays or max(16, settings.gather_samples // 2))
            spheres = _prop_spheres(scene, radiance, local_grids)
            corr = _texel_correction_records(tracer, texels, spheres, k, root_corr, settings.sh_order,
                                             omega_min, radiance)
            stats["rays_correction"] = int(corr["rays"])
            stats["correction_pairs"] = int(corr["pairs"])
        loc, glo = split(state["SH"])
        Lp = _Field(loc, glo, bounds).outgoing(corr["points"], corr["normals"], corr["albedo"])
        acc = _accumulate(corr["texel"], corr["w"], Lp, texels.n)
        E_corr, sh_corr = acc[:, 0], acc[:, 1:]
        res = solve_bounces(transport, texels.albedo, np.asarray(texel_direct_E, np.float64) + E_corr,
                            max_bounces=settings.max_bounces, tolerance=settings.bounce_tolerance)
        radiance.set_texel_L(res.L_out)
        result.texel_E_corr, result.texel_sh_corr, result.texel_bounces = E_corr, sh_corr, res
        stats["t_correction"] += time.perf_counter() - t2
        stats["rounds"] = rnd + 1
        light()
        if E_prev is not None:
            ch = float(np.abs(E_corr - E_prev).sum()) / max(float(np.abs(E_corr).sum()), 1e-300)
            stats["correction_change"] = ch
            if ch < couple_tolerance:
                break
        E_prev = E_corr
    if record_operator:
        result.prop_records = state["records"]
    SH_full = state["SH"]
    sky_sh = state["sky"]
    stored = SH_full - D_rt - (0.0 if store_sky else sky_sh)
    stored = np.where(np.isfinite(stored), stored, 0.0)
    loc, glo = split(stored)
    result.local, result.global_ = loc, glo
    stats["t_light"] = time.perf_counter() - t1 - stats["t_correction"]
    progress("probes", 3, 3)
    return result
