"""Probes (LLG and GLG) as receivers of dynamic light sets and doors.

A set's (or door's) contribution at the probes, in the convention of the base
probes (`uberbake.bake.probes_bake`: radiance SH L1, ``(p, 4, 3)``):

    S_probe = D_set + G @ L_out_set

* ``G`` (`ProbeOperator`) is the base probe gather, recorded once: for each
  gather ray of each probe, its bilinear texel footprint (the same taps the
  base probes read ``texel_L_out`` through) and its SH weight ``Y(w) 4 pi / N``.
  Light transport is linear, so every set reuses it, as the texels reuse the
  transport operator. Applying it to a set whose outgoing light ``L_out_set``
  lives on a few texels touches only the probes whose rays tap those texels
  (the operator transposed finds them): the cost follows the set's region.
* ``D_set`` is the set's direct light at the probes: `culling.direct_culled` with
  zero normals (probe receivers), restricted to the set's *baked* lights; its
  run-time lights reach the probes only through ``L_out_set`` (as in the base).
  The cull (irradiance bound + visibility pre-pass) keeps the shadow rays in
  the set's region.
* Doors: ``D_door`` is the light reaching a probe through the opening:
  directions sampled over the door's sampling box (`doors._sample_box`, whole
  sphere: probes have no horizon), a ray counts when its closed-state hit is the
  leaf and then carries what the OPEN tracer finds beyond (base ``L_out``,
  emission, the stored sky), plus the base lights' open-minus-closed direct
  light (`doors._lights_through`, identical streams). ``L_out_door`` is
  ``albedo / pi * E_door`` over the door's texel receivers (before the texel
  threshold). Only probes that see the box with solid angle
  ``>= pi * 0.1 * receiverThreshold`` get direct rays (the texels' cull).

Approximations (docs/probe-volumes.md): gather rays that hit ``localGrid``
props bring the set no light (the props' share of a set is dropped: the set's
texel solve ignores props too); a door's ``L_out`` lacks the first reflection
of run-time lights' light through the opening (it is not in the stored E);
door probes use the closed-door gather rays (probes see door-lit surfaces on
their own side; light going back through the opening is dropped).

Storage: probes whose value (the L0 luminance, as a sphere-mean irradiance) is
below ``threshold`` x the set's brightest probe are dropped under the same rule
and dropped-energy bound as texels (`lightsets.select_receivers`), over all
probes of the bake together. LLG probes keep gradients fitted from the set's
values (`local_grid.fit_gradients` is linear, so base + w S reconstructs the
gradient of the combined field exactly where the set is stored).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uberbake.bake.culling import in_box

__all__ = ["ProbeOperator", "ProbeSetContext", "ProbeSetValues", "light_set_probes", "door_probes",
           "select_probe_receivers", "combine_probes", "family_base_values", "LLG_CHANNELS", "GLG_CHANNELS"]

LUMA = np.array([0.2126, 0.7152, 0.0722])
#: floats per stored LLG probe: SH (4 x RGB) then gradients (4 x RGB x xyz); GLG: SH only.
LLG_CHANNELS = 48
GLG_CHANNELS = 12
_CHUNK_RAYS = 1 << 18
_L0_TO_E = np.sqrt(np.pi) / 2.0      # L00 coefficient -> irradiance of a uniform field of that mean


@dataclass(eq=False)
class ProbeOperator:
    """Texel outgoing radiance -> probe radiance SH through the base probe gather rays.

    B : scipy.sparse.csr_matrix (P * N, n_texels) float32, row = probe * N + ray,
        the bilinear texel taps of each gather ray's front-face lightmapped hit.
    Y : (P * N, 4) float32 SH weights Y_c(w) * 4 pi / N of each ray.
    n_probes, n_rays, n_texels : P, N and the texel count.
    """

    B: object
    Y: np.ndarray
    n_probes: int
    n_rays: int
    n_texels: int
    _BT: object = field(default=None, repr=False)

    @classmethod
    def from_chunks(cls, chunks, *, n_probes: int, n_rays: int, n_texels: int) -> "ProbeOperator":
        """From `probes_bake._gather_probes` records: [(first ray, cols (r, 4) int32, w (r, 4), Yw (r, 4))]."""
        import scipy.sparse as sp

        from uberbake.bake.operator_kernels import sorted_tap_rows     # (numba: not on import)

        R = int(n_probes) * int(n_rays)
        Y = np.zeros((R, 4), np.float32)
        # the CSR arrays straight from the taps (compiled; one pass counts each row's entries,
        # a second writes them), the same arrays as scipy's COO -> CSR with summed duplicates
        # (tested), without the COO's (nnz,) int64 row and column copies and its sort
        idx = np.int32 if max(4 * R, int(n_texels)) < 2**31 - 1 else np.int64
        cnt = np.zeros(R, idx)
        indptr = np.zeros(R + 1, idx)
        none_i, none_f = np.zeros(0, idx), np.zeros(0, np.float32)
        chunks = [(int(r0), np.ascontiguousarray(c, np.int32), np.ascontiguousarray(w), yw) for r0, c, w, yw in chunks]
        for r0, c, w, yw in chunks:
            Y[r0:r0 + c.shape[0]] = yw
            sorted_tap_rows(c, w, r0, cnt, indptr, none_i, none_f, False)
        np.cumsum(cnt, out=indptr[1:])
        nnz = int(indptr[-1])
        indices, data = np.empty(nnz, idx), np.empty(nnz, np.float32)
        for r0, c, w, _ in chunks:
            sorted_tap_rows(c, w, r0, cnt, indptr, indices, data, True)
        B = sp.csr_matrix((data, indices, indptr), shape=(R, int(n_texels)), copy=False)
        B.has_canonical_format = True          # sorted columns, no duplicates (made so above)
        return cls(B=B, Y=Y, n_probes=int(n_probes), n_rays=int(n_rays), n_texels=int(n_texels))

    @property
    def nbytes(self) -> int:
        return int(self.B.data.nbytes + self.B.indices.nbytes + self.B.indptr.nbytes + self.Y.nbytes)

    def rows_seeing(self, texels: np.ndarray) -> np.ndarray:
        """(k,) int64 sorted probes with at least one gather ray tapping one of ``texels`` (m,) int."""
        texels = np.asarray(texels, np.int64)
        if texels.size == 0 or self.B.nnz == 0:
            return np.zeros(0, np.int64)
        from uberbake.bake.operator_kernels import mark_rows_seeing     # (numba: not on import)

        if self._BT is None:
            self._BT = self.B.T.tocsr()
        mark = np.zeros(self.n_probes, bool)
        mark_rows_seeing(self._BT.indptr, self._BT.indices, np.ascontiguousarray(texels), self.n_rays, mark)
        return np.flatnonzero(mark).astype(np.int64)

    def apply(self, probes: np.ndarray, L_out: np.ndarray) -> np.ndarray:
        """(k, 4, 3) float64 SH the probes ``probes`` (k,) receive from texel radiance L_out (n_texels, 3)."""
        from uberbake.bake.operator_kernels import apply_csr_rows     # (numba: not on import)
        from uberbake.threads import ordered_map, work_threads

        probes = np.ascontiguousarray(probes, np.int64)
        L = np.ascontiguousarray(np.nan_to_num(np.asarray(L_out, np.float64)), np.float32)
        out = np.empty((probes.size, self.Y.shape[1], 3))
        B = self.B
        # one compiled pass per chunk of probes (a probe's value depends on its rows only, so
        # chunks and threads change no bit); scipy's B[rows] @ L and an einsum before
        step = max(64, -(-probes.size // (4 * work_threads())))

        def run(a):
            apply_csr_rows(B.indptr, B.indices, B.data, self.Y, L, probes[a:a + step], self.n_rays,
                           out[a:a + step])

        for _ in ordered_map(run, range(0, probes.size, step)):
            pass
        return out

    def gather(self, texels: np.ndarray, values: np.ndarray):
        """Probes reached by outgoing radiance ``values`` (m, 3) on ``texels`` (m,): (probes (k,), sh (k, 4, 3))."""
        texels = np.asarray(texels, np.int64)
        probes = self.rows_seeing(texels)
        if probes.size == 0:
            return probes, np.zeros((0, 4, 3))
        L = np.zeros((self.n_texels, 3))
        L[texels] = values
        return probes, self.apply(probes, L)


@dataclass(eq=False)
class ProbeSetContext:
    """What probe contributions need from the base bake.

    probes : ProbeBake with ``operator``, ``positions`` and ``receiver_mesh`` (record_operator=True).
    tracer : RayTracer of the shadow casters (closed doors); shadow_tracers : per-light tracers.
    settings : BakeSettings (light_samples, gather_samples).
    """

    probes: object
    tracer: object
    shadow_tracers: dict
    settings: object

    @property
    def n_probes(self) -> int:
        return int(self.probes.positions.shape[0])

    @property
    def local_offsets(self) -> np.ndarray:
        """(n_local_grids + 1,) int64 flat-index offsets of the local grids (global grids follow)."""
        return np.concatenate([[0], np.cumsum([g.n_probes for g, _, _ in self.probes.local])]).astype(np.int64)

    @property
    def n_local(self) -> int:
        return int(self.local_offsets[-1])


@dataclass
class ProbeSetValues:
    """One set's (or door's) stored probe contribution.

    llg_receivers : (k,) int64 flat LLG probe indices (local grids in storage order), increasing.
    llg_sh : (k, 4, 3) float32 radiance SH; llg_grad : (k, 4, 3, 3) float32 d/dx, d/dy, d/dz.
    glg_receivers : (m,) int64 flat GLG probe indices; glg_sh : (m, 4, 3) float32.
    threshold_used : absolute threshold on the probe value (sphere-mean irradiance luminance).
    dropped_fraction : share of the set's probe value not stored.
    n_candidates : probes with a non-zero value; rays : rays traced for it.
    """

    llg_receivers: np.ndarray
    llg_sh: np.ndarray
    llg_grad: np.ndarray
    glg_receivers: np.ndarray
    glg_sh: np.ndarray
    threshold_used: float = 0.0
    dropped_fraction: float = 0.0
    n_candidates: int = 0
    rays: int = 0

    @classmethod
    def empty(cls) -> "ProbeSetValues":
        z = np.zeros(0, np.int64)
        return cls(z, np.zeros((0, 4, 3), np.float32), np.zeros((0, 4, 3, 3), np.float32), z.copy(),
                   np.zeros((0, 4, 3), np.float32))

    @property
    def n_llg(self) -> int:
        return int(self.llg_receivers.shape[0])

    @property
    def n_glg(self) -> int:
        return int(self.glg_receivers.shape[0])

    def llg_values(self) -> np.ndarray:
        """(k, 48) float32 rows as stored: SH (coefficient, RGB) then gradients (coefficient, RGB, axis)."""
        return np.concatenate([self.llg_sh.reshape(-1, 12), self.llg_grad.reshape(-1, 36)], 1).astype(np.float32)

    def glg_values(self) -> np.ndarray:
        """(m, 12) float32 rows as stored: SH (coefficient, RGB)."""
        return np.asarray(self.glg_sh, np.float32).reshape(-1, 12)

    @classmethod
    def from_values(cls, llg_receivers, llg_values, glg_receivers, glg_values, **kw) -> "ProbeSetValues":
        lv = np.asarray(llg_values, np.float32).reshape(-1, LLG_CHANNELS)
        return cls(np.asarray(llg_receivers, np.int64), lv[:, :12].reshape(-1, 4, 3).copy(),
                   lv[:, 12:].reshape(-1, 4, 3, 3).copy(), np.asarray(glg_receivers, np.int64),
                   np.asarray(glg_values, np.float32).reshape(-1, 4, 3).copy(), **kw)

    @property
    def nbytes(self) -> int:
        return int(self.llg_receivers.nbytes + self.llg_sh.nbytes + self.llg_grad.nbytes
                   + self.glg_receivers.nbytes + self.glg_sh.nbytes)


def select_probe_receivers(ctx: ProbeSetContext, sh: np.ndarray, threshold: float, max_dropped: float,
                           *, rays: int = 0) -> ProbeSetValues:
    """Threshold a set's full probe SH ``sh`` (P, 4, 3) and split it into LLG / GLG storage."""
    from uberbake.bake.lightsets import select_receivers
    from uberbake.probes.local_grid import fit_gradients

    sh = np.nan_to_num(np.asarray(sh, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    lum = np.maximum(sh[:, 0, :] @ LUMA, 0.0) * _L0_TO_E
    mask, thr, dropped = select_receivers(lum, threshold, max_dropped)
    keep = np.flatnonzero(mask)
    offs = ctx.local_offsets
    nl = int(offs[-1])
    lk = keep[keep < nl]
    gk = keep[keep >= nl]
    grad = np.zeros((lk.size, 4, 3, 3))
    for i, (g, _, _) in enumerate(ctx.probes.local):
        a, b = int(offs[i]), int(offs[i + 1])
        sel = np.flatnonzero((lk >= a) & (lk < b))
        if sel.size:
            grad[sel] = fit_gradients(g, sh[a:b])[lk[sel] - a]
    grad = np.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
    return ProbeSetValues(llg_receivers=lk.astype(np.int64), llg_sh=sh[lk].astype(np.float32),
                          llg_grad=grad.astype(np.float32), glg_receivers=(gk - nl).astype(np.int64),
                          glg_sh=sh[gk].astype(np.float32), threshold_used=float(thr),
                          dropped_fraction=float(dropped), n_candidates=int(np.count_nonzero(lum > 0)),
                          rays=int(rays))


def _bounce(ctx, sh, texel_L_out):
    if texel_L_out is None or ctx.probes.operator is None:
        return
    rows, vals = texel_L_out
    rows = np.asarray(rows, np.int64)
    vals = np.asarray(vals, np.float64).reshape(-1, 3)
    live = np.any(vals != 0, axis=1)
    probes, add = ctx.probes.operator.gather(rows[live], vals[live])
    if probes.size:
        sh[probes] += add


def _record_owners(ctx) -> np.ndarray:
    """(r,) int64 per prop record: the local grid whose probes answer its point (the first that
    covers it, as `evaluate_probes` picks), -2 = a global grid, -1 = nothing. Cached on ctx."""
    own = getattr(ctx, "_record_owner", None)
    if own is not None:
        return own
    rec = ctx.probes.prop_records
    pts = np.asarray(rec["points"], np.float64).reshape(-1, 3)
    own = np.full(pts.shape[0], -1, np.int64)
    todo = np.isfinite(pts).all(1) & np.isfinite(np.asarray(rec["normals"], np.float64).reshape(-1, 3)).all(1)
    for i, (g, _, _) in enumerate(ctx.probes.local):
        if g.n_probes == 0 or not todo.any():
            continue
        cand = np.flatnonzero(todo)
        sel = cand[g.covers(pts[cand])]
        own[sel] = i
        todo[sel] = False
    if ctx.probes.global_ and todo.any():
        own[todo] = -2
    ctx._record_owner = own
    return own


def _prop_reflection(ctx, sh):
    """Iterate sh (P, 4, 3) in place to its fixed point with the light the set's own probe field
    reflects off ``localGrid`` props (the rays recorded in ``ProbeBake.prop_records``), as the
    base probes do. Returns inner iterations.

    Only the set's region is touched: a record is evaluated only when the grid answering its
    point (`_record_owners`) holds non-zero values of the set, and only those local grids get
    their gradients fitted. The others contribute exactly 0 (the same sums as evaluating every
    record: the skipped terms are zeros), so a set costs its region, not the level's props."""
    from uberbake.bake.probes_bake import _INNER_MAX, _INNER_TOL, _accumulate, _Field
    from uberbake.probes.local_grid import fit_gradients

    rec = ctx.probes.prop_records
    if rec is None or rec["probe"].size == 0 or not ctx.probes.local or not np.any(sh):
        return 0
    offs = ctx.local_offsets
    nl = int(offs[-1])
    gl_offs = nl + np.concatenate([[0], np.cumsum([g.n_probes for g, _ in ctx.probes.global_])]).astype(np.int64)
    bounds = [(gi.bounds_min, gi.bounds_max) for gi in ctx.probes.global_info]
    owner = _record_owners(ctx)
    src = sh.copy()
    cur = sh.copy()
    it = 0
    for it in range(1, _INNER_MAX + 1):
        active = [i for i in range(len(ctx.probes.local)) if np.any(cur[offs[i]:offs[i + 1]])]
        use = np.isin(owner, np.asarray(active, np.int64))
        if np.any(cur[nl:]):
            use |= owner == -2
        idx = np.flatnonzero(use)
        Lp = np.zeros((idx.size, 3))
        pts, nrm = rec["points"][idx], rec["normals"][idx]
        for i in active:
            m = np.flatnonzero(owner[idx] == i)
            if m.size:
                g = ctx.probes.local[i][0]
                c = cur[offs[i]:offs[i + 1]]
                loc = [(g, c, fit_gradients(g, c))]
                Lp[m] = _Field(loc, [], []).outgoing(pts[m], nrm[m], rec["albedo"][idx[m]])
        m = np.flatnonzero(owner[idx] == -2)
        if m.size:
            glo = [(g, cur[gl_offs[j]:gl_offs[j + 1]]) for j, (g, _) in enumerate(ctx.probes.global_)]
            Lp[m] = _Field([], glo, bounds).outgoing(pts[m], nrm[m], rec["albedo"][idx[m]])
        new = src + _accumulate(rec["probe"][idx], rec["Yw"][idx], Lp, sh.shape[0])
        change = float(np.abs(new - cur).sum()) / max(float(np.abs(new).sum()), 1e-300)
        cur = new
        if change < _INNER_TOL:
            break
    sh[:] = cur
    return it


def light_set_probes(scene, ctx: ProbeSetContext, *, light_ids, texel_L_out, threshold: float,
                     max_dropped: float, rng: np.random.Generator) -> ProbeSetValues:
    """A dynamic light set's probe contribution (module docstring).

    light_ids : the set's baked, non-dome lights (direct light stored at the probes).
    texel_L_out : (rows (m,) int, values (m, 3) float) the set's texel outgoing radiance
        (all bounces, run-time lights' reflection included), or None.
    threshold, max_dropped : the set's receiverThreshold and maxDroppedEnergy.
    rng : np.random.Generator of the probes' shadow rays.
    """
    from uberbake.bake.culling import direct_culled

    pb = ctx.probes
    P = ctx.n_probes
    sh = np.zeros((P, 4, 3))
    rays = 0
    ids = [i for i in light_ids if scene.lights[i].kind != "dome"]
    if ids and P:
        pos = np.asarray(pb.positions, np.float64)
        _, dsh, rays, _, _ = direct_culled(scene.lights, ids, ctx.tracer, pos, np.zeros_like(pos),
                                           pb.receiver_mesh, n_samples=ctx.settings.light_samples, rng=rng,
                                           shadow_tracers=ctx.shadow_tracers, sh_order=1)
        sh += dsh[:, :4]
    _bounce(ctx, sh, texel_L_out)
    _prop_reflection(ctx, sh)
    return select_probe_receivers(ctx, sh, threshold, max_dropped, rays=rays)


def _door_direct(ds, door_base, points, faces, lo, hi, k, rng):
    """(n, 4, 3) SH at probe points (n, 3) of what lies beyond the opening (whole sphere), rays."""
    from uberbake.bake.doors import _box_solid_angles, _sample_box
    from uberbake.encode.sh import sh_basis

    n = points.shape[0]
    out = np.zeros((n, 4, 3))
    rays = 0
    step = max(1, _CHUNK_RAYS // k)
    for a in range(0, n, step):
        b = min(n, a + step)
        p = points[a:b]
        om = _box_solid_angles(p, faces, lo, hi)
        wi, pdf = _sample_box(p, om, faces, k, rng)
        ri, si = np.nonzero(pdf > 0)
        if ri.size == 0:
            continue
        org = p[ri]
        d = wi[ri, si]
        hc = ds.closed.intersect(org, d)
        rays += ri.size
        through = ds.leaf_tri[np.where(hc.tri >= 0, hc.tri, ds.T)]
        j = np.flatnonzero(through)
        if j.size == 0:
            continue
        ho = ds.open.intersect(org[j], d[j])
        rays += j.size
        surf, skyv, _, _, _ = ds.texel_value(ho, d[j], door_base.base_L_out, emission=True, sky=True)
        L = surf + (skyv if door_base.sky_stored else 0.0)
        wgt = 1.0 / (pdf[ri[j], si[j]] * k)
        Y = sh_basis(d[j], 1) * wgt[:, None]
        loc = ri[j]
        for ch in range(3):
            for q in range(4):
                out[a:b, q, ch] += np.bincount(loc, Y[:, q] * L[:, ch], minlength=b - a)
    return out, rays


def _opening_reach(ds, lo, hi):
    """`culling.reach_box` of a door's opening box (lo, hi): rays from its centre and from its
    corners pulled a quarter of the way in, traced with the leaf open."""
    from uberbake.bake.culling import reach_box

    c = 0.5 * (np.asarray(lo, np.float64) + np.asarray(hi, np.float64))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = np.vstack([c, c + 0.75 * (corners - c)])
    return reach_box(ds.open, pts, c, 0.5 * float(np.linalg.norm(np.asarray(hi) - np.asarray(lo))))[:2]


def door_probes(scene, ctx: ProbeSetContext, door_index: int, door_base, *, texel_L_out,
                rng: np.random.Generator, n_direct: int | None = None) -> ProbeSetValues:
    """A door's probe contribution (module docstring).

    door_base : doors.DoorBase of the pipeline; texel_L_out : (rows, values) the door's texel
    outgoing radiance (``albedo / pi * E_door`` over its receivers) or None.
    n_direct : rays toward the opening per probe (default settings.gather_samples).
    """
    from uberbake.bake.doors import _box_faces, _box_solid_angles, _lights_through, _Scene, door_sampling_box
    from uberbake.bake.lightsets import DOOR_MAX_DROPPED

    door = scene.doors[door_index]
    pb = ctx.probes
    P = ctx.n_probes
    sh = np.zeros((P, 4, 3))
    rays = 0
    lo, hi = door_sampling_box(scene, door)
    if P and not door_base.passes_no_light(scene, lo, hi):
        pos = np.asarray(pb.positions, np.float64)
        faces = _box_faces(lo, hi)
        # a probe can only receive light through the opening if it sees the opening: only the
        # probes inside the opening's reach box (rays from the doorway, leaf open) are tested
        ds = _Scene(scene, door, door_base, None)
        cand = np.flatnonzero(in_box(pos, _opening_reach(ds, lo, hi)))
        om = _box_solid_angles(pos[cand], faces, lo, hi).sum(1)
        recv = cand[om >= np.pi * 0.1 * float(door.receiver_threshold)]
        if recv.size:
            k = int(n_direct or ctx.settings.gather_samples)
            seed_direct, seed_lights = (int(v) for v in rng.integers(0, 2**62, 2))
            add, r = _door_direct(ds, door_base, pos[recv], faces, lo, hi, k, np.random.default_rng(seed_direct))
            sh[recv] += add
            rays += r
            z = np.zeros((recv.size, 3))
            _, lsh, r = _lights_through(scene, ds, door_base, door_base.lights_reaching(scene, door_base.light_ids, lo, hi),
                                        pos[recv], z, z,
                                        np.asarray(pb.receiver_mesh)[recv], int(ctx.settings.light_samples),
                                        seed_lights, 1)
            sh[recv] += lsh[:, :4]
            rays += r
    _bounce(ctx, sh, texel_L_out)
    _prop_reflection(ctx, sh)
    return select_probe_receivers(ctx, sh, float(door.receiver_threshold), DOOR_MAX_DROPPED, rays=rays)


def family_base_values(probe_bake) -> tuple[np.ndarray, np.ndarray]:
    """Base probe rows as stored in the probe-set tables: LLG (n_llg, 48), GLG (n_glg, 12) float32."""
    loc = [np.concatenate([np.asarray(sh, np.float32).reshape(-1, 12), np.asarray(gr, np.float32).reshape(-1, 36)], 1)
           for _, sh, gr in probe_bake.local]
    glo = [np.asarray(sh, np.float32).reshape(-1, 12) for _, sh in probe_bake.global_]
    llg = np.concatenate(loc) if loc else np.zeros((0, LLG_CHANNELS), np.float32)
    glg = np.concatenate(glo) if glo else np.zeros((0, GLG_CHANNELS), np.float32)
    return llg, glg


def combine_probes(probe_bake, contributions, weights: dict | None = None):
    """numpy reference of the probes' run-time state: base + sum_j w_j S_j per probe.

    probe_bake : ProbeBake (base, as baked or read back); contributions : SetContribution
    list whose ``probes`` (ProbeSetValues or None) hold the stored probe values; weights :
    name or path -> (3,) RGB (missing: default weight, as `lightsets.combine`).
    Returns a new ProbeBake (same grids) with combined SH and gradients.
    """
    from uberbake.bake.lightsets import resolve_weight
    from uberbake.bake.probes_bake import ProbeBake

    loc_sh = [np.array(sh, np.float64) for _, sh, _ in probe_bake.local]
    loc_gr = [np.array(gr, np.float64) for _, _, gr in probe_bake.local]
    glo_sh = [np.array(sh, np.float64) for _, sh in probe_bake.global_]
    lo_off = np.concatenate([[0], np.cumsum([s.shape[0] for s in loc_sh])]).astype(np.int64)
    go_off = np.concatenate([[0], np.cumsum([s.shape[0] for s in glo_sh])]).astype(np.int64)
    for c in contributions:
        pv = getattr(c, "probes", None)
        if pv is None or (pv.n_llg == 0 and pv.n_glg == 0):
            continue
        w = resolve_weight(c, weights)
        if not np.any(w):
            continue
        for recv, vals, grads, off, sh_list, gr_list in (
                (pv.llg_receivers, pv.llg_sh, pv.llg_grad, lo_off, loc_sh, loc_gr),
                (pv.glg_receivers, pv.glg_sh, None, go_off, glo_sh, None)):
            if recv.size == 0:
                continue
            if recv.min() < 0 or recv.max() >= off[-1]:
                raise ValueError(f"probe receivers of {c.path} out of range (0..{int(off[-1]) - 1})")
            grid = np.searchsorted(off, recv, side="right") - 1
            for gi in np.unique(grid):
                m = grid == gi
                li = recv[m] - off[gi]
                sh_list[gi][li] += vals[m].astype(np.float64) * w[None, None, :]
                if grads is not None:
                    gr_list[gi][li] += grads[m].astype(np.float64) * w[None, None, :, None]
    out = ProbeBake(local=[(g, s, gr) for (g, _, _), s, gr in zip(probe_bake.local, loc_sh, loc_gr)],
                    global_=[(g, s) for (g, _), s in zip(probe_bake.global_, glo_sh)],
                    global_info=list(probe_bake.global_info), stats=dict(probe_bake.stats))
    return out
