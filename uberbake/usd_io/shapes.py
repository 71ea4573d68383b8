"""Small geometry, material and light helpers for building bakeable stages.

Used by scripts/make_stages.py and tests. Meshes are polygonal
(``subdivisionScheme = "none"``), right-handed, counter-clockwise = front face,
with an authored extent. Materials are UsdPreviewSurface networks whose
``diffuseColor`` / ``emissiveColor`` the bake reads; ``primvars:displayColor`` is
authored too as a fallback for viewers.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

__all__ = [
    "add_mesh",
    "add_quad",
    "add_box_mesh",
    "box_faces",
    "add_preview_material",
    "bind_material",
    "add_light",
    "set_transform",
    "aim_rotation",
    "BOX_FACES",
]

BOX_FACES = ("-x", "+x", "-y", "+y", "-z", "+z")


def add_mesh(stage: Usd.Stage, path, points, face_counts, face_indices, *,
             material: UsdShade.Material | None = None,
             display_color=None) -> UsdGeom.Mesh:
    """Define a polygonal mesh.

    points : (v, 3) float positions; face_counts : (f,) int; face_indices : (sum counts,) int.
    material : bound with UsdShadeMaterialBindingAPI when given.
    display_color : 3 floats authored as constant primvars:displayColor.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, p)) for p in pts]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in face_counts]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in face_indices]))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    if display_color is not None:
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, display_color))]))
    if material is not None:
        bind_material(mesh.GetPrim(), material)
    return mesh


def add_quad(stage: Usd.Stage, path, corners, **kw) -> UsdGeom.Mesh:
    """A single quad; ``corners`` (4, 3) counter-clockwise seen from the front side."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 3)
    return add_mesh(stage, path, c, [4], [0, 1, 2, 3], **kw)


def box_faces(lo, hi, *, inward: bool = False, omit: Sequence[str] = ()):
    """Points (24 - 4k, 3), face counts and indices of an axis-aligned box.

    Each face has its own four corners (flat shading). Faces face outward, or
    inward with ``inward=True`` (a room seen from inside). ``omit`` names faces to
    leave out by their outward normal: '-x', '+x', '-y', '+y', '-z', '+z'.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    for o in omit:
        if o not in BOX_FACES:
            raise ValueError(f"omit: unknown face {o!r} (choose from {', '.join(BOX_FACES)})")
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    # outward-facing, counter-clockwise seen from outside
    quads = {
        "-x": [(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)],
        "+x": [(x1, y0, z1), (x1, y0, z0), (x1, y1, z0), (x1, y1, z1)],
        "-y": [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        "+y": [(x0, y1, z1), (x1, y1, z1), (x1, y1, z0), (x0, y1, z0)],
        "-z": [(x1, y0, z0), (x0, y0, z0), (x0, y1, z0), (x1, y1, z0)],
        "+z": [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
    }
    pts, counts, idx = [], [], []
    for name in BOX_FACES:
        if name in omit:
            continue
        q = quads[name][::-1] if inward else quads[name]
        base = len(pts)
        pts.extend(q)
        counts.append(4)
        idx.extend(range(base, base + 4))
    return np.array(pts, dtype=np.float64).reshape(-1, 3), counts, idx


def add_box_mesh(stage: Usd.Stage, path, lo, hi, *, inward: bool = False,
                 omit: Sequence[str] = (), **kw) -> UsdGeom.Mesh:
    """An axis-aligned box mesh from ``lo`` to ``hi`` (see :func:`box_faces`)."""
    pts, counts, idx = box_faces(lo, hi, inward=inward, omit=omit)
    return add_mesh(stage, path, pts, counts, idx, **kw)


def add_preview_material(stage: Usd.Stage, path, diffuse, emissive=(0.0, 0.0, 0.0), *,
                         roughness: float = 1.0) -> UsdShade.Material:
    """A UsdPreviewSurface material: linear ``diffuse`` albedo and ``emissive`` radiance."""
    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*map(float, diffuse)))
    if any(float(e) != 0.0 for e in emissive):
        shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(
            Gf.Vec3f(*map(float, emissive)))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def bind_material(prim: Usd.Prim, material: UsdShade.Material) -> None:
    """Bind ``material`` to ``prim`` (applies MaterialBindingAPI)."""
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def set_transform(prim: Usd.Prim, translate=None, rotate_xyz=None, scale=None) -> None:
    """Author translate / rotateXYZ (degrees) / scale ops, in that order."""
    xf = UsdGeom.Xformable(prim)
    if translate is not None:
        xf.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))
    if rotate_xyz is not None:
        xf.AddRotateXYZOp().Set(Gf.Vec3f(*map(float, rotate_xyz)))
    if scale is not None:
        xf.AddScaleOp().Set(Gf.Vec3f(*map(float, scale)))


def aim_rotation(direction) -> tuple[float, float, float]:
    """rotateXYZ angles (degrees) that turn the local -Z axis to ``direction``.

    UsdLux rect, disk and distant lights emit toward their local -Z. With
    rotateXYZ = (a, b, 0): -Z -> (-cos a sin b, sin a, -cos a cos b).
    """
    d = np.asarray(direction, dtype=np.float64)
    n = float(np.linalg.norm(d))
    if not n > 0 or not math.isfinite(n):
        raise ValueError(f"direction must be a non-zero finite vector, got {direction!r}")
    d = d / n
    a = math.degrees(math.asin(max(-1.0, min(1.0, d[1]))))
    b = math.degrees(math.atan2(-d[0], -d[2])) if abs(d[1]) < 1.0 - 1e-12 else 0.0
    return (round(a, 6), round(b, 6), 0.0)


_LIGHTS = {
    "rect": UsdLux.RectLight,
    "disk": UsdLux.DiskLight,
    "sphere": UsdLux.SphereLight,
    "cylinder": UsdLux.CylinderLight,
    "distant": UsdLux.DistantLight,
    "dome": UsdLux.DomeLight,
}


def add_light(stage: Usd.Stage, path, kind: str, *, intensity: float = 1.0, color=(1.0, 1.0, 1.0),
              exposure: float | None = None, normalize: bool | None = None,
              translate=None, rotate_xyz=None, width: float | None = None,
              height: float | None = None, radius: float | None = None,
              length: float | None = None, angle: float | None = None,
              texture: str | None = None) -> Usd.Prim:
    """Define a UsdLux light of ``kind`` ('rect', 'disk', 'sphere', 'cylinder',
    'distant', 'dome') with the given inputs; size inputs only where the kind has them."""
    if kind not in _LIGHTS:
        raise ValueError(f"kind must be one of {', '.join(_LIGHTS)}, got {kind!r}")
    light = _LIGHTS[kind].Define(stage, path)
    light.CreateIntensityAttr(float(intensity))
    light.CreateColorAttr(Gf.Vec3f(*map(float, color)))
    if exposure is not None:
        light.CreateExposureAttr(float(exposure))
    if normalize is not None:
        light.CreateNormalizeAttr(bool(normalize))
    sizes = {"width": width, "height": height, "radius": radius, "length": length, "angle": angle}
    for name, value in sizes.items():
        if value is None:
            continue
        creator = getattr(light, f"Create{name.capitalize()}Attr", None)
        if creator is None:
            raise ValueError(f"a {kind} light has no {name}")
        creator(float(value))
    if texture is not None:
        creator = getattr(light, "CreateTextureFileAttr", None)
        if creator is None:
            raise ValueError(f"a {kind} light has no texture")
        creator(Sdf.AssetPath(texture))
    set_transform(light.GetPrim(), translate=translate, rotate_xyz=rotate_xyz)
    return light.GetPrim()
