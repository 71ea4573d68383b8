"""Tetrahedral meshes: barycentric coordinates, face adjacency and point location.

Pure numpy (plus ``scipy.spatial.cKDTree`` for the fallback search). Conventions:

* A tet is 4 vertex indices ``(v0, v1, v2, v3)``; either orientation is accepted.
* Barycentrics follow DESIGN.md section 3: ``(l0, l1, l2) = T^-1 (p - v3)`` with
  ``T = [v0 - v3, v1 - v3, v2 - v3]`` (columns) and ``l3 = 1 - l0 - l1 - l2``,
  so ``p = sum_i l_i v_i`` and a point is inside iff every ``l_i >= 0``.
* Face ``i`` of a tet is the face **opposite** vertex ``i``; ``neighbors[t, i]``
  is the tet across it (-1 on the boundary). Crossing face ``i`` is what a
  negative ``l_i`` asks for, which is what the walk in `locate` does.

Near-flat tets (``|det T| <= FLAT_TOL * L^3``, ``L`` the longest edge) have no
usable inverse; their barycentrics come from a truncated pseudo-inverse (the
minimum-norm solution in the tet's own span), so weights stay finite and
bounded by ``|p - v3| / (PINV_RCOND * L)`` instead of blowing up to inf/NaN.
Those weights describe the projection of p onto the tet's plane, so point
location (`TetLocator.score`) also requires the reconstruction residual of a
near-flat tet to vanish before it calls a point inside it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FLAT_TOL", "PINV_RCOND", "barycentric", "inverse_matrices", "tet_neighbors",
           "locate", "TetLocator"]

#: A tet is near-flat when |det T| <= FLAT_TOL * (longest edge)^3 (a regular tet has ~0.71).
FLAT_TOL = 1e-6
#: Singular values below PINV_RCOND * largest are dropped for near-flat tets.
PINV_RCOND = 1e-3

_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def inverse_matrices(tet_points: np.ndarray, *, return_flat: bool = False):
    """(m, 3, 3) float64 matrices ``M`` with ``(l0, l1, l2) = M (p - v3)``.

    tet_points : (m, 4, 3) float corner positions. Regular tets get ``T^-1``;
    near-flat ones (see module docstring) a truncated pseudo-inverse.
    return_flat : also return the (m,) bool near-flat mask and (m,) longest edges.
    """
    v = np.asarray(tet_points, dtype=np.float64)
    m = v.shape[0]
    if m == 0:
        z = np.zeros((0, 3, 3), np.float64)
        return (z, np.zeros(0, bool), np.zeros(0)) if return_flat else z
    cols = v[:, :3, :] - v[:, 3:4, :]                # (m, 3, 3) rows = v_i - v3
    T = np.swapaxes(cols, 1, 2)                       # columns = v_i - v3
    a, b, c = cols[:, 0], cols[:, 1], cols[:, 2]
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    edge = np.stack([np.linalg.norm(v[:, i] - v[:, j], axis=1) for i, j in _EDGES], 1).max(1)
    flat = np.abs(det) <= FLAT_TOL * edge ** 3
    out = np.zeros((m, 3, 3), np.float64)
    ok = ~flat
    if ok.any():
        # Adjugate / det: rows of T^-1 are (b x c, c x a, a x b) / det.
        inv = np.stack([np.cross(b[ok], c[ok]), np.cross(c[ok], a[ok]), np.cross(a[ok], b[ok])], 1)
        out[ok] = inv / det[ok, None, None]
    if flat.any():
        Tf = T[flat]
        scale = np.maximum(edge[flat], 1e-300)[:, None, None]
        # pinv of the scale-normalised matrix, then undo the scale: rcond is relative anyway,
        # normalising only keeps fully collapsed (all-zero) tets away from underflow.
        out[flat] = np.linalg.pinv(Tf / scale, rcond=PINV_RCOND) / scale
    return (out, flat, edge) if return_flat else out


def _apply(inv: np.ndarray, v3: np.ndarray, p: np.ndarray) -> np.ndarray:
    l012 = np.einsum("mij,mj->mi", inv, p - v3)
    return np.concatenate([l012, 1.0 - l012.sum(1, keepdims=True)], axis=1)


def barycentric(tet_points: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric weights of points in tets (one point per tet).

    Parameters
    ----------
    tet_points : (m, 4, 3) float corner positions.
    points : (m, 3) float.

    Returns
    -------
    (m, 4) float64 weights summing to 1, finite for any input (near-flat tets use
    the truncated pseudo-inverse; see the module docstring).
    """
    v = np.asarray(tet_points, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if v.shape[0] == 0:
        return np.zeros((0, 4), np.float64)
    return _apply(inverse_matrices(v), v[:, 3], p)


def tet_neighbors(tets: np.ndarray) -> np.ndarray:
    """(m, 4) int32: ``neighbors[t, i]`` = tet across the face opposite vertex i, -1 = boundary.

    tets : (m, 4) int vertex indices. A face shared by more than two tets
    (non-manifold input) is treated as boundary for all of them.
    """
    tets = np.asarray(tets, dtype=np.int64)
    m = tets.shape[0]
    out = np.full((m, 4), -1, np.int32)
    if m == 0:
        return out
    faces = np.stack([np.delete(tets, i, axis=1) for i in range(4)], axis=1)   # (m,4,3)
    faces = np.sort(faces.reshape(-1, 3), axis=1)
    owner = np.arange(4 * m, dtype=np.int64)
    order = np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))
    f = faces[order]
    same = np.all(f[1:] == f[:-1], axis=1)                 # (4m-1,) run continues
    # A pair is a run of exactly two: same[k] and not same[k-1] and not same[k+1].
    prev = np.concatenate([[False], same[:-1]])
    nxt = np.concatenate([same[1:], [False]])
    pair = same & ~prev & ~nxt
    k = np.flatnonzero(pair)
    a, b = owner[order[k]], owner[order[k + 1]]
    flat = out.reshape(-1)
    flat[a] = (b // 4).astype(np.int32)
    flat[b] = (a // 4).astype(np.int32)
    return out


@dataclass
class TetLocator:
    """Cached point location in one tet mesh (inverse matrices, centroid k-d tree).

    verts : (v, 3) float64; tets : (m, 4) int; neighbors : (m, 4) int32 or None
    (computed). Build once per mesh and call `locate` as often as needed;
    ``last`` holds the tets found by the previous call (the default walk start
    when the next call has as many points, e.g. the same moving objects).
    """

    verts: np.ndarray
    tets: np.ndarray
    neighbors: np.ndarray | None = None
    last: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self.verts = np.asarray(self.verts, np.float64)
        self.tets = np.asarray(self.tets, np.int64)
        if self.neighbors is None:
            self.neighbors = tet_neighbors(self.tets)
        self.neighbors = np.asarray(self.neighbors, np.int64)
        corners = self.verts[self.tets] if self.tets.size else np.zeros((0, 4, 3))
        self._v3 = corners[:, 3]
        self._inv, self._flat, self._edge = inverse_matrices(corners, return_flat=True)
        self._corners = corners
        self._centroids = corners.mean(1) if len(corners) else np.zeros((0, 3))
        self._radius = (float(np.linalg.norm(corners - self._centroids[:, None], axis=2).max())
                        if len(corners) else 0.0)
        self._tree = None
        self._convex = None

    @property
    def convex(self) -> bool:
        """Whether the mesh fills its convex hull (a Delaunay mesh does; the GLG's default).

        Then a walk that leaves through a boundary face has crossed a supporting plane of
        the hull, so the point is outside and no fallback search is needed. Tested once:
        the tets' total volume against the hull's (scipy ``ConvexHull``), rtol 1e-9.
        """
        if self._convex is None:
            self._convex = False
            if self.tets.shape[0]:
                c = self._corners
                vol = np.abs(np.einsum("ij,ij->i", np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]),
                                       c[:, 3] - c[:, 0])).sum() / 6.0
                try:
                    from scipy.spatial import ConvexHull
                    hull = float(ConvexHull(self.verts).volume)
                except Exception:                     # flat or degenerate: not convex-usable
                    hull = -1.0
                self._convex = hull > 0 and abs(vol - hull) <= 1e-9 * hull
        return self._convex

    @property
    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self._centroids)
        return self._tree

    def bary(self, tet: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(n, 4) weights of points (n, 3) in tets (n,) (cached inverses)."""
        return _apply(self._inv[tet], self._v3[tet], points)

    def score(self, tet: np.ndarray, points: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(n,) inside score: min weight, minus the relative off-plane residual for near-flat
        tets (whose pseudo-inverse weights project the point onto the tet's plane)."""
        s = w.min(1)
        f = self._flat[tet]
        if f.any():
            rec = np.einsum("ni,nij->nj", w[f], self._corners[tet[f]])
            res = np.linalg.norm(rec - points[f], axis=1) / np.maximum(self._edge[tet[f]], 1e-300)
            s[f] -= np.where(res > 1e-9, res + 1.0, 0.0)
        return s

    def locate(self, points: np.ndarray, start=None, *, max_steps: int = 64, eps: float = 1e-9,
               clamp: bool = False, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        """See the module-level `locate` (same arguments, minus the mesh)."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        n, m = p.shape[0], self.tets.shape[0]
        tet = np.full(n, -1, np.int64)
        bary = np.zeros((n, 4), np.float64)
        if n == 0 or m == 0:
            return tet.astype(np.int32), bary
        if start is None and self.last is not None and self.last.shape[0] == n:
            start = self.last
        if start is None:
            cur = self.tree.query(p)[1].astype(np.int64)
        else:
            cur = np.broadcast_to(np.asarray(start, np.int64), (n,)).copy()
            bad = (cur < 0) | (cur >= m)
            if bad.any():
                cur[bad] = self.tree.query(p[bad])[1]
        # -- vectorised walk: every unfinished point steps across its most negative face.
        # In a mesh that fills its convex hull, walks that leave through the boundary are
        # outside and walks that have not converged keep going (a visibility walk in a
        # Delaunay mesh terminates), so no fallback search runs.
        convex = self.convex
        steps = 2 * max_steps if convex else max_steps
        active = np.arange(n)
        unsure = []
        walk_rng = None
        for step in range(steps + 1):
            if active.size == 0:
                break
            c = cur[active]
            w = self.bary(c, p[active])
            j = np.argmin(w, axis=1)
            if step >= max_steps:
                # still walking: the greedy rule can cycle among near-flat tets (scipy's
                # Delaunay triangulates the cospherical probes of a regular grid with
                # zero-volume tets); a random choice among the negative faces cannot (a
                # stochastic walk ends with probability 1). Seeded: deterministic
                if walk_rng is None:
                    walk_rng = np.random.default_rng(0x7E7)
                r = walk_rng.random(w.shape)
                neg = r * (w < 0)
                # a near-flat tet (weights >= 0, point off its plane) gives no direction:
                # any face, at random
                j = np.where(neg.max(1) > 0, np.argmax(neg, axis=1), np.argmax(r, axis=1))
            done = self.score(c, p[active], w) >= -eps
            tet[active[done]] = c[done]
            bary[active[done]] = w[done]
            nxt = self.neighbors[c[~done], j[~done]]
            stuck = nxt < 0                                    # left through the boundary
            keep = active[~done]
            if convex:
                # only a proper tet's face plane separates the point from the hull; leaving
                # through a near-flat tet's face proves nothing: those points search
                unsure.append(keep[stuck & self._flat[c[~done]]])
            cur[keep[~stuck]] = nxt[~stuck]
            active = keep[~stuck]
        failed = np.concatenate([active] + unsure) if convex else np.flatnonzero(tet < 0)
        # -- fallback 1: the tets with the 16, then the 128 nearest centroids (vectorised).
        if failed.size:
            lo, hi = self.verts.min(0), self.verts.max(0)
            pad = eps * max(float(np.abs(self.verts).max()), 1.0)
            inbox = np.all((p[failed] >= lo - pad) & (p[failed] <= hi + pad), axis=1)
            failed = failed[inbox]                             # outside the AABB: outside
        for k in sorted({min(16, m), min(128, m)}):
            if not failed.size:
                break
            _, cand = self.tree.query(p[failed], k=k)
            cand = np.asarray(cand, np.int64).reshape(failed.size, k)
            pr = np.repeat(p[failed], k, axis=0)
            w = self.bary(cand.ravel(), pr)
            score = self.score(cand.ravel(), pr, w).reshape(failed.size, k)
            w = w.reshape(failed.size, k, 4)
            best = np.argmax(score, axis=1)
            good = score[np.arange(failed.size), best] >= -eps
            tet[failed[good]] = cand[good, best[good]]
            bary[failed[good]] = w[good, best[good]]
            failed = failed[~good]
        # -- fallback 2: every tet whose bounding sphere (about its centroid) holds the point.
        if failed.size:
            self._search(p, failed, tet, bary, eps, chunk)
        outside = np.flatnonzero(tet < 0)
        if clamp and outside.size:
            k = min(8, m)
            _, cand = self.tree.query(p[outside], k=k)
            cand = np.asarray(cand, np.int64).reshape(outside.size, k)
            pr = np.repeat(p[outside], k, axis=0)
            w = self.bary(cand.ravel(), pr)
            best = np.argmax(self.score(cand.ravel(), pr, w).reshape(outside.size, k), axis=1)
            w = w.reshape(outside.size, k, 4)
            wb = np.maximum(w[np.arange(outside.size), best], 0.0)
            s = wb.sum(1, keepdims=True)
            wb = np.where(s > 0, wb / np.where(s > 0, s, 1.0), 0.25)
            tet[outside] = cand[np.arange(outside.size), best]
            bary[outside] = wb
        self.last = np.where(tet >= 0, tet, cur).astype(np.int64)
        return tet.astype(np.int32), bary

    def _levels(self):
        """Tets grouped by bounding radius (factors of 2), each group with a centroid k-d
        tree and its largest radius: a ball query per group holds only the tets that can
        contain the point, where one tree with the largest radius (metres for a coarse
        GLG in open air) would return most of the mesh for every point."""
        if getattr(self, "_level_trees", None) is None:
            from scipy.spatial import cKDTree
            c = self._corners
            rad = np.linalg.norm(c - self._centroids[:, None], axis=2).max(1)
            r0 = max(float(np.median(rad)), 1e-300)
            lvl = np.maximum(np.ceil(np.log2(np.maximum(rad, 1e-300) / r0)), 0).astype(np.int64)
            self._level_trees = []
            for L in np.unique(lvl):
                ids = np.flatnonzero(lvl == L)
                self._level_trees.append((ids, cKDTree(self._centroids[ids]), float(rad[ids].max())))
        return self._level_trees

    def _search(self, p, idx, tet, bary, eps, chunk, budget: int = 1 << 22):
        """Brute force over the tets whose bounding sphere may hold the point (per radius
        group, see `_levels`). Ball queries run per chunk of points, sized so that at most
        ``budget`` candidates are held at once."""
        best_s = np.full(idx.size, -np.inf)
        for ids, tree, rmax in self._levels():
            r = rmax * (1 + 1e-9) + 1e-300
            counts_all = tree.query_ball_point(p[idx], r=r, return_length=True)
            s = 0
            while s < idx.size:
                csum = np.cumsum(counts_all[s:s + chunk])
                e = s + max(1, int(np.searchsorted(csum, budget, side="right")))
                rows = np.arange(s, e)
                s = e
                if counts_all[rows].sum() == 0:
                    continue
                cl = tree.query_ball_point(p[idx[rows]], r=r)
                counts = np.fromiter((len(c) for c in cl), np.int64, len(cl))
                if counts.sum() == 0:
                    continue
                cand = ids[np.concatenate([np.asarray(c, np.int64) for c in cl])]
                owner = np.repeat(np.arange(rows.size), counts)
                pts = p[idx[rows[owner]]]
                w = self.bary(cand, pts)
                score = self.score(cand, pts, w)
                # best (least negative) candidate per point, kept across the groups
                order = np.lexsort((-score, owner))
                first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
                o = rows[owner[first]]
                better = (score[first] >= -eps) & (score[first] > best_s[o])
                best_s[o[better]] = score[first[better]]
                tet[idx[o[better]]] = cand[first[better]]
                bary[idx[o[better]]] = w[first[better]]


def locate(points: np.ndarray, verts: np.ndarray, tets: np.ndarray, neighbors: np.ndarray | None = None,
           start=None, *, max_steps: int = 64, eps: float = 1e-9,
           clamp: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Find the tet holding each point, and its barycentric weights.

    A vectorised walk (all points step together, each across the face with its
    most negative weight) from ``start``, capped at ``max_steps`` steps; points
    whose walk leaves the mesh or does not converge (non-convex meshes, cycles
    in non-Delaunay meshes) are found by brute force over every tet whose
    bounding sphere (about its centroid, k-d tree) contains the point.

    Parameters
    ----------
    points : (n, 3) float.
    verts : (v, 3) float; tets : (m, 4) int; neighbors : (m, 4) int from
        `tet_neighbors` (computed when None).
    start : int or (n,) int start tets (e.g. last frame's answer); None = the
        tet with the nearest centroid.
    max_steps : walk cap before the fallback search.
    eps : a point is inside when every weight >= -eps (points on faces, edges
        and vertices are inside).
    clamp : what points outside the mesh get. False: tet -1 and zero weights.
        True: the best of the 8 tets with the nearest centroids (the one whose
        smallest weight is largest) with weights clamped to >= 0 and
        renormalised (an approximate nearest-point projection, so objects that
        leave the grid keep smooth lighting).

    Returns
    -------
    tet : (n,) int32, -1 = outside (only when clamp is False).
    bary : (n, 4) float64, sum 1 (inside: ``sum_i bary_i v_i`` reconstructs the point).

    For repeated queries build a `TetLocator` once: this function builds one per call.
    """
    return TetLocator(verts, tets, neighbors).locate(points, start, max_steps=max_steps, eps=eps,
                                                      clamp=clamp)
