"""Direct light only where a light can matter.

A level has many lights and each lights a room or two; sampling every light
at every receiver spends most shadow rays on walls. Per light, receivers get
shadow rays only if (1) the light's unoccluded irradiance bound there
(radiance x solid-angle bound of its bounding sphere) exceeds ``CULL`` of its
largest bound over the receivers, and (2) a visibility pre-pass of one ray to
each of a few points spread over the light's emitting shape (rect corners,
edge midpoints and centre; disk rim; ...) finds one unblocked, or the receiver
is next to the light. Distant and dome lights are never culled.

Before both, (0) the light's *reach*: ``REACH_RAYS`` rays from points on its shape in
a Fibonacci set of directions find the surfaces it can see; receivers outside the
box of those hits (grown by the angular gap between rays times the farthest hit,
twice) cannot be lit directly and are never considered. Without it (1) alone keeps
every receiver within ~70 m of a 0.1 m sphere light (CULL = 1e-6), so every light
scanned the whole level: O(lights x level) for the base and for every set.

The pre-pass can miss light that reaches a receiver only through gaps that hide
every one of those points (a grille in front of a light): such a receiver
loses that light. An earlier version aimed at points inside the light's
*bounding sphere*; for a ceiling light most of that sphere lies above the
ceiling, and partly shadowed floor texels lost up to 78% of their light
(docs/accuracy.md).
"""
from __future__ import annotations

import numpy as np

from uberbake.bake.lightsets import CULL, _light_centre_radius, irradiance_bound, light_points, visible_candidates

#: rays per light for its reach box (0 disables the box)
REACH_RAYS = 16384
_GOLDEN = np.pi * (3.0 - np.sqrt(5.0))


def reach_box(tracer, origins: np.ndarray, centre, radius: float, n_rays: int = REACH_RAYS):
    """World box (lo (3,), hi (3,)) of the surfaces visible from ``origins`` (k, 3).

    Rays leave the origins (cycled) along a Fibonacci sphere of ``n_rays`` directions
    (deterministic); the box holds their closest hits and the ball (centre, 2 radius),
    leaving out the rays of buried origins (more than half of their hits on back faces,
    unless every origin is buried),
    grown by 1.5 x (angular gap per origin) x the farthest hit, so surfaces between two
    neighbouring rays are inside. A surface seen only through a gap narrower than that
    angular gap can be missed (a grille). Returns (lo, hi, rays traced).
    """
    origins = np.asarray(origins, np.float64).reshape(-1, 3)
    k = origins.shape[0]
    i = np.arange(n_rays, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n_rays
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = _GOLDEN * i
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    which = np.arange(n_rays) % k
    o = origins[which]
    h = tracer.intersect(o, d)
    c = np.asarray(centre, np.float64)
    lo, hi = c - 2.0 * radius, c + 2.0 * radius
    ok = h.hit & np.isfinite(h.t)
    # an origin buried in geometry (a prop's bottom face nudged under the floor it stands on)
    # sees mostly back faces; its rays would wander under the level and blow the box up
    back = ok & (np.einsum("ij,ij->i", d, h.ng.astype(np.float64)) > 0)
    buried = np.bincount(which, back, k) > 0.5 * np.maximum(np.bincount(which, ok, k), 1)
    if not buried.all():
        ok &= ~buried[which]
    if ok.any():
        t = h.t[ok].astype(np.float64)
        p = o[ok] + t[:, None] * d[ok]
        gap = np.sqrt(4.0 * np.pi * k / n_rays)
        grow = 1.5 * gap * float(t.max()) + float(np.max(tracer.epsilon(p[:1])))
        lo = np.minimum(lo, p.min(axis=0)) - grow
        hi = np.maximum(hi, p.max(axis=0)) + grow
    return lo, hi, n_rays


def light_reach(light, tracer, n_rays: int = REACH_RAYS):
    """`reach_box` of a light (rays from the points of `light_points`), or None for
    distant / dome lights and ``n_rays`` 0 (unbounded). Returns (lo, hi, rays)."""
    if light.kind in ("distant", "dome") or n_rays <= 0:
        return None
    c, rad = _light_centre_radius(light)
    return reach_box(tracer, light_points(light), c, rad, n_rays)


def in_box(points: np.ndarray, box) -> np.ndarray:
    """(n,) bool: points (n, 3) inside box (lo, hi, ...); all True for box None."""
    if box is None:
        return np.ones(points.shape[0], bool)
    return np.all((points >= box[0]) & (points <= box[1]), axis=1)


def direct_culled(lights, light_ids, tracer, points, normals, receiver_mesh, *, n_samples, rng,
                  shadow_tracers=None, sh_order=1, geo_normals=None, cull=CULL, reach_rays=None):
    """Same result as ``direct.direct_light(..., include_dome=False)`` up to culling, one light at a time.

    Returns (E (n, 3), sh (n, nc, 3), rays, sampled receiver-light pairs, E_var (n, 3)
    the estimator variance of E, see uberbake/bake/error.py). ``reach_rays``: rays of
    each light's `light_reach` box (None: ``REACH_RAYS``; 0: no box). `direct_culled_rows`
    gives the same values on the lit rows only.
    """
    points = np.asarray(points, np.float64)
    n = points.shape[0]
    nc = (sh_order + 1) ** 2
    rows, E_r, sh_r, rays, pairs, var_r = direct_culled_rows(
        lights, light_ids, tracer, points, normals, receiver_mesh, n_samples=n_samples, rng=rng,
        shadow_tracers=shadow_tracers, sh_order=sh_order, geo_normals=geo_normals, cull=cull,
        reach_rays=reach_rays)
    E = np.zeros((n, 3))
    sh = np.zeros((n, nc, 3))
    E_var = np.zeros((n, 3))
    E[rows], sh[rows], E_var[rows] = E_r, sh_r, var_r
    return E, sh, rays, pairs, E_var


def direct_culled_rows(lights, light_ids, tracer, points, normals, receiver_mesh, *, n_samples, rng,
                       shadow_tracers=None, sh_order=1, geo_normals=None, cull=CULL, reach_rays=None):
    """`direct_culled` on the receivers some light was sampled for: (rows (m,) int64 sorted,
    E (m, 3), sh (m, nc, 3), rays, pairs, E_var (m, 3)); every other receiver gets zeros.
    No array of the full receiver count is written, so a light set's cost follows its region."""
    from uberbake.bake.direct import direct_light

    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    n = points.shape[0]
    nc = (sh_order + 1) ** 2
    parts = []
    rays = 0
    pairs = 0
    shadow_tracers = shadow_tracers or {}
    gn = normals if geo_normals is None else np.asarray(geo_normals, np.float64)
    for i in light_ids:
        light = lights[i]
        if light.kind == "dome":
            continue
        tr = shadow_tracers.get(i, tracer)
        reach = light_reach(light, tr, REACH_RAYS if reach_rays is None else int(reach_rays))
        if reach is None:
            inside = np.arange(n)
        else:
            rays += reach[2]
            inside = np.flatnonzero(in_box(points, reach))
        if inside.size == 0:
            continue
        b = irradiance_bound(light, points[inside])
        if not b.max() > 0:
            continue
        cand = inside[b > cull * b.max()]
        if cand.size and light.kind not in ("distant",):
            seen = visible_candidates(light, tr, points[cand], gn[cand], rng)
            rays += int(cand.size) * len(light_points(light))
            cand = cand[seen]
        if cand.size == 0:
            continue
        d = direct_light(lights, [i], tracer, points[cand], normals[cand],
                         np.asarray(receiver_mesh)[cand], n_samples=n_samples, rng=rng,
                         shadow_tracers=shadow_tracers, sh_order=sh_order,
                         geo_normals=None if geo_normals is None else gn[cand], include_dome=False)
        parts.append((cand, d))
        rays += int(d.rays)
        pairs += int(cand.size)
    rows = np.unique(np.concatenate([c for c, _ in parts])) if parts else np.zeros(0, np.int64)
    E = np.zeros((rows.size, 3))
    sh = np.zeros((rows.size, nc, 3))
    E_var = np.zeros((rows.size, 3))
    for cand, d in parts:                 # in light order: the sums of direct_culled, row by row
        at = np.searchsorted(rows, cand)
        E[at] += d.E
        sh[at] += d.sh[:, :nc]
        if getattr(d, "E_var", None) is not None:
            E_var[at] += d.E_var
    return rows.astype(np.int64), E, sh, rays, pairs, E_var
