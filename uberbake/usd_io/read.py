"""Composed USD stage -> ``uberbake.scene.BakeScene`` (the USD boundary). See docs/reader.md.

``open_stage`` opens a stage (payloads, population mask) and turns every failure into a
``StageOpenError`` naming the file. ``read_stage`` walks the composed stage once and reduces it
to frozen numpy arrays: world-space triangles of every visible renderable mesh (instance
prototypes read once), UsdPreviewSurface materials, UsdLux lights with their emitted radiance
(docs/radiometry.md), light linking masks, and the UberBake schema prims. Mesh work is
vectorised per batch of meshes: there is no Python loop per face, corner or triangle (docs/reader.md,
"How meshes are read").
"""
from __future__ import annotations

import gc
import hashlib
import math
import os

import numpy as np

from uberbake import errors
from uberbake import scene as sc
from uberbake import threads as _threads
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


def _instance_bounds(mesh, instances) -> tuple[np.ndarray, np.ndarray]:
    """World AABB of the used points of ``mesh`` (MeshData) under the given instances."""
    used = np.zeros(len(mesh.points), dtype=bool)
    used[np.asarray(mesh.triangles).reshape(-1)] = True
    A = np.asarray(mesh.instances)[list(instances)]
    Wp = np.matmul(np.asarray(mesh.points)[used][None], A[:, :3, :3]) + A[:, None, 3, :3]
    w = Wp.reshape(-1, 3)
    return w.min(0), w.max(0)


def _reroot(path: str, old_root: str, new_root: str) -> str:
    if path == old_root:
        return new_root
    return new_root + path[len(old_root):] if path.startswith(old_root + "/") else path


def _sanitize(x, lo=None, hi=None):
    a = np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if lo is not None or hi is not None:
        a = np.clip(a, lo, hi)
    return a


# Meshes are batched until their face vertices reach this many (then the batch is read).
BATCH_FACE_VERTICES = 1 << 22
_LM_NAMES = (schema.LM_RECEIVE, schema.LM_TEXEL_DENSITY_SCALE, schema.LM_UV_PRIMVAR, schema.LM_CASTS_SHADOWS)
_LM_SET = frozenset(_LM_NAMES)
_LM_DEFAULT = (str(FALLBACKS[schema.LM_RECEIVE]), float(FALLBACKS[schema.LM_TEXEL_DENSITY_SCALE]),
               str(FALLBACKS[schema.LM_UV_PRIMVAR] or schema.DEFAULT_LIGHTMAP_UV),
               bool(FALLBACKS[schema.LM_CASTS_SHADOWS]))
_INTERP_CLASS = {"vertex": 0, "varying": 0, "faceVarying": 1, "uniform": 2, "constant": 3}
_EMPTY_PTS = np.zeros((0, 3))
_EMPTY_INT = np.zeros(0, dtype=np.int64)
_EMPTY_N = np.zeros((0, 3), dtype=np.float32)
_EMPTY_N3 = np.zeros((0, 3, 3), dtype=np.float32)
_UV_ARRAYS: tuple = ()        # Vt.Vec2fArray, Vec2dArray, Vec2hArray (set on first use; pxr is imported lazily)


def _offsets(n: np.ndarray) -> np.ndarray:
    """(m,) counts -> (m + 1,) int64 start offsets (last = total)."""
    out = np.zeros(len(n) + 1, dtype=np.int64)
    np.cumsum(n, out=out[1:])
    return out


class _Stats:
    """Per-mesh results of ``read_kernels.mesh_stats`` (see there): bad, lo, hi, ntri, uniform,
    nv (M,) arrays and big (the largest face vertex count)."""

    __slots__ = ("bad", "lo", "hi", "ntri", "uniform", "nv", "big")


# A batch's kernels run in pieces of whole meshes on the worker threads (``uberbake.threads``)
# when it is large enough: each piece has about the same work (points + face vertices, or
# triangles), at least PIECE_MIN units, at most 4 per thread. Every piece writes only its own
# meshes' rows, so the result does not depend on the pieces or the thread count (tested).
PIECE_MIN = 1 << 16


def _pieces(work: np.ndarray, threads: int) -> list[tuple[int, int]]:
    """Contiguous ranges (lo, hi) covering ``len(work)`` items, of about equal summed ``work``."""
    n = len(work)
    total = int(work.sum()) if n else 0
    k = min(4 * threads, total // PIECE_MIN, n) if threads > 1 else 1
    if k <= 1:
        return [(0, n)]
    cuts = np.searchsorted(np.cumsum(work), total * np.arange(1, k) / k, side="left") + 1
    bounds = [0] + [int(c) for c in np.unique(cuts) if 0 < c < n] + [n]
    return list(zip(bounds[:-1], bounds[1:]))


def _run_pieces(fn, pieces, threads: int) -> list:
    """[fn(lo, hi) for each piece], on the worker threads when there is more than one piece."""
    if len(pieces) == 1:
        return [fn(*pieces[0])]
    return list(_threads.ordered_map(lambda p: fn(*p), pieces, threads))


def _mesh_stats(P, counts, idx, hole, poff, foff, coff) -> _Stats:
    from uberbake.usd_io import read_kernels as rk

    M = len(poff) - 1
    s = _Stats()
    s.bad, s.uniform = np.empty(M, dtype=bool), np.empty(M, dtype=bool)
    s.lo, s.hi = np.empty((M, 3)), np.empty((M, 3))
    s.ntri, s.nv = np.empty(M, dtype=np.int64), np.empty(M, dtype=np.int64)
    threads = _threads.work_threads()
    pieces = _pieces(np.diff(poff) + np.diff(coff), threads)
    s.big = max(_run_pieces(lambda lo, hi: rk.mesh_stats(P, counts, idx, hole, poff, foff, coff, s.bad, s.lo, s.hi,
                                                         s.ntri, s.uniform, s.nv, lo, hi), pieces, threads))
    return s


def _concat_geometry(jobs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The batch's points (p, 3) float64, faceVertexCounts (F,) int64 and faceVertexIndices
    (C,) int32 (per-mesh local ids), concatenated in mesh order."""
    if len(jobs) == 1:
        j0 = jobs[0]
        return (np.ascontiguousarray(j0.pts, dtype=np.float64), np.ascontiguousarray(j0.cnt, dtype=np.int64),
                np.ascontiguousarray(j0.idx, dtype=np.int32))
    return (np.concatenate([j.pts for j in jobs], dtype=np.float64, casting="unsafe"),
            np.concatenate([j.cnt for j in jobs], dtype=np.int64, casting="unsafe"),
            np.concatenate([j.idx for j in jobs], dtype=np.int32, casting="unsafe"))


def _size_ok(n: int, interp: str, n_points: int, n_corners: int, n_faces: int) -> bool:
    """Whether a primvar of ``n`` values with ``interp`` fits the mesh (as documented)."""
    if interp in ("vertex", "varying"):
        return n == n_points
    if interp == "faceVarying":
        return n == n_corners
    if interp == "uniform":
        return n == n_faces
    if interp == "constant":
        return n >= 1
    return False


def _handedness_groups(base: dict, placements) -> list[dict]:
    """Split a mesh with several placements by the sign of det(world_from_object): a group with
    det < 0 gets corners 1 and 2 swapped (triangles, face-vertex ids, normals, UVs together)."""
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
            d["uv_sets"] = {n: u[:, sw] for n, u in base["uv_sets"].items()}
        d["instances"] = mats[sel]
        d["instance_paths"] = tuple(placements[i][1] for i in sel)
        groups.append(d)
    return groups


# primvars that are never UV sets (their types are fixed by UsdGeom): not read as candidates
_NOT_UV = frozenset(("primvars:normals", "primvars:displayColor", "primvars:displayOpacity"))


class _Props:
    """What one list of authored property names (``GetAuthoredPropertyNames``, in USD's order)
    says about a prim. The walk makes one per distinct list and shares it between the prims
    that author the same properties (the meshes one tool exported do), so the per-mesh reader
    tests flags instead of names.

    uv : the ``primvars:*`` names that may be UV sets, in property order (``_NOT_UV`` and the
    ``:indices`` names left out), each as (name, name without ``primvars:``, whether its
    ``:indices`` is authored).
    lm_default : none of the lightmap settings is authored (``_LM_DEFAULT`` applies).
    binding : some name starts with ``material:binding`` (the walk's ``any_binding``).
    light_link, shadow_link : some ``collection:lightLink`` / ``collection:shadowLink`` property
    is authored (else a light's link collection includes everything, UsdLux's fallback).
    """

    __slots__ = ("visibility", "purpose", "binding", "points", "counts", "indices", "holes", "orientation",
                 "subdiv", "pv_normals", "normals", "display_color", "uv", "lm_default", "light_link",
                 "shadow_link")

    def __init__(self, names):
        have = frozenset(names)
        self.visibility, self.purpose = "visibility" in have, "purpose" in have
        self.binding = any(n.startswith("material:binding") for n in names)
        self.points, self.counts, self.indices = "points" in have, "faceVertexCounts" in have, \
            "faceVertexIndices" in have
        self.holes, self.orientation, self.subdiv = ("holeIndices" in have, "orientation" in have,
                                                     "subdivisionScheme" in have)
        self.pv_normals, self.normals = "primvars:normals" in have, "normals" in have
        self.display_color = "primvars:displayColor" in have
        self.uv = tuple((n, n[9:], n + ":indices" in have) for n in names
                        if n.startswith("primvars:") and not n.endswith(":indices") and n not in _NOT_UV)
        self.lm_default = _LM_SET.isdisjoint(have)
        # a light's link collections with nothing authored are UsdLux's default (every object)
        self.light_link = any(n.startswith("collection:lightLink") for n in names)
        self.shadow_link = any(n.startswith("collection:shadowLink") for n in names)


_NO_PROPS = _Props(())


class _PathIndex:
    """Every (path, mesh, instance) of ``mesh_paths`` (per mesh one path per instance), sorted by
    path, for the prim-path queries of door leaves and probe-volume targets."""

    def __init__(self, mesh_paths):
        self.source = mesh_paths
        rows = sorted((p, i, k) for i, paths in enumerate(mesh_paths) for k, p in enumerate(paths))
        self.paths = [r[0] for r in rows]
        self.rows = rows

    def under(self, targets):
        """(mesh indices, per mesh its instance indices), ascending, of the paths equal to or
        below any of ``targets`` (a path below ``/A/B`` starts with ``/A/B/``)."""
        import bisect

        hits: dict[int, set] = {}
        for tg in targets:
            tg = tg.rstrip("/") or "/"
            root = tg if tg == "/" else tg + "/"
            j = bisect.bisect_left(self.paths, tg)
            if j < len(self.paths) and self.paths[j] == tg:
                for q in range(j, bisect.bisect_right(self.paths, tg)):
                    hits.setdefault(self.rows[q][1], set()).add(self.rows[q][2])
            j = bisect.bisect_left(self.paths, root)
            while j < len(self.paths) and self.paths[j].startswith(root):
                hits.setdefault(self.rows[j][1], set()).add(self.rows[j][2])
                j += 1
        idx = sorted(hits)
        return tuple(idx), tuple(tuple(sorted(hits[i])) for i in idx)


class _MeshJob:
    """One mesh to read: the prim, where its material binding is looked up, its placements
    [(world_from_object (4,4), instance path)], its ``_Props``, and what
    ``_Reader.gather_mesh`` read."""

    __slots__ = ("prim", "binding", "placements", "pkey", "props", "prototype", "spath", "shown", "bound",
                 "gathered", "pts", "cnt", "idx", "holes", "left", "faceted", "nrm", "uvs", "mat", "subsets",
                 "mesh_light", "lm", "w_geo", "w_attr", "w_mat")

    def __init__(self, prim, binding, placements, pkey, props, prototype=None):
        self.prim, self.binding, self.placements, self.pkey, self.props = prim, binding, placements, pkey, props
        # MeshData.prototype: the instance prototype's path (pkey), or a point-instancer
        # prototype's root (pkey None: the mesh is a prim of the stage, not rerooted)
        self.prototype = pkey if prototype is None else prototype
        self.spath = str(prim.GetPath())
        self.shown = self.spath if binding is prim else str(binding.GetPath())
        self.bound = None
        self.gathered = False
        self.pts, self.cnt, self.idx = _EMPTY_PTS, _EMPTY_INT, _EMPTY_INT
        self.holes = None
        self.left = False
        self.faceted = False
        self.nrm = None
        self.uvs: list = []
        self.mat = -1
        self.subsets: list = []
        self.mesh_light = False
        self.lm = None
        self.w_geo: list = []
        self.w_attr: list = []
        self.w_mat: list = []


class _World:
    """World-space points of a batch's single-placement meshes, for the flat arrays.

    Wp : (p, 3) float64 world points (rows of multi-placement meshes undefined); tri : (t, 3)
    int32 local point ids of each triangle (final corner order); tri_mat : (t,) int32; poff,
    toff : (m + 1,) point / triangle offsets; lo, hi : (m, 3) world AABB of the points each
    mesh's triangles use (single-placement meshes with triangles; other rows zero).
    """

    __slots__ = ("Wp", "tri", "tri_mat", "poff", "toff", "lo", "hi")

    def __init__(self, Wp, tri, tri_mat, poff, toff, lo, hi):
        self.Wp, self.tri, self.tri_mat, self.poff, self.toff, self.lo, self.hi = Wp, tri, tri_mat, poff, toff, lo, hi


# v4: the mesh streams are xxh3-128 (were sha256); the final hash over them stays sha256
HASH_VERSION = "uberbake-scene-v4"
_STREAMS = ("points", "counts", "indices", "holes", "normals", "uv", "sizes", "material", "instances")


class _MeshHash:
    """The mesh part of input_hash (docs/reader.md, "input_hash"): the *authored* mesh inputs,
    one xxh3-128 stream per kind of array (``_STREAMS``), each the concatenation over meshes in
    mesh order (so it does not depend on how meshes are batched), plus ``meta``, one tuple of
    scalars per mesh (sizes, flags, names, settings) that makes the boundaries unambiguous.

    xxh3 hashes at memory speed (the benchmark stage's ~32 MB in about 1 ms), so the arrays are
    hashed in the calling thread as they are fed; sha256 needed ~18 ms of a second thread for them.
    """

    def __init__(self):
        import xxhash

        self.h = {k: xxhash.xxh3_128() for k in _STREAMS}
        self.meta: list = []
        self._pending: dict = {}

    def feed(self, stream: str, a: np.ndarray, later: bool = False):
        """Append array ``a``'s bytes (C order) to ``stream``. ``later``: keep it until
        ``flush`` (the small per-mesh arrays are joined into one buffer per stream per batch: one
        update call instead of one per mesh; the bytes are the same)."""
        if a.size == 0:
            return
        b = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        if later:
            self._pending.setdefault(stream, []).append(b)
        else:
            self.h[stream].update(b)

    def flush(self):
        for stream, parts in self._pending.items():
            self.feed(stream, np.concatenate(parts) if len(parts) > 1 else parts[0])
        self._pending = {}

    def digests(self) -> list[str]:
        return [self.h[k].hexdigest() for k in _STREAMS]


def _meta_bytes(meta: list) -> bytes:
    """The per-mesh meta tuples (str, int, float, bool, None, tuples and lists of them) as bytes
    for ``input_hash``: pickle protocol 4 without its memo (``fast``), so equal values give equal
    bytes whatever objects hold them; 5x faster than ``repr`` on 2,000 meshes."""
    import io
    import pickle

    f = io.BytesIO()
    p = pickle.Pickler(f, protocol=4)
    p.fast = True
    p.dump(meta)
    return f.getvalue()


class _Hasher:
    """sha256 over a canonical stream of scalars, strings and arrays (dtype, shape, bytes).

    Small pieces are buffered and fed to sha256 together; large arrays are fed straight from
    their memory (no ``tobytes`` copy). The byte stream is the same either way.
    """

    _SMALL = 4096

    def __init__(self):
        self.h = hashlib.sha256()
        self._buf: list[bytes] = []
        self._n = 0

    def _put(self, b: bytes):
        self._buf.append(b)
        self._n += len(b)
        if self._n > 1 << 16:
            self._flush()

    def _flush(self):
        if self._buf:
            self.h.update(b"".join(self._buf))
            self._buf.clear()
            self._n = 0

    def add(self, *items):
        for x in items:
            if isinstance(x, np.ndarray):
                a = np.ascontiguousarray(x)
                self._put(f"A{a.dtype.str}{a.shape}".encode())
                if a.nbytes < self._SMALL:
                    self._put(a.tobytes())
                else:
                    self._flush()
                    self.h.update(a.reshape(-1).view(np.uint8))
            elif isinstance(x, bytes):
                self._put(f"B{len(x)}|".encode())
                self._put(x)
            elif isinstance(x, dict):
                for k in sorted(x):
                    self.add(str(k), x[k])
            elif isinstance(x, (tuple, list)):
                self._put(f"L{len(x)}".encode())
                self.add(*x)
            else:
                self._put(f"S{x!r}|".encode())

    def hexdigest(self) -> str:
        self._flush()
        return self.h.hexdigest()


# ----------------------------------------------------------------------------- reader


def _has_time_samples(stage) -> bool:
    """Whether any layer the stage uses (clip layers included) holds a time sample. Without
    one, an array or token attribute has no value that depends on time (splines hold scalars
    only)."""
    return any(layer.ListAllTimeSamples() for layer in stage.GetUsedLayers(includeClipLayers=True))


class _Reader:
    def __init__(self, stage, time, strict, progress):
        from pxr import Usd, UsdGeom, UsdShade

        self._UsdGeom, self._UsdShade = UsdGeom, UsdShade
        self._left_handed, self._scheme_none = UsdGeom.Tokens.leftHanded, UsdGeom.Tokens.none

        self.stage = stage
        self.time = time
        # the time the mesh attributes are read at: the default time when no layer the stage
        # uses holds a time sample (value clips included), where every Get(time) of them gives
        # the default value anyway and Get() is ~0.5 us cheaper a call ("Benchmark")
        self.mesh_time = time if _has_time_samples(stage) else Usd.TimeCode.Default()
        self.strict = strict
        self.progress = progress
        self.xf = UsdGeom.XformCache(time)
        self.diagnostics: list[sc.Diagnostic] = []
        self.materials: list[sc.Material] = []
        self.material_index: dict[str, int] = {}
        self.texture_stats: dict[str, tuple] = {}
        self.unsupported: dict[str, list] = {}
        self.mesh_light_prims: set[str] = set()
        self.subset_parents: set[str] = set()     # path of every prim with a GeomSubset child
        # whether any traversed prim authors a material:binding* property; if none does (the
        # traversal visits every ancestor of every mesh and instance proxy), no mesh has a bound
        # material and ComputeBoundMaterials is skipped
        self.any_binding = False
        self.props_cache: dict[tuple, _Props] = {}   # authored property names -> _Props (walk)
        self.instancers: list = []                # (PointInstancer prim, purpose, on the stage itself)
        self._path_index: _PathIndex | None = None
        self.light_props: dict = {}               # light prim -> _Props (walk)
        self._sdf_cache: tuple | None = None
        self.mesh_hash = _MeshHash()
        self._sink: list | None = None            # where warn() goes while a mesh is being read

    # -- diagnostics
    def warn(self, prim: str, message: str):
        d = sc.Diagnostic("warning", str(prim), message)
        (self.diagnostics if self._sink is None else self._sink).append(d)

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
        (invisible prunes the subtree) and purpose (authored value, else inherited).

        meshes : list of (prim, purpose, _Props). The authored property names (one USD call per
        imageable prim) let the mesh reader skip every Get of an attribute that is not authored.
        """
        from pxr import Usd, UsdGeom, UsdLux

        meshes, instances, lights, others = [], [], [], []
        purposes = {}
        cache = self.props_cache
        it = iter(Usd.PrimRange(root, Usd.PrimDefaultPredicate))
        invisible = UsdGeom.Tokens.invisible
        imageable, mesh_t, light_api, gprim = UsdGeom.Imageable, UsdGeom.Mesh, UsdLux.LightAPI, UsdGeom.Gprim
        special = (schema.LIGHT_SET, schema.DOOR, schema.PROBE_VOLUME, schema.BAKE_SETTINGS)
        time = self.time
        top = root.IsPseudoRoot()
        if top:
            next(it, None)                 # the range starts at its root (one call, not one a prim)
        for prim in it:
            # purposes holds only the prims whose computed purpose is not base_purpose (so the
            # common stage without authored purposes makes no path look-ups)
            purpose = purposes.get(prim.GetPath().GetParentPath(), base_purpose) if purposes else base_purpose
            props = _NO_PROPS
            type_name = prim.GetTypeName()
            if type_name == "Mesh" or prim.IsA(imageable):     # (a Mesh is Imageable: no IsA call)
                key = tuple(prim.GetAuthoredPropertyNames())
                props = cache.get(key) or cache.setdefault(key, _Props(key))
                if props.visibility or props.purpose:
                    img = imageable(prim)
                    if props.visibility and img.GetVisibilityAttr().Get(time) == invisible:
                        it.PruneChildren()
                        continue
                    pa = img.GetPurposeAttr()
                    if props.purpose and pa.HasAuthoredValue():
                        purpose = str(pa.Get())
            elif not self.any_binding:
                key = tuple(prim.GetAuthoredPropertyNames())
                props = cache.get(key) or cache.setdefault(key, _Props(key))
            if props.binding:
                self.any_binding = True
            if purpose != base_purpose:
                purposes[prim.GetPath()] = purpose
            if type_name == "PointInstancer":     # nothing beneath it is drawn but through it
                self.instancers.append((prim, purpose, top))
                it.PruneChildren()
                continue
            if prim.IsInstance():
                instances.append((prim, purpose))
                it.PruneChildren()
                if type_name == "Mesh":        # an instanceable Mesh: its prototype holds only its
                    meshes.append((prim, purpose, props))   # descendants, its own geometry is its own
                    subsets = [c for c in prim.GetPrototype().GetChildren() if c.GetTypeName() == "GeomSubset"]
                    if subsets:
                        self.warn(str(prim.GetPath()), f"{len(subsets)} GeomSubset(s) of an instanceable Mesh live "
                                                       f"in its prototype and are not read (its own material "
                                                       f"binding is used for every face)")
                continue
            if type_name == "Mesh":                # (a Mesh is never a light here, as below)
                meshes.append((prim, purpose, props))
                continue
            if type_name == "GeomSubset":
                self.subset_parents.add(str(prim.GetPath().GetParentPath()))
            if prim.HasAPI(light_api) and not prim.IsA(mesh_t):
                lights.append(prim)
                self.light_props[prim] = props
                continue
            if prim.IsA(mesh_t):
                meshes.append((prim, purpose, props))
            elif type_name in special:
                others.append(prim)
            elif prim.IsA(gprim) and purpose in RENDER_PURPOSES:
                self.unsupported.setdefault(str(type_name), []).append(str(prim.GetPath()))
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
        color = (1.0, 1.0, 1.0) if color is None else tuple(float(c) for c in color)
        path = str(prim.GetPath())
        if not math.isfinite(intensity) or intensity < 0.0:
            raise errors.LightError(f"inputs:intensity must be finite and >= 0, got {intensity}",
                                    file=_where(prim, api.GetIntensityAttr(), t), prim=path)
        if not math.isfinite(exposure):
            raise errors.LightError(f"inputs:exposure must be finite, got {exposure}",
                                    file=_where(prim, api.GetExposureAttr(), t), prim=path)
        if len(color) != 3 or not all(math.isfinite(c) and c >= 0.0 for c in color):
            raise errors.LightError(f"inputs:color must be finite and >= 0, got {tuple(color)}",
                                    file=_where(prim, api.GetColorAttr(), t), prim=path)
        color = np.array(color)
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
        props = self.light_props.get(prim)
        if props is not None and not props.light_link:
            light_link = np.ones(len(mesh_paths), dtype=bool)
        else:
            light_link = self.link_mask(api.GetLightLinkCollectionAPI(), mesh_paths)
        if props is not None and not props.shadow_link:
            shadow_link = np.ones(len(mesh_paths), dtype=bool)
        else:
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
        for i, paths in enumerate(self._sdf_paths(mesh_paths)):
            mask[i] = any(query.IsPathIncluded(p) for p in paths)
        return mask

    def _sdf_paths(self, mesh_paths):
        """Per mesh its distinct instance paths as ``Sdf.Path`` (made once per read: a point-
        instanced mesh repeats one path for every instance)."""
        from pxr import Sdf

        if self._sdf_cache is None or self._sdf_cache[0] is not mesh_paths:
            self._sdf_cache = (mesh_paths, [tuple(Sdf.Path(p) for p in dict.fromkeys(paths)) for paths in mesh_paths])
        return self._sdf_cache[1]

    # -- meshes
    def lightmap_settings(self, prim):
        """(receive, texel_density_scale, lightmap_uv, casts_shadows), validated (a mesh whose
        ``_Props.lm_default`` says none is authored skips this: ``_LM_DEFAULT``)."""
        receive = str(self.attr_or_fallback(prim, schema.LM_RECEIVE))
        if receive not in schema.RECEIVE_MODES:
            raise self.schema_error(prim, schema.LM_RECEIVE,
                                    f"must be one of {', '.join(schema.RECEIVE_MODES)}, got {receive!r}")
        dens = float(self.attr_or_fallback(prim, schema.LM_TEXEL_DENSITY_SCALE))
        if not (math.isfinite(dens) and dens > 0.0):
            raise self.schema_error(prim, schema.LM_TEXEL_DENSITY_SCALE, f"must be > 0, got {dens}")
        uv = str(self.attr_or_fallback(prim, schema.LM_UV_PRIMVAR) or schema.DEFAULT_LIGHTMAP_UV)
        casts = bool(self.attr_or_fallback(prim, schema.LM_CASTS_SHADOWS))
        return receive, dens, uv, casts

    # Meshes are read in two steps. ``gather_mesh`` makes the USD calls of one mesh (only for
    # attributes that are authored) and keeps its arrays as zero-copy views; ``mesh_batch`` then
    # validates, triangulates, computes normals, expands primvars and materials per corner and
    # transforms to world space for a whole batch of meshes at once (offset indices into
    # concatenated arrays), and hands back per-mesh views. numpy's per-call overhead is then paid
    # per batch, not per mesh. ``read_meshes`` drives both and keeps the per-mesh order of
    # materials, warnings and errors exactly as a one-mesh-at-a-time reader would have it.

    def gather_mesh(self, job: "_MeshJob"):
        """USD reads of one mesh: geometry, normals and UV primvars (sizes checked), material
        binding, GeomSubset bindings. Fills ``job``; raises nothing for bad geometry (that is
        ``mesh_batch``'s job, so that errors come in mesh order)."""
        UsdGeom = self._UsdGeom

        t = self.mesh_time
        prim, pr = job.prim, job.props
        get = prim.GetAttribute
        pts = get("points").Get(t) if pr.points else None
        cnt = get("faceVertexCounts").Get(t) if pr.counts else None
        idx = get("faceVertexIndices").Get(t) if pr.indices else None
        # numpy views of the VtArrays; the Vt types the schema gives already have these shapes
        # (the reshape, ~0.3 us a call, is only for a value authored with another type)
        if pts is not None:
            a = np.asarray(pts)
            job.pts = a if a.ndim == 2 and a.shape[1] == 3 else a.reshape(-1, 3)
        if cnt is not None:
            a = np.asarray(cnt)
            job.cnt = a if a.ndim == 1 else a.reshape(-1)
        if idx is not None:
            a = np.asarray(idx)
            job.idx = a if a.ndim == 1 else a.reshape(-1)
        job.gathered = True
        n_pts, n_faces, n_corners = len(job.pts), len(job.cnt), len(job.idx)
        if pr.holes:
            holes = get("holeIndices").Get(t)
            if holes is not None and len(holes):
                job.holes = np.asarray(holes, dtype=np.int64).reshape(-1)
        if pr.orientation:
            job.left = get("orientation").Get(t) == self._left_handed
        if pr.subdiv:
            job.faceted = get("subdivisionScheme").Get(t) == self._scheme_none
        shown = job.shown

        # normals: primvars:normals wins over normals (sizes are checked here, gathered later)
        vals = interp = None
        if pr.pv_normals:
            npv = UsdGeom.Primvar(get("primvars:normals"))
            if npv and npv.HasValue():
                vals, interp = npv.ComputeFlattened(t), npv.GetInterpolation()
        if vals is None and interp is None and pr.normals:
            vals, interp = get("normals").Get(t), UsdGeom.PointBased(prim).GetNormalsInterpolation()
        if vals is not None and len(vals):
            v = np.asarray(vals, dtype=np.float64).reshape(-1, 3)
            if _size_ok(len(v), str(interp), n_pts, n_corners, n_faces):
                job.nrm = (v, str(interp))
            else:
                job.w_attr.append(sc.Diagnostic("warning", shown, f"normals ({interp}) have {len(vals)} values, "
                                                f"which does not match the mesh; computing normals"))

        # UV sets: every texCoord2f/2d/2h (float2/double2/half2) primvar, in property order
        for name, short, indexed in pr.uv:
            attr = get(name)
            if not attr:
                continue
            v = attr.Get(t)
            if not isinstance(v, _UV_ARRAYS):
                continue
            if indexed:
                v = UsdGeom.Primvar(attr).ComputeFlattened(t)
                if v is None:
                    continue
            interp = attr.GetMetadata("interpolation") or UsdGeom.Tokens.constant
            v = np.asarray(v)
            if v.ndim != 2 or v.shape[1] != 2:
                v = v.reshape(-1, 2)
            if not _size_ok(len(v), str(interp), n_pts, n_corners, n_faces):
                job.w_attr.append(sc.Diagnostic("warning", shown, f"primvar {short} ({interp}) has {len(v)} "
                                                f"values, which does not match the mesh; ignored"))
                continue
            job.uvs.append((short, v, str(interp)))

        # materials: mesh binding, displayColor fallback, GeomSubset bindings per face (job.mat
        # stays -1 when there is none of them)
        bound = job.bound
        if bound is not None or pr.display_color or job.spath in self.subset_parents:
            self._gather_materials(job, bound)
        # HasAPI(UsdLux.MeshLightAPI) by the applied schema's name (0.65 against 0.94 us)
        job.mesh_light = "MeshLightAPI" in prim.GetAppliedSchemas()
        if not job.mesh_light:          # a mesh light's own errors come first (see mesh_batch)
            job.lm = _LM_DEFAULT if pr.lm_default else self.lightmap_settings(prim)

    def _gather_materials(self, job: "_MeshJob", bound):
        """``gather_mesh``'s material part: the bound material, else displayColor, then the
        GeomSubset bindings per face; warnings go to ``job.w_mat``."""
        UsdGeom, UsdShade = self._UsdGeom, self._UsdShade
        prim, t = job.prim, self.mesh_time
        self._sink = job.w_mat
        try:
            mat = -1
            if bound is not None and bound.GetPrim().IsValid():
                mat = self.material_for(bound.GetPrim())
            if mat < 0 and job.props.display_color:
                mat = self.display_color_material(UsdGeom.Mesh(prim))
            job.mat = mat
            if job.spath in self.subset_parents:
                for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
                    sidx = subset.GetIndicesAttr().Get(t)
                    if sidx is None:
                        continue
                    job.subsets.append((np.asarray(sidx, dtype=np.int64).reshape(-1),
                                        self.bound_material(subset.GetPrim())))
        finally:
            self._sink = None

    def validate_mesh(self, job: "_MeshJob"):
        """Raise the GeometryError of one mesh exactly as the checks are documented (first
        failing check wins); called for the first mesh of a batch that fails a batched check."""
        from pxr import UsdGeom

        t = self.time
        prim, shown = job.prim, job.shown
        mesh = UsdGeom.Mesh(prim)
        pts_attr, cnt_attr, idx_attr = (mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(),
                                        mesh.GetFaceVertexIndicesAttr())
        points = np.asarray(job.pts, dtype=np.float64)
        counts = np.asarray(job.cnt, dtype=np.int64)
        indices = np.asarray(job.idx, dtype=np.int64)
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

    def check_batch(self, jobs):
        """Batched geometry checks; the first failing mesh (in order) raises its GeometryError."""
        if not jobs:
            return
        P, counts, idx = _concat_geometry(jobs)
        poff, foff, coff = (_offsets(np.array([len(a) for a in arrs], dtype=np.int64))
                            for arrs in ([j.pts for j in jobs], [j.cnt for j in jobs], [j.idx for j in jobs]))
        st = _mesh_stats(P, counts, idx, np.zeros(len(counts), dtype=bool), poff, foff, coff)
        if st.bad.any():
            self.validate_mesh(jobs[int(np.argmax(st.bad))])
            raise AssertionError("batched geometry check disagrees with validate_mesh")  # pragma: no cover

    def mesh_batch(self, jobs):
        """Triangulate and expand a batch of gathered meshes (module comment above).

        The per-face and per-triangle work runs in the compiled kernels of ``read_kernels`` over
        the whole batch (one loop per mesh, face and triangle; outputs allocated here, written
        once). Returns (groups, world): groups[i] = list of dicts with MeshData fields for jobs[i]
        (one per instance handedness); world = _World for the single-placement meshes' flat
        arrays (None when there are none).
        """
        from uberbake.usd_io import read_kernels as rk

        M = len(jobs)
        n_p = np.array([len(j.pts) for j in jobs], dtype=np.int64)
        n_f = np.array([len(j.cnt) for j in jobs], dtype=np.int64)
        n_c = np.array([len(j.idx) for j in jobs], dtype=np.int64)
        poff, foff, coff = _offsets(n_p), _offsets(n_f), _offsets(n_c)
        P, counts, idx = _concat_geometry(jobs)
        F, P_n = len(counts), len(P)

        # 1. geometry checks (the first failing mesh raises, with the documented message);
        # holes (indices outside the mesh's faces are ignored)
        hole = np.zeros(F, dtype=bool)
        for k, j in enumerate(jobs):
            if j.holes is not None:
                h = j.holes
                hole[foff[k] + h[(h >= 0) & (h < n_f[k])]] = True
        st = _mesh_stats(P, counts, idx, hole, poff, foff, coff)
        if st.bad.any():
            self.validate_mesh(jobs[int(np.argmax(st.bad))])
            raise AssertionError("batched geometry check disagrees with validate_mesh")  # pragma: no cover
        hsh = self.mesh_hash
        hsh.feed("points", P)
        hsh.feed("counts", counts)
        hsh.feed("indices", idx)

        # 2. fan triangulation, zero-area test (|cross|^2 <= (1e-9 * bbox diagonal)^4 in object
        # space), materials per triangle: one kernel over the batch
        has_p = np.flatnonzero(n_p > 0)
        ext = np.zeros(M)
        if len(has_p):
            d = st.hi[has_p] - st.lo[has_p]
            ext[has_p] = np.sqrt(np.einsum("ij,ij->i", d, d))
        with np.errstate(over="ignore"):
            thr = np.where(ext > 0, (1e-9 * ext) ** 4, np.inf)
        face_mat = np.repeat(np.array([j.mat for j in jobs], dtype=np.int32), n_f)
        for k, j in enumerate(jobs):
            for s, m in j.subsets:
                face_mat[foff[k] + s[(s >= 0) & (s < n_f[k])]] = m
        left = np.array([j.left for j in jobs], dtype=bool)
        simple = np.array([len(j.placements) == 1 for j in jobs], dtype=bool)
        A = np.array([j.placements[0][0] for j in jobs])               # (M, 4, 4) first placement
        ident = (A[:, :3, :3] == np.eye(3)).all(axis=(1, 2))
        trans_only = bool(ident.all())                                 # world = p + t for every mesh
        neg1 = np.zeros(M, dtype=bool)                                 # swap corners 1 and 2 at once
        nz = np.flatnonzero(simple & ~ident)
        if len(nz):
            neg1[nz] = np.linalg.det(A[nz, :3, :3]) < 0
        T0 = int(st.ntri.sum())
        tri = np.empty((T0, 3), dtype=np.int32)
        face_l = np.empty(T0, dtype=np.int32)
        corner_fv = np.empty((T0, 3), dtype=np.int32)
        tri_mat = np.empty(T0, dtype=np.int32)
        tcount = np.empty(M, dtype=np.int64)
        dropped = np.empty(M, dtype=np.int64)
        tri_dropped = np.empty(M, dtype=bool)

        # 3. normals (object space): authored (mode 0), computed faceted (1, per face) or smooth
        # (2, area weighted per face, summed at the points). The kernel computes the face sums
        # (and writes the faceted normals) mesh by mesh in the numpy reader's sum order:
        # sequential when every face of the batch has one count and nothing is dropped, else
        # np.add.reduceat, +0.0 added for faceted meshes that are not all-one-count-and-nothing-
        # dropped (the sign of zero). Whether anything is dropped is known only at the end, so a
        # uniform batch is summed sequentially and summed again below if a triangle was dropped.
        mode = np.array([0 if j.nrm is not None else (1 if j.faceted else 2) for j in jobs], dtype=np.int8)
        all_faceted = bool((mode == 1).all())
        if all_faceted:                   # one normal per triangle, broadcast over its corners (read-only)
            fac, fac3 = np.empty((T0, 3), dtype=np.float32), _EMPTY_N3
        else:
            fac, fac3 = _EMPTY_N, np.empty((T0, 3, 3), dtype=np.float32)
        any_smooth = bool((mode == 2).any())
        fn_raw = np.zeros((F, 3)) if any_smooth else _EMPTY_PTS
        nv = st.nv[n_f > 0]
        seq = bool(F > 0 and st.uniform[n_f > 0].all() and (nv == nv[0]).all())
        buf = np.empty((max(int(st.big) - 2, 1), 3))
        Wp = np.empty_like(P) if simple.any() else _EMPTY_PTS
        wlo, whi = np.zeros((M, 3)), np.zeros((M, 3))
        used = np.zeros(P_n if simple.any() else 0, dtype=bool)
        toff0 = _offsets(st.ntri)
        threads = _threads.work_threads()
        pieces = _pieces(st.ntri, threads)

        def fan(lo, hi):
            b = buf if len(pieces) == 1 else np.empty_like(buf)          # scratch, one per piece
            return rk.fan_triangulate(P, idx, counts, hole, poff, foff, coff, left, neg1, face_mat, thr,
                                      tri, face_l, corner_fv, tri_mat, tcount, dropped, tri_dropped,
                                      mode, seq, st.uniform, b, fn_raw, any_smooth, fac, fac3, not all_faceted,
                                      A, trans_only, simple, used, Wp, wlo, whi, lo, hi, int(toff0[lo]))
        ends = _run_pieces(fan, pieces, threads)
        T = int(tcount.sum())
        if T < T0:                  # dropped triangles: each piece's rows start at its toff0, close the gaps
            rows = [slice(int(toff0[lo]), e) for (lo, _), e in zip(pieces, ends)]

            def packed(a):
                return a[:T] if len(rows) == 1 else np.concatenate([a[r] for r in rows])
            tri, face_l, corner_fv, tri_mat = packed(tri), packed(face_l), packed(corner_fv), packed(tri_mat)
            fac, fac3 = (packed(fac), fac3) if all_faceted else (fac, packed(fac3))
        toff = _offsets(tcount)
        if seq and tri_dropped.any() and (mode > 0).any():
            plus0 = ~(st.uniform & ~tri_dropped) & (mode == 1)
            rk.face_normals(P, tri, face_l, toff, foff, poff, neg1, mode, False, plus0, buf, fn_raw, any_smooth,
                            fac, fac3, not all_faceted)
        normals = np.broadcast_to(fac[:, None, :], (T, 3, 3)) if all_faceted else fac3
        if not all_faceted and (mode != 1).any():
            vn = _EMPTY_PTS
            if any_smooth:
                vn = np.zeros((P_n, 3))
                rk.smooth_point_normals(idx, counts, poff, foff, coff, mode, fn_raw, vn)
            voff = np.zeros(M, dtype=np.int64)
            vcls = np.zeros(M, dtype=np.int8)
            vals = [j.nrm[0] for j in jobs if j.nrm is not None]
            V = _EMPTY_PTS
            if vals:
                V = np.concatenate(vals) if len(vals) > 1 else vals[0]
                ks0 = np.flatnonzero(mode == 0)
                voff[ks0] = _offsets(np.array([len(v) for v in vals], dtype=np.int64))[:-1]
                vcls[ks0] = [_INTERP_CLASS[j.nrm[1]] for j in jobs if j.nrm is not None]
            rk.corner_normals(P, tri, face_l, corner_fv, toff, poff, neg1, mode, vn, np.ascontiguousarray(V),
                              voff, vcls, normals)

        # 4. UV sets, per name over the meshes that have it (per corner, float32, finite)
        uv_out = {}
        uv_hash = None
        order = []
        for k, j in enumerate(jobs):
            for name, v, interp in j.uvs:
                if name not in uv_out:
                    uv_out[name] = []
                    order.append(name)
                uv_out[name].append((k, v, interp))
        for name in order:
            specs = uv_out[name]
            ks = np.array([k for k, _, _ in specs], dtype=np.int64)
            vals = [v for _, v, _ in specs]
            with np.errstate(over="ignore"):              # too large for float32: inf, then 0 below
                V = np.concatenate(vals, dtype=np.float32) if len(vals) > 1 else np.asarray(vals[0], dtype=np.float32)
            voff = _offsets(np.array([len(v) for v in vals], dtype=np.int64))
            vcls = np.array([_INTERP_CLASS[i] for _, _, i in specs], dtype=np.int8)
            soff = _offsets(tcount[ks])
            out = np.empty((int(soff[-1]), 3, V.shape[1]), dtype=np.float32)
            V = np.ascontiguousarray(V)
            _run_pieces(lambda lo, hi: rk.corner_gather(tri, face_l, corner_fv, toff, ks, V, voff, vcls, out, lo, hi,
                                                        int(soff[lo])), _pieces(tcount[ks], threads), threads)
            uv_out[name] = (out, soff, {int(k): i for i, k in enumerate(ks)})
            if len(order) == 1 and all(v.dtype == np.float32 for v in vals):
                uv_hash = V                 # the batch's part of the "uv" hash stream, as one array

        # 5. mesh lights (their own batch) and lightmap settings
        for k, j in enumerate(jobs):
            if j.mesh_light:
                self.mesh_light_prims.add(j.spath)
                sl = slice(toff[k], toff[k + 1])
                tri_mat[sl] = self.mesh_light_material(j.prim, j.binding, tri_mat[sl], P[tri[sl] + poff[k]],
                                                       j.placements)
            if j.lm is None:
                j.lm = _LM_DEFAULT if j.props.lm_default else self.lightmap_settings(j.prim)
            if j.pkey is None and j.prototype is not None and j.lm[0] == schema.RECEIVE_LIGHTMAP:
                j.lm = (schema.RECEIVE_GLOBAL_GRID,) + tuple(j.lm[1:])
                j.w_geo.append(sc.Diagnostic("warning", j.shown, "point-instanced mesh: lit by the global light grid "
                                             "(a point instance has no prim to carry a lightmap placement)"))

        # 6. split into per-mesh views
        self._hash_batch(jobs, n_p, n_f, n_c, left, face_mat, A, simple, uv_hash)
        toff_l = toff.tolist()
        poff_l = poff.tolist()
        dropped_l, n_c_l, simple_l = dropped.tolist(), n_c.tolist(), simple.tolist()
        groups = []
        for k, j in enumerate(jobs):
            t0, t1 = toff_l[k], toff_l[k + 1]
            uv_sets = {}
            for name, _, _ in j.uvs:
                vals, soff, pos = uv_out[name]
                i = pos[k]
                uv_sets[name] = vals[soff[i]:soff[i + 1]]
            receive, dens, lm_uv, casts = j.lm
            nd = dropped_l[k]
            # every MeshData field; _read sets path and asset_path of a prototype mesh, and
            # _handedness_groups the placements of a mesh with several
            base = dict(path=j.spath, points=P[poff_l[k]:poff_l[k + 1]], triangles=tri[t0:t1],
                        face_of_triangle=face_l[t0:t1], normals=normals[t0:t1], uv_sets=uv_sets,
                        material=tri_mat[t0:t1], instances=A[k:k + 1], instance_paths=(j.placements[0][1],),
                        prototype=j.prototype, receive=receive, texel_density_scale=dens, lightmap_uv=lm_uv,
                        casts_shadows=casts, dropped_faces=nd, corner_fv=corner_fv[t0:t1],
                        n_face_vertices=n_c_l[k], asset_path=None)
            if nd:
                j.w_geo.append(sc.Diagnostic("warning", j.shown, f"{nd} degenerate (zero-area or "
                                                                 f"<3-vertex) face(s) dropped"))
            if simple_l[k]:
                groups.append([base])
            else:
                groups.append(_handedness_groups(base, j.placements))
        world = _World(Wp, tri, tri_mat, poff, toff, wlo, whi) if simple.any() else None
        for j in jobs:                  # let the VtArray views go while they are in cache (the
            j.pts, j.cnt, j.idx = _EMPTY_PTS, _EMPTY_INT, _EMPTY_INT        # records hold copies)
            j.nrm, j.uvs, j.holes = None, [], None
        return groups, world

    def _hash_batch(self, jobs, n_p, n_f, n_c, left, face_mat, A, simple, uv_hash=None):
        """Feed the rest of a batch's authored inputs to ``mesh_hash`` (points, counts and
        indices are fed as soon as they are checked): per mesh a row of ``sizes`` (point, face,
        face-vertex and hole counts, leftHanded, subdivisionScheme none, MeshLightAPI, placements)
        and a meta tuple of what is not a number (path, prototype, normals' interpolation and size,
        per UV set its name, interpolation, dtype and size, lightmap settings, instance paths).
        ``uv_hash``: the concatenation of every mesh's UV arrays in mesh order when the batch has
        one UV set name and float32 values (the same bytes as feeding them one by one)."""
        hsh = self.mesh_hash
        if uv_hash is not None:
            hsh.feed("uv", uv_hash, later=True)
        meta = hsh.meta
        for j in jobs:
            if j.holes is not None:
                hsh.feed("holes", j.holes, later=True)
            if j.nrm is not None:
                hsh.feed("normals", j.nrm[0], later=True)
            if uv_hash is None:
                for _name, v, _interp in j.uvs:
                    hsh.feed("uv", v, later=True)
            pl = j.placements
            meta.append((j.spath, j.pkey, None if j.nrm is None else (j.nrm[1], len(j.nrm[0])),
                         [(name, interp, v.dtype.char, len(v)) for name, v, interp in j.uvs] if j.uvs else None,
                         j.lm, pl[0][1] if len(pl) == 1 else [ip for _, ip in pl]))
        hsh.feed("sizes", np.stack([n_p, n_f, n_c, [0 if j.holes is None else len(j.holes) for j in jobs], left,
                                    [j.faceted for j in jobs], [j.mesh_light for j in jobs],
                                    [len(j.placements) for j in jobs]], axis=1).astype(np.int64))
        hsh.feed("material", face_mat)
        hsh.feed("instances", A if simple.all() else np.concatenate(
            [np.stack([m for m, _ in j.placements]) for j in jobs]))
        hsh.flush()

    def point_instancer_jobs(self, pi_prim, purpose) -> list:
        """The mesh jobs of one PointInstancer on the stage: every render mesh of each prototype
        (walked from its root, visibility and purpose honoured) with one placement per instance
        that uses it, world = mesh-in-prototype @ instance transform (prototype root's own
        transform included, USD's ``IncludeProtoXform``) @ instancer world; instances masked
        by ``inactiveIds`` / ``invisibleIds`` are left out. Warns about what is not expanded."""
        from pxr import UsdGeom

        PI = UsdGeom.PointInstancer
        pi, t, path = PI(pi_prim), self.time, str(pi_prim.GetPath())
        ind = pi.GetProtoIndicesAttr().Get(t)
        ind = np.asarray(ind, dtype=np.int64).reshape(-1) if ind is not None else np.zeros(0, np.int64)
        protos = [str(q) for q in pi.GetPrototypesRel().GetForwardedTargets()]
        # checked here, so that USD's ComputeInstanceTransformsAtTime does not fail with a warning
        bad = np.flatnonzero((ind < 0) | (ind >= len(protos)))
        if len(bad):
            self.warn(path, f"PointInstancer: protoIndices has {len(bad)} value(s) outside [0, {len(protos)}) "
                            f"(the {len(protos)} prototypes; first at instance {int(bad[0])}); not expanded")
            return []
        sizes = {name: len(v) for name, v in (("positions", pi.GetPositionsAttr().Get(t)),
                                               ("orientations", pi.GetOrientationsAttr().Get(t)),
                                               ("scales", pi.GetScalesAttr().Get(t))) if v is not None and len(v)}
        wrong = {name: n for name, n in sizes.items() if n != len(ind)}
        if wrong or "positions" not in sizes:
            self.warn(path, f"PointInstancer: {len(ind)} protoIndices but "
                            + ", ".join(f"{n} {name}" for name, n in (wrong or {"positions": 0}).items())
                            + "; not expanded")
            return []
        xfs = np.asarray(pi.ComputeInstanceTransformsAtTime(t, t, PI.IncludeProtoXform, PI.IgnoreMask),
                         dtype=np.float64).reshape(-1, 4, 4)
        if len(xfs) != len(ind):      # pragma: no cover - the sizes were checked above
            self.warn(path, f"PointInstancer: USD computed {len(xfs)} transforms for {len(ind)} instances; "
                            f"not expanded")
            return []
        keep = np.ones(len(ind), dtype=bool)
        mask = pi.ComputeMaskAtTime(t)
        if len(mask):
            keep &= np.asarray(mask, dtype=bool)
        finite = np.isfinite(xfs).all(axis=(1, 2))
        if not finite.all():
            self.warn(path, f"PointInstancer: {int((~finite & keep).sum())} instance(s) with non-finite "
                            f"transforms left out")
            keep &= finite
        W = _m4(self.xf.GetLocalToWorldTransform(pi_prim))
        jobs = []
        for k, ppath in enumerate(protos):
            sel = np.flatnonzero(keep & (ind == k))
            if not len(sel):
                continue
            root = self.stage.GetPrimAtPath(ppath)
            if not root or not root.IsValid():
                self.warn(path, f"PointInstancer prototype {ppath} does not exist; its {len(sel)} instance(s) "
                                f"are left out")
                continue
            if path == ppath or path.startswith(ppath.rstrip("/") + "/"):
                self.warn(path, f"PointInstancer prototype {ppath} contains the instancer itself (an error in "
                                f"USD); its {len(sel)} instance(s) are left out")
                continue
            inst_world = xfs[sel] @ W                               # (s, 4, 4) instance -> world

            def in_root(q):                    # q's transform in the root's space (the root's own
                if q == root:                  # transform is in the instance transforms)
                    return np.eye(4)
                return _m4(self.xf.ComputeRelativeTransform(q, root)[0])

            n_inst, n_jobs = len(self.instancers), len(jobs)
            m, nested, lights, _ = self.walk(root, purpose)
            # one level of scenegraph instancing inside a prototype (an instanceable asset
            # reference): its prototype's meshes, read through the instance proxies
            deeper = 0
            for inst, ipu in nested:
                if ipu not in RENDER_PURPOSES:
                    continue
                key, ipath = str(inst.GetPrototype().GetPath()), str(inst.GetPath())
                pm, pn, pl_, _ = self.walk(inst.GetPrototype(), ipu)
                deeper += len(pn) + len(pl_)
                rel_inst = in_root(inst)
                for prim, pu, props in pm:
                    proxy = self.stage.GetPrimAtPath(_reroot(str(prim.GetPath()), key, ipath))
                    if pu not in RENDER_PURPOSES or not proxy:
                        continue
                    mats = (_m4(self.xf.GetLocalToWorldTransform(prim)) @ rel_inst) @ inst_world
                    jobs.append(_MeshJob(proxy, proxy, [(M, path) for M in mats], None, props, prototype=ppath))
            n_pi = len(self.instancers) - n_inst
            del self.instancers[n_inst:]
            if deeper or n_pi or lights:
                self.warn(ppath, f"PointInstancer prototype: {n_pi} nested PointInstancer(s), {deeper} nested "
                                 f"instance(s) or light(s) of its instances and {len(lights)} light(s) inside it "
                                 f"are not expanded")
            for prim, pu, props in m:
                if pu not in RENDER_PURPOSES:
                    continue
                mats = in_root(prim) @ inst_world
                jobs.append(_MeshJob(prim, prim, [(M, path) for M in mats], None, props, prototype=ppath))
            if len(jobs) == n_jobs:
                self.warn(ppath, f"PointInstancer prototype has no render mesh (not defined, invisible, or no "
                                 f"Mesh of purpose default/render); its {len(sel)} instance(s) draw nothing")
        return jobs

    def read_meshes(self, jobs):
        """Read every mesh job in order; returns (groups per job, (_World or None, the job's
        index in its batch) per job).

        Meshes go through ``mesh_batch`` in batches of up to ``BATCH_FACE_VERTICES`` face
        vertices; a mesh light is read alone (its emission material follows its own materials).
        An error while gathering mesh i is raised only after the geometry of meshes 0..i is
        checked, so the first error in mesh order wins.
        """
        from pxr import UsdShade, Vt

        global _UV_ARRAYS
        _UV_ARRAYS = (Vt.Vec2fArray, Vt.Vec2dArray, Vt.Vec2hArray)
        if jobs and self.any_binding:
            bound = UsdShade.MaterialBindingAPI.ComputeBoundMaterials([j.binding for j in jobs])[0]
        else:
            bound = [None] * len(jobs)
        groups: list = [None] * len(jobs)
        worlds: list = [None] * len(jobs)
        pending: list[int] = []
        pending_fv = 0

        def flush():
            nonlocal pending, pending_fv
            if pending:
                g, w = self.mesh_batch([jobs[i] for i in pending])
                for k, (i, gi) in enumerate(zip(pending, g)):
                    groups[i] = gi
                    worlds[i] = (w, k)
            pending, pending_fv = [], 0

        report = self.progress
        for i, job in enumerate(jobs):
            if report is not None:
                report("meshes", i, len(jobs))
            job.bound = bound[i]
            try:
                self.gather_mesh(job)
            except Exception:
                self.check_batch([jobs[p] for p in pending] + ([job] if job.gathered else []))
                raise
            if job.mesh_light:
                flush()
                pending, pending_fv = [i], 0
                flush()
                continue
            pending.append(i)
            pending_fv += len(job.idx)
            if pending_fv >= BATCH_FACE_VERTICES:
                flush()
        flush()
        if report is not None:
            report("meshes", len(jobs), len(jobs))
        return groups, worlds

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
        light_paths = [Sdf.Path(L.path) for L in lights]
        by_path = _PathIndex([(L.path,) for L in lights])
        for prim in prims:
            coll = Usd.CollectionAPI(prim, schema.LIGHT_SET_COLLECTION)
            query = coll.ComputeMembershipQuery()
            # USD decides membership; the lights asked are those at or below a path the query
            # has an include rule for (every light when a membership expression is authored), so
            # a level's sets x lights questions shrink to a few per set
            expr = coll.GetMembershipExpressionAttr()
            if expr and expr.HasAuthoredValue() and str(expr.Get() or "").strip():
                cand = range(len(lights))
            else:
                roots = [str(r) for r, rule in query.GetAsPathExpansionRuleMap().items() if rule != "exclude"]
                cand = by_path.under(roots)[0]
            members = tuple(i for i in cand if query.IsPathIncluded(light_paths[i]))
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
        return self._instances_under(targets, mesh_paths)[0]

    def _instances_under(self, targets, mesh_paths):
        """(mesh indices, per mesh the tuple of its instance indices) at or under ``targets``,
        both ascending.

        mesh_paths[i] holds one path per instance of mesh i (the instance proxy's), so a
        target inside one instance of an instanced prop selects that instance only. The paths
        are sorted once (``_PathIndex``); each target is then two binary searches and its hits
        (the doors and probe volumes of a level ask ~60 times: a scan of every path for each took
        half of a 6x6 generated level's read)."""
        if not targets:
            return (), ()
        if self._path_index is None or self._path_index.source is not mesh_paths:
            self._path_index = _PathIndex(mesh_paths)
        return self._path_index.under(targets)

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
            leaves, leaf_inst = self._instances_under(targets, mesh_paths)
            if targets and not leaves:
                self.warn(str(prim.GetPath()), f"{schema.DOOR_LEAF} targets no baked mesh")
            for m, ii in zip(leaves, leaf_inst):
                if len(ii) < len(mesh_paths[m]):
                    self.warn(str(prim.GetPath()),
                              f"{schema.DOOR_LEAF} selects {len(ii)} of the {len(mesh_paths[m])} instances of "
                              f"{mesh_paths[m][0]}: a door leaf is a whole prototype mesh, so every instance is "
                              f"treated as the leaf; make the leaf prim non-instanceable")
            out.append(sc.Door(path=str(prim.GetPath()), name=prim.GetName(), leaf_meshes=leaves,
                               opening_min=wlo, opening_max=whi, world_from_door=M, opening_local_min=lo,
                               opening_local_max=hi, default_opening=op, receiver_threshold=thr))
        return tuple(out)

    def read_probe_volumes(self, prims, mesh_paths, mesh_bounds, scene_bounds, mesh_records=()):
        out = []
        for prim in prims:
            path = str(prim.GetPath())
            M = _m4(self.xf.GetLocalToWorldTransform(prim))
            kind = str(self.attr_or_fallback(prim, schema.PROBE_KIND))
            if kind not in (schema.PROBE_LOCAL, schema.PROBE_GLOBAL):
                raise self.schema_error(prim, schema.PROBE_KIND, f"must be 'local' or 'global', got {kind!r}")
            rel = prim.GetRelationship(schema.PROBE_TARGETS)
            targets, target_inst = self._instances_under(
                [str(p) for p in rel.GetForwardedTargets()] if rel else [], mesh_paths)
            box = self._box(prim, schema.PROBE_BOUNDS_MIN, schema.PROBE_BOUNDS_MAX, required=False)
            if box is not None:
                wlo, whi = self._world_aabb(box[0], box[1], M)
            elif targets:
                tb = [mesh_bounds[i] if len(ii) == len(mesh_paths[i]) else _instance_bounds(mesh_records[i], ii)
                      for i, ii in zip(targets, target_inst)]
                wlo = np.min([b[0] for b in tb], axis=0)
                whi = np.max([b[1] for b in tb], axis=0)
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
                                      target_meshes=targets, target_instances=target_inst,
                                      spacing=spacing, resolution=res,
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


def _runs(flat_src):
    """Runs of consecutive single-placement records of one batch (their triangles are contiguous
    there): yields (_World, [mesh index in the batch], range of record indices)."""
    i, n = 0, len(flat_src)
    while i < n:
        if flat_src[i] is None:
            i += 1
            continue
        w = flat_src[i][0]
        j = i + 1
        while j < n and flat_src[j] is not None and flat_src[j][0] is w:
            j += 1
        yield w, [flat_src[r][1] for r in range(i, j)], range(i, j)
        i = j


def _flat_arrays(mesh_records, flat_src, counts) -> dict:
    """The flat ray-tracing arrays of ``BakeScene`` (docs/reader.md, "Flat arrays"): mesh by mesh,
    instance by instance, triangle by triangle. Returns name -> array (tri_vertices (T, 3, 3)
    float64 world corners; tri_mesh, tri_local, tri_instance, tri_material (T,) int32)."""
    from uberbake.usd_io import read_kernels as rk

    T = int(sum(counts))
    tri_vertices = np.empty((T, 3, 3), dtype=np.float64)
    tri_mesh = np.empty(T, dtype=np.int32)
    tri_local = np.empty(T, dtype=np.int32)
    tri_instance = np.zeros(T, dtype=np.int32)      # (calloc: pages nobody writes stay unmapped)
    tri_material = np.empty(T, dtype=np.int32)
    rec_off = _offsets(np.asarray(counts, dtype=np.int64))
    threads = _threads.work_threads()
    for w, ks, rr in _runs(flat_src):
        ks = np.array(ks, dtype=np.int64)
        rec = np.arange(rr.start, rr.stop, dtype=np.int32)
        _run_pieces(lambda lo, hi: rk.flat_gather(w.Wp, w.tri, w.poff, w.toff, w.tri_mat, ks[lo:hi], rec[lo:hi],
                                                  tri_vertices, tri_mesh, tri_local, tri_material,
                                                  int(rec_off[rr.start + lo])),
                    _pieces(w.toff[ks + 1] - w.toff[ks], threads), threads)
    for i, src in enumerate(flat_src):
        if src is not None:
            continue
        m = mesh_records[i]
        t, k = m.n_triangles, len(m.instances)
        o = rec_off[i]
        # transform the points once per instance, then gather the corners into the flat array
        Wp = np.matmul(m.points[None], m.instances[:, :3, :3]) + m.instances[:, None, 3, :3]   # (k, v, 3)
        sl = slice(o, o + t * k)
        np.take(Wp, m.triangles, axis=1, out=tri_vertices[sl].reshape(k, t, 3, 3), mode="clip")
        tri_mesh[sl] = i
        tri_local[sl] = np.tile(np.arange(t, dtype=np.int32), k)
        tri_instance[sl] = np.repeat(np.arange(k, dtype=np.int32), t)
        tri_material[sl] = np.tile(m.material, k)
    return dict(tri_vertices=tri_vertices, tri_mesh=tri_mesh, tri_local=tri_local, tri_instance=tri_instance,
                tri_material=tri_material)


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
    from pxr import Usd

    if isinstance(stage_or_path, Usd.Stage):
        stage = stage_or_path
    else:
        stage = open_stage(stage_or_path, load_payloads=load_payloads, population_mask=population_mask)
    root_layer = stage.GetRootLayer()
    stage_path = _layer_path(root_layer)
    time, time_value = _resolve_time(stage, time_code)
    rd = _Reader(stage, time, strict, progress)
    # The read allocates tens of Python objects per mesh (jobs, views, records) and makes no
    # reference cycles of its own: the cyclic collector, triggered by those allocations,
    # would traverse every object of the process again and again (about a third of the read
    # on the reader benchmark). It is paused for the read and resumes after it (reference
    # counting still frees everything meanwhile).
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        return _read(stage, rd, stage_path, time_value)
    finally:
        if gc_was_on:
            gc.enable()


def _read(stage, rd: "_Reader", stage_path: str, time_value: float) -> sc.BakeScene:
    from pxr import UsdGeom

    root_layer = stage.GetRootLayer()
    strict = rd.strict
    report = rd.progress or (lambda *a: None)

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
    plain = [(prim, props) for prim, purpose, props in meshes if purpose in RENDER_PURPOSES]
    if plain:
        W = np.array([rd.xf.GetLocalToWorldTransform(prim) for prim, _ in plain], dtype=np.float64).reshape(-1, 4, 4)
        for (prim, props), M in zip(plain, W):
            jobs.append(_MeshJob(prim, prim, [(M, "")], None, props))
    for pkey, (pmeshes, _) in proto_content.items():
        pl = placements_of(pkey)
        if not pl:
            continue
        for prim, purpose, props in pmeshes:
            if purpose not in RENDER_PURPOSES:
                continue
            M_rel = _m4(rd.xf.GetLocalToWorldTransform(prim))
            proxy_path = _reroot(str(prim.GetPath()), pkey, pl[0][1])
            proxy = stage.GetPrimAtPath(proxy_path)
            binding = proxy if proxy and proxy.IsValid() else prim
            jobs.append(_MeshJob(prim, binding, [(M_rel @ W, ip) for W, ip in pl], pkey, props))
    placements_of = None        # the recursive closure's cell: a cycle that would keep the stage open
    # point instancers on the stage (those inside instance prototypes are not expanded)
    for pi_prim, purpose, on_stage in list(rd.instancers):
        if purpose not in RENDER_PURPOSES:
            continue
        if on_stage:
            jobs.extend(rd.point_instancer_jobs(pi_prim, purpose))
        else:
            rd.warn(str(pi_prim.GetPath()), "a PointInstancer inside an instance prototype is not expanded")

    mesh_groups, mesh_worlds = rd.read_meshes(jobs)
    mesh_records = []
    mesh_paths = []                          # per record: every instance-proxy path of the mesh
    pi_records = []                          # the records of point-instanced meshes
    mesh_light_paths = []
    flat_src = []                            # per record: (_World, mesh index in its batch) or None
    for job, groups, world_k in zip(jobs, mesh_groups, mesh_worlds):
        if job.w_geo or job.w_attr or job.w_mat:
            rd.diagnostics.extend(job.w_geo)
            rd.diagnostics.extend(job.w_attr)
            rd.diagnostics.extend(job.w_mat)
        pkey, spath = job.pkey, job.spath
        src = world_k if len(job.placements) == 1 else None
        for g in groups:                     # (mesh_batch filled every field but these)
            if len(g["triangles"]) == 0:
                rd.warn(job.shown, "mesh has no triangles after reading; skipped")
                continue
            if pkey is None:
                proxies = (spath,) * len(g["instances"])     # (several for a point-instanced mesh)
            else:
                ipaths = g["instance_paths"]
                proxies = tuple(_reroot(spath, pkey, ip) for ip in ipaths)
                g["path"] = proxies[0]
                g["asset_path"] = _asset_path(stage, ipaths[0], spath, pkey)
            if pkey is None and job.prototype is not None:
                pi_records.append(len(mesh_records))
            mesh_records.append(sc.MeshData.from_fields(g))
            flat_src.append(src)
            mesh_paths.append(proxies)
            if spath in rd.mesh_light_prims:
                mesh_light_paths.append(proxies)
    for tname, paths in rd.unsupported.items():
        rd.warn(paths[0], f"{len(paths)} {tname} gprim(s) are not meshes and are not baked")

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage))

    # 3. bounds (now) and the flat world-space triangle arrays (deferred: computed on first use)
    counts = [m.n_triangles * len(m.instances) for m in mesh_records]
    T = int(sum(counts))
    mesh_bounds = [None] * len(mesh_records)
    lo_rows, hi_rows = [], []
    for w, kk, rr in _runs(flat_src):
        lo_rows.append(w.lo[kk])
        hi_rows.append(w.hi[kk])
        for r, k in zip(rr, kk):
            mesh_bounds[r] = (w.lo[k], w.hi[k])
    for i, src in enumerate(flat_src):
        if src is None:
            m = mesh_records[i]
            used = np.zeros(len(m.points), dtype=bool)
            used[m.triangles.reshape(-1)] = True
            Wp = np.matmul(m.points[None], m.instances[:, :3, :3]) + m.instances[:, None, 3, :3]   # as _flat_arrays
            wu = Wp[:, used].reshape(-1, 3)
            mesh_bounds[i] = (wu.min(0), wu.max(0))
            lo_rows.append(mesh_bounds[i][0][None])
            hi_rows.append(mesh_bounds[i][1][None])
    if T:
        bounds_min = np.concatenate(lo_rows).min(axis=0)
        bounds_max = np.concatenate(hi_rows).max(axis=0)
    else:
        bounds_min, bounds_max = np.zeros(3), np.zeros(3)
    flat = sc.Deferred(lambda: _flat_arrays(mesh_records, flat_src, counts), T)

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
                                   (bounds_min, bounds_max), mesh_records)
    pi_global = [mesh_records[i].path for i in pi_records if mesh_records[i].receive == schema.RECEIVE_GLOBAL_GRID]
    if pi_global and not any(v.kind == schema.PROBE_GLOBAL for v in probes):
        rd.warn(pi_global[0], f"{len(pi_global)} point-instanced mesh(es) are lit by the global light grid, but "
                              f"the stage has no global probe volume: they get no baked light")
    settings = rd.read_settings(by_type[schema.BAKE_SETTINGS])

    used = [lyr for lyr in stage.GetUsedLayers() if not lyr.anonymous]
    ids = [_layer_path(root_layer)] + sorted({_layer_path(lyr) for lyr in used} - {_layer_path(root_layer)})

    h = _Hasher()
    h.add(HASH_VERSION, mpu, up, time_value, _meta_bytes(rd.mesh_hash.meta), rd.mesh_hash.digests())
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
        h.add(pv.path, pv.kind, pv.bounds_min, pv.bounds_max, pv.target_meshes, pv.target_instances,
              pv.spacing, pv.resolution,
              pv.min_spacing, pv.max_spacing)
    h.add(repr(settings))

    return sc.BakeScene(
        stage_path=stage_path, layer_identifiers=tuple(ids), meters_per_unit=mpu, up_axis=up,
        time_code=time_value, meshes=tuple(mesh_records), materials=tuple(rd.materials), lights=lights,
        light_sets=light_sets, doors=doors, probe_volumes=probes, settings=settings,
        tri_vertices=flat, tri_mesh=flat, tri_local=flat, tri_instance=flat,
        tri_material=flat, bounds_min=bounds_min, bounds_max=bounds_max,
        diagnostics=tuple(rd.diagnostics), input_hash=h.hexdigest())
