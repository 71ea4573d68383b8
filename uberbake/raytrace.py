"""The one Embree wrapper: batched rays against the bake scene's triangles.

Only this module imports embreex and converts to float32. Rays are traced in
chunks (``CHUNK`` rays) so peak memory stays bounded; the tracer counts every
ray it traces (``rays_traced``) so benchmarks can compare against raw embreex.

Ray offsets scale with the scene: a ray leaving a surface starts ``epsilon(p)``
along the geometric normal, where epsilon grows with the magnitude of the
coordinates (float32 spacing) and with the scene diagonal, so that a shoebox
in millimetres and a level of several kilometres both self-intersect neither
nor leak through thin walls.

Backends: queries go through ``uberbake.embree`` (numba loops that call the Embree library
embreex links, ``rtcIntersect8`` / ``rtcOccluded8`` per eight consecutive rays, answers
written straight into the output arrays) where it is available, else through ``embreex.EmbreeScene.run``;
the scene and the hits are the same (docs/bake-benchmark.md, "The Embree call").

Threads: both backends release the GIL while they trace, and numpy releases it in its
loops, so the ray kernels (``transport.build_transport``, ``direct.direct_light``)
run their chunks on ``ray_threads()`` threads with :func:`ordered_map` (both from
``uberbake.threads``, shared with the reader's mesh batches, re-exported here). A tracer
may be queried from several threads at once: its BVH is committed once under a
lock and ``rays_traced`` is counted under the same lock.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from uberbake.threads import ordered_map, work_threads as ray_threads

__all__ = ["RayTracer", "Hits", "ordered_map", "ray_threads"]

CHUNK = 1 << 20
# 64 float32 ulps of the largest coordinate, and a floor relative to the scene size.
_ULP_FACTOR = 64.0 * 2.0**-23
_DIAG_FACTOR = 1e-6
_FAR1 = np.full(1, np.finfo(np.float32).max / 4, np.float32)     # tfar when none is given
_NO_IDS = np.zeros(0, np.int64)


@dataclass(frozen=True)
class Hits:
    """Closest hits of a batch of rays.

    tri : (n,) int64 global triangle index (into the scene's flat arrays), -1 = miss.
    u, v : (n,) float32 barycentrics of corners 1 and 2 (p = (1-u-v) p0 + u p1 + v p2).
    t : (n,) float32 hit distance (inf on a miss).
    ng : (n, 3) float32 unnormalised geometric normal (p1-p0) x (p2-p0) of the hit triangle.
    On a miss u, v and ng are unspecified (0 with the ``embree`` backend, whatever embreex
    left there with ``embreex``); read them only where ``tri >= 0``.
    """

    tri: np.ndarray
    u: np.ndarray
    v: np.ndarray
    t: np.ndarray
    ng: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.tri >= 0


class RayTracer:
    """Closest-hit and any-hit queries against a triangle soup.

    Parameters
    ----------
    tri_vertices : (T, 3, 3) float world-space triangle corners.
    include : (T,) bool or None; only these triangles block rays (shadow links,
        non-shadow-casting meshes). Hit indices are still global.
    diagonal : scene diagonal used for the offset floor (defaults to the triangles' own).
    backend : ``"embree"`` (compiled loops calling the Embree library embreex ships,
        ``uberbake.embree``; the default where it is available), ``"embreex"``
        (``EmbreeScene.run``; the default otherwise, or with ``UBERBAKE_EMBREE=embreex``).
        Both build the same scene and return the same hits.
    """

    def __init__(self, tri_vertices: np.ndarray, include: np.ndarray | None = None,
                 diagonal: float | None = None, backend: str | None = None):
        tri_vertices = np.asarray(tri_vertices, dtype=np.float64)
        if include is None:
            self._global = np.arange(tri_vertices.shape[0], dtype=np.int64)
        else:
            self._global = np.flatnonzero(np.asarray(include, dtype=bool)).astype(np.int64)
        # the compiled queries skip the id mapping when it is the identity
        self._gid = _NO_IDS if include is None or len(self._global) == tri_vertices.shape[0] else self._global
        tris = np.ascontiguousarray(tri_vertices[self._global], dtype=np.float32)
        if diagonal is None:
            if tri_vertices.size:
                flat = tri_vertices.reshape(-1, 3)
                diagonal = float(np.linalg.norm(flat.max(0) - flat.min(0)))
            else:
                diagonal = 1.0
        self.diagonal = max(float(diagonal), 1e-30)
        self.n_triangles = int(tris.shape[0])
        if backend is None:
            from uberbake import embree

            backend = "embree" if embree.available() else "embreex"
        if backend not in ("embree", "embreex"):
            raise ValueError(f"backend must be 'embree' or 'embreex', got {backend!r}")
        self.backend = backend
        self._lock = threading.Lock()
        self.rays_traced = 0
        if backend == "embree":
            from uberbake import embree

            if not embree.available():
                raise RuntimeError("the compiled Embree path is not available (uberbake.embree.available())")
            self._scene = embree.Scene(tris)           # committed (BVH built) here
            self._committed = True
        else:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            if self.n_triangles:
                TriangleMesh(self._scene, tris)
            self._committed = False

    def _commit(self) -> None:
        """Build the BVH (embreex does it on the first query) once, before any concurrent query."""
        with self._lock:
            if not self._committed:
                o = np.zeros((1, 3), np.float32)
                d = np.array([[0.0, 0.0, 1.0]], np.float32)
                self._scene.run(o, d, dists=np.zeros(1, np.float32), query="OCCLUDED")
                self._committed = True

    def _count(self, n: int) -> None:
        with self._lock:
            self.rays_traced += n

    # -- offsets ---------------------------------------------------------------
    def epsilon(self, points: np.ndarray) -> np.ndarray:
        """(n,) float64 self-intersection offset for points (n, 3)."""
        mag = np.abs(np.asarray(points, dtype=np.float64)).max(axis=-1)
        return np.maximum(_ULP_FACTOR * mag, _DIAG_FACTOR * self.diagonal)

    def epsilon_params(self) -> tuple[float, float]:
        """(ulp_factor, floor) with ``epsilon(p) = max(ulp_factor * max|p_i|, floor)``, for
        compiled kernels that offset points of their own (light samples)."""
        return _ULP_FACTOR, _DIAG_FACTOR * self.diagonal

    def offset(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Move points (n, 3) off their surface along unit normals (n, 3)."""
        points = np.asarray(points, dtype=np.float64)
        return points + np.asarray(normals, dtype=np.float64) * self.epsilon(points)[:, None]

    # -- queries ---------------------------------------------------------------
    def intersect(self, origins: np.ndarray, dirs: np.ndarray,
                  tfar: np.ndarray | None = None) -> Hits:
        """Closest hits of rays ``origins + t dirs`` (n, 3), t in (0, tfar)."""
        n = int(np.asarray(origins).shape[0])
        tri = np.full(n, -1, np.int64)
        u = np.zeros(n, np.float32)
        v = np.zeros(n, np.float32)
        t = np.full(n, np.inf, np.float32)
        ng = np.zeros((n, 3), np.float32)
        if n == 0 or self.n_triangles == 0:
            return Hits(tri, u, v, t, ng)
        if self.backend == "embree":
            from uberbake.embree import intersect_rays

            o, d, far, step = self._prepare_all(origins, dirs, tfar, n)
            intersect_rays(self._scene.handle, o, d, far, step, self._gid, tri, u, v, t, ng)
            self._count(n)
            return Hits(tri, u, v, t, ng)
        if not self._committed:
            self._commit()
        for s in range(0, n, CHUNK):
            e = min(n, s + CHUNK)
            o, d, far = self._prepare(origins, dirs, tfar, s, e)
            r = self._scene.run(o, d, dists=far, query="INTERSECT", output=1)
            prim = r["primID"]
            ok = prim >= 0
            tri[s:e][ok] = self._global[prim[ok]]
            u[s:e] = r["u"]
            v[s:e] = r["v"]
            tt = r["tfar"].astype(np.float32)
            tt[~ok] = np.inf
            t[s:e] = tt
            ng[s:e] = r["Ng"]
        self._count(n)
        return Hits(tri, u, v, t, ng)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray,
                 tfar: np.ndarray | None = None) -> np.ndarray:
        """(n,) bool: does anything block ``origins + t dirs`` for t in (0, tfar)?"""
        n = int(np.asarray(origins).shape[0])
        out = np.zeros(n, bool)
        if n == 0 or self.n_triangles == 0:
            return out
        if self.backend == "embree":
            from uberbake.embree import occluded_rays

            o, d, far, step = self._prepare_all(origins, dirs, tfar, n)
            occluded_rays(self._scene.handle, o, d, far, step, out)
            self._count(n)
            return out
        if not self._committed:
            self._commit()
        for s in range(0, n, CHUNK):
            e = min(n, s + CHUNK)
            o, d, far = self._prepare(origins, dirs, tfar, s, e)
            out[s:e] = self._scene.run(o, d, dists=far, query="OCCLUDED") >= 0
        self._count(n)
        return out

    @staticmethod
    def _prepare_all(origins, dirs, tfar, n):
        """float32 (n, 3) origins and directions (no copy when they already are), and tfar as
        (values, step): one value (step 0) or one per ray (step 1)."""
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(n, 3)
        d = np.ascontiguousarray(dirs, dtype=np.float32).reshape(n, 3)
        if tfar is None:
            return o, d, _FAR1, 0
        if np.ndim(tfar) == 0:
            return o, d, np.full(1, tfar, np.float32), 0
        return o, d, np.ascontiguousarray(tfar, dtype=np.float32).reshape(n), 1

    @staticmethod
    def _prepare(origins, dirs, tfar, s, e):
        o = np.ascontiguousarray(np.asarray(origins)[s:e], dtype=np.float32)
        d = np.ascontiguousarray(np.asarray(dirs)[s:e], dtype=np.float32)
        if tfar is None:
            far = np.full(e - s, np.finfo(np.float32).max / 4, np.float32)
        else:
            far = np.ascontiguousarray(np.broadcast_to(np.asarray(tfar, np.float64), (e - s,)) if np.ndim(tfar) == 0
                                       else np.asarray(tfar)[s:e], dtype=np.float32)
        return o, d, far
