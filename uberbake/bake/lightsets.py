"""Dynamic light sets: sparse additive contributions S_j over the base transport.

Run time: L = L_B + sum_j w_j S_j (DESIGN.md sections 4 and 6). Light transport
is linear, so a set reuses the base bake's gather operator: only its direct
light is new work, and its bounces are sparse products through the same
operator (``solve_bounces(..., sources=False)``).

Where a set is stored (the paper's rule): compute its direct light and two
bounces, keep the receivers whose luminance exceeds ``threshold`` times the
set's intensity (its brightest receiver), and check the energy this drops; if
it exceeds ``max_dropped_energy`` the threshold is lowered to the largest value
that respects the bound. The stored values are the set's full solution
(all bounces) on the kept receivers.

Direct light is computed only where a set's lights can matter: receivers whose
*unoccluded* irradiance bound (radiance x the light's solid-angle bound, no
shadow rays) is below ``CULL`` of the set's brightest bound get no shadow rays.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

LUMA = np.array([0.2126, 0.7152, 0.0722])
CULL = 1e-6
# share of each bounce's energy a set's solve may leave unpropagated, as a fraction of the set's
# uberbake:maxDroppedEnergy (RegionalTransport.solve's ``prune``; docs/lightsets.md)
PRUNE_SHARE = 0.01


@dataclass
class BaseContext:
    """What the base bake hands to light-set and door bakes (all doors closed)."""

    tracer: object
    texels: object
    transport: object
    shadow_tracers: dict
    receiver_mesh: np.ndarray
    base_L_out: np.ndarray
    atlas: object = None
    sky: object = None
    base_lights: list = field(default_factory=list)
    _regional: object = None

    def regional(self) -> "RegionalTransport":
        """The shared texel -> rays index, built on first use."""
        if self._regional is None:
            self._regional = RegionalTransport(self.transport)
        return self._regional


@dataclass
class SetContribution:
    """One dynamic set's (or door's) sparse contribution.

    receivers : (k,) int64 texel indices where it is stored.
    E : (k, 3) float64 irradiance along the normal.
    sh : (k, nc, 3) float32 incident-radiance SH, DC-matched so its irradiance at
        the texel normal equals E (docs/encoding.md), ready to add to the base SH.
    threshold_used : absolute luminance threshold applied.
    dropped_fraction : fraction of the set's (direct + 2 bounces) energy not stored.
    probes : `uberbake.bake.probe_sets.ProbeSetValues` (its stored LLG/GLG probe
        values) or None (the bake has no probes).
    texel_L_out : (rows (m,) int64, values (m, 3) float64) the set's texel outgoing
        radiance before the threshold (what lights the probes); transient: the
        pipeline drops it once the probes are lit, and it is not written.
    """

    kind: str                   # 'lightSet' | 'door'
    path: str
    name: str
    receivers: np.ndarray
    E: np.ndarray
    sh: np.ndarray
    default_weight: np.ndarray
    threshold_used: float = 0.0
    dropped_fraction: float = 0.0
    n_candidates: int = 0
    energy: float = 0.0
    rays: int = 0
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)
    probes: object = None
    texel_L_out: tuple | None = None

    @property
    def n_receivers(self) -> int:
        return int(self.receivers.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.receivers.nbytes + self.sh.nbytes + (self.probes.nbytes if self.probes is not None else 0))


def irradiance_bound(light, points: np.ndarray) -> np.ndarray:
    """(n,) upper bound of a light's unoccluded irradiance luminance at points (n, 3).

    Uses radiance x min(2 pi, projected solid-angle bound) with the light's
    bounding sphere; distant and dome lights bound everything by their full value.
    """
    L = float(np.dot(LUMA, np.abs(np.asarray(light.radiance, np.float64)))) * max(float(light.diffuse), 0.0)
    n = points.shape[0]
    if light.kind in ("distant", "dome"):
        return np.full(n, L * 2 * np.pi)
    M = np.asarray(light.world_from_light, np.float64)
    centre = M[3, :3]
    scale = float(np.max(np.linalg.norm(M[:3, :3], axis=1)))
    if light.kind == "rect":
        r, area = 0.5 * np.hypot(light.width, light.height), light.width * light.height
    elif light.kind == "disk":
        r, area = light.radius, np.pi * light.radius ** 2
    elif light.kind == "sphere":
        r, area = light.radius, np.pi * light.radius ** 2          # projected disk
    else:  # cylinder
        r, area = np.hypot(light.radius, 0.5 * light.length), 2 * light.radius * light.length
    r *= scale
    area *= scale * scale
    d = np.linalg.norm(points - centre, axis=1)
    gap = np.maximum(d - r, 1e-12)
    return L * np.minimum(2 * np.pi, area / (gap * gap))


def _light_centre_radius(light):
    M = np.asarray(light.world_from_light, np.float64)
    scale = float(np.max(np.linalg.norm(M[:3, :3], axis=1)))
    if light.kind == "rect":
        r = 0.5 * np.hypot(light.width, light.height)
    elif light.kind in ("disk", "sphere"):
        r = light.radius
    else:
        r = np.hypot(light.radius, 0.5 * light.length)
    return M[3, :3], float(r) * scale


def light_points(light) -> np.ndarray:
    """(m, 3) world points spread over a light's emitting shape (for visibility pre-passes).

    rect: centre, corners, edge midpoints; disk: centre and 8 rim points at 0.95 r;
    sphere: centre and 6 points at 0.95 r along the local axes; cylinder: 5 points
    along its axis and 4 on its surface at the middle.
    """
    M = np.asarray(light.world_from_light, np.float64)
    if light.kind == "rect":
        w, h = 0.5 * light.width, 0.5 * light.height
        g = np.array([[x, y, 0.0] for x in (-w, 0.0, w) for y in (-h, 0.0, h)])
    elif light.kind == "disk":
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        r = 0.95 * light.radius
        g = np.vstack([[0.0, 0.0, 0.0], np.c_[r * np.cos(a), r * np.sin(a), np.zeros(8)]])
    elif light.kind == "sphere":
        r = 0.95 * light.radius
        g = np.vstack([[0.0, 0.0, 0.0], r * np.eye(3), -r * np.eye(3)])
    else:  # cylinder along local X
        L, r = 0.5 * light.length, 0.95 * light.radius
        g = np.vstack([np.c_[np.linspace(-L, L, 5), np.zeros(5), np.zeros(5)],
                       [[0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]]])
    return g @ M[:3, :3] + M[3, :3]


def visible_candidates(light, tracer, points, normals, rng=None) -> np.ndarray:
    """(n,) bool: receivers that see at least one of ``light_points(light)`` unblocked (or
    lie next to the light). Receivers it rejects are shadowed from every sample point
    spread over the light's shape. Distant and dome lights: everything."""
    n = points.shape[0]
    if light.kind in ("distant", "dome") or n == 0:
        return np.ones(n, bool)
    c, r = _light_centre_radius(light)
    target = light_points(light)                         # (k, 3)
    k = target.shape[0]
    o = tracer.offset(points, normals)
    v = target[None, :, :] - o[:, None, :]
    dist = np.linalg.norm(v, axis=2)
    d = v / np.maximum(dist[..., None], 1e-30)
    facing = np.einsum("nkj,nj->nk", d, normals) > -1e-3
    occ = np.ones((n, k), bool)
    sel = facing.ravel()
    if sel.any():
        occ.ravel()[sel] = tracer.occluded(np.repeat(o, k, axis=0)[sel], d.reshape(-1, 3)[sel],
                                           (dist.ravel() * (1 - 1e-4))[sel])
    inside = np.linalg.norm(points - c, axis=1) <= 2 * r
    return (~occ).any(axis=1) | inside


def select_receivers(lum: np.ndarray, threshold: float, max_dropped: float):
    """Receivers to store for a set from its (direct + 2 bounces) luminance per receiver.

    Returns (mask (n,) bool, absolute threshold used, dropped energy fraction).
    """
    lum = np.maximum(np.nan_to_num(np.asarray(lum, np.float64)), 0.0)
    total = float(lum.sum())
    if total <= 0.0:
        return np.zeros(lum.shape, bool), 0.0, 0.0
    thr = float(threshold) * float(lum.max())
    mask = lum > thr
    dropped = float(lum[~mask].sum()) / total
    if dropped > max_dropped:
        # the largest threshold whose dropped energy stays within the bound; a
        # threshold drops every receiver at or below it, ties included
        order = np.sort(lum)
        cum = np.cumsum(order) / total
        through_ties = cum[np.searchsorted(order, order, side="right") - 1]
        ok = through_ties <= max_dropped
        thr = float(order[ok].max()) if ok.any() else 0.0
        mask = lum > thr
        dropped = float(lum[~mask].sum()) / total
    return mask, thr, dropped


def prune_threshold(values: np.ndarray, share: float) -> float:
    """The largest of ``max(values) * 10^-k`` (k = 3 .. 15) below which ``values`` (> 0) sum to
    at most ``share`` of their total; 0 when none does (nothing is pruned)."""
    v = np.asarray(values, np.float64)
    if v.size == 0 or not share > 0.0:
        return 0.0
    total = float(v.sum())
    top = float(v.max())
    if not (total > 0.0 and np.isfinite(total)):
        return 0.0
    budget = share * total
    for k in range(3, 16):
        t = top * 10.0 ** -k
        if float(v[v < t].sum()) <= budget:
            return t
    return 0.0


class RegionalTransport:
    """Bounces of a regional contribution through the base operator, touching only its region.

    The base operator's rows are receivers (their gather rays); a contribution
    whose outgoing light is non-zero on a few texels only reaches the receivers
    whose rays hit those texels. A texel -> rays index (the operator transposed,
    built once and shared by every set and door) finds them, so each bounce
    costs the rays that see the region, not the whole level.
    """

    def __init__(self, transport):
        self.t = transport
        self.N = int(transport.n_rays)
        self.BT = transport.B.T.tocsr()          # (n_texels + 1, n_rays_total)
        self._mark = None
        self._in_texels = None
        self._marks = None                 # the extra mark arrays of _mark_seeing's pieces
        self.nbytes = int(self.BT.data.nbytes + self.BT.indices.nbytes + self.BT.indptr.nbytes)

    def rows_seeing(self, texels: np.ndarray) -> np.ndarray:
        """Sorted receivers with at least one gather ray tapping one of ``texels``."""
        if texels.size == 0:
            return np.zeros(0, np.int64)
        BT = self.BT
        starts, ends = BT.indptr[texels], BT.indptr[texels + 1]
        n_taps = int((ends - starts).sum())
        if n_taps == 0:
            return np.zeros(0, np.int64)
        from uberbake.bake.operator_kernels import mark_rows_tapping  # (numba: not on import)

        # a mark per receiver instead of np.unique: no sort of every touching ray, and the
        # index arrays read in place (operator_kernels.py)
        if self._mark is None:
            self._mark = np.zeros(self.t.n_receivers, bool)
        mark = self._mark
        texels = np.ascontiguousarray(texels, np.int64)
        taps4 = self.t._taps4
        if taps4 is not None and n_taps * self.FORWARD_FRACTION > BT.indices.shape[0]:
            # the texels hold most of the taps (a set whose light has spread over the level):
            # walk the receivers' own taps instead, each until its first tap on them
            if self._in_texels is None:
                self._in_texels = np.zeros(self.t.n_texels + 1, bool)
            inside = self._in_texels
            inside[texels] = True
            try:
                mark_rows_tapping(self.t.B.indices, inside, 4 * self.N, mark)
            finally:
                inside[texels] = False
        else:
            self._mark_seeing(texels, ends - starts, n_taps, mark)
        rows = np.flatnonzero(mark)
        mark[rows] = False
        return rows.astype(np.int64)

    # above this many taps a transposed walk runs in pieces on the worker threads
    PARALLEL_TAPS = 1 << 20

    def _mark_seeing(self, texels, taps, n_taps, mark):
        """mark_rows_seeing over ``texels`` (``taps`` (m,) their tap counts): in pieces of about
        equal taps on the worker threads, each into a mark array of its own, OR-ed into
        ``mark`` after (the same marks as one walk; on the 6x6 level the walk was 3.4 s of
        the light sets on the main thread alone)."""
        from uberbake.bake.operator_kernels import mark_rows_seeing
        from uberbake.threads import ordered_map, work_threads

        BT = self.BT
        threads = work_threads()
        if threads == 1 or n_taps < self.PARALLEL_TAPS:
            mark_rows_seeing(BT.indptr, BT.indices, texels, self.N, mark)
            return
        cuts = np.searchsorted(np.cumsum(taps), np.arange(1, threads) * (n_taps / threads))
        bounds = [0, *(int(c) for c in cuts), texels.size]
        if self._marks is None or len(self._marks) < threads - 1:
            self._marks = [np.zeros_like(mark) for _ in range(threads - 1)]
        marks = [mark, *self._marks[:threads - 1]]

        def walk(j):
            mark_rows_seeing(BT.indptr, BT.indices, texels[bounds[j]:bounds[j + 1]], self.N, marks[j])

        for _ in ordered_map(walk, range(threads), threads):
            pass
        for m in marks[1:]:
            np.logical_or(mark, m, out=mark)
            m[:] = False

    # walk the operator forward (mark_rows_tapping) once the texels hold more than
    # 1 / FORWARD_FRACTION of all taps; below it the transposed walk reads fewer
    FORWARD_FRACTION = 3

    def union(self, arrays) -> np.ndarray:
        """Sorted union of receiver index arrays (``np.unique(np.concatenate(arrays))``,
        by a mark per receiver instead of a sort)."""
        if self._mark is None:
            self._mark = np.zeros(self.t.n_receivers, bool)
        mark = self._mark
        for a in arrays:
            mark[a] = True
        rows = np.flatnonzero(mark)
        mark[rows] = False
        return rows.astype(np.int64)

    # above this fraction of all receivers the plain full product is cheaper
    FULL_FRACTION = 0.25

    def _scratch(self):
        """The (n_texels + 1, 3) float32 radiance vector gathers read; zero between calls."""
        if getattr(self, "_L32", None) is None:
            self._L32 = np.zeros((self.t.n_texels + 1, 3), np.float32)
        return self._L32

    def gather(self, rows: np.ndarray, texels: np.ndarray, L_vals: np.ndarray, channels) -> np.ndarray:
        """(len(rows), n_sel, 3): the operator applied, for receivers ``rows`` only, to the
        outgoing radiance that is ``L_vals`` (m, 3) on ``texels`` (m,) and zero elsewhere."""
        t, N = self.t, self.N
        L = self._scratch()
        L[texels] = L_vals
        try:
            if t._taps4 is not None:
                return t.apply_rows(L, rows, channels)
            if rows.size > self.FULL_FRACTION * t.n_receivers:
                return t.apply_padded(L, channels)[rows]
            w = t.ray_w[:, channels, :] if not isinstance(channels, int) else t.ray_w[:, channels:channels + 1, :]
            out = np.empty((rows.size, w.shape[1], 3))
            step = max(1, (1 << 18) // N)
            for a in range(0, rows.size, step):
                r = rows[a:a + step]
                ray_rows = (r[:, None] * N + np.arange(N)[None, :]).ravel()
                Lr = t.B[ray_rows] @ L
                out[a:a + r.size] = np.matmul(w[r], Lr.reshape(r.size, N, 3))
            return out
        finally:
            L[texels] = 0.0

    def solve(self, albedo, rows0, E0, *, max_bounces: int, tolerance: float, probe_bounces: int = 2,
              prune: float = 0.0):
        """Series expansion of a contribution's own direct light E0 (m, 3) on receivers
        ``rows0`` (sorted, unique; zero elsewhere), touching only the rows it reaches.

        prune : share of each bounce's energy that may stay where it landed instead of
            bouncing on: the faintest receivers of the bounce, whose values sum to at most
            ``prune`` times its energy, keep their value but are not propagated further
            (``prune_threshold``). 0 = the exact series. A small share keeps a set's region
            from spreading over the level through light leaks of 1e-4 of its energy.

        Returns (D (k,) sorted rows reached, E_total (k, 3), E_probe (k, 3) direct +
        probe_bounces bounces, L_out (k, 3), bounces_done); zero on every row not in D.
        """
        n = self.t.n_receivers
        rows0 = np.asarray(rows0, np.int64)
        E0 = np.asarray(E0, np.float64).reshape(-1, 3)
        if getattr(self, "_acc", None) is None:
            self._acc = np.zeros((n, 3))
        acc = self._acc                      # zero outside the rows touched by this call
        acc[rows0] = E0
        touched = [rows0]
        pos = np.any(E0 > 0, axis=1)
        supp, vals = rows0[pos], E0[pos]
        so_far = float(vals.sum())
        rho_pi = None
        probe = (rows0, E0.copy()) if probe_bounces == 0 else None
        done = 0
        try:
            for k in range(int(max_bounces)):
                rho = np.asarray(albedo[supp], np.float64) / np.pi
                rows = self.rows_seeing(supp)
                new_vals = self.gather(rows, supp, rho * vals, 0)[:, 0] if rows.size else np.zeros((0, 3))
                done += 1
                acc[rows] += new_vals
                touched.append(rows)
                keep = np.any(new_vals > 0, axis=1)
                if prune > 0.0 and keep.any():
                    lum = new_vals.sum(axis=1)
                    keep &= lum >= prune_threshold(lum[keep], prune)
                supp, vals = rows[keep], new_vals[keep]
                if k + 1 == probe_bounces:
                    pr = self.union(touched)
                    probe = (pr, acc[pr].copy())
                e = float(new_vals.sum())
                if so_far <= 0 or e <= tolerance * so_far or supp.size == 0:
                    break
                so_far += e
            D = self.union(touched)
            E_tot = acc[D].copy()
        finally:
            for r in touched:
                acc[r] = 0.0
        if probe is None:
            E_probe = E_tot.copy()
        else:
            E_probe = np.zeros_like(E_tot)
            E_probe[np.searchsorted(D, probe[0])] = probe[1]
        rho_pi = np.asarray(albedo[D], np.float64) / np.pi
        return D, E_tot, E_probe, rho_pi * E_tot, done

    def project_sh(self, D, L_out, rows_d, direct_sh):
        """Incident-radiance SH = direct SH (``direct_sh`` (m, nc', 3) on ``rows_d``) + the
        operator's SH channels applied to L_out (``L_out`` (k, 3) on ``D``), on the rows where
        either is non-zero: returns (rows (r,) sorted, sh (r, max(nc, nc'), 3))."""
        nc = self.t.n_channels - 1
        direct_sh = np.asarray(direct_sh, np.float64)
        lit = np.any(L_out > 0, axis=1)
        rows = self.rows_seeing(D[lit])
        out_rows = np.union1d(np.asarray(rows_d, np.int64), rows).astype(np.int64)
        out = np.zeros((out_rows.size, max(nc, direct_sh.shape[1]), 3))
        out[np.searchsorted(out_rows, rows_d), :direct_sh.shape[1]] = direct_sh
        if rows.size:
            out[np.searchsorted(out_rows, rows), :nc] += self.gather(rows, D[lit], L_out[lit], slice(1, None))
        return out_rows, out


def _on(rows, vals, where):
    """Values (len(where), ...) of a sparse (rows sorted, vals) vector at rows ``where``
    (zero where it has no row)."""
    out = np.zeros((len(where),) + vals.shape[1:], vals.dtype)
    if rows.size and len(where):
        at = np.minimum(np.searchsorted(rows, where), rows.size - 1)
        hit = rows[at] == where
        out[hit] = vals[at[hit]]
    return out


def bake_light_set(scene, set_index: int, ctx, settings, *, seed_key: int, lights=None) -> SetContribution:
    """Bake dynamic light set ``scene.light_sets[set_index]`` over the base context ``ctx``.

    ctx : pipeline.BaseContext (tracer, texels, transport, shadow tracers, receiver meshes).
    seed_key : distinguishes this set's random stream (stable when other sets change).
    lights : the set's lights to bake (default all its members; the pipeline passes
        them without lights an earlier dynamic set already owns).
    """
    from uberbake.encode import match_irradiance

    t0 = time.perf_counter()
    ls = scene.light_sets[set_index]
    tex = ctx.texels
    ids = [i for i in (ls.lights if lights is None else lights) if scene.lights[i].kind != "dome"]
    baked = [i for i in ids if scene.lights[i].direct == "baked"]
    runtime = [i for i in ids if scene.lights[i].direct != "baked"]
    rng = np.random.default_rng(np.random.SeedSequence(settings.seed, spawn_key=(7, seed_key)))

    from uberbake.bake.culling import direct_culled_rows

    nc = (settings.sh_order + 1) ** 2
    # every array below lives on the rows the set reaches (its region), not the level
    rows_b, E_b, sh_b = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, nc, 3))
    rows_r, E_r = np.zeros(0, np.int64), np.zeros((0, 3))
    rays = 0
    pairs = 0
    for group, is_baked in ((baked, True), (runtime, False)):
        if not group:
            continue
        r_, dE, dsh, drays, dpairs, _ = direct_culled_rows(
            scene.lights, group, ctx.tracer, tex.position, tex.normal, ctx.receiver_mesh,
            n_samples=settings.light_samples, rng=rng, shadow_tracers=ctx.shadow_tracers,
            sh_order=settings.sh_order, geo_normals=tex.geo_normal)
        if is_baked:
            rows_b, E_b, sh_b = r_, dE, dsh
        else:
            rows_r, E_r = r_, dE
        rays += drays
        pairs += dpairs
    rows_s = np.union1d(rows_b, rows_r).astype(np.int64)
    src = _on(rows_b, E_b, rows_s) + _on(rows_r, E_r, rows_s)
    cand = int(np.any(src > 0, axis=1).sum())
    # one regional series expansion gives both the "direct + two bounces" value
    # that decides where the set is stored and the full solution that is stored
    reg = ctx.regional()
    D, E_tot, E_probe, L_out, done = reg.solve(tex.albedo, rows_s, src, max_bounces=settings.max_bounces,
                                               tolerance=settings.bounce_tolerance,
                                               probe_bounces=min(2, settings.max_bounces),
                                               prune=PRUNE_SHARE * float(ls.max_dropped_energy))
    E_r_D = _on(rows_r, E_r, D)
    lum = (E_probe - E_r_D) @ LUMA
    mask, thr, dropped = select_receivers(lum, ls.receiver_threshold, ls.max_dropped_energy)
    E = np.maximum(E_tot - E_r_D, 0.0)
    sh_rows, sh = reg.project_sh(D, L_out, rows_b, sh_b)
    res_bounces = done
    keep = D[mask]
    E_k = E[mask]
    sh_k = match_irradiance(_on(sh_rows, sh, keep), tex.normal[keep].astype(np.float64), E_k) if keep.size \
        else np.zeros((0, nc, 3))
    nz = np.any(np.nan_to_num(L_out) != 0, axis=1)
    return SetContribution(
        kind="lightSet", path=ls.path, name=ls.name, receivers=keep.astype(np.int64), E=E_k,
        sh=sh_k.astype(np.float32), default_weight=np.asarray(ls.default_weight, np.float64),
        threshold_used=thr, dropped_fraction=dropped, n_candidates=cand,
        energy=float((E @ LUMA).sum()), rays=rays, seconds=time.perf_counter() - t0,
        stats={"bounces": int(res_bounces)}, texel_L_out=(D[nz].astype(np.int64), np.nan_to_num(L_out[nz])))


def _support(L_out: np.ndarray) -> tuple:
    """(rows (m,) int64, values (m, 3) float64) of the non-zero rows of L_out (n, 3)."""
    L_out = np.nan_to_num(np.asarray(L_out, np.float64))
    rows = np.flatnonzero(np.any(L_out != 0, axis=1))
    return rows.astype(np.int64), L_out[rows]


def combine(base_sh: np.ndarray, contributions, weights: dict | None = None) -> np.ndarray:
    """numpy reference of the run-time combination: base + sum_j w_j S_j per texel.

    base_sh : (n, nc, 3); contributions : SetContribution list; weights : name or
    path -> (3,) RGB weight (missing sets use their default weight; doors their
    default opening).
    """
    out = np.array(base_sh, dtype=np.float64, copy=True)
    for c in contributions:
        w = resolve_weight(c, weights)
        if not np.any(w):
            continue
        out[c.receivers] += c.sh.astype(np.float64) * w[None, None, :]
    return out


def resolve_weight(c, weights):
    if weights:
        for key in (c.path, c.name):
            if key in weights:
                return np.asarray(weights[key], np.float64).reshape(-1)[:3] * np.ones(3)
    return np.asarray(c.default_weight, np.float64).reshape(-1)[:3] * np.ones(3)


DOOR_MAX_DROPPED = 0.01


def door_contribution(scene, door_index: int, door_base, settings) -> SetContribution:
    """Bake door ``door_index`` (docs/doors.md) and store it like a light set.

    The door's weight at run time is its opening amount (0 closed, 1 open); its
    default weight is ``uberbake:defaultOpening``.
    """
    from uberbake.bake.doors import bake_door
    from uberbake.encode import match_irradiance

    t0 = time.perf_counter()
    door = scene.doors[door_index]
    rng = np.random.default_rng(np.random.SeedSequence(settings.seed, spawn_key=(11, door_index)))
    dc = bake_door(scene, door_index, base=door_base, settings=settings, rng=rng)
    tex = door_base.texels
    E = np.maximum(np.nan_to_num(np.asarray(dc.E, np.float64)), 0.0)
    mask, thr, dropped = select_receivers(E @ LUMA, door.receiver_threshold, DOOR_MAX_DROPPED)
    keep = np.asarray(dc.receivers, np.int64)[mask]
    sh = np.asarray(dc.sh, np.float64)[mask]
    sh = match_irradiance(sh, tex.normal[keep].astype(np.float64), E[mask]) if keep.size else sh
    rays = int(dc.stats.get("rays", 0))
    rec_all = np.asarray(dc.receivers, np.int64)
    L_door = np.asarray(tex.albedo, np.float64)[rec_all] / np.pi * E
    return SetContribution(
        kind="door", path=door.path, name=door.name, receivers=keep, E=E[mask], sh=sh.astype(np.float32),
        default_weight=np.full(3, float(door.default_opening)), threshold_used=thr, dropped_fraction=dropped,
        n_candidates=int(len(dc.receivers)), energy=float((E @ LUMA).sum()), rays=rays,
        seconds=time.perf_counter() - t0, stats=dict(dc.stats), texel_L_out=(rec_all, L_door))
