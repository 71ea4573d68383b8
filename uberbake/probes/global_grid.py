"""Global light grid (GLG): a tetrahedral grid of SH probes over a probe volume.

Structure and rules (docs/probes.md has the full story and the measured figures):

* **Placement.** An adaptive octree over the volume bounds: cells start at
  ``max_spacing`` and split while they are within their half-diagonal plus one
  finest cell of the scene's surfaces (distance from the cell centre to a k-d tree
  of area-uniform surface samples), down to a finest size in
  ``[min_spacing, 2 min_spacing)``. Probes are the corners of the leaf cells
  (deduplicated on the finest integer lattice), jittered by 2% of the finest
  size so that no four probes are co-spherical, and clipped to the bounds.
* **Probes in solid geometry** are found with `push_out_of_geometry` (a probe
  whose random rays hit back faces more than a quarter of the time is inside)
  and moved just past the nearest back face, or dropped when still inside or
  when the move lands on top of another probe.
* **Tetrahedralisation.** ``scipy.spatial.Delaunay`` over the probe positions
  (qhull options ``DELAUNAY_OPTIONS``: scipy's default less Qz)
  (``method='delaunay'``, the default). ``method='tetwild'`` uses pytetwild's
  geometry-conforming background mesh (vertices = probes) clipped to the
  volume; it was measured and rejected as default (uniform edge length, probes
  on surfaces; see docs/probes.md).
* **Visibility against leaking.** Each tet carries a barycentric lattice of
  ``K = C(level + 3, 3)`` sample points (`sample_lattice`); ``face_visibility[t, i]``
  is a uint64 bit mask over those samples: bit k set iff probe ``tets[t, i]``
  sees sample k (one shadow ray each). Probe i's view into the tet goes
  through the face opposite it, hence the name. A query uses the mask of its
  nearest sample (restricted to samples in front of the query's normal when
  one is given), drops the probes that do not see it and renormalises the
  weights (unmodified weights when every probe is dropped).

Evaluation returns irradiance ``E(n) = max(0, sum_lm A_l L_lm Y_lm(n))`` of the
interpolated radiance SH (`uberbake.encode.sh.irradiance_at`), so it is
consistent with lightmaps and local grids.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..encode.sh import irradiance_at, project_samples
from ..sampling import stratified_2d, uniform_sphere
from .tetra import TetLocator, tet_neighbors

__all__ = ["GlobalGrid", "build_global_grid", "compute_face_visibility", "sample_lattice", "sample_surface",
           "push_out_of_geometry", "gather_probes", "octree_probe_points", "estimate_global_probes",
           "check_volume_size", "MAX_PROBES"]

#: Probe budget: a bake whose up-front estimate exceeds this many probes (all volumes) is refused.
MAX_PROBES = 2_000_000
#: Near-surface octree corners per (area / finest size^2); calibrated on generated levels
#: (docs/probe-volumes.md, Benchmark): the estimate lands within about 1.5x of the built count.
_SHELL_FACTOR = 5.5

#: Rays per probe of the inside test, and the back-face fraction above which a probe is inside.
INSIDE_RAYS = 32
BACKFACE_FRACTION = 0.25
_RAY_CHUNK = 1 << 20
#: Shadow rays per chunk of ``compute_face_visibility`` (chunks run on the worker threads; ~100
#: bytes of temporaries a ray, so two threads in flight hold ~80 MB).
_VIS_CHUNK = 1 << 18
#: Rays per chunk of ``push_out_of_geometry``'s inside test (on the worker threads; the
#: directions are drawn before, in the calling thread, so results do not depend on it).
_INSIDE_CHUNK = 1 << 17


# -- shared placement helpers (also used by local_grid) --------------------------------------
def sample_surface(tri_vertices: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 points uniform by area over triangles (T, 3, 3); empty if no area."""
    tv = np.asarray(tri_vertices, np.float64).reshape(-1, 3, 3)
    if tv.shape[0] == 0 or n <= 0:
        return np.zeros((0, 3), np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        return np.zeros((0, 3), np.float64)
    tri = rng.choice(tv.shape[0], size=int(n), p=area / total)
    u = rng.random((int(n), 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    c = tv[tri]
    return c[:, 0] + u[:, :1] * (c[:, 1] - c[:, 0]) + u[:, 1:] * (c[:, 2] - c[:, 0])


def _surface_samples_for(tri_vertices, spacing, lo, hi, rng, cap=400_000):
    """Surface samples about spacing/2 apart over triangles touching the box [lo, hi]."""
    tv = np.asarray(tri_vertices, np.float64).reshape(-1, 3, 3)
    if tv.shape[0] == 0:
        return np.zeros((0, 3))
    tmin, tmax = tv.min(1), tv.max(1)
    near = np.all((tmax >= lo) & (tmin <= hi), axis=1)
    tv = tv[near]
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum()
    n = int(np.clip(4.0 * area / max(spacing, 1e-30) ** 2, 256, cap))
    pts = sample_surface(tv, n, rng)
    # triangle corners too, so small triangles are never missed
    return np.concatenate([pts, tv.reshape(-1, 3)[:cap]])


def push_out_of_geometry(tracer, positions: np.ndarray, rng: np.random.Generator, *,
                         margin: float, n_rays: int = INSIDE_RAYS,
                         backface_fraction: float = BACKFACE_FRACTION) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move probes out of solid geometry (or mark them for dropping).

    A probe is *inside* when more than ``backface_fraction`` of ``n_rays``
    uniform-sphere rays hit a triangle from behind. It is moved along the
    direction of its nearest back-face hit to ``margin`` past that face
    (the shortest escape among the rays), then tested again.

    Parameters
    ----------
    tracer : uberbake.raytrace.RayTracer.
    positions : (p, 3) float.
    margin : distance past the escaping face (stage units).

    Returns
    -------
    positions : (p, 3) float64 (moved where needed).
    keep : (p,) bool, False for probes still inside after the move.
    moved : (p,) bool.
    """
    pos = np.array(positions, np.float64).reshape(-1, 3)
    p = pos.shape[0]
    keep = np.ones(p, bool)
    moved = np.zeros(p, bool)
    if p == 0 or tracer.n_triangles == 0:
        return pos, keep, moved

    from ..threads import ordered_map

    per = max(1, _INSIDE_CHUNK // n_rays)              # probes per chunk on the worker threads

    def test(idx):
        dirs, _ = uniform_sphere(stratified_2d(idx.size, n_rays, rng))         # (k, r, 3), drawn here
        inside = np.empty(idx.size, bool)
        t_min = np.empty(idx.size)
        d_min = np.empty((idx.size, 3))
        push = np.empty((idx.size, 3))

        def part(a):
            """Probes a..b of idx: their rays traced, their rows of the outputs written."""
            b = min(idx.size, a + per)
            k = b - a
            o = np.repeat(pos[idx[a:b]], n_rays, axis=0)
            d = dirs[a:b].reshape(-1, 3)
            h = tracer.intersect(o, d)
            ng = h.ng.astype(np.float64)
            facing_away = h.hit & (np.einsum("ij,ij->i", d, ng) > 0)
            # a probe lying exactly on a surface (a wall, an edge, a corner) touches the
            # surfaces it sits on at t ~ 0; those hits are handled by stepping off them
            near = h.t.astype(np.float64) <= 4.0 * tracer.epsilon(o)
            back = facing_away & ~near
            frac = back.reshape(k, n_rays).mean(1)
            t = np.where(back, h.t.astype(np.float64), np.inf).reshape(k, n_rays)
            j = np.argmin(t, axis=1)
            nb = facing_away & near
            nrm = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-30)
            inside[a:b] = frac > backface_fraction
            t_min[a:b] = t[np.arange(k), j]
            d_min[a:b] = d.reshape(k, n_rays, 3)[np.arange(k), j]
            push[a:b] = (nrm * nb[:, None]).reshape(k, n_rays, 3).sum(1)

        for _ in ordered_map(part, range(0, idx.size, per)):
            pass
        return inside, t_min, d_min, push

    idx = np.arange(p)
    # 1. probes on surfaces step off them, to the front side of every surface they touch
    for _ in range(3):
        _, _, _, push = test(idx)
        on = np.linalg.norm(push, axis=1) > 0
        if not on.any():
            break
        step = push[on] / np.linalg.norm(push[on], axis=1, keepdims=True)
        pos[idx[on]] += step * margin
        moved[idx[on]] = True
        idx = idx[on]
    # 2. probes inside solid geometry move past the nearest back face, or are dropped
    idx = np.arange(p)
    inside, t, d, _ = test(idx)
    ins = idx[inside]
    if ins.size:
        pos[ins] = pos[ins] + d[inside] * (t[inside] + margin)[:, None]
        moved[ins] = True
        still, _, _, _ = test(ins)
        keep[ins[still]] = False
    return pos, keep, moved


#: qhull options of the GLG's Delaunay: scipy's default for 3-d input ("Qbb Qc Qz Q12") less
#: ``Qz``. Qz adds a point at infinity against precision errors with cospherical sites, which
#: the 2% jitter already rules out; with it, the large coplanar layers of probes clipped onto a
#: bound face (a level's floor and ceiling when the volume hugs them) took qhull 6x longer: the
#: 6x6 generated level's 58k probes 12.6 s against 2.1 s, the same tetrahedra (docs/probes.md).
DELAUNAY_OPTIONS = "Qbb Qc Q12"


def _delaunay(pos: np.ndarray) -> np.ndarray:
    """(m, 4) int32 Delaunay tetrahedra of the probes: qhull with ``DELAUNAY_OPTIONS``, and
    scipy's default options (with Qz) if that fails."""
    import scipy.spatial

    try:
        d = scipy.spatial.Delaunay(pos, qhull_options=DELAUNAY_OPTIONS)
    except scipy.spatial.QhullError:
        d = scipy.spatial.Delaunay(pos)
    return d.simplices.astype(np.int32)


def _drop_crowded(pos, keep, moved, min_dist):
    """Drop moved probes closer than min_dist to another kept probe."""
    from scipy.spatial import cKDTree
    cand = np.flatnonzero(moved & keep)
    if cand.size == 0:
        return keep
    tree = cKDTree(pos[keep])
    d, _ = tree.query(pos[cand], k=2)
    keep = keep.copy()
    keep[cand[d[:, 1] < min_dist]] = False
    return keep


# -- placement --------------------------------------------------------------------------------
def octree_probe_points(lo, hi, min_spacing: float, max_spacing: float,
                        surface_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners of an adaptive octree refined toward surface samples.

    Parameters
    ----------
    lo, hi : (3,) float box.
    min_spacing, max_spacing : float, leaf sizes lie in [min_spacing, max_spacing]
        (per axis the coarse size is shrunk to tile the box exactly).
    surface_points : (s, 3) float samples of the geometry.

    Returns
    -------
    points : (p, 3) float64 unique leaf corners.
    spacing : (p,) float64 size (longest axis) of the finest leaf touching each point.
    """
    from scipy.spatial import cKDTree
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    ext = np.maximum(hi - lo, 1e-12)
    min_spacing = max(float(min_spacing), 1e-12)
    max_spacing = max(float(max_spacing), min_spacing)
    levels = max(0, int(math.floor(math.log2(max_spacing / min_spacing) + 1e-9)))
    n0 = np.maximum(np.ceil(ext / max_spacing - 1e-9), 1).astype(np.int64)
    size0 = ext / n0                                                    # (3,) coarse cell size
    fine = size0 / 2 ** levels
    tree = cKDTree(surface_points) if len(surface_points) else None
    cells = np.stack(np.meshgrid(*[np.arange(k) for k in n0], indexing="ij"), -1).reshape(-1, 3)
    cells = cells * 2 ** levels                                         # fine-lattice corner
    leaves, leaf_level = [], []
    for level in range(levels + 1):
        step = 2 ** (levels - level)
        if level == levels or tree is None:
            leaves.append(cells); leaf_level.append(np.full(len(cells), level))
            break
        size = fine * step
        centre = lo + (cells + 0.5 * step) * fine
        dist, _ = tree.query(centre, distance_upper_bound=float(np.linalg.norm(size)) + 2 * fine.max())
        split = dist < 0.5 * np.linalg.norm(size) + fine.max()
        leaves.append(cells[~split]); leaf_level.append(np.full(int((~split).sum()), level))
        half = step // 2
        off = np.array([[i, j, k] for i in (0, half) for j in (0, half) for k in (0, half)], np.int64)
        cells = (cells[split][:, None, :] + off[None]).reshape(-1, 3)
        if cells.size == 0:
            break
    leaves = np.concatenate(leaves) if leaves else np.zeros((0, 3), np.int64)
    leaf_level = np.concatenate(leaf_level)
    step = 2 ** (levels - leaf_level)
    corner_off = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
    corners = (leaves[:, None, :] + corner_off[None] * step[:, None, None]).reshape(-1, 3)
    csize = np.repeat(step, 8).astype(np.float64) * float(fine.max())
    uniq, inv = _unique_rows(corners)
    spacing = np.full(len(uniq), np.inf)
    np.minimum.at(spacing, inv.ravel(), csize)
    return lo + uniq * fine, spacing


def _unique_rows(corners: np.ndarray):
    """``np.unique(corners, axis=0, return_inverse=True)`` for (n, 3) lattice points with
    non-negative int64 coordinates, through one int64 key per point ((x * ny + y) * nz + z sorts
    as the rows do): numpy's row-wise unique sorts structured records, ~10x slower. Falls back
    to it when the key could overflow."""
    if corners.shape[0] == 0 or corners.min() < 0:
        return np.unique(corners, axis=0, return_inverse=True)
    n = corners.max(axis=0).astype(np.float64) + 1.0
    if n[0] * n[1] * n[2] >= 2.0 ** 62:
        return np.unique(corners, axis=0, return_inverse=True)
    ny, nz = int(n[1]), int(n[2])
    key = (corners[:, 0] * ny + corners[:, 1]) * nz + corners[:, 2]
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return corners[first], inv


def sample_lattice(level: int) -> np.ndarray:
    """(K, 4) float64 barycentrics of the visibility samples of a tet, K = C(level+3, 3).

    Lattice points ``a`` (non-negative integers summing to ``level``) pulled
    inside: ``b = (a + 1/2) / (level + 2)``, so every sample is interior.
    """
    level = int(level)
    a = np.array([(i, j, k, level - i - j - k) for i in range(level + 1)
                  for j in range(level + 1 - i) for k in range(level + 1 - i - j)], np.float64)
    return (a + 0.5) / (level + 2.0)


# -- the grid -----------------------------------------------------------------------------------
@dataclass
class GlobalGrid:
    """A tetrahedral probe grid.

    positions : (p, 3) float64 probe positions (world, stage units).
    tets : (m, 4) int32 probe indices.
    neighbors : (m, 4) int32 tet across the face opposite vertex i (-1 boundary).
    face_visibility : (m, 4) uint64; bit k of ``[t, i]`` = probe ``tets[t, i]`` sees
        visibility sample k of tet t (``sample_bary[k]``). All ones = no visibility data.
    sample_bary : (K, 4) float64 visibility sample barycentrics (`sample_lattice`), K <= 64.
    spacing : (p,) float64 local probe spacing (octree leaf size; nan for tetwild).
    """

    positions: np.ndarray
    tets: np.ndarray
    neighbors: np.ndarray
    face_visibility: np.ndarray
    sample_bary: np.ndarray
    spacing: np.ndarray | None = None
    _locator: TetLocator | None = field(default=None, repr=False, compare=False)

    @property
    def n_probes(self) -> int:
        return int(self.positions.shape[0])

    @property
    def locator(self) -> TetLocator:
        if self._locator is None:
            self._locator = TetLocator(self.positions, self.tets, self.neighbors)
        return self._locator

    def weights(self, points: np.ndarray, normals: np.ndarray | None = None, *,
                use_visibility: bool = True, start=None) -> tuple[np.ndarray, np.ndarray]:
        """Tet and probe weights per query point.

        points : (n, 3) float.
        normals : (n, 3) float unit or None. When given, the visibility sample is the
            nearest one **in front of** the normal (for receivers on a surface whose
            normal points away from the geometry they lie on: walls, floors); None
            picks the nearest sample (points in the air: particles, object centres).
        Returns tet (n,) int32 (clamped to the nearest tet outside the grid, -1 only
        for an empty grid) and w (n, 4) float64 (sum 1, >= 0 outside the grid).
        """
        p = np.asarray(points, np.float64).reshape(-1, 3)
        n = p.shape[0]
        if self.tets.shape[0] == 0:
            return np.full(n, -1, np.int32), np.zeros((n, 4))
        tet, w = self.locator.locate(p, start, clamp=True)
        if not use_visibility or n == 0:
            return tet, w
        corners = self.positions[self.tets[tet]]                         # (n, 4, 3)
        samples = np.einsum("kj,njc->nkc", self.sample_bary, corners)    # (n, K, 3)
        d2 = ((samples - p[:, None, :]) ** 2).sum(-1)
        if normals is not None:
            nrm = np.asarray(normals, np.float64).reshape(-1, 3)
            side = np.einsum("nkc,nc->nk", samples - p[:, None, :], nrm)
            front = side >= 0
            any_front = front.any(1, keepdims=True)
            d2 = np.where(front | ~any_front, d2, np.inf)
        k = np.argmin(d2, axis=1).astype(np.uint64)
        bits = (self.face_visibility[tet] >> k[:, None]) & np.uint64(1)  # (n, 4)
        wv = w * bits.astype(np.float64)
        s = wv.sum(1, keepdims=True)
        ok = s[:, 0] > 1e-12
        w = np.where(ok[:, None], wv / np.where(ok, s[:, 0], 1.0)[:, None], w)
        return tet, w

    def interpolate(self, sh_coeffs: np.ndarray, points: np.ndarray, side_normals: np.ndarray | None = None,
                    *, use_visibility: bool = True) -> np.ndarray:
        """(n, nc, C) float64 radiance SH interpolated at points (see `weights`).

        sh_coeffs : (p, nc, C) float radiance SH per probe.
        side_normals : (n, 3) or None, passed to `weights` as ``normals``.
        """
        sh = np.asarray(sh_coeffs, np.float64)
        tet, w = self.weights(points, side_normals, use_visibility=use_visibility)
        if self.tets.shape[0] == 0:
            return np.zeros((len(tet),) + sh.shape[1:])
        return np.einsum("ni,nijc->njc", w, sh[self.tets[tet]])

    def evaluate(self, sh_coeffs: np.ndarray, points: np.ndarray, normals: np.ndarray, *,
                 use_visibility: bool = True, on_surface: bool = False) -> np.ndarray:
        """(n, C) float64 irradiance >= 0 at points (n, 3) for unit normals (n, 3).

        sh_coeffs : (p, nc, C) float radiance SH per probe (e.g. from `gather_probes`).
        on_surface : the points lie on static surfaces facing their normals; the
            visibility sample is then picked on the normal's side (`weights`).
        """
        nrm = np.asarray(normals, np.float64).reshape(-1, 3)
        sh = self.interpolate(sh_coeffs, points, nrm if on_surface else None,
                              use_visibility=use_visibility)
        return irradiance_at(sh, nrm)


def compute_face_visibility(tracer, positions: np.ndarray, tets: np.ndarray, sample_bary: np.ndarray,
                            *, progress: Callable[[float], None] | None = None) -> np.ndarray:
    """(m, 4) uint64 visibility masks (see `GlobalGrid`): one shadow ray per (tet, vertex, sample).

    positions : (p, 3) float; tets : (m, 4) int; sample_bary : (K, 4) float, K <= 64.
    """
    tets = np.asarray(tets, np.int64)
    m, K = tets.shape[0], sample_bary.shape[0]
    if K > 64:
        raise ValueError(f"at most 64 visibility samples per tet, got {K}")
    out = np.zeros((m, 4), np.uint64)
    if m == 0:
        return out
    from ..threads import ordered_map
    from .probe_kernels import visibility_masks, visibility_rays       # (numba: not on import)

    per = 4 * K
    step = max(1, _VIS_CHUNK // per)
    positions = np.asarray(positions, np.float64)
    sample_bary = np.asarray(sample_bary, np.float64)

    def chunk(s):
        """Trace tets s..s+step; writes only their rows of ``out``."""
        e = min(m, s + step)
        corners = np.ascontiguousarray(positions[tets[s:e]])            # (b, 4, 3)
        samples = np.einsum("kj,bjc->bkc", sample_bary, corners)         # (b, K, 3)
        n = (e - s) * per
        o, d, tfar = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.float32)
        visibility_rays(corners, np.ascontiguousarray(samples), o, d, tfar)   # corner -> sample rays
        visibility_masks(tracer.occluded(o, d, tfar=tfar), out[s:e])
        return e

    # chunks on the worker threads (numpy and the Embree call let go of the GIL); each tet's
    # rays are its own, so the masks are the same for any chunking or thread count
    for e in ordered_map(chunk, range(0, m, step)):
        if progress is not None:
            progress(e / m)
    return out


def check_volume_size(volume, lo=None, hi=None) -> None:
    """Raise BakeInputError naming ``volume.path`` when its world box has zero (or negative) size."""
    from ..errors import BakeInputError
    lo = np.asarray(volume.bounds_min if lo is None else lo, np.float64)
    hi = np.asarray(volume.bounds_max if hi is None else hi, np.float64)
    ext = hi - lo
    if not (np.all(np.isfinite(ext)) and np.all(ext > 0)):
        axes = "".join("xyz"[i] for i in range(3) if not (np.isfinite(ext[i]) and ext[i] > 0))
        raise BakeInputError(
            f"probe volume has zero or negative size along {axes} (world bounds "
            f"{np.round(lo, 6).tolist()} .. {np.round(hi, 6).tolist()}); author uberbake:boundsMin < "
            f"uberbake:boundsMax on every axis (and no zero scale)", prim=volume.path)


def _area_in_box(tri_vertices, lo, hi) -> float:
    """Triangle area inside [lo, hi], each triangle weighted by its bbox's overlap fraction."""
    tv = np.asarray(tri_vertices, np.float64).reshape(-1, 3, 3)
    if tv.shape[0] == 0:
        return 0.0
    tmin, tmax = tv.min(1), tv.max(1)
    near = np.all((tmax >= lo) & (tmin <= hi), axis=1)
    t, tmin, tmax = tv[near], tmin[near], tmax[near]
    w = tmax - tmin
    ov = np.minimum(tmax, hi) - np.maximum(tmin, lo)
    frac = np.where(w > 1e-12, np.clip(ov / np.maximum(w, 1e-12), 0.0, 1.0), 1.0).prod(1)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    return float((area * frac).sum())


def estimate_global_probes(scene, volume) -> int:
    """Up-front estimate (int) of the probes `build_global_grid` places in a global volume.

    The octree's finest cells form a shell around the surfaces inside the box:
    about ``_SHELL_FACTOR * area / fine^2`` corners, plus the coarse lattice,
    capped by the full lattice at the finest size. Costs one pass over the
    triangles; nothing is allocated per probe.
    """
    lo = np.asarray(volume.bounds_min, np.float64)
    hi = np.asarray(volume.bounds_max, np.float64)
    ext = np.maximum(hi - lo, 1e-12)
    hmin = max(float(volume.min_spacing), 1e-12)
    hmax = max(float(volume.max_spacing), hmin)
    levels = max(0, int(math.floor(math.log2(hmax / hmin) + 1e-9)))
    n0 = np.maximum(np.ceil(ext / hmax - 1e-9), 1)
    fine = ext / n0 / 2 ** levels
    full = float(np.prod(n0 * 2 ** levels + 1))
    coarse = float(np.prod(n0 + 1))
    reach = 2.0 * float(fine.max())          # surfaces just outside still refine the cells next to them
    area = _area_in_box(scene.tri_vertices, lo - reach, hi + reach)
    shell = _SHELL_FACTOR * area / float(fine.max()) ** 2
    est = min(full, coarse + shell)
    return int(min(est, 2.0**62))


def build_global_grid(scene, volume, tracer, *, rng: np.random.Generator, method: str = "delaunay",
                      visibility_level: int = 3, visibility: bool = True,
                      max_probes: int | None = MAX_PROBES,
                      progress: Callable[[float], None] | None = None) -> GlobalGrid:
    """Place, clean, tetrahedralise the probes of a global ProbeVolume and trace their visibility.

    Parameters
    ----------
    scene : uberbake.scene.BakeScene (its flat triangle arrays are used).
    volume : uberbake.scene.ProbeVolume (bounds_min/max, min_spacing, max_spacing).
    tracer : uberbake.raytrace.RayTracer over the scene's shadow-casting triangles.
    rng : numpy Generator (surface samples, jitter, inside-test rays).
    method : 'delaunay' (octree probes, scipy Delaunay) or 'tetwild' (pytetwild's
        conforming background mesh, edge length min_spacing, clipped to the volume).
    visibility_level : sample lattice level (K = C(level+3, 3); 3 gives 20 samples).
    visibility : trace the masks (False stores all ones).
    max_probes : refuse (BakeInputError) when `estimate_global_probes` exceeds it; None: no limit.
    progress : optional callback with a fraction in [0, 1].

    Raises
    ------
    uberbake.errors.BakeInputError naming ``volume.path``: zero or negative size, an
    estimate over ``max_probes``, no free space (fewer than 4 probes outside solid
    geometry), or a failed tetrahedralisation (degenerate free space, tetwild error).
    """
    from ..errors import BakeInputError
    check_volume_size(volume)
    lo = np.asarray(volume.bounds_min, np.float64)
    hi = np.asarray(volume.bounds_max, np.float64)
    hmin, hmax = float(volume.min_spacing), float(volume.max_spacing)
    if max_probes is not None:
        est = estimate_global_probes(scene, volume)
        if est > max_probes:
            raise BakeInputError(budget_message(est, max_probes, volume), prim=volume.path)
    sample_bary = sample_lattice(visibility_level)
    if method == "delaunay":
        surf = _surface_samples_for(scene.tri_vertices, 0.5 * hmin, lo - hmax, hi + hmax, rng)
        pos, spacing = octree_probe_points(lo, hi, hmin, hmax, surf)
        fine = float(spacing.min()) if spacing.size else hmin
        pos = np.clip(pos + rng.uniform(-0.02, 0.02, pos.shape) * fine, lo + 0.02 * fine, hi - 0.02 * fine)
        pos, keep, moved = push_out_of_geometry(tracer, pos, rng, margin=0.25 * fine)
        keep = _drop_crowded(pos, keep, moved, 0.3 * fine)
        keep &= np.all((pos >= lo - 1e-9 * fine) & (pos <= hi + 1e-9 * fine), axis=1)
        placed = pos.shape[0]
        pos, spacing = pos[keep], spacing[keep]
        if pos.shape[0] < 4:
            raise BakeInputError(
                f"probe volume contains no free space: {pos.shape[0]} of {placed} probes lie outside "
                f"solid geometry (a tetrahedral grid needs at least 4); move its bounds into open space",
                prim=volume.path)
        import scipy.spatial
        try:
            tets = _delaunay(pos)
        except (scipy.spatial.QhullError, ValueError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise BakeInputError(
                f"tetrahedralisation of {pos.shape[0]} probes failed ({first}); the free space is too "
                f"thin or flat for a tetrahedral grid: enlarge the volume or lower uberbake:minSpacing",
                prim=volume.path) from None
        if tets.shape[0] == 0:
            raise BakeInputError(f"tetrahedralisation of {pos.shape[0]} probes produced no tetrahedra "
                                 f"(degenerate free space): enlarge the volume or lower uberbake:minSpacing",
                                 prim=volume.path)
    elif method == "tetwild":
        import pytetwild
        tv = np.asarray(scene.tri_vertices, np.float64).reshape(-1, 3)
        faces = np.arange(tv.shape[0], dtype=np.int32).reshape(-1, 3)
        try:
            verts, tt = pytetwild.tetrahedralize(tv, faces, edge_length_abs=hmin, disable_filtering=True,
                                                 quiet=True)
        except Exception as e:                     # pytetwild raises plain RuntimeErrors
            raise BakeInputError(f"tetrahedralisation (tetwild) failed: {e}", prim=volume.path) from None
        tol = 1e-6 * float(np.linalg.norm(hi - lo))
        inb = np.all((verts >= lo - tol) & (verts <= hi + tol), axis=1)
        _, keep_v, _ = push_out_of_geometry(tracer, verts, rng, margin=0.0)
        ok_v = inb & keep_v
        tt = tt[ok_v[tt].all(1)]
        used = np.unique(tt)
        remap = np.full(verts.shape[0], -1, np.int64)
        remap[used] = np.arange(used.size)
        pos, tets = verts[used], remap[tt].astype(np.int32)
        spacing = np.full(pos.shape[0], np.nan)
        if tets.shape[0] == 0:
            raise BakeInputError("tetrahedralisation (tetwild) left no tetrahedron in free space inside the "
                                 "volume: move its bounds into open space or lower uberbake:minSpacing",
                                 prim=volume.path)
    else:
        raise ValueError(f"method must be 'delaunay' or 'tetwild', got {method!r}")
    neighbors = tet_neighbors(tets)
    if visibility:
        vis = compute_face_visibility(tracer, pos, tets, sample_bary, progress=progress)
    else:
        vis = np.full((tets.shape[0], 4), np.uint64((1 << sample_bary.shape[0]) - 1), np.uint64)
    return GlobalGrid(positions=pos, tets=tets, neighbors=neighbors, face_visibility=vis,
                      sample_bary=sample_bary, spacing=spacing)


def budget_message(estimate: int, budget: int, volume=None) -> str:
    """The refusal text for a probe estimate over the budget (global or local volume)."""
    if volume is not None and getattr(volume, "kind", "global") == "global":
        how = (f"raise uberbake:minSpacing (now {float(volume.min_spacing):g}; the count falls like "
               f"1/minSpacing^2) or shrink the volume's bounds")
    elif volume is not None:
        how = f"raise uberbake:spacing (now {float(volume.spacing):g}) or lower uberbake:resolution"
    else:
        how = "raise the volumes' spacing or shrink their bounds"
    return f"the probe volume would create about {estimate:,} probes, over the budget of {budget:,}: {how}"


# -- probe gather -------------------------------------------------------------------------------
def gather_probes(tracer, positions: np.ndarray, n_rays: int, rng: np.random.Generator,
                  radiance_fn: Callable, *, order: int = 1) -> np.ndarray:
    """Project the radiance arriving at each probe onto SH (full sphere).

    Stratified uniform-sphere directions per probe; the estimate is
    ``L_lm = 4 pi / N * sum_k L(w_k) Y_lm(w_k)`` (unbiased).

    Parameters
    ----------
    tracer : RayTracer; positions : (p, 3) float; n_rays : N rays per probe.
    radiance_fn : ``radiance_fn(hits, dirs) -> (r, C)`` radiance arriving along each
        ray (``hits``: raytrace.Hits of the r rays, misses have tri -1; ``dirs``:
        (r, 3) float64 unit ray directions, for the sky on a miss).
    order : SH order (1 -> 4 coefficients).

    Returns
    -------
    (p, (order+1)^2, C) float64 radiance SH.
    """
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    p, n_rays = pos.shape[0], int(n_rays)
    chunk = max(1, _RAY_CHUNK // max(n_rays, 1))
    out = None
    for s in range(0, p, chunk):
        e = min(p, s + chunk)
        d, _ = uniform_sphere(stratified_2d(e - s, n_rays, rng))                  # (b, N, 3)
        o = np.repeat(pos[s:e], n_rays, axis=0)
        flat = d.reshape(-1, 3)
        hits = tracer.intersect(o, flat)
        L = np.asarray(radiance_fn(hits, flat), np.float64).reshape(e - s, n_rays, -1)
        L = np.where(np.isfinite(L), L, 0.0)
        sh = project_samples(d, L, 4.0 * np.pi / n_rays, order)
        if out is None:
            out = np.zeros((p,) + sh.shape[1:])
        out[s:e] = sh
    if out is None:
        out = np.zeros((0, (order + 1) ** 2, 3))
    return out
