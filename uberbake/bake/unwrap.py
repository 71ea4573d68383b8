"""Lightmap UVs and atlas layout: one unwrap per mesh, one rectangle per placement.

Policy (docs/lightmaps.md has the long form):

* Only meshes with ``receive == 'lightmap'`` get UVs. When the mesh carries its
  lightmap primvar (``mesh.lightmap_uv in mesh.uv_sets``) those UVs are used as
  authored (validated finite; if they leave [0,1]^2 they are normalised by the
  mesh's UV bounding box with one uniform scale, keeping their aspect and layout).
  Otherwise the mesh is unwrapped with xatlas, **once per MeshData** (per prototype):
  all instances share the chart UVs (``Atlas.mesh_uv``) and differ only by their
  scale-offset.
* Each placement (mesh instance) gets its own rectangle in a page; atlas UV =
  chart UV * (sx, sy) + (ox, oy). The rectangle is sized so that the instance's
  *world-space* area gets ``texels_per_unit * texel_density_scale`` texels per unit:
  the instance scale is measured from the flat world triangles
  (s_i = sqrt(world area / object area), exact for uniform scale, the area-average
  for non-uniform scale).
* xatlas is called with ``texels_per_unit = density * s_ref`` (object units) for a
  reference instance scale s_ref, so its chart padding is exactly
  ``settings.padding`` texels at s_ref. Instances with s_i >= s_ref get that layout
  magnified by s_i / s_ref (padding too, never less than asked); smaller ones get the
  reference size (more texels per unit than asked, never fewer, and never padding
  below ``padding``). s_ref minimises a model of the total pixel area
  (``_reference_scale``); it is the only scale when instances share one. The
  reference rectangle reproduces xatlas's pixel grid exactly (integer origin).
* Rectangles (+ ``ceil(padding / 2)`` texels on every side for xatlas layouts, whose
  charts already sit half a texel inside, so neighbouring placements are ``padding``
  apart like xatlas's charts; + ``padding`` for authored UVs) are packed with a first-fit
  decreasing-height shelf packer into pages of at most ``settings.max_page_size``;
  pages are trimmed to their used extent (rounded up to a multiple of 4).
* A placement that would not fit a page is shrunk to fit (its density drops); a
  ``Diagnostic`` is appended to the optional ``diagnostics`` list.
* Unwraps are cached by a content hash of (points, triangles, options) in
  ``cache_dir`` as ``xatlas-<sha256>.npz``.

Pixel convention: see ``uberbake.bake.receivers``.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np

from uberbake.bake.receivers import Atlas
from uberbake.errors import BakeInputError
from uberbake.scene import BakeScene, Diagnostic
from uberbake.settings import BakeSettings

_CACHE_VERSION = "uberbake-xatlas-1"
_UV_TOL = 1e-3          # authored UVs within [-tol, 1+tol] are taken as they are


@dataclass(frozen=True)
class ChartLayout:
    """Chart UVs of one mesh.

    uv : (t, 3, 2) float32 per-corner chart UVs in [0,1]^2, v up.
    width, height : float, the size in texels of the unit square at the reference
        scale (the smallest instance), i.e. xatlas's atlas size.
    authored : bool.
    """

    uv: np.ndarray
    width: float
    height: float
    authored: bool


# -- xatlas -----------------------------------------------------------------------------
# xatlas's internal task scheduler deadlocks now and then (seen here: a bake stuck
# forever in a futex inside Atlas.generate, intermittently, on inputs that unwrap
# fine on the next try). Unwraps therefore run in a separate worker process with
# a time limit: a hung worker is killed and the unwrap retried in a fresh one.
# The worker is a plain subprocess running ``xatlas_worker.py`` (numpy and xatlas only),
# not a multiprocessing one: a spawn worker re-imports the caller's main script, so a
# pipeline script without an ``if __name__ == "__main__":`` guard ran itself again there
# and every unwrap failed as if xatlas had hung.
XATLAS_TIMEOUT_S = 120.0
XATLAS_TRIES = 3
_WORKER = None
_AT_EXIT = False
_WORKER_LOCK = threading.Lock()
_WORKER_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "xatlas_worker.py")
_WORKER_CODE = ("import importlib.util, sys; s = importlib.util.spec_from_file_location('uberbake_xatlas_worker', "
                "sys.argv[1]); m = importlib.util.module_from_spec(s); s.loader.exec_module(m); m.serve()")


class _WorkerDied(Exception):
    pass


class _Worker:
    """One xatlas worker process and its pipes (``xatlas_worker`` has the protocol)."""

    def __init__(self):
        import subprocess

        self.owner = os.getpid()             # a forked child must not share these pipes
        self.err = tempfile.TemporaryFile()
        from multiprocessing import spawn

        # the interpreter multiprocessing would start (sys.executable, unless a host
        # application that embeds Python set another with multiprocessing.set_executable)
        exe = os.fsdecode(spawn.get_executable())
        self.proc = subprocess.Popen([exe, "-c", _WORKER_CODE, _WORKER_FILE], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.err, bufsize=0)

    def call(self, args, limit: float):
        """The worker's answer to one request, waiting at most ``limit`` seconds: raises
        TimeoutError, or _WorkerDied (with the end of its stderr) when it exits."""
        import select
        import struct

        from uberbake.bake.xatlas_worker import write_message

        try:
            write_message(self.proc.stdin, args)
        except (BrokenPipeError, OSError):
            raise _WorkerDied(self._stderr_tail()) from None
        deadline = time.monotonic() + limit
        fd = self.proc.stdout.fileno()
        buf = bytearray()
        need = 8
        while True:
            while len(buf) < need:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                ready, _, _ = select.select([fd], [], [], left)
                if not ready:
                    continue
                chunk = os.read(fd, max(need - len(buf), 1 << 16))
                if not chunk:
                    raise _WorkerDied(self._stderr_tail())
                buf += chunk
            if need == 8:
                need = 8 + struct.unpack("<Q", bytes(buf[:8]))[0]
                continue
            return pickle.loads(bytes(buf[8:need]))

    def _stderr_tail(self) -> str:
        try:
            self.proc.wait(timeout=5)
        except Exception:  # still running: its output so far
            pass
        self.err.seek(0)
        text = self.err.read().decode("utf-8", "replace").strip()
        return text.splitlines()[-1] if text else f"exit status {self.proc.returncode}"

    def close(self, kill: bool = False):
        try:
            if kill:
                self.proc.kill()
            else:
                self.proc.stdin.close()          # the worker exits at the end of its input
            self.proc.wait(timeout=10)
        except Exception:  # pragma: no cover - already gone, or stuck: kill it
            self.proc.kill()
        for f in (self.proc.stdout, self.err):
            try:
                f.close()
            except OSError:  # pragma: no cover
                pass


def _worker() -> _Worker:
    global _WORKER, _AT_EXIT
    if _WORKER is not None and _WORKER.owner != os.getpid():
        _WORKER = None                       # inherited through fork: the parent's, left alone
    if _WORKER is None or _WORKER.proc.poll() is not None:
        if _WORKER is not None:
            _WORKER.close(kill=True)
        if not _AT_EXIT:                     # once per process, however often workers restart
            import atexit

            atexit.register(_shutdown_worker)
            _AT_EXIT = True
        _WORKER = _Worker()
    return _WORKER


def _shutdown_worker():
    """At exit: let the worker finish (it exits when its input closes)."""
    global _WORKER
    if _WORKER is not None and _WORKER.owner == os.getpid():
        _WORKER.close()
        _WORKER = None


def _kill_worker():
    global _WORKER
    if _WORKER is not None:
        _WORKER.close(kill=True)
        _WORKER = None


def _xatlas_unwrap(points: np.ndarray, triangles: np.ndarray, texels_per_unit: float,
                   padding: int) -> tuple[np.ndarray, int, int]:
    """Run xatlas on one mesh (the only xatlas call; tests monkeypatch it to count calls).

    points : (v, 3) float32; triangles : (t, 3) uint32; texels_per_unit in object units.
    Returns (uv (t, 3, 2) float32 normalised xatlas UVs, x right / y down, width, height).
    Raises RuntimeError when xatlas produces nothing usable, does not finish, or its worker
    process cannot run.
    """
    limit = XATLAS_TIMEOUT_S + 1e-3 * len(triangles)
    args = (np.ascontiguousarray(points, np.float32), np.ascontiguousarray(triangles, np.uint32),
            float(texels_per_unit), int(padding))
    died = None
    with _WORKER_LOCK:
        for _ in range(XATLAS_TRIES):
            try:
                status, value = _worker().call(args, limit)
            except TimeoutError:
                _kill_worker()
                continue
            except _WorkerDied as e:
                _kill_worker()
                died = str(e)
                continue
            if status == "ok":
                return value
            raise RuntimeError(value)      # xatlas's own verdict on the mesh: no retry
    if died is not None:
        raise RuntimeError(f"the xatlas worker process failed {XATLAS_TRIES} times: {died}")
    raise RuntimeError(f"xatlas did not finish within {limit:.0f} s, {XATLAS_TRIES} tries")


def _cache_key(points32: np.ndarray, tris32: np.ndarray, texels_per_unit: float, padding: int) -> str:
    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(points32).tobytes())
    h.update(np.ascontiguousarray(tris32).tobytes())
    h.update(repr((float(texels_per_unit), int(padding), True)).encode())
    return h.hexdigest()


def unwrap_mesh(points: np.ndarray, triangles: np.ndarray, texels_per_unit: float, padding: int,
                *, cache_dir: str | None = None, path: str = "") -> ChartLayout:
    """Unwrap one mesh with xatlas (cached by content when ``cache_dir`` is given).

    points : (v, 3) float object space; triangles : (t, 3) int; texels_per_unit : texels
    per object unit at the reference scale; padding : texels between charts.
    Raises BakeInputError naming ``path`` when the mesh cannot be unwrapped.
    """
    # xatlas has fixed epsilons: hand it the mesh at unit size (centred, so float32
    # keeps its precision far from the origin too) with the density scaled to match.
    pts = np.asarray(points, np.float64)
    lo, hi = (pts.min(0), pts.max(0)) if len(pts) else (np.zeros(3), np.ones(3))
    extent = float(np.max(hi - lo))
    if not extent > 0:
        raise BakeInputError("mesh has zero extent; it cannot be unwrapped for its lightmap", prim=path)
    p32 = np.ascontiguousarray((pts - 0.5 * (lo + hi)) / extent, np.float32)
    texels_per_unit = float(texels_per_unit) * extent
    t32 = np.ascontiguousarray(triangles, np.uint32)
    file = None
    if cache_dir:
        file = os.path.join(cache_dir, f"xatlas-{_cache_key(p32, t32, texels_per_unit, padding)}.npz")
        if os.path.exists(file):
            try:
                with np.load(file) as z:
                    uv, w, h = z["uv"], int(z["width"]), int(z["height"])
                if uv.shape == (t32.shape[0], 3, 2) and np.isfinite(uv).all():
                    return _layout_from_xatlas(uv, w, h)
            except (OSError, KeyError, ValueError):
                pass   # a broken cache entry is recomputed
    try:
        uv, w, h = _xatlas_unwrap(p32, t32, texels_per_unit, padding)
    except (RuntimeError, ValueError) as e:
        raise BakeInputError(f"xatlas cannot unwrap this mesh for its lightmap ({e})", prim=path) from None
    if not (_uv_area(_layout_from_xatlas(uv, w, h).uv) > 0):
        raise BakeInputError("xatlas produced zero-area lightmap UVs (degenerate mesh)", prim=path)
    if file:
        os.makedirs(cache_dir, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".npz")
        os.close(fd)
        np.savez(tmp, uv=uv, width=w, height=h)
        os.replace(tmp, file)
    return _layout_from_xatlas(uv, w, h)


def _layout_from_xatlas(uv: np.ndarray, w: int, h: int) -> ChartLayout:
    chart = np.empty_like(uv, dtype=np.float32)
    chart[..., 0] = uv[..., 0]
    chart[..., 1] = 1.0 - uv[..., 1]          # xatlas rows go down; chart v goes up
    return ChartLayout(np.clip(chart, 0.0, 1.0), float(w), float(h), False)


def _uv_area(uv: np.ndarray) -> float:
    """Total unsigned area of (t, 3, 2) UV triangles."""
    e1 = uv[:, 1].astype(np.float64) - uv[:, 0]
    e2 = uv[:, 2].astype(np.float64) - uv[:, 0]
    return float(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())


def authored_layout(uv: np.ndarray, object_area: float, texels_per_unit: float, path: str = "") -> ChartLayout:
    """Validate authored lightmap UVs (t, 3, 2) and size them for ``texels_per_unit``.

    UVs outside [0,1]^2 (beyond 1e-3) are normalised by their bounding box with one
    uniform scale (aspect and layout kept). The unit square's size in texels is
    ``texels_per_unit * sqrt(object_area / uv_area)`` on both axes.
    """
    uv = np.asarray(uv, np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2):
        raise BakeInputError(f"lightmap UVs have shape {uv.shape}, expected (t, 3, 2)", prim=path)
    if not np.isfinite(uv).all():
        raise BakeInputError("authored lightmap UVs contain NaN or Inf", prim=path)
    lo, hi = uv.reshape(-1, 2).min(0), uv.reshape(-1, 2).max(0)
    if (lo < -_UV_TOL).any() or (hi > 1.0 + _UV_TOL).any():
        ext = float((hi - lo).max())
        if ext <= 0:
            raise BakeInputError("authored lightmap UVs are all one point", prim=path)
        uv = (uv - lo) / ext
    uv = np.clip(uv, 0.0, 1.0)
    area = _uv_area(uv)
    if area <= 1e-12:
        raise BakeInputError("authored lightmap UVs have zero area", prim=path)
    side = texels_per_unit * np.sqrt(object_area / area)
    return ChartLayout(uv.astype(np.float32), float(side), float(side), True)


# -- geometry helpers --------------------------------------------------------------------
def _tri_areas(corners: np.ndarray) -> np.ndarray:
    """(n,) float64 areas of (n, 3, 3) triangles."""
    c = np.asarray(corners, np.float64)
    return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)


def _lightmapped(scene: BakeScene) -> np.ndarray:
    """(M,) bool: meshes that receive a lightmap and have at least one instance."""
    return np.array([m.receive == "lightmap" and m.instances.shape[0] > 0 and m.n_triangles > 0
                     for m in scene.meshes], bool)


def _instance_world_areas(scene: BakeScene, lm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Placement offsets (M+1,) per mesh and world area (I,) of each placement."""
    counts = np.array([m.instances.shape[0] if lm[i] else 0 for i, m in enumerate(scene.meshes)], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    areas = np.zeros(int(offsets[-1]), np.float64)
    if scene.n_triangles and areas.size:
        tm = scene.tri_mesh.astype(np.int64)
        sel = lm[tm]
        key = offsets[tm[sel]] + scene.tri_instance[sel].astype(np.int64)
        areas = np.bincount(key, weights=_tri_areas(scene.tri_vertices[sel]), minlength=areas.size)
    return offsets, areas


def chart_estimate(points: np.ndarray, triangles: np.ndarray, crease_degrees: float = 45.0):
    """Rough chart structure of a mesh without unwrapping it.

    Faces are joined across manifold edges whose dihedral angle is below
    ``crease_degrees``; returns (n_charts int, seam_length float): the number of
    joined components and the summed length of chart borders (open edges once,
    crease / non-manifold edges twice), in object units.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tri = np.asarray(triangles, np.int64)
    t = tri.shape[0]
    if t == 0:
        return 0, 0.0
    c = np.asarray(points, np.float64)[tri]
    fn = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    e = np.sort(np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], 1).reshape(-1, 2), axis=1)
    face = np.repeat(np.arange(t), 3)
    length = np.linalg.norm(np.asarray(points, np.float64)[e[:, 0]] - np.asarray(points, np.float64)[e[:, 1]], axis=1)
    _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    shared = cnt[inv[order]] == 2
    a = order[shared][0::2]
    b = order[shared][1::2]
    smooth = (fn[face[a]] * fn[face[b]]).sum(1) >= np.cos(np.radians(crease_degrees))
    g = coo_matrix((np.ones(int(smooth.sum())), (face[a][smooth], face[b][smooth])), shape=(t, t))
    n_charts = int(connected_components(g, directed=False)[0])
    seam = float(length[cnt[inv] != 2].sum() + length[a][~smooth].sum() * 2 + 0.0)
    return n_charts, seam


def estimate_texels(scene: BakeScene, settings: BakeSettings) -> int:
    """Texel count the lightmaps will have, estimated without unwrapping.

    Sum over lightmapped instances of world area * d^2 plus one texel per texel of
    chart border (seams from ``chart_estimate``, scaled by the instance) for the
    partly covered texels conservative rasterisation adds, with
    d = texels_per_unit * texel_density_scale. Instances smaller than their mesh's
    reference scale are counted at the reference (see ``build_atlas``).
    """
    lm = _lightmapped(scene)
    offsets, areas = _instance_world_areas(scene, lm)
    tpu = settings.texels_per_unit(scene.meters_per_unit)
    total = 0.0
    for i, m in enumerate(scene.meshes):
        if not lm[i]:
            continue
        obj_area = float(_tri_areas(m.points[m.triangles]).sum())
        if obj_area <= 0:
            continue
        d = tpu * m.texel_density_scale
        n_charts, seam = chart_estimate(m.points, m.triangles)
        s = np.sqrt(areas[offsets[i]:offsets[i + 1]] / obj_area)
        s = np.maximum(s, _reference_scale(s, obj_area, n_charts, d, settings.padding))
        total += float((s ** 2).sum() * obj_area * d * d + s.sum() * seam * d)
    return int(np.ceil(total))


def _reference_scale(s: np.ndarray, obj_area: float, n_charts: int, density: float, pad: int) -> float:
    """The instance scale at which to unwrap a mesh shared by instances of scales ``s``.

    Charts are packed once, with ``pad`` texels of padding at the reference scale; an
    instance of scale s_i >= s_ref is that layout magnified by s_i / s_ref (padding
    too), a smaller one is drawn at the reference size (never fewer texels than asked).
    Minimises the modelled total pixel area over the candidates s_ref in ``s``, with
    pixels(s_ref) = n_charts * (sqrt(obj_area / n_charts) * density * s_ref + pad + 1)^2.
    """
    cand = np.unique(s)
    if cand.size == 1:
        return float(cand[0])
    nc = max(int(n_charts), 1)
    base = nc * (np.sqrt(obj_area / nc) * density * cand + pad + 1) ** 2          # (c,)
    k = np.maximum(s[None, :], cand[:, None]) / cand[:, None]                       # (c, k)
    cost = base * (k ** 2).sum(1)
    return float(cand[int(np.argmin(cost))])


# -- packing -----------------------------------------------------------------------------
def pack_rectangles(sizes: np.ndarray, max_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-fit decreasing-height shelf packing into pages of at most ``max_size``.

    sizes : (n, 2) int (width, height), each <= max_size.
    Returns page (n,) int32, xy (n, 2) int32 top-left corner in the page, and
    page_sizes (P, 2) int32 (width, height), trimmed to the used extent and rounded
    up to a multiple of 4 (capped at max_size). Deterministic.
    """
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    n = sizes.shape[0]
    if n == 0:
        return np.zeros(0, np.int32), np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int32)
    if (sizes > max_size).any() or (sizes <= 0).any():
        raise ValueError("rectangle larger than a page or empty")
    total = float((sizes[:, 0] * sizes[:, 1]).sum())
    width = int(min(max_size, max(sizes[:, 0].max(), np.ceil(np.sqrt(total / 0.85)))))
    page, xy = _shelf_pack(sizes, width, max_size)
    if page.max() > 0 and width < max_size:
        page, xy = _shelf_pack(sizes, max_size, max_size)
    n_pages = int(page.max()) + 1
    far = xy + sizes
    page_sizes = np.zeros((n_pages, 2), np.int64)
    np.maximum.at(page_sizes, page, far)
    page_sizes = np.minimum(-(-page_sizes // 4) * 4, max_size)
    return page.astype(np.int32), xy.astype(np.int32), page_sizes.astype(np.int32)


def _shelf_pack(sizes: np.ndarray, width: int, max_height: int):
    n = sizes.shape[0]
    order = np.lexsort((np.arange(n), -sizes[:, 0], -sizes[:, 1]))   # tall first, then wide
    page = np.zeros(n, np.int64)
    xy = np.zeros((n, 2), np.int64)
    cap = 64
    sh_page = np.zeros(cap, np.int64)
    sh_y = np.zeros(cap, np.int64)
    sh_h = np.zeros(cap, np.int64)
    sh_x = np.zeros(cap, np.int64)
    n_sh = 0
    cur_page, page_top = 0, 0
    for r in order:
        w, h = int(sizes[r, 0]), int(sizes[r, 1])
        fit = np.flatnonzero((width - sh_x[:n_sh] >= w) & (sh_h[:n_sh] >= h))
        if fit.size:
            s = int(fit[0])
        else:
            if page_top + h > max_height:
                cur_page, page_top = cur_page + 1, 0
            if n_sh == cap:
                cap *= 2
                sh_page, sh_y, sh_h, sh_x = (np.resize(a, cap) for a in (sh_page, sh_y, sh_h, sh_x))
            s = n_sh
            sh_page[s], sh_y[s], sh_h[s], sh_x[s] = cur_page, page_top, h, 0
            page_top += h
            n_sh += 1
        page[r] = sh_page[s]
        xy[r] = (sh_x[s], sh_y[s])
        sh_x[s] += w
    return page, xy


# -- the atlas ---------------------------------------------------------------------------
def build_atlas(scene: BakeScene, settings: BakeSettings, *, cache_dir: str | None = None,
                progress=None, diagnostics: list | None = None) -> Atlas:
    """Lightmap UVs for every lightmapped mesh and a packed atlas of its placements.

    scene : the bake scene; settings : texels_per_metre, max_page_size, padding.
    cache_dir : folder for cached xatlas unwraps (None = no cache).
    progress : optional ``progress(stage, done, total)`` callback (stage 'unwrap').
    diagnostics : optional list; a ``uberbake.scene.Diagnostic`` warning is appended
        for each placement shrunk to fit a page.
    Returns an ``Atlas`` (see uberbake.bake.receivers). Raises BakeInputError naming
    the mesh when a mesh cannot be unwrapped or has zero area.
    """
    pad = int(settings.padding)
    max_page = int(settings.max_page_size)
    # Empty texels kept on each side of a placement's unit square: xatlas keeps its
    # charts 0.5 texel inside its atlas, so ceil(pad/2) puts neighbouring placements'
    # charts about ``pad`` apart; authored UVs may touch the square's border: ``pad``.
    margin_x, margin_a = (pad + 1) // 2, pad
    limit = max_page - 2 * margin_a - 1      # largest chart rectangle (before ceil)
    if limit < 1:
        raise BakeInputError(f"max_page_size {max_page} leaves no room with padding {pad}")
    tpu = float(settings.texels_per_unit(scene.meters_per_unit))
    if not (tpu > 0 and np.isfinite(tpu)):
        raise BakeInputError(f"texel density {tpu} texels per unit is not positive")
    lm = _lightmapped(scene)
    offsets, world_area = _instance_world_areas(scene, lm)
    n_place = int(offsets[-1])
    meshes = scene.meshes
    mesh_uv: list = [None] * len(meshes)
    authored = [False] * len(meshes)
    rect_wh = np.zeros((n_place, 2), np.float64)       # chart rectangle size in texels (float)
    place_mesh = np.zeros(n_place, np.int32)
    place_inst = np.zeros(n_place, np.int32)
    margin = np.zeros(n_place, np.int64)
    todo = np.flatnonzero(lm)
    for done, mi in enumerate(todo):
        m = meshes[mi]
        if progress is not None:
            progress("unwrap", done, len(todo))
        obj_area = float(_tri_areas(m.points[m.triangles]).sum())
        wa = world_area[offsets[mi]:offsets[mi + 1]]
        if not (obj_area > 0) or not (wa > 0).all():
            raise BakeInputError("lightmapped mesh has zero surface area", prim=m.path)
        s = np.sqrt(wa / obj_area)                    # per-instance linear scale
        density = tpu * float(m.texel_density_scale)  # texels per world unit
        s_ref = float(s.min())
        if s.size > 1 and float(s.max()) > s_ref * 1.0001:
            s_ref = _reference_scale(s, obj_area, chart_estimate(m.points, m.triangles)[0], density, pad)
        if m.lightmap_uv in m.uv_sets:
            layout = authored_layout(m.uv_sets[m.lightmap_uv], obj_area, density * s_ref, m.path)
        else:
            t_obj = density * s_ref
            layout = unwrap_mesh(m.points, m.triangles, t_obj, pad, cache_dir=cache_dir, path=m.path)
            for _ in range(3):                        # too big for a page: unwrap coarser
                big = max(layout.width, layout.height)
                if big <= limit:
                    break
                t_obj *= 0.97 * limit / big
                layout = unwrap_mesh(m.points, m.triangles, t_obj, pad, cache_dir=cache_dir, path=m.path)
            if t_obj < density * s_ref and diagnostics is not None:
                diagnostics.append(Diagnostic(
                    "warning", m.path, f"lightmap does not fit a {max_page} page at full density; "
                    f"texel density reduced by {t_obj / (density * s_ref):.3f}"))
        mesh_uv[mi] = layout.uv
        authored[mi] = layout.authored
        k = np.maximum(s, s_ref) / s_ref
        big = max(layout.width, layout.height) * k
        shrink = big > limit
        if shrink.any() and diagnostics is not None:
            for ii in np.flatnonzero(shrink):
                diagnostics.append(Diagnostic(
                    "warning", m.instance_paths[ii] or m.path,
                    f"lightmap of {big[ii]:.0f} texels does not fit a {max_page} page; "
                    f"texel density reduced by {limit / big[ii]:.3f}"))
        k = np.where(shrink, k * limit / np.maximum(big, 1e-30), k)
        sl = slice(offsets[mi], offsets[mi + 1])
        rect_wh[sl, 0] = layout.width * k
        rect_wh[sl, 1] = layout.height * k
        place_mesh[sl] = mi
        margin[sl] = margin_a if layout.authored else margin_x
        place_inst[sl] = np.arange(m.instances.shape[0])
    if progress is not None:
        progress("unwrap", len(todo), len(todo))

    alloc = np.ceil(rect_wh - 1e-6).astype(np.int64) + 2 * margin[:, None]
    page, xy, page_sizes = pack_rectangles(alloc, max_page)
    origin = xy.astype(np.float64) + margin[:, None]              # chart square top-left, pixels
    pw = page_sizes[page, 0].astype(np.float64) if n_place else np.zeros(0)
    ph = page_sizes[page, 1].astype(np.float64) if n_place else np.zeros(0)
    so = np.stack([rect_wh[:, 0] / np.maximum(pw, 1), rect_wh[:, 1] / np.maximum(ph, 1),
                   origin[:, 0] / np.maximum(pw, 1),
                   1.0 - (origin[:, 1] + rect_wh[:, 1]) / np.maximum(ph, 1)], 1).astype(np.float32)

    tri_page, tri_uv_px = _flat_triangles(scene, lm, offsets, mesh_uv, page, origin, rect_wh)
    util = np.zeros(page_sizes.shape[0], np.float64)
    on = tri_page >= 0
    if on.any():
        q = tri_uv_px[on].astype(np.float64)
        e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
        a = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        util = np.bincount(tri_page[on], weights=a, minlength=page_sizes.shape[0])
        util = util / np.maximum(page_sizes[:, 0].astype(np.float64) * page_sizes[:, 1], 1.0)
    return Atlas(page_sizes=page_sizes, mesh_uv=tuple(mesh_uv), mesh_uv_authored=tuple(authored),
                 placement_page=page.astype(np.int32), placement_scale_offset=so,
                 placement_mesh=place_mesh, placement_instance=place_inst,
                 tri_page=tri_page, tri_uv_px=tri_uv_px, texels_per_unit=tpu,
                 utilisation=np.minimum(util, 1.0))


def _flat_triangles(scene, lm, offsets, mesh_uv, page, origin, rect_wh):
    """tri_page (T,) int32 and tri_uv_px (T, 3, 2) float32 for the flat scene triangles."""
    T = scene.n_triangles
    tri_page = np.full(T, -1, np.int32)
    tri_uv_px = np.zeros((T, 3, 2), np.float32)
    if T == 0 or not lm.any():
        return tri_page, tri_uv_px
    tm = scene.tri_mesh.astype(np.int64)
    sel = np.flatnonzero(lm[tm])
    counts = np.array([mesh_uv[i].shape[0] if lm[i] else 0 for i in range(len(scene.meshes))], np.int64)
    uv_off = np.concatenate([[0], np.cumsum(counts)])
    all_uv = np.concatenate([mesh_uv[i] for i in range(len(scene.meshes)) if lm[i]]).astype(np.float64)
    uv = all_uv[uv_off[tm[sel]] + scene.tri_local[sel]]          # (n, 3, 2)
    pl = offsets[tm[sel]] + scene.tri_instance[sel].astype(np.int64)
    uv = _match_corner_order(scene, sel, pl, uv, offsets, lm)
    px = origin[pl, None, 0] + uv[..., 0] * rect_wh[pl, None, 0]
    py = origin[pl, None, 1] + (1.0 - uv[..., 1]) * rect_wh[pl, None, 1]
    tri_page[sel] = page[pl]
    tri_uv_px[sel] = np.stack([px, py], -1).astype(np.float32)
    return tri_page, tri_uv_px


def _match_corner_order(scene, sel, pl, uv, offsets, lm):
    """Swap UV corners 1 and 2 of flat triangles whose corners were listed in reverse
    (a reader may flip the winding of negatively scaled instances)."""
    dets = np.concatenate([np.linalg.det(m.instances[:, :3, :3]) for i, m in enumerate(scene.meshes) if lm[i]])
    neg = np.flatnonzero(dets[pl] < 0)
    if neg.size == 0:
        return uv
    t = sel[neg]
    meshes = scene.meshes
    expect1 = np.empty((neg.size, 3))
    expect2 = np.empty((neg.size, 3))
    tm = scene.tri_mesh[t]
    for mi in np.unique(tm):
        j = np.flatnonzero(tm == mi)
        m = meshes[mi]
        M = m.instances[scene.tri_instance[t[j]]]
        c = m.points[m.triangles[scene.tri_local[t[j]]]]          # (j, 3, 3)
        w = np.einsum("jkc,jcd->jkd", c, M[:, :3, :3]) + M[:, None, 3, :3]
        expect1[j], expect2[j] = w[:, 1], w[:, 2]
    got = scene.tri_vertices[t, 1]
    swap = np.linalg.norm(got - expect2, axis=1) < np.linalg.norm(got - expect1, axis=1)
    uv = uv.copy()
    uv[neg[swap], 1], uv[neg[swap], 2] = uv[neg[swap], 2].copy(), uv[neg[swap], 1].copy()
    return uv
