"""Composed USD stage -> ``uberbake.scene.BakeScene`` (the USD boundary). See docs/reader.md.

``open_stage`` opens a stage (payloads, population mask) and turns every failure into a
``StageOpenError`` naming the file. ``read_stage`` walks the composed stage once and reduces it
to frozen numpy arrays: world-space triangles of every visible renderable mesh (instance
prototypes read once), UsdPreviewSurface materials, UsdLux lights with their emitted radiance
(docs/radiometry.md), light linking masks, and the UberBake schema prims. Mesh work is
vectorised per mesh: there is no Python loop per face, corner or triangle.
"""
from __future__ import annotations

import hashlib
import math
import os

import numpy as np

from uberbake import errors
from uberbake import scene as sc
from uberbake.usd_io import lights as lux
from uberbake.usd_io import schema

# Documented fallbacks of the UberBake schema (used when an attribute is not authored; the
# reader never relies on the schema plugin's registered fallbacks).
FALLBACKS = {
    schema.LIGHT_SET_DYNAMIC: True,
    schema.LIGHT_SET_DEFAULT_WEIGHT: (1.0, 1.0, 1.0),
    schema.LIGHT_SET_THRESHOLD: 1e-3,
    schema.LIGHT_SET_MAX_DROPPED: 0.01,
    schema.LIGHT_DIRECT: schema.DIRECT_BAKED,
    schema.DOOR_DEFAULT_OPENING: 0.0,
    schema.DOOR_THRESHOLD: 1e-3,
    schema.PROBE_KIND: schema.PROBE_LOCAL,
    schema.PROBE_SPACING: 0.25,
    schema.PROBE_RESOLUTION: (0, 0, 0),
    schema.PROBE_MIN_SPACING: 0.5,
    schema.PROBE_MAX_SPACING: 4.0,
    schema.LM_RECEIVE: schema.RECEIVE_LIGHTMAP,
    schema.LM_TEXEL_DENSITY_SCALE: 1.0,
    schema.LM_UV_PRIMVAR: schema.DEFAULT_LIGHTMAP_UV,
    schema.LM_CASTS_SHADOWS: True,
}

RENDER_PURPOSES = ("default", "render")       # 'guide' and 'proxy' meshes are never baked
UV_TYPE_NAMES = ("texCoord2f[]", "float2[]", "texCoord2d[]", "double2[]", "texCoord2h[]", "half2[]")
PREVIEW_DIFFUSE_FALLBACK = (0.18, 0.18, 0.18)  # UsdPreviewSurface inputs:diffuseColor fallback
QUALITIES = ("draft", "medium", "high", "ultra")
ENCODINGS = ("ahd", "sh")
_ALL = "__all__"


# ----------------------------------------------------------------------------- opening


def open_stage(path, *, load_payloads: bool = True, population_mask: list[str] | None = None):
    """Open ``path`` as a composed ``Usd.Stage``.

    load_payloads : load every payload (``Usd.Stage.LoadAll``) or none (``LoadNone``).
    population_mask : prim paths to populate (``Usd.StagePopulationMask``); None = everything.
    Raises ``StageOpenError`` (naming the file) when the file is missing, unreadable, not a
    layer USD can parse, or a mask path is invalid.
    """
    from pxr import Sdf, Tf, Usd

    p = os.fspath(path)
    if not os.path.exists(p):
        raise errors.StageOpenError("no such file", file=p)
    if os.path.isdir(p):
        raise errors.StageOpenError("is a directory, not a USD layer", file=p)
    if not os.access(p, os.R_OK):
        raise errors.StageOpenError("file is not readable (permission denied)", file=p)
    load = Usd.Stage.LoadAll if load_payloads else Usd.Stage.LoadNone
    try:
        if population_mask:
            mask = Usd.StagePopulationMask()
            for m in population_mask:
                sp = Sdf.Path(m) if Sdf.Path.IsValidPathString(m) else Sdf.Path()
                if sp.isEmpty or not sp.IsAbsolutePath():
                    raise errors.StageOpenError(f"invalid population mask path {m!r}", file=p)
                mask.Add(sp)
            stage = Usd.Stage.OpenMasked(p, mask, load)
        else:
            stage = Usd.Stage.Open(p, load)
    except Tf.ErrorException as exc:
        first = str(exc).strip().splitlines()
        detail = next((ln.strip() for ln in first if ln.strip()), "unknown error")
        raise errors.StageOpenError(f"cannot open layer: {detail}", file=p) from exc
    if stage is None:
        raise errors.StageOpenError("cannot open layer (malformed or unsupported format)", file=p)
    return stage


# ----------------------------------------------------------------------------- helpers


def _m4(gf_matrix) -> np.ndarray:
    return np.array(gf_matrix, dtype=np.float64).reshape(4, 4)


def _layer_path(layer) -> str:
    return layer.realPath or layer.identifier


def _where(prim, attr=None, time=None) -> str:
    """The file to name in an error: the layer authoring ``attr``'s value, else the prim's
    defining layer (strongest ``def``), else the stage's root layer."""
    try:
        if attr is not None:
            stack = attr.GetPropertyStack(time) if time is not None else attr.GetPropertyStack()
            if stack:
                return _layer_path(stack[0].layer)
        stack = prim.GetPrimStack()
        from pxr import Sdf

        for spec in stack:
            if spec.specifier == Sdf.SpecifierDef:
                return _layer_path(spec.layer)
        if stack:
            return _layer_path(stack[0].layer)
    except Exception:  # pragma: no cover - prototype prims may have no stack
        pass
    return _layer_path(prim.GetStage().GetRootLayer())


def _reroot(path: str, old_root: str, new_root: str) -> str:
    if path == old_root:
        return new_root
    return new_root + path[len(old_root):] if path.startswith(old_root + "/") else path


def _sanitize(x, lo=None, hi=None):
    a = np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if lo is not None or hi is not None:
        a = np.clip(a, lo, hi)
    return a


def _unit_rows(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Normalise rows of (n, 3) ``v``; rows with (near) zero length take ``fallback`` rows."""
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    ok = n > 1e-30
    if ok.all():
        return v / n[:, None]
    fb = np.broadcast_to(fallback, v.shape)
    return np.where(ok[:, None], v / np.where(ok, n, 1.0)[:, None], fb)


def _per_corner(values: np.ndarray, interp: str, tri_vtx, tri_corner, tri_face, n_points, n_corners,
                n_faces):
    """Gather a primvar to (t, 3, ...) per-corner values; None when its size does not match."""
    values = np.asarray(values)
    if interp in ("vertex", "varying"):
        return values[tri_vtx] if len(values) == n_points else None
    if interp == "faceVarying":
        return values[tri_corner] if len(values) == n_corners else None
    if interp == "uniform":
        if len(values) != n_faces:
            return None
        return np.repeat(values[tri_face][:, None], 3, axis=1)
    if interp == "constant":
        if len(values) < 1:
            return None
        return np.broadcast_to(values[0], (len(tri_face), 3) + values.shape[1:]).copy()
    return None


class _Hasher:
    """sha256 over a canonical stream of scalars, strings and arrays (dtype, shape, bytes)."""

    def __init__(self):
        self.h = hashlib.sha256()

    def add(self, *items):
        for x in items:
            if isinstance(x, np.ndarray):
                a = np.ascontiguousarray(x)
                self.h.update(f"A{a.dtype.str}{a.shape}".encode())
                self.h.update(a.tobytes())
            elif isinstance(x, dict):
                for k in sorted(x):
                    self.add(str(k), x[k])
            elif isinstance(x, (tuple, list)):
                self.h.update(f"L{len(x)}".encode())
                self.add(*x)
            else:
                self.h.update(f"S{x!r}|".encode())

    def hexdigest(self) -> str:
        return self.h.hexdigest()


# ----------------------------------------------------------------------------- reader


class _Reader:
    def __init__(self, stage, time, strict, progress):
        from pxr import UsdGeom

        self.stage = stage
        self.time = time
        self.strict = strict
        self.progress = progress
        self.xf = UsdGeom.XformCache(time)
        self.diagnostics: list[sc.Diagnostic] = []
        self.materials: list[sc.Material] = []
        self.material_index: dict[str, int] = {}
        self.texture_stats: dict[str, tuple] = {}
        self.unsupported: dict[str, list] = {}
        self.mesh_light_prims: set[str] = set()

    # -- diagnostics
    def warn(self, prim: str, message: str):
        self.diagnostics.append(sc.Diagnostic("warning", str(prim), message))

    def authored(self, prim, name):
        a = prim.GetAttribute(name)
        if a and a.HasAuthoredValue():
            return a.Get(self.time)
        return None

    def attr_or_fallback(self, prim, name):
        v = self.authored(prim, name)
        return FALLBACKS[name] if v is None else v

    def schema_error(self, prim, name, message):
        return errors.SchemaValueError(f"{name} {message}", file=_where(prim, prim.GetAttribute(name)),
                                       prim=str(prim.GetPath()))

    # -- traversal
    def walk(self, root, base_purpose="default"):
        """Collect (meshes, instances, lights, others) under ``root`` honouring visibility
        (invisible prunes the subtree) and purpose (authored value, else inherited)."""
        from pxr import Usd, UsdGeom, UsdLux

        meshes, instances, lights, others = [], [], [], []
        purposes = {}
        it = iter(Usd.PrimRange(root, Usd.PrimDefaultPredicate))
        invisible = UsdGeom.Tokens.invisible
        for prim in it:
            if prim.IsPseudoRoot():
                continue
            path = prim.GetPath()
            purpose = purposes.get(path.GetParentPath(), base_purpose)
            if prim.IsA(UsdGeom.Imageable):
                img = UsdGeom.Imageable(prim)
                if img.GetVisibilityAttr().Get(self.time) == invisible:
                    it.PruneChildren()
                    continue
                pa = img.GetPurposeAttr()
                if pa.HasAuthoredValue():
                    purpose = str(pa.Get())
            purposes[path] = purpose
            if prim.IsInstance():
                instances.append((prim, purpose))
                it.PruneChildren()
                continue
            type_name = prim.GetTypeName()
            if prim.HasAPI(UsdLux.LightAPI) and not prim.IsA(UsdGeom.Mesh):
                lights.append(prim)
                continue
            if type_name == "Mesh" or prim.IsA(UsdGeom.Mesh):
                meshes.append((prim, purpose))
            elif type_name in (schema.LIGHT_SET, schema.DOOR, schema.PROBE_VOLUME, schema.BAKE_SETTINGS):
                others.append(prim)
            elif prim.IsA(UsdGeom.Gprim) and purpose in RENDER_PURPOSES:
                self.unsupported.setdefault(str(type_name), []).append(str(path))
        return meshes, instances, lights, others

    # -- materials
    def _texture_mean(self, path: str, color_space: str) -> np.ndarray | None:
        key = (path, color_space)
        if key in self.texture_stats:
            return self.texture_stats[key]
        mean = None
        try:
            import OpenImageIO as oiio

            buf = oiio.ImageBuf(path)
            if not buf.has_error:
                px = np.asarray(buf.get_pixels(oiio.FLOAT), dtype=np.float64)
                if px.ndim == 2:
                    px = px[..., None]
                px = px.reshape(-1, px.shape[-1])
                srgb = color_space == "sRGB" or (color_space in ("auto", "") and buf.spec().format == oiio.UINT8)
                rgb = px[:, :3] if px.shape[1] >= 3 else np.repeat(px[:, :1], 3, axis=1)
                if srgb:
                    rgb = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
                mean = _sanitize(rgb.mean(axis=0)) if rgb.shape[0] else np.zeros(3)
        except Exception:  # pragma: no cover - OIIO missing or unreadable image
            mean = None
        self.texture_stats[key] = mean
        return mean

    def _shader_input(self, shader, name, fallback, owner_path):
        """(rgb (3,), texture path | None, uv primvar) of a UsdPreviewSurface colour input."""
        from pxr import UsdShade

        inp = shader.GetInput(name)
        if not inp:
            return np.asarray(fallback, dtype=np.float64), None, "st"
        for attr in inp.GetValueProducingAttributes():
            prim = attr.GetPrim()
            attr_name = attr.GetName()
            if not attr_name.startswith("outputs:"):
                v = attr.Get(self.time)
                if v is not None:
                    return np.asarray(v, dtype=np.float64).reshape(-1)[:3], None, "st"
                continue
            src = UsdShade.Shader(prim)
            sid = src.GetIdAttr().Get() if src else None
            if sid != "UsdUVTexture":
                self.warn(owner_path, f"{name} is connected to unsupported shader {sid!r}; using fallback")
                break
            out = attr_name.split(":", 1)[1]
            finp = src.GetInput("file")
            asset = finp.Get(self.time) if finp else None
            resolved = (asset.resolvedPath if asset is not None else "") or ""
            fb = src.GetInput("fallback")
            fbv = np.asarray(fb.Get(self.time) if fb and fb.Get(self.time) is not None else (0, 0, 0, 1),
                             dtype=np.float64)
            sc_in, bi_in = src.GetInput("scale"), src.GetInput("bias")
            scale = np.asarray(sc_in.Get(self.time) if sc_in and sc_in.Get(self.time) is not None
                               else (1, 1, 1, 1), dtype=np.float64)
            bias = np.asarray(bi_in.Get(self.time) if bi_in and bi_in.Get(self.time) is not None
                              else (0, 0, 0, 0), dtype=np.float64)
            cs_in = src.GetInput("sourceColorSpace")
            cs = str(cs_in.Get(self.time) or "auto") if cs_in else "auto"
            uv = "st"
            st = src.GetInput("st")
            if st:
                for a2 in st.GetValueProducingAttributes():
                    rdr = UsdShade.Shader(a2.GetPrim())
                    if a2.GetName().startswith("outputs:") and rdr:
                        vn = rdr.GetInput("varname")
                        if vn:
                            for a3 in vn.GetValueProducingAttributes():
                                v3 = a3.Get(self.time)
                                if v3:
                                    uv = str(v3)
                                    break
            mean = self._texture_mean(resolved, cs) if resolved else None
            if mean is None:
                shown = asset.path if asset is not None else "?"
                self.warn(owner_path, f"texture @{shown}@ for {name} could not be resolved or read; "
                                      f"using the UsdUVTexture fallback")
                rgb = fbv[:3]
                return rgb, None, uv
            rgb4 = np.concatenate([mean, [1.0]])
            rgb4 = rgb4 * scale + bias
            chan = {"r": 0, "g": 1, "b": 2, "a": 3}
            rgb = np.full(3, rgb4[chan[out]]) if out in chan else rgb4[:3]
            return rgb, os.path.abspath(resolved), uv
        return np.asarray(fallback, dtype=np.float64), None, "st"

    def material_for(self, mat_prim) -> int:
        from pxr import UsdShade

        key = str(mat_prim.GetPath())
        if key in self.material_index:
            return self.material_index[key]
        material = UsdShade.Material(mat_prim)
        diffuse = np.asarray(PREVIEW_DIFFUSE_FALLBACK)
        emissive = np.zeros(3)
        dtex = etex = None
        duv = euv = "st"
        src = material.ComputeSurfaceSource()
        shader = src[0] if src else None
        sid = shader.GetIdAttr().Get() if shader and shader.GetPrim().IsValid() else None
        if sid == "UsdPreviewSurface":
            diffuse, dtex, duv = self._shader_input(shader, "diffuseColor", PREVIEW_DIFFUSE_FALLBACK, key)
            emissive, etex, euv = self._shader_input(shader, "emissiveColor", (0, 0, 0), key)
        else:
            self.warn(key, f"material has no UsdPreviewSurface surface (found {sid!r}); "
                           f"using diffuse {PREVIEW_DIFFUSE_FALLBACK}")
        m = sc.Material(path=key, diffuse=_sanitize(diffuse, 0.0, 1.0).astype(np.float32),
                        emissive=_sanitize(emissive, 0.0).astype(np.float32),
                        diffuse_texture=dtex, emissive_texture=etex, diffuse_uv=duv, emissive_uv=euv)
        return self._add_material(key, m)

    def _add_material(self, key, m) -> int:
        self.material_index[key] = len(self.materials)
        self.materials.append(m)
        return self.material_index[key]

    def display_color_material(self, mesh) -> int:
        pv = mesh.GetDisplayColorPrimvar()
        if not pv or not pv.HasValue():
            return -1
        vals = pv.ComputeFlattened(self.time)
        if vals is None or len(vals) == 0:
            return -1
        c = _sanitize(np.asarray(vals, dtype=np.float64).reshape(-1, 3).mean(axis=0), 0.0, 1.0)
        key = "displayColor(%.6g,%.6g,%.6g)" % tuple(c)
        if key in self.material_index:
            return self.material_index[key]
        return self._add_material(key, sc.Material(path=key, diffuse=c.astype(np.float32),
                                                   emissive=np.zeros(3, np.float32)))

    def bound_material(self, prim) -> int:
        from pxr import UsdShade

        mat, _rel = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if mat and mat.GetPrim().IsValid():
            return self.material_for(mat.GetPrim())
        return -1

    # -- lights
    def light_radiance_inputs(self, prim):
        """(intensity, exposure, color, temperature rgb | None, normalize, diffuse) validated."""
        from pxr import UsdLux

        api = UsdLux.LightAPI(prim)
        t = self.time
        intensity = api.GetIntensityAttr().Get(t)
        exposure = api.GetExposureAttr().Get(t)
        color = api.GetColorAttr().Get(t)
        intensity = 1.0 if intensity is None else float(intensity)
        exposure = 0.0 if exposure is None else float(exposure)
        color = np.ones(3) if color is None else np.asarray(color, dtype=np.float64)
        path = str(prim.GetPath())
        if not math.isfinite(intensity) or intensity < 0.0:
            raise errors.LightError(f"inputs:intensity must be finite and >= 0, got {intensity}",
                                    file=_where(prim, api.GetIntensityAttr(), t), prim=path)
        if not math.isfinite(exposure):
            raise errors.LightError(f"inputs:exposure must be finite, got {exposure}",
                                    file=_where(prim, api.GetExposureAttr(), t), prim=path)
        if not np.all(np.isfinite(color)) or np.any(color < 0.0):
            raise errors.LightError(f"inputs:color must be finite and >= 0, got {tuple(color)}",
                                    file=_where(prim, api.GetColorAttr(), t), prim=path)
        temp_rgb = None
        if api.GetEnableColorTemperatureAttr().Get(t):
            temp = api.GetColorTemperatureAttr().Get(t)
            temp = 6500.0 if temp is None else float(temp)
            if not math.isfinite(temp) or temp <= 0.0:
                raise errors.LightError(f"inputs:colorTemperature must be finite and > 0, got {temp}",
                                        file=_where(prim, api.GetColorTemperatureAttr(), t), prim=path)
            temp_rgb = np.asarray(UsdLux.BlackbodyTemperatureAsRgb(temp), dtype=np.float64)
        normalize = bool(api.GetNormalizeAttr().Get(t))
        diffuse = api.GetDiffuseAttr().Get(t)
        diffuse = 1.0 if diffuse is None else float(diffuse)
        if not math.isfinite(diffuse) or diffuse < 0.0:
            raise errors.LightError(f"inputs:diffuse must be finite and >= 0, got {diffuse}",
                                    file=_where(prim, api.GetDiffuseAttr(), t), prim=path)
        return intensity, exposure, color, temp_rgb, normalize, diffuse

    def read_light(self, prim, mesh_paths):
        from pxr import UsdLux

        t = self.time
        path = str(prim.GetPath())
        M = _m4(self.xf.GetLocalToWorldTransform(prim))
        if prim.IsA(UsdLux.RectLight):
            kind = "rect"
        elif prim.IsA(UsdLux.DiskLight):
            kind = "disk"
        elif prim.IsA(UsdLux.SphereLight):
            kind = "sphere"
        elif prim.IsA(UsdLux.CylinderLight):
            kind = "cylinder"
        elif prim.IsA(UsdLux.DistantLight):
            kind = "distant"
        elif prim.IsA(UsdLux.DomeLight) or prim.GetTypeName() == "DomeLight_1":
            kind = "dome"
        else:
            self.warn(path, f"light type {prim.GetTypeName()!r} is not supported by the baker; ignored")
            return None
        intensity, exposure, color, temp_rgb, normalize, diffuse = self.light_radiance_inputs(prim)

        def geom(name, fallback):
            a = prim.GetAttribute(name)
            v = a.Get(t) if a else None
            v = fallback if v is None else float(v)
            if not math.isfinite(v) or v < 0.0:
                raise errors.LightError(f"{name} must be finite and >= 0, got {v}",
                                        file=_where(prim, a, t), prim=path)
            return v

        kw = {}
        size = 1.0
        if kind == "rect":
            kw["width"], kw["height"] = geom("inputs:width", 1.0), geom("inputs:height", 1.0)
            size = lux.rect_area(kw["width"], kw["height"], M)
        elif kind == "disk":
            kw["radius"] = geom("inputs:radius", 0.5)
            size = lux.disk_area(kw["radius"], M)
        elif kind == "sphere":
            kw["radius"] = geom("inputs:radius", 0.5)
            size = lux.sphere_area(kw["radius"], M)
        elif kind == "cylinder":
            kw["radius"], kw["length"] = geom("inputs:radius", 0.5), geom("inputs:length", 1.0)
            size = lux.cylinder_area(kw["radius"], kw["length"], M)
        elif kind == "distant":
            kw["angle"] = geom("inputs:angle", 0.53)
            size = lux.distant_size_factor(kw["angle"])
        if kind == "dome" or not normalize:
            size = 1.0
        if not (size > 0.0 and math.isfinite(size)):
            raise errors.LightError("inputs:normalize is on but the light has zero world-space size",
                                    file=_where(prim), prim=path)
        radiance = lux.emitted_radiance(intensity, exposure, color, temp_rgb, size)
        if not np.all(np.isfinite(radiance)):
            raise errors.LightError("emitted radiance is not finite", file=_where(prim), prim=path)
        if kind in ("rect", "dome"):
            ta = prim.GetAttribute("inputs:texture:file")
            asset = ta.Get(t) if ta else None
            if asset is not None and asset.path:
                if asset.resolvedPath:
                    kw["texture"] = os.path.abspath(asset.resolvedPath)
                else:
                    self.warn(path, f"light texture @{asset.path}@ could not be resolved; ignored")
        if prim.HasAPI(UsdLux.ShapingAPI):
            sh = UsdLux.ShapingAPI(prim)
            ang = sh.GetShapingConeAngleAttr().Get(t)
            soft = sh.GetShapingConeSoftnessAttr().Get(t)
            foc = sh.GetShapingFocusAttr().Get(t)
            tint = sh.GetShapingFocusTintAttr().Get(t)
            kw["shaping_cone_angle"] = float(_sanitize(90.0 if ang is None else ang, 0.0, 180.0))
            kw["shaping_cone_softness"] = float(_sanitize(0.0 if soft is None else soft, 0.0, 1.0))
            kw["shaping_focus"] = float(_sanitize(0.0 if foc is None else foc, 0.0))
            kw["shaping_focus_tint"] = _sanitize((0, 0, 0) if tint is None else tint, 0.0)
        direct = self.attr_or_fallback(prim, schema.LIGHT_DIRECT)
        if str(direct) not in (schema.DIRECT_BAKED, schema.DIRECT_RUNTIME):
            raise self.schema_error(prim, schema.LIGHT_DIRECT,
                                    f"must be '{schema.DIRECT_BAKED}' or '{schema.DIRECT_RUNTIME}', got {direct!r}")
        api = UsdLux.LightAPI(prim)
        light_link = self.link_mask(api.GetLightLinkCollectionAPI(), mesh_paths)
        shadow_link = self.link_mask(api.GetShadowLinkCollectionAPI(), mesh_paths)
        return sc.Light(path=path, kind=kind, world_from_light=M, radiance=radiance,
                        direct=str(direct), light_link=light_link, shadow_link=shadow_link,
                        diffuse=diffuse, **kw)

    def link_mask(self, coll, mesh_paths) -> np.ndarray:
        """(n_meshes,) bool: mesh i is a member if any of its instance paths is included."""
        from pxr import Sdf

        n = len(mesh_paths)
        query = coll.ComputeMembershipQuery()
        rules = query.GetAsPathExpansionRuleMap()
        expr_attr = coll.GetMembershipExpressionAttr()
        has_expr = bool(expr_attr and expr_attr.HasAuthoredValue() and str(expr_attr.Get() or "").strip())
        if not has_expr and len(rules) == 1 and rules.get(Sdf.Path("/")) == "expandPrims":
            return np.ones(n, dtype=bool)
        mask = np.zeros(n, dtype=bool)
        for i, paths in enumerate(mesh_paths):
            mask[i] = any(query.IsPathIncluded(Sdf.Path(p)) for p in paths)
        return mask

    # -- meshes
    def lightmap_settings(self, prim):
        path = str(prim.GetPath())
        receive = str(self.attr_or_fallback(prim, schema.LM_RECEIVE))
        if receive not in schema.RECEIVE_MODES:
            raise self.schema_error(prim, schema.LM_RECEIVE,
                                    f"must be one of {', '.join(schema.RECEIVE_MODES)}, got {receive!r}")
        dens = float(self.attr_or_fallback(prim, schema.LM_TEXEL_DENSITY_SCALE))
        if not (math.isfinite(dens) and dens > 0.0):
            raise self.schema_error(prim, schema.LM_TEXEL_DENSITY_SCALE, f"must be > 0, got {dens}")
        uv = str(self.attr_or_fallback(prim, schema.LM_UV_PRIMVAR) or schema.DEFAULT_LIGHTMAP_UV)
        casts = bool(self.attr_or_fallback(prim, schema.LM_CASTS_SHADOWS))
        del path
        return receive, dens, uv, casts

    def read_mesh(self, prim, binding_prim, placements):
        """Read one mesh prim (object space) and split it by instance handedness.

        placements : list of (world_from_object (4,4), instance_path) per instance.
        Returns a list of dicts (one per handedness group) with MeshData fields.
        """
        from pxr import UsdGeom, UsdLux

        t = self.time
        mesh = UsdGeom.Mesh(prim)
        path = str(prim.GetPath())
        shown = str(binding_prim.GetPath())
        pts_attr, cnt_attr, idx_attr = (mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(),
                                        mesh.GetFaceVertexIndicesAttr())
        pts = pts_attr.Get(t)
        cnt = cnt_attr.Get(t)
        idx = idx_attr.Get(t)
        points = np.asarray(pts, dtype=np.float64).reshape(-1, 3) if pts is not None else np.zeros((0, 3))
        counts = np.asarray(cnt, dtype=np.int64).reshape(-1) if cnt is not None else np.zeros(0, np.int64)
        indices = np.asarray(idx, dtype=np.int64).reshape(-1) if idx is not None else np.zeros(0, np.int64)
        n_pts, n_faces, n_corners = len(points), len(counts), len(indices)
        if not np.all(np.isfinite(points)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(points), axis=1))[0])
            raise errors.GeometryError(f"points has non-finite values (first at point {bad})",
                                       file=_where(prim, pts_attr, t), prim=shown)
        if n_faces and counts.min() < 0:
            raise errors.GeometryError("faceVertexCounts has negative counts",
                                       file=_where(prim, cnt_attr, t), prim=shown)
        if int(counts.sum()) != n_corners:
            raise errors.GeometryError(
                f"faceVertexCounts sums to {int(counts.sum())} but faceVertexIndices has {n_corners} entries",
                file=_where(prim, cnt_attr, t), prim=shown)
        if n_corners and (indices.min() < 0 or indices.max() >= n_pts):
            raise errors.GeometryError(
                f"faceVertexIndices out of range [0, {n_pts}) (min {int(indices.min())}, max {int(indices.max())})",
                file=_where(prim, idx_attr, t), prim=shown)

        holes = mesh.GetHoleIndicesAttr().Get(t)
        hole = np.zeros(n_faces, dtype=bool)
        if holes is not None and len(holes):
            h = np.asarray(holes, dtype=np.int64)
            hole[h[(h >= 0) & (h < n_faces)]] = True
        valid = (counts >= 3) & ~hole
        uniform = n_faces > 0 and bool(valid.all()) and int(counts.min()) == int(counts.max())
        if uniform:
            # every face has the same vertex count: the fan is one template per face
            nv = int(counts[0])
            k = np.arange(nv - 2)
            template = np.stack([np.zeros_like(k), k + 1, k + 2], axis=1)
            corner = (np.arange(n_faces, dtype=np.int64)[:, None, None] * nv + template).reshape(-1, 3)
            face = np.repeat(np.arange(n_faces, dtype=np.int64), nv - 2)
        else:
            start = np.cumsum(counts) - counts
            ntri = np.where(valid, counts - 2, 0)
            n_tri = int(ntri.sum())
            face = np.repeat(np.arange(n_faces, dtype=np.int64), ntri)
            k = np.arange(n_tri, dtype=np.int64) - np.repeat(np.cumsum(ntri) - ntri, ntri)
            c0 = start[face]
            corner = np.stack([c0, c0 + k + 1, c0 + k + 2], axis=1)
        if mesh.GetOrientationAttr().Get(t) == UsdGeom.Tokens.leftHanded:
            corner = corner[:, [0, 2, 1]]
        tri = indices[corner]

        # degenerate triangles (zero area in object space) are dropped
        p0 = points[tri[:, 0]]
        cross = np.cross(points[tri[:, 1]] - p0, points[tri[:, 2]] - p0)
        twice_area2 = np.einsum("ij,ij->i", cross, cross)
        ext = float(np.linalg.norm(points.max(0) - points.min(0))) if n_pts else 0.0
        keep = twice_area2 > (1e-9 * ext) ** 4 if ext > 0 else np.zeros(len(tri), dtype=bool)
        dropped = int(((counts < 3) & ~hole).sum())
        if not keep.all():
            kept_per_face = np.bincount(face[keep], minlength=n_faces)
            dropped += int((valid & (kept_per_face == 0)).sum())
            tri, corner, face, cross = tri[keep], corner[keep], face[keep], cross[keep]
        if dropped:
            self.warn(shown, f"{dropped} degenerate (zero-area or <3-vertex) face(s) dropped")

        args = (tri, corner, face, n_pts, n_corners, n_faces)
        normals = None
        pvapi = UsdGeom.PrimvarsAPI(prim)
        npv = pvapi.GetPrimvar("normals")
        if npv and npv.HasValue():
            vals, interp = npv.ComputeFlattened(t), npv.GetInterpolation()
        else:
            vals, interp = mesh.GetNormalsAttr().Get(t), mesh.GetNormalsInterpolation()
        if vals is not None and len(vals):
            g = _per_corner(np.asarray(vals, dtype=np.float64).reshape(-1, 3), str(interp), *args)
            if g is None:
                self.warn(shown, f"normals ({interp}) have {len(vals)} values, which does not match "
                                 f"the mesh; computing normals")
            else:
                tri_n = _unit_rows(cross, np.array([0.0, 0.0, 1.0]))
                normals = _unit_rows(g.reshape(-1, 3), np.repeat(tri_n, 3, axis=0)).reshape(-1, 3, 3)
        if normals is None:
            # area-weighted per *face* (independent of the fan triangulation)
            if uniform and len(face) == n_faces * (nv - 2):
                fn_raw = cross.reshape(n_faces, nv - 2, 3).sum(axis=1) if nv > 3 else cross
            else:
                fn_raw = np.zeros((n_faces, 3))
                for c in range(3):
                    fn_raw[:, c] = np.bincount(face, weights=cross[:, c], minlength=n_faces)
            scheme = mesh.GetSubdivisionSchemeAttr().Get(t)
            if scheme == UsdGeom.Tokens.none:
                fn = _unit_rows(fn_raw, np.array([0.0, 0.0, 1.0])).astype(np.float32)
                normals = np.repeat(fn[face][:, None, :], 3, axis=1)
            else:
                face_of_corner = np.repeat(np.arange(n_faces), counts)
                vn = np.zeros((n_pts, 3))
                for c in range(3):
                    vn[:, c] = np.bincount(indices, weights=fn_raw[face_of_corner, c], minlength=n_pts)
                g = vn[tri].reshape(-1, 3)
                tri_n = _unit_rows(cross, np.array([0.0, 0.0, 1.0]))
                normals = _unit_rows(g, np.repeat(tri_n, 3, axis=0)).reshape(-1, 3, 3)

        uv_sets = {}
        for pv in pvapi.GetPrimvars():
            if str(pv.GetTypeName()) not in UV_TYPE_NAMES or not pv.HasValue():
                continue
            name = str(pv.GetPrimvarName())
            vals = pv.ComputeFlattened(t)
            if vals is None:
                continue
            g = _per_corner(np.asarray(vals).reshape(-1, 2), str(pv.GetInterpolation()), *args)
            if g is None:
                self.warn(shown, f"primvar {name} ({pv.GetInterpolation()}) has {len(vals)} values, "
                                 f"which does not match the mesh; ignored")
                continue
            g = g.astype(np.float32)
            if not np.isfinite(g).all():
                g = _sanitize(g).astype(np.float32)
            uv_sets[name] = g

        # materials: mesh binding, GeomSubset bindings per face, displayColor fallback
        mat = self.bound_material(binding_prim)
        if mat < 0:
            mat = self.display_color_material(mesh)
        face_mat = np.full(n_faces, mat, dtype=np.int32)
        from pxr import UsdShade

        for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
            sidx = subset.GetIndicesAttr().Get(t)
            if sidx is None:
                continue
            m = self.bound_material(subset.GetPrim())
            s = np.asarray(sidx, dtype=np.int64)
            face_mat[s[(s >= 0) & (s < n_faces)]] = m
        tri_mat = face_mat[face]

        if prim.HasAPI(UsdLux.MeshLightAPI):
            self.mesh_light_prims.add(path)
            tri_mat = self.mesh_light_material(prim, binding_prim, tri_mat, points[tri], placements)

        receive, dens, lm_uv, casts = self.lightmap_settings(prim)
        base = dict(points=points, triangles=tri.astype(np.int32), face_of_triangle=face.astype(np.int32),
                    normals=normals.astype(np.float32, copy=False), uv_sets=uv_sets, material=tri_mat.astype(np.int32),
                    receive=receive, texel_density_scale=dens, lightmap_uv=lm_uv, casts_shadows=casts,
                    dropped_faces=dropped, corner_fv=corner.astype(np.int32), n_face_vertices=int(n_corners))
        mats = np.stack([m for m, _ in placements]) if placements else np.zeros((0, 4, 4))
        neg = np.linalg.det(mats[:, :3, :3]) < 0 if len(mats) else np.zeros(0, bool)
        groups = []
        for flip in (False, True):
            sel = np.flatnonzero(neg == flip)
            if len(sel) == 0:
                continue
            d = dict(base)
            if flip:
                sw = [0, 2, 1]
                d["triangles"] = d["triangles"][:, sw]
                d["corner_fv"] = d["corner_fv"][:, sw]
                d["normals"] = d["normals"][:, sw]
                d["uv_sets"] = {n: u[:, sw] for n, u in uv_sets.items()}
            d["instances"] = mats[sel]
            d["instance_paths"] = tuple(placements[i][1] for i in sel)
            groups.append(d)
        return groups

    def mesh_light_material(self, prim, binding_prim, tri_mat, obj_tris, placements):
        """MeshLightAPI: the mesh's triangles get a copy of their material whose emissive is the
        light's UsdLux radiance (normalize divides by the first placement's world area)."""
        intensity, exposure, color, temp_rgb, normalize, _ = self.light_radiance_inputs(prim)
        size = 1.0
        if normalize:
            M = placements[0][0] if placements else np.eye(4)
            size = lux.triangle_area(obj_tris @ M[:3, :3] + M[3, :3])
            if not size > 0.0:
                raise errors.LightError("inputs:normalize is on but the mesh light has zero area",
                                        file=_where(prim), prim=str(binding_prim.GetPath()))
        L = lux.emitted_radiance(intensity, exposure, color, temp_rgb, size).astype(np.float32)
        out = tri_mat.copy()
        for m in np.unique(tri_mat):
            key = f"{binding_prim.GetPath()}.meshLight[{int(m)}]"
            base = self.materials[m] if m >= 0 else None
            em = sc.Material(path=key,
                             diffuse=(base.diffuse if base is not None else np.full(3, 0.5, np.float32)),
                             emissive=L, diffuse_texture=base.diffuse_texture if base else None,
                             diffuse_uv=base.diffuse_uv if base else "st")
            out[tri_mat == m] = self._add_material(key, em)
        return out

    # -- uberbake prims
    def read_light_sets(self, prims, lights):
        from pxr import Sdf, Usd

        out = []
        for prim in prims:
            coll = Usd.CollectionAPI(prim, schema.LIGHT_SET_COLLECTION)
            query = coll.ComputeMembershipQuery()
            members = tuple(i for i, L in enumerate(lights) if query.IsPathIncluded(Sdf.Path(L.path)))
            dyn = bool(self.attr_or_fallback(prim, schema.LIGHT_SET_DYNAMIC))
            w = np.asarray(self.attr_or_fallback(prim, schema.LIGHT_SET_DEFAULT_WEIGHT), dtype=np.float64)
            if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise self.schema_error(prim, schema.LIGHT_SET_DEFAULT_WEIGHT, f"must be finite and >= 0, got {w}")
            thr = float(self.attr_or_fallback(prim, schema.LIGHT_SET_THRESHOLD))
            if not (math.isfinite(thr) and thr >= 0):
                raise self.schema_error(prim, schema.LIGHT_SET_THRESHOLD, f"must be >= 0, got {thr}")
            mde = float(self.attr_or_fallback(prim, schema.LIGHT_SET_MAX_DROPPED))
            if not (math.isfinite(mde) and 0.0 <= mde <= 1.0):
                raise self.schema_error(prim, schema.LIGHT_SET_MAX_DROPPED, f"must be in [0, 1], got {mde}")
            if not members:
                self.warn(str(prim.GetPath()), "light set has no member lights")
            out.append(sc.LightSet(path=str(prim.GetPath()), name=prim.GetName(), lights=members, dynamic=dyn,
                                   default_weight=w, receiver_threshold=thr, max_dropped_energy=mde))
        return tuple(out)

    def _meshes_under(self, targets, mesh_paths):
        idx = []
        for i, paths in enumerate(mesh_paths):
            if any(p == tg or p.startswith(tg.rstrip("/") + "/") for p in paths for tg in targets):
                idx.append(i)
        return tuple(idx)

    def _box(self, prim, name_min, name_max, required=True):
        lo, hi = self.authored(prim, name_min), self.authored(prim, name_max)
        if lo is None or hi is None:
            if required:
                raise self.schema_error(prim, name_min if lo is None else name_max, "is not authored")
            return None
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise self.schema_error(prim, name_min, f"must be finite and <= {name_max} ({lo} vs {hi})")
        return lo, hi

    @staticmethod
    def _world_aabb(lo, hi, M):
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        w = corners @ M[:3, :3] + M[3, :3]
        return w.min(0), w.max(0)

    def read_doors(self, prims, mesh_paths):
        out = []
        for prim in prims:
            M = _m4(self.xf.GetLocalToWorldTransform(prim))
            rel = prim.GetRelationship(schema.DOOR_LEAF)
            targets = [str(p) for p in rel.GetForwardedTargets()] if rel else []
            lo, hi = self._box(prim, schema.DOOR_OPENING_MIN, schema.DOOR_OPENING_MAX)
            wlo, whi = self._world_aabb(lo, hi, M)
            op = float(self.attr_or_fallback(prim, schema.DOOR_DEFAULT_OPENING))
            if not (math.isfinite(op) and 0.0 <= op <= 1.0):
                raise self.schema_error(prim, schema.DOOR_DEFAULT_OPENING, f"must be in [0, 1], got {op}")
            thr = float(self.attr_or_fallback(prim, schema.DOOR_THRESHOLD))
            if not (math.isfinite(thr) and thr >= 0):
                raise self.schema_error(prim, schema.DOOR_THRESHOLD, f"must be >= 0, got {thr}")
            leaves = self._meshes_under(targets, mesh_paths)
            if targets and not leaves:
                self.warn(str(prim.GetPath()), f"{schema.DOOR_LEAF} targets no baked mesh")
            out.append(sc.Door(path=str(prim.GetPath()), name=prim.GetName(), leaf_meshes=leaves,
                               opening_min=wlo, opening_max=whi, world_from_door=M, opening_local_min=lo,
                               opening_local_max=hi, default_opening=op, receiver_threshold=thr))
        return tuple(out)

    def read_probe_volumes(self, prims, mesh_paths, mesh_bounds, scene_bounds):
        out = []
        for prim in prims:
            path = str(prim.GetPath())
            M = _m4(self.xf.GetLocalToWorldTransform(prim))
            kind = str(self.attr_or_fallback(prim, schema.PROBE_KIND))
            if kind not in (schema.PROBE_LOCAL, schema.PROBE_GLOBAL):
                raise self.schema_error(prim, schema.PROBE_KIND, f"must be 'local' or 'global', got {kind!r}")
            rel = prim.GetRelationship(schema.PROBE_TARGETS)
            targets = self._meshes_under([str(p) for p in rel.GetForwardedTargets()] if rel else [], mesh_paths)
            box = self._box(prim, schema.PROBE_BOUNDS_MIN, schema.PROBE_BOUNDS_MAX, required=False)
            if box is not None:
                wlo, whi = self._world_aabb(box[0], box[1], M)
            elif targets:
                wlo = np.min([mesh_bounds[i][0] for i in targets], axis=0)
                whi = np.max([mesh_bounds[i][1] for i in targets], axis=0)
            elif kind == schema.PROBE_GLOBAL:
                wlo, whi = scene_bounds
            else:
                raise self.schema_error(prim, schema.PROBE_BOUNDS_MIN, "is not authored and the volume has no targets")
            spacing = float(self.attr_or_fallback(prim, schema.PROBE_SPACING))
            if not (math.isfinite(spacing) and spacing > 0):
                raise self.schema_error(prim, schema.PROBE_SPACING, f"must be > 0, got {spacing}")
            res = tuple(int(v) for v in self.attr_or_fallback(prim, schema.PROBE_RESOLUTION))
            if len(res) != 3 or min(res) < 0:
                raise self.schema_error(prim, schema.PROBE_RESOLUTION, f"must be three ints >= 0, got {res}")
            mn = float(self.attr_or_fallback(prim, schema.PROBE_MIN_SPACING))
            mx = float(self.attr_or_fallback(prim, schema.PROBE_MAX_SPACING))
            if not (math.isfinite(mn) and mn > 0):
                raise self.schema_error(prim, schema.PROBE_MIN_SPACING, f"must be > 0, got {mn}")
            if not (math.isfinite(mx) and mx >= mn):
                raise self.schema_error(prim, schema.PROBE_MAX_SPACING, f"must be >= minSpacing ({mn}), got {mx}")
            del path
            out.append(sc.ProbeVolume(path=str(prim.GetPath()), kind=kind, bounds_min=np.asarray(wlo, float),
                                      bounds_max=np.asarray(whi, float), world_from_volume=M,
                                      target_meshes=targets, spacing=spacing, resolution=res,
                                      min_spacing=mn, max_spacing=mx))
        return tuple(out)

    def read_settings(self, prims):
        if not prims:
            return sc.StageSettings()
        prim = prims[0]
        if len(prims) > 1:
            self.warn(str(prims[1].GetPath()), f"more than one {schema.BAKE_SETTINGS} prim; using "
                                               f"{prim.GetPath()}")
        a = lambda n: self.authored(prim, n)  # noqa: E731
        q = a(schema.SET_QUALITY)
        if q is not None and str(q) not in QUALITIES:
            raise self.schema_error(prim, schema.SET_QUALITY, f"must be one of {', '.join(QUALITIES)}, got {q!r}")
        checks = [(schema.SET_SAMPLES, lambda v: v >= 0, ">= 0"),
                  (schema.SET_MAX_BOUNCES, lambda v: v >= -1, ">= -1"),
                  (schema.SET_SH_ORDER, lambda v: v in (1, 2), "1 or 2"),
                  (schema.SET_TEXELS_PER_UNIT, lambda v: math.isfinite(v) and v >= 0, ">= 0")]
        vals = {}
        for name, ok, text in checks:
            v = a(name)
            if v is not None and not ok(v):
                raise self.schema_error(prim, name, f"must be {text}, got {v!r}")
            vals[name] = v
        enc = a(schema.SET_ENCODING)
        if enc is not None and str(enc) not in ENCODINGS:
            raise self.schema_error(prim, schema.SET_ENCODING, f"must be 'ahd' or 'sh', got {enc!r}")
        out_layer = a(schema.SET_OUTPUT_LAYER)
        out_path = None
        if out_layer is not None and getattr(out_layer, "path", ""):
            layer = prim.GetAttribute(schema.SET_OUTPUT_LAYER).GetPropertyStack()[0].layer
            out_path = out_layer.path if os.path.isabs(out_layer.path) else os.path.normpath(
                os.path.join(os.path.dirname(_layer_path(layer)), out_layer.path))
        seed = a(schema.SET_SEED)
        img = a(schema.SET_IMAGE_DIR)
        tpu = vals[schema.SET_TEXELS_PER_UNIT]
        return sc.StageSettings(
            path=str(prim.GetPath()), quality=str(q) if q is not None else None,
            samples=int(vals[schema.SET_SAMPLES]) if vals[schema.SET_SAMPLES] is not None else None,
            max_bounces=int(vals[schema.SET_MAX_BOUNCES]) if vals[schema.SET_MAX_BOUNCES] is not None else None,
            seed=int(seed) if seed is not None else None,
            sh_order=int(vals[schema.SET_SH_ORDER]) if vals[schema.SET_SH_ORDER] is not None else None,
            texels_per_unit=float(tpu) if tpu is not None else None,
            encoding=str(enc) if enc is not None else None, output_layer=out_path,
            image_dir=str(img) if img is not None else None)


# ----------------------------------------------------------------------------- read_stage


def _asset_path(stage, instance_path: str, proto_mesh_path: str, proto_root: str) -> str | None:
    """Path of a prototype mesh inside the asset its instance references (or payloads).

    That is where an asset pipeline authors the mesh's lightmap UVs: the
    strongest reference/payload arc of the instance root gives the asset's prim.
    """
    from pxr import Pcp, Usd

    inst = stage.GetPrimAtPath(instance_path)
    if not inst:
        return None
    rel = proto_mesh_path[len(proto_root):]
    try:
        arcs = Usd.PrimCompositionQuery(inst).GetCompositionArcs()
    except Exception:  # pragma: no cover - depends on USD build
        return None
    for arc in arcs:
        if arc.GetArcType() in (Pcp.ArcTypeReference, Pcp.ArcTypePayload):
            return str(arc.GetTargetNode().path) + rel
    return None


def _resolve_time(stage, time_code):
    from pxr import Usd

    if time_code is not None:
        t = float(time_code)
        if not math.isfinite(t):
            raise ValueError(f"time_code must be finite, got {time_code!r}")
        return Usd.TimeCode(t), t
    if stage.HasAuthoredTimeCodeRange():
        t = float(stage.GetStartTimeCode())
        return Usd.TimeCode(t), t
    return Usd.TimeCode.EarliestTime(), float(Usd.TimeCode.EarliestTime().GetValue())


def read_stage(stage_or_path, *, time_code: float | None = None, load_payloads: bool = True,
               population_mask: list[str] | None = None, strict: bool = False, progress=None) -> sc.BakeScene:
    """Reduce a composed stage to a ``BakeScene`` (docs/reader.md).

    stage_or_path : a ``Usd.Stage`` or a file path (opened with ``open_stage``; ``load_payloads``
        and ``population_mask`` apply only when a path is given).
    time_code : the time to read; None = the stage's startTimeCode when authored, else
        ``Usd.TimeCode.EarliestTime()`` (the earliest time sample, or default values).
    strict : unresolvable references/payloads raise ``CompositionError`` instead of warnings.
    progress : optional ``callable(phase: str, done: int, total: int)``.
    Raises StageOpenError, CompositionError, GeometryError, LightError, SchemaValueError.
    """
    import uberbake  # noqa: F401  (schema plugin registered before the stage is opened)
    from pxr import Usd, UsdGeom

    if isinstance(stage_or_path, Usd.Stage):
        stage = stage_or_path
    else:
        stage = open_stage(stage_or_path, load_payloads=load_payloads, population_mask=population_mask)
    root_layer = stage.GetRootLayer()
    stage_path = _layer_path(root_layer)
    time, time_value = _resolve_time(stage, time_code)
    rd = _Reader(stage, time, strict, progress)
    report = progress or (lambda *a: None)

    for err in stage.GetCompositionErrors():
        site = getattr(err, "rootSite", None)
        prim = str(getattr(site, "path", "")) if site is not None else ""
        msg = str(err).strip()
        if strict:
            raise errors.CompositionError(msg, file=stage_path, prim=prim or None)
        rd.warn(prim, f"composition error: {msg}")

    # 1. traverse the stage and every prototype reachable from it
    meshes, instances, light_prims, others = rd.walk(stage.GetPseudoRoot())
    proto_content = {}                      # proto path -> (meshes, nested instances)
    proto_placements = {}                   # proto path -> [(world (4,4), instance path)]
    pending = [(inst, purpose) for inst, purpose in instances]
    top = []
    for inst, purpose in pending:
        if purpose in RENDER_PURPOSES:
            top.append(inst)
    queue = [i.GetPrototype() for i in top]
    while queue:
        proto = queue.pop()
        key = str(proto.GetPath())
        if key in proto_content:
            continue
        m, nested, lp, ot = rd.walk(proto)
        if lp:
            rd.warn(str(lp[0].GetPath()), f"{len(lp)} light(s) inside instance prototypes are ignored")
        proto_content[key] = (m, [i for i, pu in nested if pu in RENDER_PURPOSES])
        queue.extend(i.GetPrototype() for i, pu in nested if pu in RENDER_PURPOSES)

    # placements of each prototype (nested instancing composes outer placements)
    direct = {}
    for inst in top:
        direct.setdefault(str(inst.GetPrototype().GetPath()), []).append(
            (_m4(rd.xf.GetLocalToWorldTransform(inst)), str(inst.GetPath())))
    parents = {}
    for pkey, (_, nested) in proto_content.items():
        for inst in nested:
            parents.setdefault(str(inst.GetPrototype().GetPath()), []).append((pkey, inst))

    def placements_of(key, depth=0):
        if key in proto_placements:
            return proto_placements[key]
        out = list(direct.get(key, []))
        if depth < 64:
            for pkey, inst in parents.get(key, []):
                M_rel = _m4(rd.xf.GetLocalToWorldTransform(inst))
                for W, ipath in placements_of(pkey, depth + 1):
                    out.append((M_rel @ W, _reroot(str(inst.GetPath()), pkey, ipath)))
        proto_placements[key] = out
        return out

    # 2. meshes (non-instanced, then prototype meshes)
    jobs = []
    for prim, purpose in meshes:
        if purpose in RENDER_PURPOSES:
            jobs.append((prim, prim, [(_m4(rd.xf.GetLocalToWorldTransform(prim)), "")], None))
    for pkey, (pmeshes, _) in proto_content.items():
        pl = placements_of(pkey)
        if not pl:
            continue
        for prim, purpose in pmeshes:
            if purpose not in RENDER_PURPOSES:
                continue
            M_rel = _m4(rd.xf.GetLocalToWorldTransform(prim))
            proxy_path = _reroot(str(prim.GetPath()), pkey, pl[0][1])
            proxy = stage.GetPrimAtPath(proxy_path)
            binding = proxy if proxy and proxy.IsValid() else prim
            jobs.append((prim, binding, [(M_rel @ W, ip) for W, ip in pl], pkey))

    mesh_records = []
    mesh_paths = []                          # per record: every instance-proxy path of the mesh
    mesh_light_paths = []
    for j, (prim, binding, pl, pkey) in enumerate(jobs):
        report("meshes", j, len(jobs))
        for g in rd.read_mesh(prim, binding, pl):
            if g["triangles"].shape[0] == 0:
                rd.warn(str(binding.GetPath()), "mesh has no triangles after reading; skipped")
                continue
            if pkey is None:
                path, ipaths, proxies = str(prim.GetPath()), ("",) * len(g["instances"]), (str(prim.GetPath()),)
            else:
                ipaths = g["instance_paths"]
                proxies = tuple(_reroot(str(prim.GetPath()), pkey, ip) for ip in ipaths)
                path = proxies[0]
            g["instance_paths"] = ipaths
            if pkey is not None:
                g["asset_path"] = _asset_path(stage, ipaths[0], str(prim.GetPath()), pkey)
            mesh_records.append(sc.MeshData(path=path, prototype=pkey, **g))
            mesh_paths.append(proxies)
            if str(prim.GetPath()) in rd.mesh_light_prims:
                mesh_light_paths.append(proxies)
    report("meshes", len(jobs), len(jobs))
    for tname, paths in rd.unsupported.items():
        rd.warn(paths[0], f"{len(paths)} {tname} gprim(s) are not meshes and are not baked")

    # 3. flat world-space triangle arrays
    counts = [m.n_triangles * len(m.instances) for m in mesh_records]
    T = int(sum(counts))
    tri_vertices = np.empty((T, 3, 3), dtype=np.float64)
    tri_mesh = np.empty(T, dtype=np.int32)
    tri_local = np.empty(T, dtype=np.int32)
    tri_instance = np.empty(T, dtype=np.int32)
    tri_material = np.empty(T, dtype=np.int32)
    mesh_bounds = []
    o = 0
    for i, m in enumerate(mesh_records):
        t, k = m.n_triangles, len(m.instances)
        # transform the points once per instance, then gather the corners into the flat array
        Wp = np.matmul(m.points[None], m.instances[:, :3, :3]) + m.instances[:, None, 3, :3]   # (k, v, 3)
        sl = slice(o, o + t * k)
        out = tri_vertices[sl].reshape(k, t, 3, 3)
        for j in range(k):
            np.take(Wp[j], m.triangles, axis=0, out=out[j])
        tri_mesh[sl] = i
        tri_local[sl] = np.tile(np.arange(t, dtype=np.int32), k)
        tri_instance[sl] = np.repeat(np.arange(k, dtype=np.int32), t)
        tri_material[sl] = np.tile(m.material, k)
        used = np.zeros(len(m.points), dtype=bool)
        used[m.triangles.reshape(-1)] = True
        wu = Wp[:, used].reshape(-1, 3)
        mesh_bounds.append((wu.min(0), wu.max(0)))
        o += t * k
    if T:
        bounds_min = np.min([b[0] for b in mesh_bounds], axis=0)
        bounds_max = np.max([b[1] for b in mesh_bounds], axis=0)
    else:
        bounds_min, bounds_max = np.zeros(3), np.zeros(3)

    # 4. lights, light sets, doors, probe volumes, settings
    report("lights", 0, len(light_prims))
    lights = tuple(L for L in (rd.read_light(p, mesh_paths) for p in light_prims) if L is not None)
    by_type = {n: [p for p in others if p.GetTypeName() == n]
               for n in (schema.LIGHT_SET, schema.DOOR, schema.PROBE_VOLUME, schema.BAKE_SETTINGS)}
    light_sets = rd.read_light_sets(by_type[schema.LIGHT_SET], lights)
    for ls_prim in by_type[schema.LIGHT_SET]:
        from pxr import Sdf, Usd as _Usd

        q = _Usd.CollectionAPI(ls_prim, schema.LIGHT_SET_COLLECTION).ComputeMembershipQuery()
        for paths in mesh_light_paths:
            if any(q.IsPathIncluded(Sdf.Path(p)) for p in paths):
                rd.warn(str(ls_prim.GetPath()), f"mesh light {paths[0]} cannot be switched by a light set; "
                                                f"it is baked as static emission")
    doors = rd.read_doors(by_type[schema.DOOR], mesh_paths)
    probes = rd.read_probe_volumes(by_type[schema.PROBE_VOLUME], mesh_paths, mesh_bounds,
                                   (bounds_min, bounds_max))
    settings = rd.read_settings(by_type[schema.BAKE_SETTINGS])

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage))
    used = [lyr for lyr in stage.GetUsedLayers() if not lyr.anonymous]
    ids = [_layer_path(root_layer)] + sorted({_layer_path(lyr) for lyr in used} - {_layer_path(root_layer)})

    h = _Hasher()
    h.add("uberbake-scene-v1", mpu, up, time_value)
    for m in mesh_records:
        h.add(m.path, m.points, m.triangles, m.normals, m.uv_sets, m.material, m.instances, m.receive,
              m.texel_density_scale, m.lightmap_uv, m.casts_shadows)
    for mt in rd.materials:
        tex = []
        for f in (mt.diffuse_texture, mt.emissive_texture):
            if f and os.path.exists(f):
                st = os.stat(f)
                tex.append((f, st.st_size, st.st_mtime_ns))
        h.add(mt.path, mt.diffuse, mt.emissive, mt.diffuse_uv, mt.emissive_uv, tex)
    for L in lights:
        h.add(L.path, L.kind, L.world_from_light, L.radiance, L.width, L.height, L.radius, L.length, L.angle,
              L.texture, L.shaping_cone_angle, L.shaping_cone_softness, L.shaping_focus,
              np.asarray(L.shaping_focus_tint, float), L.direct, L.light_link, L.shadow_link, L.diffuse)
    for s in light_sets:
        h.add(s.path, s.lights, s.dynamic, s.default_weight, s.receiver_threshold, s.max_dropped_energy)
    for d in doors:
        h.add(d.path, d.leaf_meshes, d.world_from_door, d.opening_local_min, d.opening_local_max,
              d.default_opening, d.receiver_threshold)
    for pv in probes:
        h.add(pv.path, pv.kind, pv.bounds_min, pv.bounds_max, pv.target_meshes, pv.spacing, pv.resolution,
              pv.min_spacing, pv.max_spacing)
    h.add(repr(settings))

    return sc.BakeScene(
        stage_path=stage_path, layer_identifiers=tuple(ids), meters_per_unit=mpu, up_axis=up,
        time_code=time_value, meshes=tuple(mesh_records), materials=tuple(rd.materials), lights=lights,
        light_sets=light_sets, doors=doors, probe_volumes=probes, settings=settings,
        tri_vertices=tri_vertices, tri_mesh=tri_mesh, tri_local=tri_local, tri_instance=tri_instance,
        tri_material=tri_material, bounds_min=bounds_min, bounds_max=bounds_max,
        diagnostics=tuple(rd.diagnostics), input_hash=h.hexdigest())
