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
    probes: object = None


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
    pages = []
    for p in page_paths:
        try:
            pages.append(read_exr(p)[0])
        except (OSError, ValueError) as e:
            raise StageOpenError(f"cannot read lightmap page {p}: {e}", file=bake_path,
                                 prim="/UberBakeResult") from None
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
    from uberbake.usd_io.probes_io import read_probes

    probes = read_probes(bake_path)
    return BakeData(bake_path=bake_path, stage_path=stage_path, info=info, scene=scene, encoding=encoding,
                    pages=pages, tri_page=tri_page, tri_uv_px=tri_uv, sets=sets, probes=probes)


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
            threshold_used=float(get(child, "thresholdUsed")), dropped_fraction=float(get(child, "droppedEnergy")),
            probes=_read_probe_values(child, get, path)))
    contributions.sort(key=lambda c: c.path)
    return SetsData(base_sh=base, page=get(root, "texels:page", np.int32), x=get(root, "texels:x", np.int32),
                    y=get(root, "texels:y", np.int32), valid=get(root, "texels:valid", np.int32).astype(bool),
                    normal=get(root, "texels:normal", np.float32).reshape(-1, 3), contributions=contributions)


def _read_probe_values(spec, get, path):
    """A set's stored probe values (``uberbake:llg:*`` / ``glg:*`` on its prim), or None."""
    from uberbake.bake.probe_sets import GLG_CHANNELS, LLG_CHANNELS, ProbeSetValues
    from uberbake.usd_io import schema as S

    if spec.attributes.get(S.NS + "llg:receivers") is None:
        return None
    lr, lv = get(spec, "llg:receivers", np.int64), get(spec, "llg:values", np.float32)
    gr, gv = get(spec, "glg:receivers", np.int64), get(spec, "glg:values", np.float32)
    if lv.size != lr.size * LLG_CHANNELS or gv.size != gr.size * GLG_CHANNELS:
        raise StageOpenError("probe values of a light set do not match its probe receivers", file=path,
                             prim=str(spec.path))
    return ProbeSetValues.from_values(lr, lv, gr, gv, threshold_used=float(get(spec, "probes:thresholdUsed")),
                                      dropped_fraction=float(get(spec, "probes:droppedEnergy")))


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


# ------------------------------------------------------------------ stored combinations (runtime)

@dataclass(frozen=True)
class StoredSet:
    """One dynamic set or door of a light-set layer, in *set-id* order (``/LightSets/Set_<id>``).

    index : its set id in the combination tables; path, name : the source prim's path and name;
    kind : 'lightSet' | 'door'; default_weight : (3,) float64; receivers : (k,) int64 texels.
    """

    index: int
    path: str
    name: str
    kind: str
    default_weight: np.ndarray
    receivers: np.ndarray


@dataclass(frozen=True)
class StoredCombinations:
    """The run-time tables of a light-set layer, exactly as the bake wrote them.

    combos : uberbake.bake.combinations.Combinations rebuilt from ``/LightSets/Combinations``
        (no re-clustering); packed : (combos.n_value_rows, channels) float32 in ``pack_values``
        layout; sets : list of StoredSet by set id; base : (n, channels) float32 base SH;
        channels : floats per texel (3 x SH coefficients).
    """

    path: str
    combos: object
    packed: np.ndarray
    sets: list
    base: np.ndarray
    channels: int


def sets_layer_path(bake_data: BakeData) -> str | None:
    """Absolute path of a bake's light-set layer (``OUT_sets.usdc``), None when it has no sets."""
    name = bake_data.info.get("sets") if bake_data.info else None
    if not name:
        return None
    return os.path.join(os.path.dirname(os.path.abspath(bake_data.bake_path)), name)


def read_combinations(path: str) -> StoredCombinations:
    """Read the combination tables of a light-set layer written by ``write._write_sets``.

    Rebuilds ``Combinations(sets, receivers, offsets, n_receivers, n_sets, combination_of)``
    from ``uberbake:sets`` + ``setOffsets``, ``receivers``, ``offsets`` and checks that the
    tables are consistent (offsets, set ids in range and ascending, every affected receiver in
    one combination, ``values`` of ``n_value_rows x channels`` floats, each set's receivers
    equal to the union of its combinations' runs). Raises StageOpenError otherwise.
    """
    from pxr import Sdf

    from uberbake.usd_io import schema as S

    layer = Sdf.Layer.Find(path)
    if layer is not None:
        layer.Reload(force=True)
    else:
        layer = Sdf.Layer.FindOrOpen(path) if os.path.exists(path) else None
    if layer is None:
        raise StageOpenError("cannot open the light-set layer of this bake", file=path)
    root = layer.GetPrimAtPath("/LightSets")
    cs = layer.GetPrimAtPath("/LightSets/Combinations")
    if root is None or cs is None:
        raise StageOpenError("light-set layer lacks /LightSets/Combinations", file=path)

    def get(spec, name, dtype=None):
        a = spec.attributes.get(S.NS + name)
        if a is None:
            raise StageOpenError(f"light-set layer lacks {S.NS + name}", file=path, prim=str(spec.path))
        v = a.default
        return np.asarray(v, dtype) if dtype is not None else v

    def bad(msg):
        return StageOpenError(f"inconsistent combination tables: {msg}", file=path, prim=str(cs.path))

    nch = int(get(root, "channels"))
    base = get(root, "base:sh", np.float32)
    if nch <= 0 or base.size % nch:
        raise bad(f"base:sh has {base.size} floats, not a multiple of {nch} channels")
    base = base.reshape(-1, nch)
    sets = _stored_sets(root, get, bad)
    return _check_tables(path, cs, get, bad, base, sets, nch)


def _stored_sets(root, get, bad, receivers_attr: str = "receivers") -> list:
    """StoredSet list by set id from ``/LightSets/Set_<id>``; receivers from ``receivers_attr``
    (a set without that attribute, e.g. no probe values, has none)."""
    from uberbake.usd_io import schema as S

    sets = []
    for child in root.nameChildren:
        if child.name == "Combinations":
            continue
        if not child.name.startswith("Set_") or not child.name[4:].isdigit():
            raise bad(f"unexpected prim {child.path}")
        sets.append(StoredSet(
            index=int(child.name[4:]), path=str(get(child, "source")), name=str(get(child, "name")),
            kind=str(get(child, "kind")),
            default_weight=np.asarray(get(child, "defaultWeight"), np.float64).reshape(-1)[:3] * np.ones(3),
            receivers=(get(child, receivers_attr, np.int64) if receivers_attr == "receivers"
                       or child.attributes.get(S.NS + receivers_attr) is not None
                       else np.zeros(0, np.int64))))
    sets.sort(key=lambda s: s.index)
    if [s.index for s in sets] != list(range(len(sets))):
        raise bad(f"set ids {[s.index for s in sets]} are not 0..{len(sets) - 1}")
    return sets


def _check_tables(path, cs, get, bad, base, sets, nch) -> StoredCombinations:
    """Rebuild and check one receiver family's combination tables on prim spec ``cs``."""
    from uberbake.bake.combinations import Combinations

    n = base.shape[0]
    n_sets = len(sets)
    flat = get(cs, "sets", np.int64)
    set_off = get(cs, "setOffsets", np.int64)
    receivers = get(cs, "receivers", np.int64)
    offsets = get(cs, "offsets", np.int64)
    values = get(cs, "values", np.float32)
    n_comb = offsets.size - 1
    if n_comb < 0 or set_off.size != n_comb + 1 or offsets[0] != 0 or offsets[-1] != receivers.size \
            or set_off[0] != 0 or set_off[-1] != flat.size:
        raise bad("offset tables do not match their arrays")
    if np.any(np.diff(offsets) <= 0) or np.any(np.diff(set_off) <= 0):
        raise bad("empty combination or combination without sets")
    if flat.size and (flat.min() < 0 or flat.max() >= n_sets):
        raise bad("set id out of range")
    if receivers.size and (receivers.min() < 0 or receivers.max() >= n):
        raise bad("receiver index out of range")
    combination_of = np.full(n, -1, np.int32)
    comb_of_entry = np.repeat(np.arange(n_comb, dtype=np.int32), np.diff(offsets))
    combination_of[receivers] = comb_of_entry
    if np.unique(receivers).size != receivers.size:
        raise bad("a receiver is in two combinations")
    flat_l = flat.tolist()
    combo_sets = [tuple(flat_l[set_off[c]:set_off[c + 1]]) for c in range(n_comb)]
    if any(list(t) != sorted(set(t)) for t in combo_sets):
        raise bad("set ids of a combination are not ascending and unique")
    combos = Combinations(combo_sets, receivers.astype(np.int32), offsets.astype(np.int64), n, n_sets,
                          combination_of)
    if values.size != combos.n_value_rows * nch:
        raise bad(f"values has {values.size} floats, expected {combos.n_value_rows} rows x {nch}")
    # each set's receivers are exactly the union of the runs of the combinations holding it
    counts = np.diff(offsets)
    members = np.repeat(np.arange(n_comb), np.diff(set_off))
    for s in sets:
        cmb = members[flat == s.index]
        got = np.sort(np.concatenate([receivers[offsets[c]:offsets[c] + counts[c]] for c in cmb])) \
            if cmb.size else np.zeros(0, np.int64)
        if not np.array_equal(got, np.sort(s.receivers)):
            raise bad(f"set {s.index} ({s.path}) lists receivers its combinations do not hold")
    return StoredCombinations(path=path, combos=combos, packed=values.reshape(-1, nch), sets=sets, base=base,
                              channels=nch)


def read_probe_combinations(path: str, family: str) -> StoredCombinations | None:
    """The probe receivers' tables of a light-set layer: ``family`` 'llg' or 'glg'.

    ``/ProbeSets/LLG`` (48 channels per probe: SH then gradients) or ``/ProbeSets/GLG``
    (12: SH), checked as `read_combinations` checks the texels' tables; each StoredSet's
    receivers are its ``uberbake:<family>:receivers``. None when the layer stores no
    probe contributions (a bake without probes).
    """
    from pxr import Sdf

    from uberbake.usd_io import schema as S

    if family not in ("llg", "glg"):
        raise ValueError(f"family must be 'llg' or 'glg', got {family!r}")
    layer = Sdf.Layer.Find(path)
    if layer is not None:
        layer.Reload(force=True)
    else:
        layer = Sdf.Layer.FindOrOpen(path) if os.path.exists(path) else None
    if layer is None:
        raise StageOpenError("cannot open the light-set layer of this bake", file=path)
    root = layer.GetPrimAtPath("/LightSets")
    cs = layer.GetPrimAtPath("/ProbeSets/" + family.upper())
    if root is None or cs is None:
        return None

    def get(spec, name, dtype=None):
        a = spec.attributes.get(S.NS + name)
        if a is None:
            raise StageOpenError(f"light-set layer lacks {S.NS + name}", file=path, prim=str(spec.path))
        v = a.default
        return np.asarray(v, dtype) if dtype is not None else v

    def bad(msg):
        return StageOpenError(f"inconsistent probe combination tables: {msg}", file=path, prim=str(cs.path))

    nch = int(get(cs, "channels"))
    base = get(cs, "base", np.float32)
    if nch <= 0 or base.size % nch:
        raise bad(f"base has {base.size} floats, not a multiple of {nch} channels")
    sets = _stored_sets(root, get, bad, receivers_attr=family + ":receivers")
    return _check_tables(path, cs, get, bad, base.reshape(-1, nch), sets, nch)
