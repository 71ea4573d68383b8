"""The bake scene: a composed USD stage reduced to plain, frozen numpy arrays.

``uberbake.usd_io.read.read_stage`` builds it; everything below the USD boundary
(kernels, bakers, probes) sees only this. Conventions:

* All positions are **world space in stage units** (float64 on the host; the
  Embree wrapper converts to float32). ``meters_per_unit`` says what a unit is.
* Directions are unit float32 vectors; normals face the side that receives light
  (the front face, after ``orientation`` and negative-scale handedness are applied).
* Radiance is in the stage's radiance units, exactly as UsdLux defines emitted
  radiance (docs/radiometry.md). Colours are linear RGB.
* Triangles are listed once per *instance* in the flat arrays (what rays hit),
  while ``MeshData`` keeps one record per mesh prim or per prototype mesh, with
  ``instances`` giving its world transforms.
"""
from __future__ import annotations

import threading
from dataclasses import MISSING, dataclass, field, fields

import numpy as np


class Deferred:
    """Arrays computed together on first use: ``fn() -> dict name -> array`` runs once (thread
    safe), then the result is kept and ``fn`` dropped. ``length`` is the number of rows the
    arrays will have (so ``BakeScene.n_triangles`` needs no computation).

    ``read_stage`` passes one ``Deferred`` for the flat ray-tracing arrays of ``BakeScene``;
    anyone may pass plain arrays instead (the field then behaves as an ordinary field).
    """

    __slots__ = ("_fn", "_value", "_lock", "length")

    def __init__(self, fn, length: int):
        self._fn, self._value, self._lock, self.length = fn, None, threading.Lock(), int(length)

    @property
    def computed(self) -> bool:
        return self._fn is None

    def get(self, name: str):
        if self._fn is not None:
            with self._lock:
                if self._fn is not None:
                    self._value = self._fn()
                    self._fn = None
        return self._value[name]


class _LazyField:
    """Data descriptor for a frozen-dataclass field whose value may be a ``Deferred``: the first
    read computes it and keeps the array (reads are then a dict look-up). The field stays a
    required ``__init__`` argument; ``dataclasses.replace``, ``==``, ``repr`` and pickling see
    the computed array."""

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            raise AttributeError(self.name)        # no class-level default: the field stays required
        v = obj.__dict__[self.name]
        if isinstance(v, Deferred):
            v = v.get(self.name)
            obj.__dict__[self.name] = v
        return v

    def __set__(self, obj, value):                 # only reached from the dataclass __init__
        obj.__dict__[self.name] = value


def _resolved_state(obj) -> dict:
    """``obj.__dict__`` with every ``Deferred`` computed (for pickling / copying)."""
    return {k: (getattr(obj, k) if isinstance(v, Deferred) else v) for k, v in obj.__dict__.items()}


@dataclass(frozen=True)
class Material:
    """UsdPreviewSurface (or displayColor fallback) reduced to what a diffuse baker needs.

    diffuse : (3,) float32 linear albedo in [0,1] (constant, or the texture's mean
        when ``diffuse_texture`` is set; the texture is looked up per texel).
    emissive : (3,) float32 emitted radiance (UsdPreviewSurface emissiveColor).
    diffuse_texture / emissive_texture : resolved absolute file path or None.
    diffuse_uv / emissive_uv : primvar name the texture reads (UsdPrimvarReader varname).
    """

    path: str
    diffuse: np.ndarray
    emissive: np.ndarray
    diffuse_texture: str | None = None
    emissive_texture: str | None = None
    diffuse_uv: str = "st"
    emissive_uv: str = "st"


@dataclass(frozen=True)
class MeshData:
    """One renderable mesh (or one prototype mesh shared by instances).

    path : prim path (for a prototype mesh: the path under the first instance).
    points : (v, 3) float64 object-space points (for non-instanced meshes
        ``instances`` is a single world_from_object, so world = points @ M).
    triangles : (t, 3) int32 indices into points, counter-clockwise = front.
    face_of_triangle : (t,) int32 index of the authored face each triangle came from.
    normals : (t, 3, 3) float32 per-corner object-space shading normals.
    uv_sets : name -> (t, 3, 2) float32 per-corner UVs (every texCoord2f primvar).
    material : (t,) int32 index into BakeScene.materials (-1 = default grey).
    instances : (k, 4, 4) float64 world_from_object per placement, **row-vector**
        convention as in USD (p_world = [p, 1] @ M).
    instance_paths : k instance-root prim paths ('' for a non-instanced mesh).
    prototype : prototype path for instanced meshes, else None.
    receive : 'lightmap' | 'localGrid' | 'globalGrid' | 'none'.
    texel_density_scale : float > 0.
    lightmap_uv : primvar name for lightmap UVs; ``lightmap_uv in uv_sets`` means authored.
    casts_shadows : whether it blocks light.
    dropped_faces : count of zero-area/degenerate faces dropped while reading.
    corner_fv : (t, 3) int32 face-vertex index (position in the authored
        faceVertexIndices) of each triangle corner, so per-corner data (lightmap
        UVs) can be written back as a faceVarying primvar. None if unknown.
    n_face_vertices : length of the authored faceVertexIndices.
    asset_path : for a prototype mesh, its prim path inside the referenced asset
        (where an asset pipeline authors its lightmap UVs), else None.
    """

    path: str
    points: np.ndarray
    triangles: np.ndarray
    face_of_triangle: np.ndarray
    normals: np.ndarray
    uv_sets: dict
    material: np.ndarray
    instances: np.ndarray
    instance_paths: tuple
    prototype: str | None = None
    receive: str = "lightmap"
    texel_density_scale: float = 1.0
    lightmap_uv: str = "uberLightmapST"
    casts_shadows: bool = True
    dropped_faces: int = 0
    corner_fv: np.ndarray | None = None
    n_face_vertices: int = 0
    asset_path: str | None = None

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @classmethod
    def from_fields(cls, values: dict) -> "MeshData":
        """``MeshData(**values)`` without the frozen dataclass's per-field ``object.__setattr__``
        (the reader makes one per mesh, with every field: 0.35 instead of 4.5 us). Fields not
        given take their defaults; an unknown or missing required field raises TypeError as the
        constructor does."""
        obj = object.__new__(cls)
        if values.keys() == _MESH_FIELDS:         # every field given (the reader's records)
            obj.__dict__.update(values)
            return obj
        d = _MESH_DEFAULTS.copy()
        d.update(values)
        if d.keys() != _MESH_FIELDS:
            raise TypeError(f"MeshData: unknown fields {sorted(d.keys() - _MESH_FIELDS)}, "
                            f"missing {sorted(_MESH_FIELDS - d.keys())}")
        obj.__dict__.update(d)
        return obj


_MESH_FIELDS = frozenset(f.name for f in fields(MeshData))
_MESH_DEFAULTS = {f.name: f.default for f in fields(MeshData) if f.default is not MISSING}


@dataclass(frozen=True)
class Light:
    """A UsdLux light, with emitted radiance already computed per the UsdLux schema.

    kind : 'rect' | 'disk' | 'sphere' | 'cylinder' | 'distant' | 'dome'.
    world_from_light : (4, 4) float64, row-vector convention. The light's local
        frame: rect/disk emit toward local -Z; cylinder axis is local X.
    radiance : (3,) float64 emitted radiance L (intensity * 2^exposure * color *
        temperature colour, divided by world-space area when normalize is on; for a
        distant light, divided by pi sin^2(angle/2) when normalize is on).
    width, height : rect size (local units); radius : disk/sphere/cylinder;
        length : cylinder; angle : distant angular diameter in degrees.
    texture : dome/rect texture file (resolved path) or None.
    shaping_cone_angle : degrees (180 = no cone); shaping_cone_softness in [0,1];
        shaping_focus, shaping_focus_tint as UsdLux ShapingAPI.
    direct : 'baked' (direct + indirect baked) or 'runtime' (only bounces baked).
    light_link : (n_meshes,) bool, meshes the light illuminates.
    shadow_link : (n_meshes,) bool, meshes that cast shadows from this light.
    diffuse : the light's inputs:diffuse multiplier.
    """

    path: str
    kind: str
    world_from_light: np.ndarray
    radiance: np.ndarray
    width: float = 1.0
    height: float = 1.0
    radius: float = 0.5
    length: float = 1.0
    angle: float = 0.53
    texture: str | None = None
    shaping_cone_angle: float = 180.0
    shaping_cone_softness: float = 0.0
    shaping_focus: float = 0.0
    shaping_focus_tint: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direct: str = "baked"
    light_link: np.ndarray | None = None
    shadow_link: np.ndarray | None = None
    diffuse: float = 1.0


@dataclass(frozen=True)
class LightSet:
    """An UberLightSet: lights switched together at run time (or a static group)."""

    path: str
    name: str
    lights: tuple            # indices into BakeScene.lights
    dynamic: bool = True
    default_weight: np.ndarray = field(default_factory=lambda: np.ones(3))
    receiver_threshold: float = 1e-3
    max_dropped_energy: float = 0.01


@dataclass(frozen=True)
class Door:
    """An UberDoor. Opening bounds are a world-space box (min, max) around the opening."""

    path: str
    name: str
    leaf_meshes: tuple       # indices into BakeScene.meshes
    opening_min: np.ndarray
    opening_max: np.ndarray
    world_from_door: np.ndarray
    opening_local_min: np.ndarray
    opening_local_max: np.ndarray
    default_opening: float = 0.0
    receiver_threshold: float = 1e-3


@dataclass(frozen=True)
class ProbeVolume:
    """An UberProbeVolume: a local grid (around targets or within bounds) or the global tet volume."""

    path: str
    kind: str                # 'local' | 'global'
    bounds_min: np.ndarray   # world-space AABB of the (transformed) local bounds
    bounds_max: np.ndarray
    world_from_volume: np.ndarray
    target_meshes: tuple = ()
    # per target mesh, the tuple of its instance indices the targets select (an instance
    # proxy inside one instance of an instanced prop selects that instance only); () = all
    target_instances: tuple = ()
    spacing: float = 0.25
    resolution: tuple = (0, 0, 0)
    min_spacing: float = 0.5
    max_spacing: float = 4.0


@dataclass(frozen=True)
class StageSettings:
    """Values authored on an UberBakeSettings prim (None = not authored)."""

    path: str | None = None
    quality: str | None = None
    samples: int | None = None
    max_bounces: int | None = None
    seed: int | None = None
    sh_order: int | None = None
    texels_per_unit: float | None = None
    encoding: str | None = None
    output_layer: str | None = None
    image_dir: str | None = None


@dataclass(frozen=True)
class Diagnostic:
    """A non-fatal problem found while reading (dropped faces, unresolved reference...)."""

    severity: str            # 'warning' | 'error'
    prim: str
    message: str


@dataclass(frozen=True)
class BakeScene:
    """Everything a bake needs, with no reference to USD.

    Flat ray-tracing arrays (one row per world-space triangle, all instances expanded):
    tri_vertices : (T, 3, 3) float64 world-space corners.
    tri_mesh : (T,) int32 index into meshes.
    tri_local : (T,) int32 triangle index within its mesh.
    tri_instance : (T,) int32 instance index within its mesh.
    tri_material : (T,) int32 material index (-1 default grey 0.5).

    The five flat arrays may be given as one ``Deferred`` (``read_stage`` does): they are then
    computed together on the first read of any of them and kept (docs/reader.md, "Flat
    arrays"). Reading them looks the same either way; ``flat_arrays_computed`` tells which.
    """

    stage_path: str
    layer_identifiers: tuple     # every layer in the stage's layer stack + used layers
    meters_per_unit: float
    up_axis: str
    time_code: float
    meshes: tuple
    materials: tuple
    lights: tuple
    light_sets: tuple
    doors: tuple
    probe_volumes: tuple
    settings: StageSettings
    tri_vertices: np.ndarray = _LazyField()
    tri_mesh: np.ndarray = _LazyField()
    tri_local: np.ndarray = _LazyField()
    tri_instance: np.ndarray = _LazyField()
    tri_material: np.ndarray = _LazyField()
    bounds_min: np.ndarray
    bounds_max: np.ndarray
    diagnostics: tuple = ()
    input_hash: str = ""

    @property
    def n_triangles(self) -> int:
        v = self.__dict__["tri_vertices"]
        return v.length if isinstance(v, Deferred) else int(v.shape[0])

    @property
    def flat_arrays_computed(self) -> bool:
        """False while the flat arrays are still a pending ``Deferred``."""
        v = self.__dict__["tri_vertices"]
        return not isinstance(v, Deferred) or v.computed

    def __getstate__(self):
        return _resolved_state(self)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.bounds_max - self.bounds_min))
