"""The bake, end to end: read -> unwrap -> rasterise -> trace -> direct -> bounces -> encode -> write.

This module orchestrates; the numerics live in the kernels it calls. Every
stage reports progress through ``progress(stage, done, total)``. Light transport
is linear, so the gather rays are traced once into a sparse operator and every
light source (baked lights, run-time lights' bounced light, emission, sky)
reuses it (DESIGN.md section 4).

Dome/sky light reaches receivers through the gather rays that escape the scene
(the estimator is the same as cosine-sampling the dome with shadow rays, and it
costs no extra rays); the other lights are sampled with shadow rays.
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict

import numpy as np

from uberbake.bake.result import BakeReport, LightmapPages, finite_or_raise
from uberbake.errors import BakeInputError, OutputError
from uberbake.scene import Diagnostic
from uberbake.settings import BakeSettings, resolve_settings

# Bytes the factored transport operator costs per gather ray: 4 bilinear taps
# (int32 column + float32 weight), one CSR row pointer, and 1 + (order+1)^2
# float32 estimator weights (docs/transport.md); plus per-texel arrays and a
# fixed allowance for the per-chunk temporaries (~250 B x 2^18 rays).
BYTES_PER_TEXEL = 600
TRANSIENT_BYTES = 256 << 20


def bytes_per_ray(sh_order: int = 1) -> int:
    # + 3 B/ray each for the emission and sky contrasts of the error estimate
    return 4 * (4 + 4) + 4 + 4 * (1 + (sh_order + 1) ** 2) + 6


def _noop(*_a, **_k):
    pass


def estimate_memory(n_texels: int, settings: BakeSettings) -> int:
    """Peak bytes the lightmap bake needs for ``n_texels`` (operator + per-texel arrays)."""
    return (int(n_texels) * (settings.gather_samples * bytes_per_ray(settings.sh_order) + BYTES_PER_TEXEL)
            + TRANSIENT_BYTES)


def check_output(out_path: str, scene) -> None:
    """Refuse outputs that would overwrite an input layer or cannot be written."""
    out_real = os.path.realpath(out_path)
    for ident in scene.layer_identifiers:
        if ident and os.path.realpath(ident) == out_real:
            raise OutputError("output path is one of the stage's input layers; refusing to overwrite it",
                              file=out_path)
    folder = os.path.dirname(out_real) or "."
    if not os.path.isdir(folder):
        raise OutputError(f"output folder {folder} does not exist", file=out_path)
    if not os.access(folder, os.W_OK):
        raise OutputError(f"output folder {folder} is not writable", file=out_path)
    ext = os.path.splitext(out_path)[1].lower()
    if ext not in (".usda", ".usdc", ".usd"):
        raise OutputError("output must end in .usda, .usdc or .usd", file=out_path)


def bake_stage(stage_path: str, out_path: str, *, quality=None, samples=None, bounces=None, seed=None,
               texels_per_metre=None, encoding=None, lit=False, strict=False, load_payloads=True,
               progress=None, memory_budget_gib=None, settings: BakeSettings | None = None) -> BakeReport:
    """Bake ``stage_path`` and write the bake layer ``out_path`` (+ EXR pages next to it).

    Options left None come from the stage's UberBakeSettings, then the preset.
    Returns a BakeReport; raises an UberBakeError subclass for input/output problems.
    """
    from uberbake.usd_io.read import read_stage

    progress = progress or _noop
    progress("read", 0, 1)
    scene = read_stage(stage_path, load_payloads=load_payloads, strict=strict)
    progress("read", 1, 1)
    check_output(out_path, scene)
    for name, v in (("--samples", samples), ("--bounces", bounces)):
        if v is not None and v < 0:
            raise BakeInputError(f"{name} must be >= 0, got {v}")
    if texels_per_metre is not None and not texels_per_metre > 0:
        raise BakeInputError(f"--texelsPerUnit must be > 0, got {texels_per_metre}")
    if samples == 0:
        raise BakeInputError("--samples must be at least 1")
    if settings is None:
        settings = resolve_settings(scene.settings, quality, gather_samples=samples, max_bounces=bounces,
                                    seed=seed, texels_per_metre=texels_per_metre, encoding=encoding,
                                    memory_budget_bytes=None if memory_budget_gib is None
                                    else int(memory_budget_gib * 2**30))
    result = bake_scene(scene, settings, progress=progress)

    from uberbake.usd_io.write import write_bake

    progress("write", 0, 1)
    paths = write_bake(scene, settings, result, out_path, lit=lit)
    progress("write", 1, 1)
    atlas, texels = result["atlas"], result["texels"]
    return BakeReport(
        stage_path=stage_path, out_path=out_path, lit_path=paths.get("lit"),
        image_paths=paths["images"], n_texels=texels.n, n_valid_texels=int(texels.valid.sum()),
        n_pages=len(atlas.page_sizes), page_sizes=[tuple(int(v) for v in s) for s in atlas.page_sizes],
        utilisation=[float(u) for u in atlas.utilisation], rays_traced=result["rays_traced"],
        bounces_done=result["bounces_done"], per_bounce_energy=result["per_bounce_energy"],
        settings=asdict(settings), diagnostics=tuple(scene.diagnostics) + tuple(result["warnings"]),
        stats=result["stats"], contributions=result["contributions"],
    )


def bake_scene(scene, settings: BakeSettings, *, progress=None) -> dict:
    """Bake a BakeScene's lightmaps in memory. Returns a dict of results (see keys below).

    keys: atlas, texels, E (n,3) stored irradiance along the normal, sh (n,4,3) stored
    incident-radiance SH, pages (LightmapPages), rays_traced, bounces_done,
    per_bounce_energy, stats.
    """
    from uberbake.bake.direct import sky_source
    from uberbake.bake.texels import rasterize_texels
    from uberbake.bake.transport import build_transport, project_sh, solve_bounces
    from uberbake.bake.unwrap import build_atlas, estimate_texels
    from uberbake.raytrace import RayTracer

    progress = progress or _noop
    lightmapped = [i for i, m in enumerate(scene.meshes) if m.receive == "lightmap"]
    if not lightmapped:
        raise BakeInputError("no lightmapped geometry: every mesh has uberbake:receive other than "
                             "'lightmap' (or the stage has no meshes)", file=scene.stage_path)
    has_emission = any(np.any(np.asarray(m.emissive) > 0) for m in scene.materials)
    if not scene.lights and not has_emission:
        raise BakeInputError("the stage has no lights and no emissive surfaces: nothing to bake",
                             file=scene.stage_path)

    # refuse bad probe volumes (zero size, over the probe budget) before any ray is traced
    from uberbake.bake.probes_bake import check_probe_volumes, needs_probes as _needs

    if _needs(scene):
        check_probe_volumes(scene)

    est = estimate_texels(scene, settings)
    need = estimate_memory(est, settings)
    if need > settings.memory_budget_bytes:
        raise BakeInputError(
            f"the bake would need about {need / 2**30:.1f} GiB for {est:,} texels at "
            f"{settings.gather_samples} samples (budget {settings.memory_budget_bytes / 2**30:.1f} GiB); "
            f"lower --texelsPerUnit (now {settings.texels_per_metre:g}/m) or --samples",
            file=scene.stage_path)

    rng = np.random.default_rng(np.random.SeedSequence(settings.seed))
    gather_rng, light_rng = [np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(2)]
    del rng

    atlas = build_atlas(scene, settings, progress=progress)
    casters = np.array([scene.meshes[m].casts_shadows for m in range(len(scene.meshes))], bool)
    include = casters[scene.tri_mesh] if len(casters) else None
    tracer = RayTracer(scene.tri_vertices, include=include, diagonal=scene.diagonal)

    progress("rasterise", 0, 1)
    texels = rasterize_texels(scene, atlas, tracer=tracer)
    progress("rasterise", 1, 1)
    if texels.n == 0:
        raise BakeInputError("lightmapped geometry covers no texels at this density; raise --texelsPerUnit",
                             file=scene.stage_path)
    receiver_mesh = scene.tri_mesh[texels.tri]

    # Lights by role. Lights of dynamic sets are not in the base (L_B = every
    # dynamic set off); dome lights reach receivers through escaping gather rays.
    warnings = []
    dynamic_sets = [j for j, ls in enumerate(scene.light_sets) if ls.dynamic]
    if len(dynamic_sets) + len(scene.doors) > MAX_DYNAMIC_SETS:
        raise BakeInputError(f"{len(dynamic_sets)} dynamic light sets and {len(scene.doors)} doors exceed the "
                             f"run-time format's limit of {MAX_DYNAMIC_SETS}; make some sets static "
                             "(uberbake:dynamic = false) or merge them", file=scene.stage_path)
    # A light belongs to at most one dynamic set: the first in stage order wins
    # (otherwise switching both sets on would count it twice).
    in_dynamic = {}
    set_lights = {}
    for j in dynamic_sets:
        ls = scene.light_sets[j]
        mine = []
        for i in ls.lights:
            if scene.lights[i].kind == "dome":
                warnings.append(Diagnostic("warning", scene.lights[i].path,
                                           "dome lights cannot be switched as part of a dynamic light set "
                                           f"({ls.path}); baked into the base"))
            elif i in in_dynamic:
                warnings.append(Diagnostic("warning", scene.lights[i].path,
                                           f"light is in two dynamic light sets; it stays in "
                                           f"{scene.light_sets[in_dynamic[i]].path} (the first) and is "
                                           f"left out of {ls.path}"))
            else:
                in_dynamic[i] = j
                mine.append(i)
        if not ls.lights:
            warnings.append(Diagnostic("warning", ls.path, "light set has no lights; stored empty"))
        set_lights[j] = tuple(mine)
    for k, door in enumerate(scene.doors):
        if not _box_touches_geometry(scene, door.opening_min, door.opening_max):
            raise BakeInputError("the door's opening bounds touch no geometry: no light can flow through "
                                 "them (check uberbake:openingMin/Max, given in the door's local space)",
                                 file=scene.stage_path, prim=door.path)
    base_ids = [i for i in range(len(scene.lights)) if i not in in_dynamic]
    domes = [i for i in base_ids if scene.lights[i].kind == "dome"]
    baked = [i for i in base_ids if scene.lights[i].kind != "dome" and scene.lights[i].direct == "baked"]
    runtime = [i for i in base_ids if scene.lights[i].kind != "dome" and scene.lights[i].direct != "baked"]
    dome_lights = [scene.lights[i] for i in domes]
    sky = sky_source(dome_lights)
    dome_runtime = bool(domes) and all(scene.lights[i].direct != "baked" for i in domes)

    t_base0 = time.perf_counter()
    transport = build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                                n_rays=settings.gather_samples, rng=gather_rng, sky=sky,
                                sh_order=settings.sh_order, progress=progress)

    shadow_tracers = _shadow_tracers(scene, tracer, range(len(scene.lights)))
    progress("direct", 0, 1)
    nc = (settings.sh_order + 1) ** 2
    E_baked = np.zeros((texels.n, 3))
    sh_baked = np.zeros((texels.n, nc, 3))
    E_rt = np.zeros((texels.n, 3))
    E_var = np.zeros((texels.n, 3))
    rays = 0
    from uberbake.bake.culling import direct_culled

    for ids, E_acc, sh_acc in ((baked, E_baked, sh_baked), (runtime, E_rt, None)):
        if not ids:
            continue
        dE, dsh, drays, _, dvar = direct_culled(scene.lights, ids, tracer, texels.position, texels.normal,
                                                receiver_mesh, n_samples=settings.light_samples, rng=light_rng,
                                                shadow_tracers=shadow_tracers, sh_order=settings.sh_order,
                                                geo_normals=texels.geo_normal)
        E_acc += dE
        if sh_acc is not None:
            sh_acc += dsh
            E_var += dvar
        rays += drays
    progress("direct", 1, 1)

    # solve_bounces adds the transport's own sources (emission and sky hits) to
    # bounce 0; run-time lights' direct light bounces but is not stored.
    not_stored = E_rt + (transport.sky_E if dome_runtime else 0.0)
    progress("bounces", 0, 1)
    res = solve_bounces(transport, texels.albedo, E_baked + E_rt, max_bounces=settings.max_bounces,
                        tolerance=settings.bounce_tolerance)
    # Probe volumes (only when the stage asks for them): probes gather the texels'
    # light; localGrid props feed their light back into the texel solve.
    from uberbake.bake.probes_bake import bake_probes, needs_probes

    probes = None
    if needs_probes(scene):
        probe_rng = np.random.default_rng(np.random.SeedSequence(settings.seed).spawn(3)[2])
        probes = bake_probes(scene, settings, tracer=tracer, atlas=atlas, texels=texels, texel_L_out=res.L_out,
                             lights_base=baked, lights_runtime=runtime, sky=sky, store_sky=not dome_runtime,
                             rng=probe_rng, transport=transport, texel_direct_E=E_baked + E_rt,
                             shadow_tracers=shadow_tracers, progress=progress,
                             record_operator=bool(dynamic_sets or scene.doors))
        if probes.texel_bounces is not None:
            res = probes.texel_bounces
            sh_baked = sh_baked + probes.texel_sh_corr[:, :nc]
    E = res.E_total - not_stored
    sh = project_sh(transport, res.L_out, sh_baked)
    if sky is not None and dome_runtime:
        sh = sh - transport.sky_SH
    progress("bounces", 1, 1)
    E = np.maximum(finite_or_raise("irradiance", E), 0.0)
    finite_or_raise("SH", sh)
    # the bake's own error estimate, from the spread of its samples (docs/error-estimate.md)
    from uberbake.bake.error import estimate_texel_error

    se, error_summary = estimate_texel_error(transport, res.L_out, E_var, E=E, texels=texels,
                                             include_sky=not dome_runtime, per_bounce_energy=res.per_bounce_energy)
    t_base = time.perf_counter() - t_base0

    # Dynamic light sets: their direct light, propagated through the same operator.
    from uberbake.bake.lightsets import BaseContext, bake_light_set

    ctx = BaseContext(tracer=tracer, texels=texels, transport=transport, shadow_tracers=shadow_tracers,
                      receiver_mesh=receiver_mesh, base_L_out=res.L_out, atlas=atlas, sky=sky,
                      base_lights=base_ids)
    contributions = []
    t_sets0 = time.perf_counter()
    # probes as receivers of the sets and doors (uberbake/bake/probe_sets.py)
    pctx = None
    if probes is not None and not probes.empty and probes.positions is not None:
        from uberbake.bake.probe_sets import ProbeSetContext

        pctx = ProbeSetContext(probes=probes, tracer=tracer, shadow_tracers=shadow_tracers, settings=settings)
    for k, j in enumerate(dynamic_sets):
        progress("light sets", k, len(dynamic_sets))
        c = bake_light_set(scene, j, ctx, settings, seed_key=j, lights=set_lights[j])
        finite_or_raise(f"light set {c.path}", c.sh)
        if pctx is not None:
            from uberbake.bake.probe_sets import light_set_probes

            ls = scene.light_sets[j]
            ids = [i for i in set_lights[j] if scene.lights[i].direct == "baked"]
            c.probes = light_set_probes(scene, pctx, light_ids=ids, texel_L_out=c.texel_L_out,
                                        threshold=ls.receiver_threshold, max_dropped=ls.max_dropped_energy,
                                        rng=np.random.default_rng(np.random.SeedSequence(settings.seed,
                                                                                         spawn_key=(13, j))))
            _probe_stats(c)
        c.texel_L_out = None
        if c.n_receivers == 0 and scene.light_sets[j].lights and \
                (c.probes is None or c.probes.n_llg + c.probes.n_glg == 0):
            warnings.append(Diagnostic("warning", c.path, "light set lights no receiver; stored empty"))
        contributions.append(c)
        rays += c.rays
    if dynamic_sets:
        progress("light sets", len(dynamic_sets), len(dynamic_sets))

    # Doors: the light flowing through each opening (all other doors closed).
    if scene.doors:
        from uberbake.bake.doors import DoorBase
        from uberbake.bake.lightsets import door_contribution

        dbase = DoorBase(tracer_closed=tracer, atlas=atlas, texels=texels, transport=transport,
                         base_L_out=res.L_out, light_ids=tuple(baked), runtime_light_ids=tuple(runtime),
                         sky=sky, sky_stored=not dome_runtime, shadow_tracers=shadow_tracers)
        for k in range(len(scene.doors)):
            progress("doors", k, len(scene.doors))
            c = door_contribution(scene, k, dbase, settings)
            finite_or_raise(f"door {c.path}", c.sh)
            if pctx is not None:
                from uberbake.bake.probe_sets import door_probes

                c.probes = door_probes(scene, pctx, k, dbase, texel_L_out=c.texel_L_out,
                                       rng=np.random.default_rng(np.random.SeedSequence(settings.seed,
                                                                                        spawn_key=(17, k))))
                _probe_stats(c)
            c.texel_L_out = None
            if c.stats.get("no_base_light"):
                warnings.append(Diagnostic(
                    "warning", c.path, "no light of the base (dynamic light sets off, doors closed) reaches "
                    "the door's opening, so it carries none; stored empty (a door carries the base's light "
                    "only: docs/doors.md)"))
            contributions.append(c)
            rays += c.rays
        progress("doors", len(scene.doors), len(scene.doors))
    t_sets = time.perf_counter() - t_sets0

    progress("encode", 0, 1)
    from uberbake.encode import match_irradiance

    base_sh = match_irradiance(sh, texels.normal.astype(np.float64), E)
    pages = encode_pages(texels, atlas, E, base_sh, settings, matched=True)
    progress("encode", 1, 1)
    stats = {
        "transport_bytes": int(getattr(transport, "nbytes", 0)),
        "hit_fraction": float(getattr(transport, "hit_fraction", 0.0)),
        "seconds_base": float(t_base),
        "seconds_sets": float(t_sets),
        "error_estimate": error_summary,
    }
    if "relative_error_estimate" in error_summary:
        stats["relative_error_estimate"] = float(error_summary["relative_error_estimate"])
    if pctx is not None:
        stats["probe_set_receivers"] = {c.path: {"llg": c.probes.n_llg, "glg": c.probes.n_glg}
                                        for c in contributions if c.probes is not None}
        probes.operator = None          # only the sets and doors need it
    if probes is not None:
        stats["probes"] = probes.stats
        stats["llg_probes"] = int(sum(len(g.positions) for g, _, _ in probes.local))
        stats["glg_probes"] = int(sum(len(g.positions) for g, _ in probes.global_))
    return dict(atlas=atlas, texels=texels, E=E, se=se, sh=base_sh, pages=pages, contributions=contributions,
                rays_traced=int(tracer.rays_traced + rays), bounces_done=int(res.bounces_done),
                per_bounce_energy=[float(e) for e in res.per_bounce_energy], stats=stats,
                warnings=tuple(warnings), context=ctx, probes=probes)


MAX_DYNAMIC_SETS = 4096   # dynamic light sets + doors per bake (docs/lightsets.md)


def _probe_stats(c) -> None:
    """Record a contribution's stored probe receivers in its stats (and its probe rays)."""
    pv = c.probes
    finite_or_raise(f"probe values of {c.path}", pv.llg_sh)
    finite_or_raise(f"probe values of {c.path}", pv.llg_grad)
    finite_or_raise(f"probe values of {c.path}", pv.glg_sh)
    c.stats.update(probe_receivers_llg=pv.n_llg, probe_receivers_glg=pv.n_glg,
                   probe_threshold_used=pv.threshold_used, probe_dropped_fraction=pv.dropped_fraction,
                   probe_rays=pv.rays)
    c.rays += int(pv.rays)


def _box_touches_geometry(scene, lo, hi) -> bool:
    """Does the (slightly grown) world box [lo, hi] overlap any triangle's bounding box?"""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = 1e-3 * max(float(np.max(hi - lo)), 1e-9) + 1e-6 * scene.diagonal
    tmin = scene.tri_vertices.min(axis=1)
    tmax = scene.tri_vertices.max(axis=1)
    return bool(np.any(np.all(tmax >= lo - pad, axis=1) & np.all(tmin <= hi + pad, axis=1)))


def _shadow_tracers(scene, tracer, light_ids):
    """Per-light tracers for lights whose shadow link excludes some shadow casters."""
    from uberbake.raytrace import RayTracer

    out = {}
    casters = np.array([m.casts_shadows for m in scene.meshes], bool)
    for i in light_ids:
        link = scene.lights[i].shadow_link
        if link is None:
            continue
        link = np.asarray(link, bool)
        if np.array_equal(link & casters, casters):
            continue
        out[i] = RayTracer(scene.tri_vertices, include=(link & casters)[scene.tri_mesh], diagonal=scene.diagonal)
    return out


def encode_pages(texels, atlas, E, sh, settings: BakeSettings, *, matched: bool = False) -> LightmapPages:
    """Encode texel irradiance into page images (AHD or raw SH) and dilate the padding.

    ``matched``: ``sh`` is already DC-matched to E (``encode.match_irradiance``).
    """
    from uberbake.bake.texels import scatter_pages
    from uberbake.encode import encode_texels, match_irradiance

    normals = texels.normal.astype(np.float64)
    if not matched:
        sh = match_irradiance(sh, normals, E)
    names, values = encode_texels(settings.encoding, sh, normals)
    values = finite_or_raise("encoded lightmap", values)
    sizes = [(int(h), int(w)) for w, h in atlas.page_sizes]
    pages = scatter_pages(names, values, texels.page, texels.x, texels.y, texels.valid, sizes)
    return LightmapPages(channels=pages, encoding=settings.encoding)
