"""What a bake would see: a JSON-able summary of a BakeScene (``uberbake inspect``).

No ``pxr`` here: this works on the frozen ``BakeScene`` only. The keys of the dictionary are
documented in docs/reader.md ("The inspect report").
"""
from __future__ import annotations

import numpy as np

from uberbake.scene import BakeScene
from uberbake.settings import BakeSettings, resolve_settings


def _vec(a) -> list:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def mesh_world_areas(scene: BakeScene) -> np.ndarray:
    """(n_meshes,) float64 world-space area of each mesh, summed over its instances."""
    v = scene.tri_vertices
    if v.shape[0] == 0:
        return np.zeros(len(scene.meshes))
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return np.bincount(scene.tri_mesh, weights=area, minlength=len(scene.meshes))


def describe_scene(scene: BakeScene, settings: BakeSettings | None = None) -> dict:
    """Summarise ``scene`` as plain JSON types (see docs/reader.md for every key).

    settings : the bake settings to estimate texel counts with; None = the stage's
        UberBakeSettings over the default preset (``resolve_settings(scene.settings)``).
    """
    if settings is None:
        settings = resolve_settings(scene.settings)
    tpu = float(settings.texels_per_unit(scene.meters_per_unit))
    areas = mesh_world_areas(scene)
    by_receive: dict[str, int] = {}
    texels = 0.0
    for m, a in zip(scene.meshes, areas):
        by_receive[m.receive] = by_receive.get(m.receive, 0) + 1
        if m.receive == "lightmap":
            texels += float(a) * (tpu * float(m.texel_density_scale)) ** 2
    instanced = [m for m in scene.meshes if m.prototype is not None]
    by_kind: dict[str, int] = {}
    for L in scene.lights:
        by_kind[L.kind] = by_kind.get(L.kind, 0) + 1
    emissive = [mt.path for mt in scene.materials if float(np.max(mt.emissive)) > 0.0]
    lights = [scene.lights[i].path for i in range(len(scene.lights))]
    mesh_paths = [m.path for m in scene.meshes]
    return {
        "stage": scene.stage_path,
        "layers": list(scene.layer_identifiers),
        "meters_per_unit": float(scene.meters_per_unit),
        "up_axis": scene.up_axis,
        "time_code": float(scene.time_code),
        "meshes": {
            "count": len(scene.meshes),
            "by_receive": by_receive,
            "dropped_faces": int(sum(m.dropped_faces for m in scene.meshes)),
        },
        "triangles": int(scene.n_triangles),
        "unique_triangles": int(sum(m.n_triangles for m in scene.meshes)),
        "instancing": {
            "prototypes": len({m.prototype for m in instanced}),
            "prototype_meshes": len(instanced),
            "instances": int(sum(len(m.instances) for m in instanced)),
        },
        "materials": {"count": len(scene.materials), "emissive": emissive},
        "lights": {
            "count": len(scene.lights),
            "by_kind": by_kind,
            "items": [{"path": L.path, "kind": L.kind, "radiance": _vec(L.radiance), "direct": L.direct,
                       "linked_meshes": int(np.sum(L.light_link)) if L.light_link is not None else len(mesh_paths)}
                      for L in scene.lights],
        },
        "light_sets": [{"path": s.path, "name": s.name, "dynamic": bool(s.dynamic),
                        "members": [lights[i] for i in s.lights], "default_weight": _vec(s.default_weight)}
                       for s in scene.light_sets],
        "doors": [{"path": d.path, "name": d.name, "leaf_meshes": [mesh_paths[i] for i in d.leaf_meshes],
                   "opening_min": _vec(d.opening_min), "opening_max": _vec(d.opening_max),
                   "default_opening": float(d.default_opening)} for d in scene.doors],
        "probe_volumes": [{"path": p.path, "kind": p.kind, "bounds_min": _vec(p.bounds_min),
                           "bounds_max": _vec(p.bounds_max),
                           "targets": [mesh_paths[i] for i in p.target_meshes],
                           "spacing": float(p.spacing) if p.kind == "local" else None}
                          for p in scene.probe_volumes],
        "bounds": {"min": _vec(scene.bounds_min), "max": _vec(scene.bounds_max)},
        "texels_per_unit": tpu,
        "lightmap_texels": float(texels),
        "diagnostics": [{"severity": d.severity, "prim": d.prim, "message": d.message} for d in scene.diagnostics],
        "input_hash": scene.input_hash,
        "plan": bake_plan(scene, settings, texels),
    }


# Throughput figures measured on this kind of machine (docs/bake-benchmark.md),
# used only for the estimate inspect prints.
_RAYS_PER_SECOND = 1.5e6


def _probe_estimates(scene: BakeScene, vols: dict, local_meshes: list) -> tuple[int, int]:
    """(LLG, GLG) probe counts the bake will build, from the probe estimators (no rays)."""
    from uberbake.probes.global_grid import estimate_global_probes
    from uberbake.probes.local_grid import estimate_local_probes, local_grid_jobs

    n_llg = n_glg = 0
    if vols["local"] or local_meshes:
        n_llg = sum(estimate_local_probes(j)[0] for j in local_grid_jobs(scene, scene.probe_volumes))
    for v in scene.probe_volumes:
        if v.kind == "global":
            n_glg += estimate_global_probes(scene, v)
    return int(n_llg), int(n_glg)


def bake_plan(scene: BakeScene, settings: BakeSettings, texels: float) -> dict:
    """What a bake of ``scene`` will compute and why: passes, receivers, rays, time and memory.

    A pass runs only when the scene asks for it (``reason`` says what asked); the
    estimates use the settings' sample counts and the measured ray throughput.
    """
    from uberbake.bake.pipeline import estimate_memory

    n_tex = int(round(texels))
    dyn = [s for s in scene.light_sets if s.dynamic]
    in_dyn = {i for s in dyn for i in s.lights if scene.lights[i].kind != "dome"}
    base_lights = [i for i in range(len(scene.lights)) if i not in in_dyn and scene.lights[i].kind != "dome"]
    local_meshes = [m.path for m in scene.meshes if m.receive == "localGrid"]
    vols = {"local": [v.path for v in scene.probe_volumes if v.kind == "local"],
            "global": [v.path for v in scene.probe_volumes if v.kind == "global"]}
    gather = n_tex * settings.gather_samples
    shadow = n_tex * settings.light_samples * len(base_lights)
    n_llg, n_glg = _probe_estimates(scene, vols, local_meshes)
    passes = [
        {"pass": "lightmap", "runs": n_tex > 0, "receivers": n_tex, "rays": int(gather + shadow),
         "reason": f"{sum(m.receive == 'lightmap' for m in scene.meshes)} lightmapped meshes"},
        {"pass": "light sets", "runs": bool(dyn), "sets": len(dyn),
         "reason": (f"{len(dyn)} dynamic UberLightSet prims" if dyn else "no dynamic light set")},
        {"pass": "doors", "runs": bool(scene.doors), "doors": len(scene.doors),
         "reason": (f"{len(scene.doors)} UberDoor prims" if scene.doors else "no door")},
        {"pass": "local grids", "runs": bool(vols["local"] or local_meshes), "receivers": n_llg,
         "rays": int(n_llg * (settings.gather_samples + settings.light_samples * len(base_lights))),
         "reason": (f"{len(vols['local'])} local volumes, {len(local_meshes)} localGrid meshes"
                    if vols["local"] or local_meshes else "no local probe volume or localGrid mesh")},
        {"pass": "global grid", "runs": bool(vols["global"]), "receivers": n_glg,
         "rays": int(n_glg * (settings.gather_samples + settings.light_samples * len(base_lights))),
         "reason": (f"{len(vols['global'])} global volumes" if vols["global"] else "no global probe volume")},
    ]
    rays = gather + shadow + passes[3]["rays"] + passes[4]["rays"]
    # each dynamic set or door costs about its share of shadow rays plus a bounce pass
    rays += (len(dyn) + len(scene.doors)) * 0.25 * gather
    return {
        "quality": settings.quality, "gather_samples": settings.gather_samples,
        "light_samples": settings.light_samples, "max_bounces": settings.max_bounces,
        "sh_order": settings.sh_order, "encoding": settings.encoding,
        "passes": passes, "estimated_rays": int(rays),
        "estimated_seconds": float(rays / _RAYS_PER_SECOND),
        "estimated_peak_bytes": int(estimate_memory(n_tex, settings)),
    }


def format_describe(d: dict) -> str:
    """Human-readable table of a ``describe_scene`` dictionary."""
    out = []
    row = lambda k, v: out.append(f"  {k:<22} {v}")  # noqa: E731
    out.append(f"stage {d['stage']}")
    row("metersPerUnit / upAxis", f"{d['meters_per_unit']:g} / {d['up_axis']}")
    m = d["meshes"]
    rec = ", ".join(f"{k} {v}" for k, v in sorted(m["by_receive"].items())) or "-"
    row("meshes", f"{m['count']} ({rec})")
    row("triangles", f"{d['triangles']:,} ({d['unique_triangles']:,} unique)")
    inst = d["instancing"]
    row("instancing", f"{inst['prototypes']} prototypes, {inst['prototype_meshes']} meshes, "
                      f"{inst['instances']} placements")
    row("materials", f"{d['materials']['count']} ({len(d['materials']['emissive'])} emissive)")
    row("lightmap texels", f"{d['lightmap_texels']:,.0f} at {d['texels_per_unit']:g} texels/unit")
    lo, hi = d["bounds"]["min"], d["bounds"]["max"]
    row("bounds", f"({lo[0]:g}, {lo[1]:g}, {lo[2]:g}) - ({hi[0]:g}, {hi[1]:g}, {hi[2]:g})")
    out.append(f"lights ({d['lights']['count']})")
    for L in d["lights"]["items"]:
        r = L["radiance"]
        out.append(f"  {L['kind']:<9} {L['path']:<40} L=({r[0]:.4g}, {r[1]:.4g}, {r[2]:.4g}) {L['direct']}")
    out.append(f"light sets ({len(d['light_sets'])})")
    for s in d["light_sets"]:
        out.append(f"  {s['path']:<40} {'dynamic' if s['dynamic'] else 'static'}: "
                   f"{', '.join(s['members']) or '(no lights)'}")
    out.append(f"doors ({len(d['doors'])})")
    for dr in d["doors"]:
        out.append(f"  {dr['path']:<40} leaf: {', '.join(dr['leaf_meshes']) or '-'}")
    out.append(f"probe volumes ({len(d['probe_volumes'])})")
    for p in d["probe_volumes"]:
        out.append(f"  {p['kind']:<7} {p['path']:<40} targets: {len(p['targets'])}")
    out.append(f"diagnostics ({len(d['diagnostics'])})")
    for g in d["diagnostics"]:
        out.append(f"  {g['severity']}: <{g['prim']}> {g['message']}")
    plan = d.get("plan")
    if plan:
        out.append(f"bake plan ({plan['quality']}: {plan['gather_samples']} gather rays, "
                   f"{plan['light_samples']} light samples, <= {plan['max_bounces']} bounces, "
                   f"{plan['encoding']}, SH order {plan['sh_order']})")
        for p in plan["passes"]:
            n = f" ({p['receivers']:,} receivers)" if p["runs"] and p.get("receivers") else ""
            out.append(f"  {'runs' if p['runs'] else 'skips':<5} {p['pass']:<12} {p['reason']}{n}")
        row("estimated rays", f"{plan['estimated_rays']:,}")
        row("estimated time", f"{plan['estimated_seconds']:.0f} s (at {_RAYS_PER_SECOND / 1e6:.1f} Mrays/s)")
        row("estimated peak memory", f"{plan['estimated_peak_bytes'] / 2**30:.2f} GiB")
    return "\n".join(out)
