"""Probe grids <-> USD: the bake layer's ``/UberBakeResult/Probes`` and its binary payload.

Layout (docs/probe-volumes.md):

* In the **bake layer** (light, human-readable): ``def Scope "/UberBakeResult/Probes"``
  with ``payload = @./<stem>.probes.<hash>.usdc@</Probes>`` and ``customData``
  ``{localGrids, localProbes, globalGrids, globalProbes, tets, bytes, file}``;
  one child per grid, ``Local_<i>`` / ``Global_<i>`` (``def Scope``), carrying
  ``uberbake:probes:kind`` (token ``localGrid`` | ``globalGrid``),
  ``uberbake:probes:served`` (string: the UberProbeVolume path, or the prop's
  mesh path with ``[instance]``), ``rel uberbake:probes:servedPrim`` (when that
  is a prim path), ``uberbake:probes:count`` and, for local grids, the lattice
  ``origin`` (double3), ``spacing`` (double3), ``dims`` (int3); for global
  grids the volume ``boundsMin`` / ``boundsMax`` (double3).
* In the **payload** ``<stem>.probes.<hash>.usdc`` (crate, Sdf API in one
  ChangeBlock), on ``/Probes/<child>``: ``positions`` double3[] (p), ``sh``
  float[] (p * 12: probe, then coefficient [Y00, Y1-1, Y10, Y11], then RGB),
  local grids: ``grad`` float[] (p * 36: probe, coefficient, RGB, d/dx d/dy d/dz),
  ``sites`` int3[] (p), ``index`` int[] (prod(dims), C order x-major, -1 absent),
  ``meshes`` int[]; global grids: ``tets`` int4[], ``neighbors`` int4[],
  ``visibility`` uint64[] (m * 4), ``sampleBary`` double4[] (K), ``spacing`` double[].
  The file name carries a content hash, so a half-finished bake never rewrites
  the payload an existing layer uses; `remove_stale_probe_files` deletes old ones
  once the new layer is in place.

SH and gradients are stored as float32 (what the GPU reads); positions,
bounds and lattice frames as float64, so tet location reads back bit-exact.
"""
from __future__ import annotations

import glob
import hashlib
import os

import numpy as np

__all__ = ["author_probes", "read_probes", "remove_stale_probe_files", "PROBES_PRIM", "probe_file_pattern"]

PROBES_PRIM = "/UberBakeResult/Probes"
_NS = "uberbake:probes:"


def probe_file_pattern(stem: str) -> str:
    return f"{glob.escape(stem)}.probes.*.usdc"


def _arrays(probe_bake):
    """[(child name, light dict, heavy dict of numpy arrays)] in storage order."""
    out = []
    for i, (g, sh, grad) in enumerate(probe_bake.local):
        light = dict(kind="localGrid", served=g.path, count=g.n_probes,
                     origin=np.asarray(g.origin, np.float64), spacing=np.asarray(g.spacing, np.float64),
                     dims=np.asarray(g.dims, np.int64))
        heavy = dict(positions=np.asarray(g.positions, np.float64),
                     sh=np.asarray(sh, np.float32).reshape(-1),
                     grad=np.asarray(grad, np.float32).reshape(-1),
                     sites=np.asarray(g.sites, np.int32).reshape(-1, 3),
                     index=np.asarray(g.index, np.int32).reshape(-1),
                     meshes=np.asarray(g.meshes, np.int32).reshape(-1))
        out.append((f"Local_{i}", light, heavy))
    for j, ((g, sh), info) in enumerate(zip(probe_bake.global_, probe_bake.global_info)):
        light = dict(kind="globalGrid", served=info.path, count=g.n_probes,
                     boundsMin=np.asarray(info.bounds_min, np.float64),
                     boundsMax=np.asarray(info.bounds_max, np.float64))
        sp = g.spacing if g.spacing is not None else np.full(g.n_probes, np.nan)
        heavy = dict(positions=np.asarray(g.positions, np.float64),
                     sh=np.asarray(sh, np.float32).reshape(-1),
                     tets=np.asarray(g.tets, np.int32).reshape(-1, 4),
                     neighbors=np.asarray(g.neighbors, np.int32).reshape(-1, 4),
                     visibility=np.asarray(g.face_visibility, np.uint64).reshape(-1),
                     sampleBary=np.asarray(g.sample_bary, np.float64).reshape(-1, 4),
                     spacing=np.asarray(sp, np.float64))
        out.append((f"Global_{j}", light, heavy))
    return out


def _vt(name, a):
    from pxr import Sdf, Vt

    table = {
        "positions": (Sdf.ValueTypeNames.Double3Array, Vt.Vec3dArray),
        "sh": (Sdf.ValueTypeNames.FloatArray, Vt.FloatArray),
        "grad": (Sdf.ValueTypeNames.FloatArray, Vt.FloatArray),
        "sites": (Sdf.ValueTypeNames.Int3Array, Vt.Vec3iArray),
        "index": (Sdf.ValueTypeNames.IntArray, Vt.IntArray),
        "meshes": (Sdf.ValueTypeNames.IntArray, Vt.IntArray),
        "tets": (Sdf.ValueTypeNames.Int4Array, Vt.Vec4iArray),
        "neighbors": (Sdf.ValueTypeNames.Int4Array, Vt.Vec4iArray),
        "visibility": (Sdf.ValueTypeNames.UInt64Array, Vt.UInt64Array),
        "sampleBary": (Sdf.ValueTypeNames.Double4Array, Vt.Vec4dArray),
        "spacing": (Sdf.ValueTypeNames.DoubleArray, Vt.DoubleArray),
    }
    tname, vt = table[name]
    return tname, vt.FromNumpy(np.ascontiguousarray(a))


def _set(spec, name, type_name, value):
    from pxr import Sdf

    a = spec.attributes.get(name) if hasattr(spec.attributes, "get") else None
    if a is None:
        a = Sdf.AttributeSpec(spec, name, type_name)
    a.default = value
    return a


def author_probes(layer, probe_bake, *, folder: str, stem: str) -> dict:
    """Write the probe grids: the payload file next to the bake layer and the prims into ``layer``.

    layer : Sdf.Layer (the bake layer being built; the caller exports it).
    probe_bake : ProbeBake. folder : the bake layer's folder; stem : its file stem.
    Returns {} when there is nothing to write (no file, no prims); otherwise the
    statistics dict also stored as customData on ``/UberBakeResult/Probes``:
    localGrids, localProbes, globalGrids, globalProbes, tets, bytes (array bytes
    in the payload), file (payload file name), path (its absolute path).
    """
    from pxr import Gf, Sdf

    from uberbake.usd_io.write import _atomic_export

    items = _arrays(probe_bake)
    if not items:
        return {}
    digest = hashlib.sha256()
    nbytes = 0
    for name, light, heavy in items:
        digest.update(name.encode())
        digest.update(repr(sorted((k, str(v)) for k, v in light.items())).encode())
        for k in sorted(heavy):
            digest.update(k.encode())
            digest.update(np.ascontiguousarray(heavy[k]).tobytes())
            nbytes += int(heavy[k].nbytes)
    fname = f"{stem}.probes.{digest.hexdigest()[:10]}.usdc"
    fpath = os.path.join(folder, fname)

    heavy_layer = Sdf.Layer.CreateAnonymous("probes.usdc")
    with Sdf.ChangeBlock():
        root = Sdf.CreatePrimInLayer(heavy_layer, "/Probes")
        root.specifier = Sdf.SpecifierDef
        root.typeName = "Scope"
        for name, _, heavy in items:
            spec = Sdf.CreatePrimInLayer(heavy_layer, "/Probes/" + name)
            spec.specifier = Sdf.SpecifierDef
            spec.typeName = "Scope"
            for k, a in heavy.items():
                tname, val = _vt(k, a)
                _set(spec, _NS + k, tname, val)
    heavy_layer.customLayerData = {"uberbake": {"role": "probe arrays", "bake": stem}}
    _atomic_export(heavy_layer, fpath)

    stats = {
        "localGrids": len(probe_bake.local), "localProbes": int(probe_bake.n_local_probes),
        "globalGrids": len(probe_bake.global_), "globalProbes": int(probe_bake.n_global_probes),
        "tets": int(sum(g.tets.shape[0] for g, _ in probe_bake.global_)), "bytes": int(nbytes), "file": fname,
    }
    with Sdf.ChangeBlock():
        res = Sdf.CreatePrimInLayer(layer, "/UberBakeResult")
        if res.specifier != Sdf.SpecifierDef:
            res.specifier = Sdf.SpecifierDef
            res.typeName = "Scope"
        spec = Sdf.CreatePrimInLayer(layer, PROBES_PRIM)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "Scope"
        spec.payloadList.explicitItems = [Sdf.Payload("./" + fname, Sdf.Path("/Probes"))]
        spec.customData = dict(stats)
        for name, light, _ in items:
            c = Sdf.CreatePrimInLayer(layer, PROBES_PRIM + "/" + name)
            c.specifier = Sdf.SpecifierDef
            c.typeName = "Scope"
            _set(c, _NS + "kind", Sdf.ValueTypeNames.Token, light["kind"])
            _set(c, _NS + "served", Sdf.ValueTypeNames.String, light["served"])
            _set(c, _NS + "count", Sdf.ValueTypeNames.Int, int(light["count"]))
            if Sdf.Path.IsValidPathString(light["served"]) and light["served"].startswith("/"):
                r = Sdf.RelationshipSpec(c, _NS + "servedPrim", custom=True)
                r.targetPathList.explicitItems = [Sdf.Path(light["served"])]
            if light["kind"] == "localGrid":
                _set(c, _NS + "origin", Sdf.ValueTypeNames.Double3, Gf.Vec3d(*(float(v) for v in light["origin"])))
                _set(c, _NS + "spacing", Sdf.ValueTypeNames.Double3, Gf.Vec3d(*(float(v) for v in light["spacing"])))
                _set(c, _NS + "dims", Sdf.ValueTypeNames.Int3, Gf.Vec3i(*(int(v) for v in light["dims"])))
            else:
                _set(c, _NS + "boundsMin", Sdf.ValueTypeNames.Double3, Gf.Vec3d(*(float(v) for v in light["boundsMin"])))
                _set(c, _NS + "boundsMax", Sdf.ValueTypeNames.Double3, Gf.Vec3d(*(float(v) for v in light["boundsMax"])))
    stats["path"] = fpath
    return stats


def remove_stale_probe_files(folder: str, stem: str, keep: str | None) -> list:
    """Delete ``<stem>.probes.*.usdc`` in folder other than ``keep`` (call after the new layer is in place)."""
    removed = []
    k = os.path.abspath(keep) if keep else None
    for old in glob.glob(os.path.join(folder, probe_file_pattern(stem))):
        if os.path.abspath(old) != k:
            try:
                os.unlink(old)
                removed.append(old)
            except OSError:
                pass
    return removed


# -- reading ------------------------------------------------------------------------------------
def _open_layer(path):
    from pxr import Sdf

    layer = Sdf.Layer.Find(path)
    if layer is not None:
        layer.Reload(force=True)
    else:
        layer = Sdf.Layer.FindOrOpen(path)
    return layer


def _getters_from_layers(bake_path):
    """{child name: getter(attr) -> value or None} from the bake layer + its payload (Sdf only)."""
    from uberbake.errors import StageOpenError

    bake_path = os.path.abspath(bake_path)
    layer = _open_layer(bake_path)
    if layer is None:
        raise StageOpenError("cannot open bake layer", file=bake_path)
    spec = layer.GetPrimAtPath(PROBES_PRIM)
    if spec is None:
        return {}
    heavy_specs = {}
    keep = [layer]                 # specs expire with their layer: hold both while reading
    items = list(spec.payloadList.explicitItems) + list(spec.payloadList.prependedItems)
    if items:
        pl = items[0]
        hpath = os.path.normpath(os.path.join(os.path.dirname(bake_path), pl.assetPath))
        heavy = _open_layer(hpath)
        if heavy is None:
            raise StageOpenError("cannot open the probe payload", file=hpath)
        keep.append(heavy)
        hroot = heavy.GetPrimAtPath(pl.primPath if not pl.primPath.isEmpty else heavy.defaultPrim)
        if hroot is not None:
            heavy_specs = {c.name: c for c in hroot.nameChildren}
    out = {}
    for c in spec.nameChildren:
        h = heavy_specs.get(c.name)

        def get(attr, c=c, h=h, keep=keep):
            for s in (c, h):
                if s is None:
                    continue
                a = s.attributes.get(_NS + attr)
                if a is not None:
                    return a.default
            return None
        out[c.name] = get
    return out


def _getters_from_stage(stage):
    prim = stage.GetPrimAtPath(PROBES_PRIM)
    if not prim:
        return {}
    if not prim.IsLoaded():
        prim.Load()
    out = {}
    for c in prim.GetChildren():
        def get(attr, c=c):
            a = c.GetAttribute(_NS + attr)
            return a.Get() if a and a.HasAuthoredValue() else None
        out[c.GetName()] = get
    return out


def read_probes(source):
    """ProbeBake read back from a bake layer path (str / PathLike) or a composed Usd.Stage.

    Returns an empty ProbeBake when the layer has no ``/UberBakeResult/Probes``.
    Positions, frames and indices read back exactly; SH and gradients as float32.
    """
    from uberbake.bake.probes_bake import GlobalInfo, ProbeBake
    from uberbake.probes.global_grid import GlobalGrid
    from uberbake.probes.local_grid import LocalGrid

    if isinstance(source, (str, os.PathLike)):
        getters = _getters_from_layers(os.fspath(source))
    else:
        getters = _getters_from_stage(source)

    def key(name):
        kind, _, i = name.partition("_")
        return (0 if kind == "Local" else 1, int(i) if i.isdigit() else 0)

    pb = ProbeBake()
    for name in sorted(getters, key=key):
        get = getters[name]
        kind = str(get("kind"))
        pos = np.asarray(get("positions"), np.float64).reshape(-1, 3)
        p = pos.shape[0]
        sh = np.asarray(get("sh"), np.float32).astype(np.float64).reshape(p, 4, 3)
        if kind == "localGrid":
            dims = np.asarray(get("dims"), np.int64).reshape(3)
            grid = LocalGrid(path=str(get("served")), origin=np.asarray(get("origin"), np.float64).reshape(3),
                             spacing=np.asarray(get("spacing"), np.float64).reshape(3), dims=dims,
                             index=np.asarray(get("index"), np.int32).reshape(tuple(dims)).copy(),
                             positions=pos.copy(), sites=np.asarray(get("sites"), np.int64).reshape(-1, 3).copy(),
                             meshes=tuple(int(m) for m in np.asarray(get("meshes") or [], np.int64)))
            grad = np.asarray(get("grad"), np.float32).astype(np.float64).reshape(p, 4, 3, 3)
            pb.local.append((grid, sh, grad))
        elif kind == "globalGrid":
            tets = np.asarray(get("tets"), np.int32).reshape(-1, 4).copy()
            grid = GlobalGrid(positions=pos.copy(), tets=tets,
                              neighbors=np.asarray(get("neighbors"), np.int32).reshape(-1, 4).copy(),
                              face_visibility=np.asarray(get("visibility"), np.uint64).reshape(-1, 4).copy(),
                              sample_bary=np.asarray(get("sampleBary"), np.float64).reshape(-1, 4).copy(),
                              spacing=np.asarray(get("spacing"), np.float64).copy())
            pb.global_.append((grid, sh))
            pb.global_info.append(GlobalInfo(str(get("served")), np.asarray(get("boundsMin"), np.float64).reshape(3),
                                             np.asarray(get("boundsMax"), np.float64).reshape(3)))
    return pb
