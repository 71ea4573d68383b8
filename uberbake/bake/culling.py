"""Direct light only where a light can matter.

A level has many lights and each lights a room or two; sampling every light
at every receiver spends most shadow rays on walls. Per light, receivers get
shadow rays only if (1) the light's unoccluded irradiance bound there
(radiance x solid-angle bound of its bounding sphere) exceeds ``CULL`` of its
largest bound over the receivers, and (2) a visibility pre-pass of one ray to
each of a few points spread over the light's emitting shape (rect corners,
edge midpoints and centre; disk rim; ...) finds one unblocked, or the receiver
is next to the light. Distant and dome lights are never culled.

The pre-pass can miss light that reaches a receiver only through gaps that hide
every one of those points (a grille in front of a light): such a receiver
loses that light. An earlier version aimed at points inside the light's
*bounding sphere*; for a ceiling light most of that sphere lies above the
ceiling, and partly shadowed floor texels lost up to 78% of their light
(docs/accuracy.md).
"""
from __future__ import annotations

import numpy as np

from uberbake.bake.lightsets import CULL, irradiance_bound, visible_candidates


def direct_culled(lights, light_ids, tracer, points, normals, receiver_mesh, *, n_samples, rng,
                  shadow_tracers=None, sh_order=1, geo_normals=None, cull=CULL):
    """Same result as ``direct.direct_light(..., include_dome=False)`` up to culling, one light at a time.

    Returns (E (n, 3), sh (n, nc, 3), rays, sampled receiver-light pairs, E_var (n, 3)
    the estimator variance of E, see uberbake/bake/error.py).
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
        b = irradiance_bound(light, points)
        if not b.max() > 0:
            continue
        cand = np.flatnonzero(b > cull * b.max())
        tr = shadow_tracers.get(i, tracer)
        if cand.size and light.kind not in ("distant",):
            from uberbake.bake.lightsets import light_points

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
