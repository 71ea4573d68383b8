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


def light_reach(light, tracer, n_rays: int = REACH_RAYS):
    """World box (lo (3,), hi (3,)) holding every surface ``light`` can light directly, or
    None (distant / dome lights, ``n_rays`` 0: unbounded).

    Rays leave the points of `light_points` (cycled) along a Fibonacci sphere of
    ``n_rays`` directions (deterministic); the box holds their closest hits and the
    light's bounding sphere twice over, grown by 1.5 x (angular gap per origin) x the
    farthest hit, so surfaces between two neighbouring rays are inside. A region lit
    only through a gap narrower than that angular gap can be missed (as with
    `visible_candidates`, a grille). Returns (lo, hi, rays traced).
    """
    if light.kind in ("distant", "dome") or n_rays <= 0:
        return None
    origins = light_points(light)
    k = origins.shape[0]
    i = np.arange(n_rays, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n_rays
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = _GOLDEN * i
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    o = origins[np.arange(n_rays) % k]
    h = tracer.intersect(o, d)
    c, rad = _light_centre_radius(light)
    lo, hi = c - 2.0 * rad, c + 2.0 * rad
    ok = h.hit & np.isfinite(h.t)
    if ok.any():
        t = h.t[ok].astype(np.float64)
        p = o[ok] + t[:, None] * d[ok]
        gap = np.sqrt(4.0 * np.pi * k / n_rays)
        grow = 1.5 * gap * float(t.max()) + float(np.max(tracer.epsilon(p[:1])))
        lo = np.minimum(lo, p.min(axis=0)) - grow
        hi = np.maximum(hi, p.max(axis=0)) + grow
    return lo, hi, n_rays


def direct_culled(lights, light_ids, tracer, points, normals, receiver_mesh, *, n_samples, rng,
                  shadow_tracers=None, sh_order=1, geo_normals=None, cull=CULL, reach_rays=None):
    """Same result as ``direct.direct_light(..., include_dome=False)`` up to culling, one light at a time.

    Returns (E (n, 3), sh (n, nc, 3), rays, sampled receiver-light pairs, E_var (n, 3)
    the estimator variance of E, see uberbake/bake/error.py). ``reach_rays``: rays of
    each light's `light_reach` box (None: ``REACH_RAYS``; 0: no box).
    """
    from uberbake.bake.direct import direct_light

    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    n = points.shape[0]
    nc = (sh_order + 1) ** 2
    E = np.zeros((n, 3))
    sh = np.zeros((n, nc, 3))
    E_var = np.zeros((n, 3))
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
            lo, hi, rr = reach
            rays += rr
            inside = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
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
        E[cand] += d.E
        sh[cand] += d.sh[:, :nc]
        if getattr(d, "E_var", None) is not None:
            E_var[cand] += d.E_var
        rays += int(d.rays)
        pairs += int(cand.size)
    return E, sh, rays, pairs, E_var
