"""Write a :class:`uberbake.levelgen.LevelLayout` to USD, fast.

Everything is authored through the Sdf API inside one ``Sdf.ChangeBlock`` (about
50x faster than the Usd API for tens of thousands of prims; see USD-NOTES). The
attributes are exactly those :mod:`uberbake.usd_io.authoring` writes; a test
checks the two agree by reading the result back through the Usd API.

Prim layout::

    /World                      Xform (defaultPrim), metersPerUnit 1, upAxis Y
      Looks/{Wall,Floor,Door}   UsdPreviewSurface materials
      Rooms/Room_<ix>_<iz>      Xform at the room's interior corner
        Floor, Walls            Mesh
        Props/Prop_<j>          instanceable reference to the prop asset
        Lights/Light_<j>        SphereLight
      Doors/Door_<k>            UberDoor, with child Mesh "Leaf"
      LightSets/Set_<k>         UberLightSet (collection:lights:includes)
        LocalGrid               UberProbeVolume kind=local targeting Props (only with
                                local_grid_spacing; the prop asset then receives localGrid)
      Probes/Global             UberProbeVolume kind=global over the level bounds
"""
from __future__ import annotations

import os
import time

import numpy as np
from pxr import Gf, Sdf, Vt

from uberbake.usd_io import schema

__all__ = ["write_level", "write_prop_asset"]

_V = Sdf.ValueTypeNames
_U = Sdf.VariabilityUniform

_MATERIALS = {
    "Wall": (0.7, 0.7, 0.7),
    "Floor": (0.45, 0.38, 0.3),
    "Door": (0.4, 0.26, 0.15),
    "Prop": (0.55, 0.42, 0.25),
}


def _prim(layer, path, type_name="", specifier=Sdf.SpecifierDef) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = specifier
    if type_name:
        spec.typeName = type_name
    return spec


def _attr(spec, name, type_name, value, variability=Sdf.VariabilityVarying) -> None:
    a = Sdf.AttributeSpec(spec, name, type_name, variability)
    a.default = value


def _rel(spec, name, targets) -> None:
    r = Sdf.RelationshipSpec(spec, name, custom=False)
    r.targetPathList.explicitItems = [Sdf.Path(str(t)) for t in targets]


def _api(spec, names) -> None:
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=list(names)))


def _xform(spec, translate=None, rotate_y=None) -> None:
    order = []
    if translate is not None:
        _attr(spec, "xformOp:translate", _V.Double3, Gf.Vec3d(*map(float, translate)))
        order.append("xformOp:translate")
    if rotate_y is not None and float(rotate_y) != 0.0:
        _attr(spec, "xformOp:rotateY", _V.Float, float(rotate_y))
        order.append("xformOp:rotateY")
    if order:
        _attr(spec, "xformOpOrder", _V.TokenArray, Vt.TokenArray(order), _U)


def _mesh(layer, path, points, counts, indices, material=None, tds=1.0, receive=None) -> None:
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    spec = _prim(layer, path, "Mesh")
    _attr(spec, "points", _V.Point3fArray, Vt.Vec3fArray.FromNumpy(pts))
    _attr(spec, "faceVertexCounts", _V.IntArray,
          Vt.IntArray.FromNumpy(np.ascontiguousarray(counts, dtype=np.int32)))
    _attr(spec, "faceVertexIndices", _V.IntArray,
          Vt.IntArray.FromNumpy(np.ascontiguousarray(indices, dtype=np.int32)))
    _attr(spec, "subdivisionScheme", _V.Token, "none", _U)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    _attr(spec, "extent", _V.Float3Array,
          Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    apis = []
    if material is not None:
        apis.append("MaterialBindingAPI")
        _rel(spec, "material:binding", [material])
    if tds != 1.0 or receive is not None:
        apis.append(schema.LIGHTMAP_API)
    if tds != 1.0:
        _attr(spec, schema.LM_TEXEL_DENSITY_SCALE, _V.Float, float(tds), _U)
    if receive is not None:
        _attr(spec, schema.LM_RECEIVE, _V.Token, receive, _U)
    if apis:
        _api(spec, apis)


def _material(layer, path, diffuse) -> None:
    _prim(layer, path, "Material")
    sh = _prim(layer, f"{path}/PreviewSurface", "Shader")
    _attr(sh, "info:id", _V.Token, "UsdPreviewSurface", _U)
    _attr(sh, "inputs:diffuseColor", _V.Color3f, Gf.Vec3f(*diffuse))
    _attr(sh, "inputs:roughness", _V.Float, 1.0)
    Sdf.AttributeSpec(sh, "outputs:surface", _V.Token)
    m = layer.GetPrimAtPath(path)
    o = Sdf.AttributeSpec(m, "outputs:surface", _V.Token)
    o.connectionPathList.explicitItems = [Sdf.Path(f"{path}/PreviewSurface.outputs:surface")]


def _box_quads(lo, hi) -> np.ndarray:
    """Outward-facing corners (24, 3) of an axis-aligned box (6 quads)."""
    from uberbake.levelgen import _quad

    x0, y0, z0 = map(float, lo)
    x1, y1, z1 = map(float, hi)
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    quads = [
        _quad((x0, y0, z0), (0, 0, dz), (0, dy, 0)),    # -x
        _quad((x1, y0, z1), (0, 0, -dz), (0, dy, 0)),   # +x
        _quad((x0, y0, z0), (dx, 0, 0), (0, 0, dz)),    # -y
        _quad((x0, y1, z1), (dx, 0, 0), (0, 0, -dz)),   # +y
        _quad((x1, y0, z0), (-dx, 0, 0), (0, dy, 0)),   # -z
        _quad((x0, y0, z1), (dx, 0, 0), (0, dy, 0)),    # +z
    ]
    return np.concatenate(quads)


def _stage_metadata(layer, default_prim="World") -> None:
    layer.defaultPrim = default_prim
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    layer.pseudoRoot.SetInfo("upAxis", "Y")


def _new_layer(path) -> Sdf.Layer:
    path = os.fspath(path)
    layer = Sdf.Layer.FindOrOpen(path) if os.path.exists(path) else None
    if layer is not None:
        layer.Clear()
        return layer
    layer = Sdf.Layer.CreateNew(path)
    if layer is None:
        raise OSError(f"cannot create layer {path}")
    return layer


def write_prop_asset(path, texel_density_scale: float = 1.0, receive: str | None = None) -> None:
    """The shared crate prop: /Prop (Xform, kind component) with Mesh /Prop/Geom.

    receive : None (lightmap, unauthored) or an ``uberbake:receive`` token.
    """
    from uberbake.levelgen import PROP_BOX, PROP_LID

    layer = _new_layer(path)
    with Sdf.ChangeBlock():
        _stage_metadata(layer, "Prop")
        root = _prim(layer, "/Prop", "Xform")
        root.kind = "component"
        _material(layer, "/Prop/Looks/Crate", _MATERIALS["Prop"])
        pts = np.concatenate([_box_quads(*PROP_BOX), _box_quads(*PROP_LID)])
        n = pts.shape[0] // 4
        _mesh(layer, "/Prop/Geom", pts, np.full(n, 4), np.arange(4 * n),
              material="/Prop/Looks/Crate", tds=texel_density_scale, receive=receive)
    layer.Save()


def write_level(layout, path, *, prop_asset: str | None = None) -> dict:
    """Write ``layout`` to ``path`` (and the prop asset beside it); returns file info."""
    t0 = time.perf_counter()
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    stem, ext = os.path.splitext(os.path.basename(path))
    if ext not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"level path must end in .usda, .usdc or .usd, got {path!r}")
    prop_name = prop_asset or f"{stem}_prop{ext}"
    tds = layout.texel_density_scale
    n_props = int(layout.prop_room.size)
    if n_props:
        write_prop_asset(os.path.join(folder, prop_name), tds,
                         None if layout.local_grid_spacing is None else schema.RECEIVE_LOCAL_GRID)

    layer = _new_layer(path)
    nx, nz = layout.rooms
    room_paths = [f"/World/Rooms/Room_{int(i)}_{int(k)}" for i, k in layout.room_index]
    light_paths = []
    with Sdf.ChangeBlock():
        _stage_metadata(layer)
        world = _prim(layer, "/World", "Xform")
        world.kind = "assembly"
        _prim(layer, "/World/Looks", "Scope")
        for name in ("Wall", "Floor", "Door"):
            _material(layer, f"/World/Looks/{name}", _MATERIALS[name])
        _prim(layer, "/World/Rooms", "Xform")
        floor_pts, floor_counts, floor_idx = layout.floor
        ref = Sdf.Reference(f"./{prop_name}")
        props_by_room = np.split(np.arange(n_props), np.cumsum(np.bincount(
            layout.prop_room, minlength=layout.n_rooms))[:-1]) if n_props else \
            [np.zeros(0, int)] * layout.n_rooms
        n_lights = int(layout.light_room.size)
        lights_by_room = np.split(np.arange(n_lights), np.cumsum(np.bincount(
            layout.light_room, minlength=layout.n_rooms))[:-1]) if n_lights else \
            [np.zeros(0, int)] * layout.n_rooms
        light_paths = [""] * n_lights
        for r, rp in enumerate(room_paths):
            room = _prim(layer, rp, "Xform")
            origin = layout.room_lo[r]
            _xform(room, translate=origin)
            _mesh(layer, f"{rp}/Floor", floor_pts, floor_counts, floor_idx,
                  "/World/Looks/Floor", tds)
            wp, wc, wi = layout.walls[r]
            _mesh(layer, f"{rp}/Walls", wp, wc, wi, "/World/Looks/Wall", tds)
            if len(props_by_room[r]):
                _prim(layer, f"{rp}/Props", "Xform")
                for j, p in enumerate(props_by_room[r]):
                    spec = _prim(layer, f"{rp}/Props/Prop_{j}")
                    spec.referenceList.Prepend(ref)
                    spec.instanceable = True
                    _xform(spec, translate=layout.prop_position[p] - origin,
                           rotate_y=layout.prop_rotate_y[p])
                if layout.local_grid_spacing is not None:
                    lg = _prim(layer, f"{rp}/LocalGrid", schema.PROBE_VOLUME)
                    _attr(lg, schema.PROBE_KIND, _V.Token, schema.PROBE_LOCAL, _U)
                    _rel(lg, schema.PROBE_TARGETS, [f"{rp}/Props"])
                    _attr(lg, schema.PROBE_SPACING, _V.Float, float(layout.local_grid_spacing), _U)
            if len(lights_by_room[r]):
                _prim(layer, f"{rp}/Lights", "Xform")
                for j, li in enumerate(lights_by_room[r]):
                    lp = f"{rp}/Lights/Light_{j}"
                    light_paths[li] = lp
                    spec = _prim(layer, lp, "SphereLight")
                    _attr(spec, "inputs:intensity", _V.Float, float(layout.light_intensity))
                    _attr(spec, "inputs:radius", _V.Float, float(layout.light_radius))
                    _attr(spec, "inputs:color", _V.Color3f,
                          Gf.Vec3f(*map(float, layout.light_color[li])))
                    _xform(spec, translate=layout.light_position[li] - origin)

        n_doors = int(layout.door_connection.size)
        if n_doors:
            _prim(layer, "/World/Doors", "Xform")
        leaf = _box_quads(layout.leaf_min, layout.leaf_max)
        omin = Gf.Vec3f(*map(float, layout.opening_min))
        omax = Gf.Vec3f(*map(float, layout.opening_max))
        for d in range(n_doors):
            a, b = layout.connections[layout.door_connection[d]]
            dp = f"/World/Doors/Door_{int(a)}_{int(b)}"
            spec = _prim(layer, dp, schema.DOOR)
            _xform(spec, translate=layout.door_center[d], rotate_y=layout.door_rotate_y[d])
            _rel(spec, schema.DOOR_LEAF, [f"{dp}/Leaf"])
            _attr(spec, schema.DOOR_OPENING_MIN, _V.Point3f, omin)
            _attr(spec, schema.DOOR_OPENING_MAX, _V.Point3f, omax)
            _mesh(layer, f"{dp}/Leaf", leaf, np.full(6, 4), np.arange(24), "/World/Looks/Door", tds)

        if layout.n_light_sets:
            _prim(layer, "/World/LightSets", "Scope")
            order = np.argsort(layout.light_set, kind="stable")
            members = np.split(order, np.cumsum(np.bincount(
                layout.light_set, minlength=layout.n_light_sets))[:-1])
            for k, mem in enumerate(members):
                spec = _prim(layer, f"/World/LightSets/Set_{k}", schema.LIGHT_SET)
                _api(spec, [f"CollectionAPI:{schema.LIGHT_SET_COLLECTION}"])
                _attr(spec, schema.LIGHT_SET_DYNAMIC, _V.Bool, True, _U)
                _rel(spec, f"collection:{schema.LIGHT_SET_COLLECTION}:includes",
                     [light_paths[i] for i in mem])

        lo, hi = layout.bounds
        _prim(layer, "/World/Probes", "Scope")
        gp = _prim(layer, "/World/Probes/Global", schema.PROBE_VOLUME)
        _attr(gp, schema.PROBE_KIND, _V.Token, schema.PROBE_GLOBAL, _U)
        _attr(gp, schema.PROBE_BOUNDS_MIN, _V.Point3f, Gf.Vec3f(*map(float, lo)))
        _attr(gp, schema.PROBE_BOUNDS_MAX, _V.Point3f,
              Gf.Vec3f(float(hi[0]), float(layout.height), float(hi[2])))
        _attr(gp, schema.PROBE_MIN_SPACING, _V.Float, float(layout.glg_min_spacing), _U)
        _attr(gp, schema.PROBE_MAX_SPACING, _V.Float, float(layout.glg_max_spacing), _U)
        world.customData = {"uberbakeLevelgen": {
            "rooms": Vt.IntArray([int(nx), int(nz)]), "seed": int(layout.seed)}}
    layer.Save()
    return {"path": path, "prop_asset": os.path.join(folder, prop_name) if n_props else None,
            "write_seconds": round(time.perf_counter() - t0, 4)}
