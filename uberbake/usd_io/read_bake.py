"""Read a bake layer back: the composed lit stage, lightmap UVs and pages.

Used by ``uberbake sample`` (and later the runtime): it composes [bake, stage]
exactly as a pipeline would layer it, reads the scene through the normal
reader, and rebuilds each triangle's atlas coordinates from the authored
lightmap UV primvars (atlas space for plain meshes; chart space times the
instance root's ``primvars:uberbake:lightmapScaleOffset`` for instances).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from uberbake.errors import StageOpenError


@dataclass(frozen=True)
class BakeData:
    """A bake layer, read back.

    scene : BakeScene of the lit composition.
    info : the layer's customLayerData['uberbake'] dict.
    encoding : 'ahd' | 'sh'.
    pages : list of dict channel -> (H, W) float32.
    tri_page : (T,) int32 page of each flat triangle (-1: not lightmapped).
    tri_uv_px : (T, 3, 2) float32 atlas pixel coordinates of the corners.
    """

    bake_path: str
    stage_path: str
    info: dict
    scene: object
    encoding: str
    pages: list
    tri_page: np.ndarray
    tri_uv_px: np.ndarray
    sets: object = None


@dataclass(frozen=True)
class SetsData:
    """The run-time data of a bake with dynamic sets (``OUT_sets.usdc``).

    base_sh : (n, nc, 3) float32 base SH per texel; page, x, y, valid : (n,) texel layout;
    normal : (n, 3); contributions : list of lightsets.SetContribution (E left empty).
    """

    base_sh: np.ndarray
    page: np.ndarray
    x: np.ndarray
    y: np.ndarray
    valid: np.ndarray
    normal: np.ndarray
    contributions: list


def load_bake(bake_path: str) -> BakeData:
    from pxr import Sdf, Usd

    from uberbake.images import read_exr
    from uberbake.usd_io import schema as S
    from uberbake.usd_io.read import read_stage

    if not os.path.exists(bake_path):
        raise StageOpenError("bake layer does not exist", file=bake_path)
    try:
        layer = Sdf.Layer.Find(bake_path)
        if layer is not None:   # a layer cached by this process may be older than the file
            layer.Reload(force=True)
        else:
            layer = Sdf.Layer.FindOrOpen(bake_path)
    except Exception as e:  # pxr raises Tf.ErrorException
        raise StageOpenError(f"cannot open bake layer: {str(e).strip().splitlines()[-1]}", file=bake_path)
    if layer is None:
        raise StageOpenError("cannot open bake layer", file=bake_path)
    info = dict(layer.customLayerData.get("uberbake", {}))
    if not info:
        raise StageOpenError("not an UberBake bake layer (no customLayerData 'uberbake')", file=bake_path)
    folder = os.path.dirname(os.path.abspath(bake_path))
    stage_path = os.path.normpath(os.path.join(folder, info["stage"]))
    root = Sdf.Layer.CreateAnonymous("query.usda")
    root.subLayerPaths = [os.path.abspath(bake_path), stage_path]
    stage = Usd.Stage.Open(root)
    scene = read_stage(stage)

    res = stage.GetPrimAtPath("/UberBakeResult")
    if not res:
        raise StageOpenError("bake layer has no /UberBakeResult prim", file=bake_path)
    page_paths = [p.resolvedPath or os.path.join(folder, p.path) for p in res.GetAttribute(S.NS + "pages").Get()]
    pages = [read_exr(p)[0] for p in page_paths]
    encoding = str(res.GetAttribute(S.NS + "encoding").Get())

    assets = None
    if info.get("assets"):
        assets = Sdf.Layer.FindOrOpen(os.path.join(folder, info["assets"]))
    T = scene.n_triangles
    tri_page = np.full(T, -1, np.int32)
    tri_uv = np.zeros((T, 3, 2), np.float32)
    sizes = [next(iter(pg.values())).shape for pg in pages]  # (H, W)
    for mi, mesh in enumerate(scene.meshes):
        sel = np.flatnonzero(scene.tri_mesh == mi)
        if sel.size == 0:
            continue
        local = scene.tri_local[sel]
        inst = scene.tri_instance[sel]
        if mesh.prototype is None:
            uv = mesh.uv_sets.get(mesh.lightmap_uv)
            pa = stage.GetPrimAtPath(mesh.path).GetAttribute(S.NS + "lightmap:page")
            if uv is None or not pa or pa.Get() is None:
                continue
            tri_page[sel] = int(pa.Get())
            tri_uv[sel] = uv[local]
        else:
            uv = mesh.uv_sets.get(mesh.lightmap_uv)
            if uv is None and assets is not None and mesh.asset_path:
                uv = _asset_uv(assets, mesh)
            if uv is None:
                continue
            so = np.zeros((len(mesh.instance_paths), 4), np.float32)
            pg = np.full(len(mesh.instance_paths), -1, np.int32)
            for k, root_path in enumerate(mesh.instance_paths):
                prim = stage.GetPrimAtPath(root_path)
                a = prim.GetAttribute("primvars:" + S.NS + "lightmapScaleOffset") if prim else None
                b = prim.GetAttribute("primvars:" + S.NS + "lightmapPage") if prim else None
                if a and a.Get() is not None and b and b.Get() is not None:
                    so[k] = np.array(a.Get(), np.float32)
                    pg[k] = int(b.Get())
            tri_page[sel] = pg[inst]
            tri_uv[sel] = uv[local] * so[inst][:, None, :2] + so[inst][:, None, 2:]
    # UV -> pixel coordinates of the page (v up, rows down)
    for p, (h, w) in enumerate(sizes):
        m = tri_page == p
        tri_uv[m, :, 0] *= w
        tri_uv[m, :, 1] = (1.0 - tri_uv[m, :, 1]) * h
    sets = _read_sets(os.path.join(folder, info["sets"])) if info.get("sets") else None
    return BakeData(bake_path=bake_path, stage_path=stage_path, info=info, scene=scene, encoding=encoding,
                    pages=pages, tri_page=tri_page, tri_uv_px=tri_uv, sets=sets)


def _read_sets(path: str) -> SetsData:
    from pxr import Sdf

    from uberbake.bake.lightsets import SetContribution
    from uberbake.usd_io import schema as S

    layer = Sdf.Layer.FindOrOpen(path)
    if layer is None:
        raise StageOpenError("cannot open the light-set layer of this bake", file=path)
    root = layer.GetPrimAtPath("/LightSets")

    def get(spec, name, dtype=None):
        a = spec.attributes.get(S.NS + name)
        if a is None:
            raise StageOpenError(f"light-set layer lacks {S.NS + name}", file=path, prim=str(spec.path))
        v = a.default
        return np.asarray(v, dtype) if dtype is not None else v

    nch = int(get(root, "channels"))
    base = get(root, "base:sh", np.float32).reshape(-1, nch // 3, 3)
    contributions = []
    for child in root.nameChildren:
        if child.name == "Combinations":
            continue
        rec = get(child, "receivers", np.int64)
        contributions.append(SetContribution(
            kind=str(get(child, "kind")), path=str(get(child, "source")), name=str(get(child, "name")),
            receivers=rec, E=np.zeros((0, 3)), sh=get(child, "values", np.float32).reshape(len(rec), nch // 3, 3),
            default_weight=np.asarray(get(child, "defaultWeight"), np.float64),
            threshold_used=float(get(child, "thresholdUsed")), dropped_fraction=float(get(child, "droppedEnergy"))))
    contributions.sort(key=lambda c: c.path)
    return SetsData(base_sh=base, page=get(root, "texels:page", np.int32), x=get(root, "texels:x", np.int32),
                    y=get(root, "texels:y", np.int32), valid=get(root, "texels:valid", np.int32).astype(bool),
                    normal=get(root, "texels:normal", np.float32).reshape(-1, 3), contributions=contributions)


def _asset_uv(assets_layer, mesh):
    """Per-corner chart UVs of a prototype mesh from the asset UV layer."""
    spec = assets_layer.GetPrimAtPath(mesh.asset_path)
    if spec is None:
        return None
    vals = spec.attributes.get("primvars:" + mesh.lightmap_uv)
    idx = spec.attributes.get("primvars:" + mesh.lightmap_uv + ":indices")
    if vals is None or idx is None or mesh.corner_fv is None:
        return None
    values = np.asarray(vals.default, np.float32)
    indices = np.asarray(idx.default, np.int64)
    return values[indices[np.asarray(mesh.corner_fv)]]
