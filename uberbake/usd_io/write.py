"""Bake results -> an over-layer (Sdf API) + EXR pages, written atomically.

Layout of what is written (docs/bake-layer.md):

* ``OUT`` (.usda/.usdc): an over-layer on the level's prim paths. Per lightmapped,
  non-instanced mesh: the lightmap UV primvar (texCoord2f[], faceVarying, indexed)
  in *atlas* space, ``uberbake:lightmap:page`` (int), ``uberbake:lightmap:texture``
  (asset, relative to OUT) and ``uberbake:lightmap:encoding``. Per instance root of
  an instanced mesh: ``primvars:uberbake:lightmapScaleOffset`` (float4, constant,
  inherited by the prototype's meshes: atlas UV = chart UV * xy + zw) and
  ``primvars:uberbake:lightmapPage`` (int). ``/UberBakeResult`` (a Scope) lists the
  pages, the encoding, the settings and the input hash in its customData.
* ``OUT_assets.usda``: the chart UVs of meshes inside instance prototypes, authored
  on the *asset's* prim paths, for an asset pipeline to sublayer over the asset
  (instance proxies cannot be edited from the level).
* ``<imageDir>/<stem>.<hash>.page<N>.exr``: one multi-channel EXR per page.
* with ``lit``: ``OUT_lit.usda`` sublayering [OUT, stage].

Atomicity: images first (each written to a temp file and renamed; names carry a
content hash, so a half-finished bake never overwrites the images an existing
layer uses), then the layers (temp + rename). Stale images of earlier bakes of
the same layer are removed only after the new layer is in place.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import tempfile

import numpy as np


def _atomic_export(layer, path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path)) or "."
    ext = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix=".uberbake-", suffix=ext, dir=folder)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        if not layer.Export(tmp):
            raise OSError(f"USD could not write {tmp}")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _relpath(target: str, start_file: str) -> str:
    rel = os.path.relpath(os.path.abspath(target), os.path.dirname(os.path.abspath(start_file)))
    rel = rel.replace(os.sep, "/")
    return rel if rel.startswith(".") else "./" + rel


def _fv_primvar(mesh, uv_corners: np.ndarray):
    """Per-corner UVs (t,3,2) -> (values (3t,2), indices (n_fv,)) for an indexed faceVarying primvar."""
    t = uv_corners.shape[0]
    values = uv_corners.reshape(-1, 2).astype(np.float32)
    n_fv = int(mesh.n_face_vertices) if mesh.n_face_vertices else 3 * t
    indices = np.zeros(n_fv, np.int32)
    if mesh.corner_fv is not None:
        indices[np.asarray(mesh.corner_fv).reshape(-1)] = np.arange(3 * t, dtype=np.int32)
    else:
        indices[: 3 * t] = np.arange(3 * t, dtype=np.int32)
    return values, indices


def write_bake(scene, settings, result: dict, out_path: str, *, lit: bool = False) -> dict:
    """Write the bake layer, asset UV layer, EXR pages (and the lit wrapper). Returns paths written."""
    from pxr import Sdf, Vt

    from uberbake.images import write_exr
    from uberbake.usd_io import schema as S

    atlas, pages = result["atlas"], result["pages"]
    out_path = os.path.abspath(out_path)
    folder = os.path.dirname(out_path)
    stem = os.path.splitext(os.path.basename(out_path))[0]
    img_dir = os.path.join(folder, settings.image_dir)
    os.makedirs(img_dir, exist_ok=True)

    # 1. images, content-hashed names
    digest = hashlib.sha256()
    for page in pages.channels:
        for name in sorted(page):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(page[name]).tobytes())
    tag = digest.hexdigest()[:10]
    image_paths = []
    meta = {"uberbakeEncoding": pages.encoding, "uberbakeStage": os.path.basename(scene.stage_path)}
    for p, page in enumerate(pages.channels):
        path = os.path.join(img_dir, f"{stem}.{tag}.page{p}.exr")
        write_exr(path, page, half=True, metadata=meta)
        image_paths.append(path)

    # 2. layers
    fmt = os.path.splitext(out_path)[1]
    layer = Sdf.Layer.CreateAnonymous("bake" + fmt)
    assets = Sdf.Layer.CreateAnonymous("assets.usda")
    rel_images = [_relpath(p, out_path) for p in image_paths]
    written_meshes = 0
    with Sdf.ChangeBlock():
        for mi, mesh in enumerate(scene.meshes):
            uv = atlas.mesh_uv[mi] if mi < len(atlas.mesh_uv) else None
            if uv is None or mesh.receive != S.RECEIVE_LIGHTMAP:
                continue
            sel = np.flatnonzero(atlas.placement_mesh == mi)
            if mesh.prototype is None and len(sel) == 1:
                so = atlas.placement_scale_offset[sel[0]]
                page = int(atlas.placement_page[sel[0]])
                uv_atlas = uv * so[:2] + so[2:]
                spec = Sdf.CreatePrimInLayer(layer, mesh.path)
                _author_uv(spec, mesh, uv_atlas, Sdf, Vt)
                _attr(spec, S.NS + "lightmap:page", Sdf.ValueTypeNames.Int, page)
                _attr(spec, S.NS + "lightmap:texture", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(rel_images[page]))
                _attr(spec, S.NS + "lightmap:encoding", Sdf.ValueTypeNames.Token, pages.encoding)
                written_meshes += 1
            else:
                # prototype charts on the asset's paths; placements on each instance root
                for k in sel:
                    inst = int(atlas.placement_instance[k])
                    root = mesh.instance_paths[inst] if inst < len(mesh.instance_paths) else ""
                    if not root:
                        continue
                    so = atlas.placement_scale_offset[k]
                    page = int(atlas.placement_page[k])
                    rspec = Sdf.CreatePrimInLayer(layer, root)
                    a = _attr(rspec, "primvars:" + S.NS + "lightmapScaleOffset", Sdf.ValueTypeNames.Float4,
                              tuple(float(v) for v in so))
                    a.SetInfo("interpolation", "constant")
                    b = _attr(rspec, "primvars:" + S.NS + "lightmapPage", Sdf.ValueTypeNames.Int, page)
                    b.SetInfo("interpolation", "constant")
                    _attr(rspec, S.NS + "lightmap:texture", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(rel_images[page]))
                asset_path = mesh.asset_path
                target = asset_path or mesh.path
                aspec = Sdf.CreatePrimInLayer(assets, target)
                _author_uv(aspec, mesh, uv, Sdf, Vt)
                written_meshes += 1

        res = Sdf.CreatePrimInLayer(layer, "/UberBakeResult")
        res.specifier = Sdf.SpecifierDef
        res.typeName = "Scope"
        _attr(res, S.NS + "pages", Sdf.ValueTypeNames.AssetArray, Sdf.AssetPathArray(rel_images))
        _attr(res, S.NS + "encoding", Sdf.ValueTypeNames.Token, pages.encoding)
        _attr(res, S.NS + "pageSizes", Sdf.ValueTypeNames.Int2Array,
              Vt.Vec2iArray.FromNumpy(np.asarray(atlas.page_sizes, np.int32).reshape(-1, 2)))

    probe_stats = {}
    if result.get("probes") is not None:
        from uberbake.usd_io.probes_io import author_probes

        probe_stats = author_probes(layer, result["probes"], folder=folder, stem=stem)

    sets_path = None
    contributions = result.get("contributions") or []
    if contributions:
        sets_path = os.path.join(folder, stem + "_sets.usdc")
        _write_sets(sets_path, scene, result)
        with Sdf.ChangeBlock():
            ls = Sdf.CreatePrimInLayer(layer, "/UberBakeResult/LightSets")
            ls.specifier = Sdf.SpecifierDef
            ls.typeName = "Scope"
            ls.payloadList.Prepend(Sdf.Payload(_relpath(sets_path, out_path), Sdf.Path("/LightSets")))

    info = {
        "version": 1,
        "stage": _relpath(scene.stage_path, out_path),
        "inputHash": scene.input_hash,
        "encoding": pages.encoding,
        "settings": json.dumps({k: v for k, v in vars(settings).items()}, sort_keys=True, default=str),
        "texels": int(result["texels"].n),
        "raysTraced": int(result["rays_traced"]),
        "bounces": int(result["bounces_done"]),
        "metersPerUnit": float(scene.meters_per_unit),
        "assets": stem + "_assets.usda" if len(assets.rootPrims) else "",
        "sets": os.path.basename(sets_path) if sets_path else "",
        "stats": _stats(scene, result),
        "probes": {k: v for k, v in probe_stats.items() if k != "path"},
    }
    layer.customLayerData = {"uberbake": info}
    layer.documentation = f"UberBake lightmap bake of {os.path.basename(scene.stage_path)}; sublayer over the level."

    paths = {"layer": out_path, "images": image_paths}
    if len(assets.rootPrims):
        apath = os.path.join(folder, stem + "_assets.usda")
        assets.customLayerData = {"uberbake": {"role": "asset lightmap UVs", "bake": os.path.basename(out_path)}}
        _atomic_export(assets, apath)
        paths["assets"] = apath
    if sets_path:
        paths["sets"] = sets_path
    _atomic_export(layer, out_path)
    if probe_stats.get("path"):
        paths["probes"] = probe_stats["path"]
    from uberbake.usd_io.probes_io import remove_stale_probe_files

    remove_stale_probe_files(folder, stem, probe_stats.get("path"))
    if lit:
        lit_layer = Sdf.Layer.CreateAnonymous("lit.usda")
        # The asset UV layer is not sublayered here: it authors the *asset's* paths
        # and belongs over the asset file, not over the level.
        subs = [_relpath(out_path, out_path), _relpath(scene.stage_path, out_path)]
        lit_layer.subLayerPaths = subs
        lit_layer.documentation = "UberBake lit level: the bake layer over the level."
        lpath = os.path.join(folder, stem + "_lit.usda")
        _atomic_export(lit_layer, lpath)
        paths["lit"] = lpath
    # 3. remove stale images of earlier bakes of this layer
    keep = set(os.path.abspath(p) for p in image_paths)
    for old in glob.glob(os.path.join(img_dir, f"{glob.escape(stem)}.*.page*.exr")):
        if os.path.abspath(old) not in keep:
            try:
                os.unlink(old)
            except OSError:
                pass
    return paths


def _stats(scene, result) -> dict:
    """The paper's table for this bake (see ``uberbake inspect BAKE``)."""
    texels = result["texels"]
    nc = result["sh"].shape[1]
    contributions = result.get("contributions") or []
    base_bytes = sum(int(sum(ch.nbytes // 2 for ch in page.values())) for page in result["pages"].channels)
    set_bytes = sum(c.nbytes for c in contributions)
    st = result.get("stats", {})
    return {
        "lightmapTexels": int(texels.n),
        "llgProbes": int(st.get("llg_probes", 0)),
        "glgProbes": int(st.get("glg_probes", 0)),
        "lightSets": int(sum(1 for c in contributions if c.kind == "lightSet")),
        "doors": int(sum(1 for c in contributions if c.kind == "door")),
        "bytesWithoutSets": int(base_bytes),
        "bytesWithSets": int(base_bytes + set_bytes + texels.n * nc * 3 * 4),
        "secondsWithoutSets": float(st.get("seconds_base", 0.0)),
        "secondsWithSets": float(st.get("seconds_base", 0.0) + st.get("seconds_sets", 0.0)),
        "setReceivers": int(sum(c.n_receivers for c in contributions)),
        "setProbeReceivers": {c.path: {"llg": int(c.probes.n_llg), "glg": int(c.probes.n_glg)}
                              for c in contributions if getattr(c, "probes", None) is not None},
        "relativeErrorEstimate": float(st.get("relative_error_estimate", 0.0)),
        "bounceTailEstimate": float(st.get("error_estimate", {}).get("bounce_tail_estimate", 0.0)),
    }


def _write_sets(path: str, scene, result) -> None:
    """Binary crate layer with the run-time data: base SH per texel, each set's sparse
    values, and the combination tables the GLSL combiner consumes (docs/bake-layer.md)."""
    from pxr import Sdf, Vt

    from uberbake.bake.combinations import cluster_receivers, masks_from_receivers, pack_values
    from uberbake.usd_io import schema as S

    texels, contributions = result["texels"], result["contributions"]
    n = texels.n
    base = np.ascontiguousarray(result["sh"], np.float32).reshape(n, -1)
    combos = cluster_receivers(masks_from_receivers([c.receivers for c in contributions], n), n_receivers=n)
    nch = base.shape[1]
    packed = pack_values(combos, [c.sh.reshape(c.n_receivers, nch) for c in contributions],
                         [c.receivers for c in contributions])
    layer = Sdf.Layer.CreateAnonymous("sets.usdc")
    F, I, I64 = Vt.FloatArray.FromNumpy, Vt.IntArray.FromNumpy, Vt.Int64Array.FromNumpy
    T = Sdf.ValueTypeNames
    with Sdf.ChangeBlock():
        root = Sdf.CreatePrimInLayer(layer, "/LightSets")
        root.specifier = Sdf.SpecifierDef
        root.typeName = "Scope"
        _attr(root, S.NS + "channels", T.Int, int(base.shape[1]))
        _attr(root, S.NS + "texels:page", T.IntArray, I(texels.page.astype(np.int32)))
        _attr(root, S.NS + "texels:x", T.IntArray, I(texels.x.astype(np.int32)))
        _attr(root, S.NS + "texels:y", T.IntArray, I(texels.y.astype(np.int32)))
        _attr(root, S.NS + "texels:valid", T.IntArray, I(texels.valid.astype(np.int32)))
        _attr(root, S.NS + "texels:normal", T.FloatArray, F(texels.normal.astype(np.float32).ravel()))
        _attr(root, S.NS + "base:sh", T.FloatArray, F(base.ravel()))
        for k, c in enumerate(contributions):
            spec = Sdf.CreatePrimInLayer(layer, f"/LightSets/Set_{k}")
            spec.specifier = Sdf.SpecifierDef
            spec.typeName = "Scope"
            _attr(spec, S.NS + "source", T.String, c.path)
            _attr(spec, S.NS + "name", T.String, c.name)
            _attr(spec, S.NS + "kind", T.Token, c.kind)
            _attr(spec, S.NS + "defaultWeight", T.Color3f, tuple(float(v) for v in c.default_weight[:3]))
            _attr(spec, S.NS + "receivers", T.IntArray, I(c.receivers.astype(np.int32)))
            _attr(spec, S.NS + "values", T.FloatArray, F(c.sh.astype(np.float32).ravel()))
            _attr(spec, S.NS + "thresholdUsed", T.Float, float(c.threshold_used))
            _attr(spec, S.NS + "droppedEnergy", T.Float, float(c.dropped_fraction))
            pv = getattr(c, "probes", None)
            if pv is not None:
                _attr(spec, S.NS + "llg:receivers", T.IntArray, I(pv.llg_receivers.astype(np.int32)))
                _attr(spec, S.NS + "llg:values", T.FloatArray, F(pv.llg_values().ravel()))
                _attr(spec, S.NS + "glg:receivers", T.IntArray, I(pv.glg_receivers.astype(np.int32)))
                _attr(spec, S.NS + "glg:values", T.FloatArray, F(pv.glg_values().ravel()))
                _attr(spec, S.NS + "probes:thresholdUsed", T.Float, float(pv.threshold_used))
                _attr(spec, S.NS + "probes:droppedEnergy", T.Float, float(pv.dropped_fraction))
        cs = Sdf.CreatePrimInLayer(layer, "/LightSets/Combinations")
        cs.specifier = Sdf.SpecifierDef
        cs.typeName = "Scope"
        flat = np.array([j for t in combos.sets for j in t], np.int32)
        set_off = np.concatenate([[0], np.cumsum([len(t) for t in combos.sets])]).astype(np.int64)
        _attr(cs, S.NS + "sets", T.IntArray, I(flat))
        _attr(cs, S.NS + "setOffsets", T.Int64Array, I64(set_off))
        _attr(cs, S.NS + "receivers", T.IntArray, I(combos.receivers.astype(np.int32)))
        _attr(cs, S.NS + "offsets", T.Int64Array, I64(combos.offsets.astype(np.int64)))
        _attr(cs, S.NS + "values", T.FloatArray, F(np.ascontiguousarray(packed, np.float32).ravel()))
        if result.get("probes") is not None and any(getattr(c, "probes", None) is not None for c in contributions):
            _write_probe_tables(layer, result["probes"], contributions)
    _atomic_export(layer, path)


def _write_probe_tables(layer, probe_bake, contributions) -> None:
    """``/ProbeSets/LLG`` and ``/ProbeSets/GLG``: the probes' own receiver families, each with its
    base rows and combination tables in the layout of ``/LightSets/Combinations`` (docs/bake-layer.md)."""
    from pxr import Sdf, Vt

    from uberbake.bake.combinations import cluster_receivers, masks_from_receivers, pack_values
    from uberbake.bake.probe_sets import family_base_values
    from uberbake.usd_io import schema as S

    F, I, I64 = Vt.FloatArray.FromNumpy, Vt.IntArray.FromNumpy, Vt.Int64Array.FromNumpy
    T = Sdf.ValueTypeNames
    root = Sdf.CreatePrimInLayer(layer, "/ProbeSets")
    root.specifier = Sdf.SpecifierDef
    root.typeName = "Scope"
    llg_base, glg_base = family_base_values(probe_bake)
    empty = np.zeros(0, np.int64)
    for fam, base in (("llg", llg_base), ("glg", glg_base)):
        n, nch = base.shape
        recv = [(getattr(c.probes, fam + "_receivers") if c.probes is not None else empty) for c in contributions]
        vals = [(getattr(c.probes, fam + "_values")() if c.probes is not None else np.zeros((0, nch), np.float32))
                for c in contributions]
        combos = cluster_receivers(masks_from_receivers(recv, n), n_receivers=n)
        packed = pack_values(combos, vals, recv) if combos.n_combinations else np.zeros((0, nch), np.float32)
        cs = Sdf.CreatePrimInLayer(layer, "/ProbeSets/" + fam.upper())
        cs.specifier = Sdf.SpecifierDef
        cs.typeName = "Scope"
        _attr(cs, S.NS + "channels", T.Int, int(nch))
        _attr(cs, S.NS + "base", T.FloatArray, F(np.ascontiguousarray(base, np.float32).ravel()))
        flat = np.array([j for t in combos.sets for j in t], np.int32)
        set_off = np.concatenate([[0], np.cumsum([len(t) for t in combos.sets])]).astype(np.int64)
        _attr(cs, S.NS + "sets", T.IntArray, I(flat))
        _attr(cs, S.NS + "setOffsets", T.Int64Array, I64(set_off))
        _attr(cs, S.NS + "receivers", T.IntArray, I(combos.receivers.astype(np.int32)))
        _attr(cs, S.NS + "offsets", T.Int64Array, I64(combos.offsets.astype(np.int64)))
        _attr(cs, S.NS + "values", T.FloatArray, F(np.ascontiguousarray(packed, np.float32).ravel()))


def _attr(spec, name, type_name, value):
    from pxr import Sdf

    a = spec.attributes.get(name) if hasattr(spec.attributes, "get") else None
    if a is None:
        a = Sdf.AttributeSpec(spec, name, type_name)
    a.default = value
    return a


def _author_uv(spec, mesh, uv_corners, Sdf, Vt):
    values, indices = _fv_primvar(mesh, np.asarray(uv_corners, np.float32))
    a = _attr(spec, "primvars:" + mesh.lightmap_uv, Sdf.ValueTypeNames.TexCoord2fArray,
              Vt.Vec2fArray.FromNumpy(values))
    a.SetInfo("interpolation", "faceVarying")
    _attr(spec, "primvars:" + mesh.lightmap_uv + ":indices", Sdf.ValueTypeNames.IntArray,
          Vt.IntArray.FromNumpy(indices))
