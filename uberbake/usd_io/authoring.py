"""Authoring API for the UberBake schemas: light sets, doors, probe volumes, bake options.

DCC scripts and pipeline tools call these instead of spelling attribute names
(those live in :mod:`uberbake.usd_io.schema`). Every function validates its
arguments and raises ``ValueError`` with a message naming the bad argument; it
authors only what is passed (``None`` leaves the schema fallback in force), so a
stage stays minimal and its fallbacks can still change centrally.

The functions work whether or not the codeless schema plugin is registered: typed
prims are defined by type name, API schemas are added by name, and attributes are
created with the exact value types and variability of ``schemas/schema.usda``.

Geometry, material and light helpers for building test stages are in
:mod:`uberbake.usd_io.shapes`. See docs/authoring.md for examples.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from uberbake.settings import PRESETS
from uberbake.usd_io import schema

__all__ = [
    "define_light_set",
    "add_lights_to_set",
    "set_light_direct",
    "define_door",
    "define_probe_volume",
    "set_lightmap_settings",
    "define_bake_settings",
    "ENCODINGS",
    "SH_ORDERS",
]

ENCODINGS = ("ahd", "sh")
SH_ORDERS = (1, 2)
_INT32 = (-(2**31), 2**31 - 1)

_V = Sdf.ValueTypeNames
_UNIFORM = Sdf.VariabilityUniform
_VARYING = Sdf.VariabilityVarying

# attribute name -> (value type, variability), mirroring schemas/schema.usda
_ATTRS = {
    schema.LIGHT_SET_DYNAMIC: (_V.Bool, _UNIFORM),
    schema.LIGHT_SET_DEFAULT_WEIGHT: (_V.Color3f, _VARYING),
    schema.LIGHT_SET_THRESHOLD: (_V.Float, _UNIFORM),
    schema.LIGHT_SET_MAX_DROPPED: (_V.Float, _UNIFORM),
    schema.LIGHT_DIRECT: (_V.Token, _UNIFORM),
    schema.DOOR_OPENING_MIN: (_V.Point3f, _VARYING),
    schema.DOOR_OPENING_MAX: (_V.Point3f, _VARYING),
    schema.DOOR_DEFAULT_OPENING: (_V.Float, _VARYING),
    schema.PROBE_KIND: (_V.Token, _UNIFORM),
    schema.PROBE_BOUNDS_MIN: (_V.Point3f, _VARYING),
    schema.PROBE_BOUNDS_MAX: (_V.Point3f, _VARYING),
    schema.PROBE_SPACING: (_V.Float, _UNIFORM),
    schema.PROBE_RESOLUTION: (_V.Int3, _UNIFORM),
    schema.PROBE_MIN_SPACING: (_V.Float, _UNIFORM),
    schema.PROBE_MAX_SPACING: (_V.Float, _UNIFORM),
    schema.LM_RECEIVE: (_V.Token, _UNIFORM),
    schema.LM_TEXEL_DENSITY_SCALE: (_V.Float, _UNIFORM),
    schema.LM_UV_PRIMVAR: (_V.Token, _UNIFORM),
    schema.LM_CASTS_SHADOWS: (_V.Bool, _UNIFORM),
    schema.SET_QUALITY: (_V.Token, _UNIFORM),
    schema.SET_SAMPLES: (_V.Int, _UNIFORM),
    schema.SET_MAX_BOUNCES: (_V.Int, _UNIFORM),
    schema.SET_SEED: (_V.Int, _UNIFORM),
    schema.SET_SH_ORDER: (_V.Int, _UNIFORM),
    schema.SET_TEXELS_PER_UNIT: (_V.Float, _UNIFORM),
    schema.SET_ENCODING: (_V.Token, _UNIFORM),
    schema.SET_OUTPUT_LAYER: (_V.Asset, _UNIFORM),
    schema.SET_IMAGE_DIR: (_V.String, _UNIFORM),
}

# Fallbacks the validation of dependent values needs (schema.usda has the same).
_FALLBACK_MIN_SPACING = 0.5
_FALLBACK_MAX_SPACING = 4.0


# --------------------------------------------------------------------------- checks

def _set(prim: Usd.Prim, name: str, value) -> Usd.Attribute:
    type_name, variability = _ATTRS[name]
    attr = prim.CreateAttribute(name, type_name, False, variability)
    attr.Set(value)
    return attr


def _check_prim_path(path, what: str = "path") -> Sdf.Path:
    p = Sdf.Path(str(path)) if not isinstance(path, Sdf.Path) else path
    if p.isEmpty or not p.IsAbsolutePath() or not p.IsPrimPath():
        raise ValueError(f"{what} must be an absolute prim path, got {str(path)!r}")
    return p


def _check_stage(stage) -> None:
    if not isinstance(stage, Usd.Stage):
        raise ValueError(f"stage must be a Usd.Stage, got {type(stage).__name__}")


def _check_prim(prim, what: str = "prim") -> Usd.Prim:
    if not isinstance(prim, Usd.Prim) or not prim.IsValid():
        raise ValueError(f"{what} must be a valid Usd.Prim, got {prim!r}")
    if prim.IsInstanceProxy():
        raise ValueError(f"{what} {prim.GetPath()} is an instance proxy and cannot be edited; "
                         "author on the prototype's source asset or break the instance")
    return prim


def _targets(items, what: str) -> list[Sdf.Path]:
    if isinstance(items, (str, Sdf.Path, Usd.Prim)):
        items = (items,)
    out = []
    for item in items:
        if isinstance(item, Usd.Prim):
            if not item.IsValid():
                raise ValueError(f"{what}: invalid prim {item!r}")
            out.append(item.GetPath())
        elif hasattr(item, "GetPrim") and not isinstance(item, (str, Sdf.Path)):
            out.append(item.GetPrim().GetPath())        # schema objects (UsdLux.SphereLight...)
        else:
            out.append(_check_prim_path(item, what))
    return out


def _check_bool(value, what: str) -> bool:
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return bool(value)
    raise ValueError(f"{what} must be a bool, got {value!r}")


def _check_int(value, what: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) and not hasattr(value, "__index__"):
        raise ValueError(f"{what} must be an int, got {value!r}")
    v = int(value)
    lo = _INT32[0] if lo is None else lo
    hi = _INT32[1] if hi is None else hi
    if not lo <= v <= hi:
        raise ValueError(f"{what} must be in [{lo}, {hi}], got {v}")
    return v


def _check_float(value, what: str, *, lo: float | None = None, lo_open: bool = False,
                 hi: float | None = None) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{what} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{what} must be <= {hi}, got {v}")
    return v


def _check_vec3(value, what: str) -> tuple[float, float, float]:
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{what} must be 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ValueError(f"{what} must be 3 numbers, got {len(items)}")
    return tuple(_check_float(x, f"{what}[{i}]") for i, x in enumerate(items))


def _check_box(lo, hi, what: str) -> tuple[Gf.Vec3f, Gf.Vec3f]:
    a = _check_vec3(lo, f"{what} min")
    b = _check_vec3(hi, f"{what} max")
    if not all(x < y for x, y in zip(a, b)):
        raise ValueError(f"{what}: every component of the min corner must be < the max corner's, "
                         f"got min {a}, max {b}")
    return Gf.Vec3f(*a), Gf.Vec3f(*b)


def _check_token(value, allowed: Sequence[str], what: str) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{what} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def _define(stage, path, type_name: str) -> Usd.Prim:
    _check_stage(stage)
    p = _check_prim_path(path)
    prim = stage.DefinePrim(p, type_name)
    if not prim.IsValid():
        raise ValueError(f"could not define {type_name} at {p}")
    return prim


def _apply(prim: Usd.Prim, api: str) -> None:
    if api not in prim.GetAppliedSchemas():
        prim.AddAppliedSchema(api)


# --------------------------------------------------------------------------- light sets

def define_light_set(stage: Usd.Stage, path, lights: Iterable = (), *, dynamic: bool = True,
                     default_weight=None, receiver_threshold: float | None = None,
                     max_dropped_energy: float | None = None,
                     expression: str | None = None) -> Usd.Prim:
    """Define an ``UberLightSet`` whose members are the collection ``collection:lights``.

    lights : prims, schema objects or absolute paths of UsdLux lights (or prims above
        them: the collection expands to descendants) added to ``collection:lights:includes``.
    dynamic : bool, authored always. True = switchable at run time; False = folded into
        the base bake with ``default_weight``.
    default_weight : float (grey) or 3 floats >= 0; None = fallback (1, 1, 1).
    receiver_threshold : relative threshold >= 0; None = fallback 0.001.
    max_dropped_energy : float in [0, 1]; None = fallback 0.01.
    expression : a USD path expression (e.g. ``"/World/Room1/Lights/*"``) authored as
        ``collection:lights:membershipExpression``. USD uses it only while the
        collection has no includes/excludes, so give either ``lights`` or ``expression``.
    """
    paths = _targets(lights, "lights")
    dyn = _check_bool(dynamic, "dynamic")
    weight = None
    if default_weight is not None:
        if isinstance(default_weight, (int, float)) and not isinstance(default_weight, bool):
            w = _check_float(default_weight, "default_weight", lo=0.0)
            weight = (w, w, w)
        else:
            weight = _check_vec3(default_weight, "default_weight")
            if min(weight) < 0:
                raise ValueError(f"default_weight components must be >= 0, got {weight}")
    thr = None if receiver_threshold is None else _check_float(
        receiver_threshold, "receiver_threshold", lo=0.0)
    drop = None if max_dropped_energy is None else _check_float(
        max_dropped_energy, "max_dropped_energy", lo=0.0, hi=1.0)
    expr = None
    if expression is not None:
        if paths:
            raise ValueError("give lights or expression, not both (USD ignores the expression "
                             "while the collection has includes)")
        expr = Sdf.PathExpression(str(expression))
        if expr.IsEmpty():
            raise ValueError(f"expression {expression!r} is not a valid path expression")

    prim = _define(stage, path, schema.LIGHT_SET)
    coll = Usd.CollectionAPI.Apply(prim, schema.LIGHT_SET_COLLECTION)
    _set(prim, schema.LIGHT_SET_DYNAMIC, dyn)
    if weight is not None:
        _set(prim, schema.LIGHT_SET_DEFAULT_WEIGHT, Gf.Vec3f(*weight))
    if thr is not None:
        _set(prim, schema.LIGHT_SET_THRESHOLD, thr)
    if drop is not None:
        _set(prim, schema.LIGHT_SET_MAX_DROPPED, drop)
    if paths:
        rel = coll.CreateIncludesRel()
        for p in paths:
            rel.AddTarget(p)
    if expr is not None:
        coll.CreateMembershipExpressionAttr(expr)
    return prim


def add_lights_to_set(set_prim: Usd.Prim, lights: Iterable) -> None:
    """Append lights (prims, schema objects or paths) to a light set's includes."""
    _check_prim(set_prim, "set_prim")
    paths = _targets(lights, "lights")
    coll = Usd.CollectionAPI(set_prim, schema.LIGHT_SET_COLLECTION)
    expr_attr = coll.GetMembershipExpressionAttr()
    if paths and expr_attr and expr_attr.HasAuthoredValue():
        raise ValueError(f"{set_prim.GetPath()} uses a membershipExpression; extend the "
                         "expression instead of adding includes (USD would ignore it)")
    rel = coll.CreateIncludesRel()
    for p in paths:
        rel.AddTarget(p)


def set_light_direct(light_prim: Usd.Prim, mode: str) -> None:
    """Apply ``UberLightAPI`` and author ``uberbake:direct``.

    mode : 'baked' (direct and indirect light are baked) or 'runtime' (only its
        bounces are baked; the game computes its direct light).
    The prim must be a UsdLux light or a gprim (an emissive surface).
    """
    _check_prim(light_prim, "light_prim")
    _check_token(mode, (schema.DIRECT_BAKED, schema.DIRECT_RUNTIME), "mode")
    if not (light_prim.HasAPI(UsdLux.LightAPI) or light_prim.IsA(UsdGeom.Gprim)):
        raise ValueError(f"{light_prim.GetPath()} is neither a UsdLux light nor a gprim")
    _apply(light_prim, schema.LIGHT_API)
    _set(light_prim, schema.LIGHT_DIRECT, mode)


# --------------------------------------------------------------------------- doors

def define_door(stage: Usd.Stage, path, leaf, opening_min, opening_max, *,
                default_opening: float | None = None,
                receiver_threshold: float | None = None) -> Usd.Prim:
    """Define an ``UberDoor`` (Xformable) with its leaf and opening box.

    leaf : one or more prims/paths of the moving geometry (at least one).
    opening_min, opening_max : 3 floats each, the opening box in the door prim's local
        space (min < max on every axis).
    default_opening : initial opening in [0, 1]; None = fallback 0 (closed).
    receiver_threshold : relative threshold >= 0; None = fallback 0.001.
    Place the door with the usual xformOps on the returned prim.
    """
    leaf_paths = _targets(leaf, "leaf")
    if not leaf_paths:
        raise ValueError("leaf needs at least one target (the door's moving geometry)")
    lo, hi = _check_box(opening_min, opening_max, "opening")
    opening = None if default_opening is None else _check_float(
        default_opening, "default_opening", lo=0.0, hi=1.0)
    thr = None if receiver_threshold is None else _check_float(
        receiver_threshold, "receiver_threshold", lo=0.0)

    prim = _define(stage, path, schema.DOOR)
    rel = prim.CreateRelationship(schema.DOOR_LEAF, False)
    rel.SetTargets(leaf_paths)
    _set(prim, schema.DOOR_OPENING_MIN, lo)
    _set(prim, schema.DOOR_OPENING_MAX, hi)
    if opening is not None:
        _set(prim, schema.DOOR_DEFAULT_OPENING, opening)
    if thr is not None:
        _set(prim, schema.DOOR_THRESHOLD, thr)
    return prim


# --------------------------------------------------------------------------- probes

def define_probe_volume(stage: Usd.Stage, path, kind: str = schema.PROBE_LOCAL, *,
                        bounds_min=None, bounds_max=None, targets: Iterable = (),
                        spacing: float | None = None, resolution=None,
                        min_spacing: float | None = None,
                        max_spacing: float | None = None) -> Usd.Prim:
    """Define an ``UberProbeVolume`` (Xformable); ``kind`` is authored always.

    kind : 'local' (regular local light grid) or 'global' (tetrahedral global grid).
    bounds_min, bounds_max : both or neither; 3 floats, local space, min < max.
        A local volume needs bounds or ``targets``; a global one without bounds
        covers the whole stage.
    targets : (local only) prims/paths the grid serves (their receive = localGrid).
    spacing : (local only) probe spacing > 0, stage units.
    resolution : (local only) 3 ints, each 0 (use spacing) or >= 2.
    min_spacing, max_spacing : (global only) > 0, max >= min (unauthored ones take
        the fallbacks 0.5 / 4 in that comparison).
    """
    _check_token(kind, (schema.PROBE_LOCAL, schema.PROBE_GLOBAL), "kind")
    if (bounds_min is None) != (bounds_max is None):
        raise ValueError("give both bounds_min and bounds_max, or neither")
    box = None if bounds_min is None else _check_box(bounds_min, bounds_max, "bounds")
    tgt = _targets(targets, "targets")
    local = kind == schema.PROBE_LOCAL
    if local:
        if min_spacing is not None or max_spacing is not None:
            raise ValueError("min_spacing/max_spacing apply to kind='global' only")
        if not tgt and box is None:
            raise ValueError("a local probe volume needs targets or bounds_min/bounds_max")
    else:
        if tgt:
            raise ValueError("targets apply to kind='local' only")
        if spacing is not None or resolution is not None:
            raise ValueError("spacing/resolution apply to kind='local' only")
    sp = None if spacing is None else _check_float(spacing, "spacing", lo=0.0, lo_open=True)
    res = None
    if resolution is not None:
        try:
            items = list(resolution)
        except TypeError:
            raise ValueError(f"resolution must be 3 ints, got {resolution!r}") from None
        if len(items) != 3:
            raise ValueError(f"resolution must be 3 ints, got {len(items)}")
        res = tuple(_check_int(r, f"resolution[{i}]", lo=0) for i, r in enumerate(items))
        if any(r == 1 for r in res):
            raise ValueError(f"resolution components must be 0 (use spacing) or >= 2, got {res}")
    mn = None if min_spacing is None else _check_float(min_spacing, "min_spacing", lo=0.0,
                                                       lo_open=True)
    mx = None if max_spacing is None else _check_float(max_spacing, "max_spacing", lo=0.0,
                                                       lo_open=True)
    eff_min = _FALLBACK_MIN_SPACING if mn is None else mn
    eff_max = _FALLBACK_MAX_SPACING if mx is None else mx
    if eff_max < eff_min:
        raise ValueError(f"max_spacing ({eff_max}) must be >= min_spacing ({eff_min})")

    prim = _define(stage, path, schema.PROBE_VOLUME)
    _set(prim, schema.PROBE_KIND, kind)
    if box is not None:
        _set(prim, schema.PROBE_BOUNDS_MIN, box[0])
        _set(prim, schema.PROBE_BOUNDS_MAX, box[1])
    if tgt:
        prim.CreateRelationship(schema.PROBE_TARGETS, False).SetTargets(tgt)
    if sp is not None:
        _set(prim, schema.PROBE_SPACING, sp)
    if res is not None:
        _set(prim, schema.PROBE_RESOLUTION, Gf.Vec3i(*res))
    if mn is not None:
        _set(prim, schema.PROBE_MIN_SPACING, mn)
    if mx is not None:
        _set(prim, schema.PROBE_MAX_SPACING, mx)
    return prim


# --------------------------------------------------------------------------- lightmaps

def set_lightmap_settings(prim: Usd.Prim, *, receive: str | None = None,
                          texel_density_scale: float | None = None,
                          lightmap_uv: str | None = None,
                          casts_shadows: bool | None = None) -> None:
    """Apply ``UberLightmapAPI`` to a gprim and author the options given.

    receive : 'lightmap' | 'localGrid' | 'globalGrid' | 'none'.
    texel_density_scale : float > 0 (multiplies the bake's texel density).
    lightmap_uv : primvar name (an identifier, without "primvars:").
    casts_shadows : bool.
    The prim must be a gprim and not an instance proxy (author on the asset instead).
    """
    _check_prim(prim, "prim")
    if not prim.IsA(UsdGeom.Gprim):
        raise ValueError(f"{prim.GetPath()} is not a gprim (type {prim.GetTypeName()!r}); "
                         "UberLightmapAPI applies to gprims only")
    if receive is not None:
        _check_token(receive, schema.RECEIVE_MODES, "receive")
    tds = None if texel_density_scale is None else _check_float(
        texel_density_scale, "texel_density_scale", lo=0.0, lo_open=True)
    if lightmap_uv is not None and (not isinstance(lightmap_uv, str)
                                    or not Sdf.Path.IsValidNamespacedIdentifier(lightmap_uv)):
        raise ValueError(f"lightmap_uv must be a primvar name (identifier), got {lightmap_uv!r}")
    shadows = None if casts_shadows is None else _check_bool(casts_shadows, "casts_shadows")

    _apply(prim, schema.LIGHTMAP_API)
    if receive is not None:
        _set(prim, schema.LM_RECEIVE, receive)
    if tds is not None:
        _set(prim, schema.LM_TEXEL_DENSITY_SCALE, tds)
    if lightmap_uv is not None:
        _set(prim, schema.LM_UV_PRIMVAR, lightmap_uv)
    if shadows is not None:
        _set(prim, schema.LM_CASTS_SHADOWS, shadows)


# --------------------------------------------------------------------------- settings

def define_bake_settings(stage: Usd.Stage, path="/UberBakeSettings", *,
                         quality: str | None = None, samples: int | None = None,
                         max_bounces: int | None = None, seed: int | None = None,
                         sh_order: int | None = None, texels_per_unit: float | None = None,
                         encoding: str | None = None, output_layer: str | None = None,
                         image_dir: str | None = None) -> Usd.Prim:
    """Define an ``UberBakeSettings`` prim with the options given.

    quality : 'draft' | 'medium' | 'high' | 'ultra'.
    samples : gather rays per receiver, int >= 0 (0 = preset).
    max_bounces : int >= -1 (-1 = preset, 0 = direct only).
    seed : 32-bit int.
    sh_order : 1 or 2.
    texels_per_unit : texels per metre, float >= 0 (0 = preset).
    encoding : 'ahd' | 'sh'.
    output_layer : asset path of the bake layer, relative to the authoring layer.
    image_dir : folder for EXRs relative to the bake layer (non-empty, relative).
    """
    if quality is not None:
        _check_token(quality, tuple(PRESETS), "quality")
    smp = None if samples is None else _check_int(samples, "samples", lo=0)
    mb = None if max_bounces is None else _check_int(max_bounces, "max_bounces", lo=-1)
    sd = None if seed is None else _check_int(seed, "seed")
    sh = None
    if sh_order is not None:
        sh = _check_int(sh_order, "sh_order")
        if sh not in SH_ORDERS:
            raise ValueError(f"sh_order must be 1 or 2, got {sh}")
    tpu = None if texels_per_unit is None else _check_float(texels_per_unit, "texels_per_unit",
                                                            lo=0.0)
    if encoding is not None:
        _check_token(encoding, ENCODINGS, "encoding")
    if output_layer is not None and not isinstance(output_layer, str):
        raise ValueError(f"output_layer must be a string path, got {output_layer!r}")
    if image_dir is not None:
        if not isinstance(image_dir, str) or not image_dir.strip():
            raise ValueError(f"image_dir must be a non-empty string, got {image_dir!r}")
        if image_dir.startswith("/") or ":" in image_dir:
            raise ValueError(f"image_dir must be relative to the bake layer, got {image_dir!r}")

    prim = _define(stage, path, schema.BAKE_SETTINGS)
    if quality is not None:
        _set(prim, schema.SET_QUALITY, quality)
    if smp is not None:
        _set(prim, schema.SET_SAMPLES, smp)
    if mb is not None:
        _set(prim, schema.SET_MAX_BOUNCES, mb)
    if sd is not None:
        _set(prim, schema.SET_SEED, sd)
    if sh is not None:
        _set(prim, schema.SET_SH_ORDER, sh)
    if tpu is not None:
        _set(prim, schema.SET_TEXELS_PER_UNIT, tpu)
    if encoding is not None:
        _set(prim, schema.SET_ENCODING, encoding)
    if output_layer is not None:
        _set(prim, schema.SET_OUTPUT_LAYER, Sdf.AssetPath(output_layer))
    if image_dir is not None:
        _set(prim, schema.SET_IMAGE_DIR, image_dir)
    return prim
