"""Tet barycentrics, adjacency and point location (uberbake.probes.tetra)."""
import numpy as np
import pytest
from scipy.spatial import Delaunay

from uberbake.probes.tetra import TetLocator, barycentric, locate, tet_neighbors

EPS = 1e-9


def _mesh(n=300, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.random((n, 3)), np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T])
    d = Delaunay(pts)
    return pts, d.simplices.astype(np.int32), d


def test_barycentric_round_trip():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(500, 4, 3))
    w_true = rng.dirichlet(np.ones(4), 500)
    p = np.einsum("mi,mij->mj", w_true, v)
    w = barycentric(v, p)
    assert np.allclose(w, w_true, atol=1e-8)
    assert np.allclose(w.sum(1), 1.0)
    # DESIGN convention: (l0, l1, l2) = T^-1 (p - v3)
    T = np.stack([v[0, 0] - v[0, 3], v[0, 1] - v[0, 3], v[0, 2] - v[0, 3]], 1)
    assert np.allclose(np.linalg.solve(T, p[0] - v[0, 3]), w[0, :3])


@pytest.mark.parametrize("height", [1e-7, 1e-9, 1e-13, 0.0])
def test_near_flat_tets_finite_bounded(height):
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, height]], float)
    v = np.repeat(base[None], 200, 0)
    rng = np.random.default_rng(2)
    w_in = rng.dirichlet(np.ones(4), 200)
    p = np.einsum("mi,mij->mj", w_in, v) + rng.normal(scale=1e-3, size=(200, 3)) * [0, 0, 1]
    w = barycentric(v, p)
    assert np.all(np.isfinite(w))
    assert np.allclose(w.sum(1), 1.0)
    assert np.abs(w).max() < 1e4, np.abs(w).max()      # |p - v3| / (rcond L) bound
    # in-plane reconstruction holds even for the collapsed tet
    rec = np.einsum("mi,mij->mj", w, v)
    assert np.allclose(rec[:, :2], p[:, :2], atol=1e-6)
    # a fully collapsed tet (all four corners equal) gives finite weights too
    z = barycentric(np.zeros((3, 4, 3)), np.ones((3, 3)))
    assert np.all(np.isfinite(z)) and np.allclose(z.sum(1), 1.0)


def test_neighbors_match_scipy():
    pts, tets, d = _mesh()
    nb = tet_neighbors(tets)
    assert np.array_equal(nb, d.neighbors.astype(np.int32))
    # symmetry: t is a neighbour of each of its neighbours
    t, i = np.nonzero(nb >= 0)
    assert np.all((nb[nb[t, i]] == t[:, None]).any(1))


def _check(p, verts, tets, tet, bary):
    inside = tet >= 0
    assert np.all(bary[inside] >= -1e-7)
    assert np.allclose(bary[inside].sum(1), 1.0)
    assert np.all(bary[~inside] == 0.0)
    rec = np.einsum("ni,nij->nj", bary[inside], verts[tets[tet[inside]]])
    assert np.allclose(rec, p[inside], atol=1e-9)


def test_locate_random_faces_edges_vertices_outside():
    pts, tets, d = _mesh()
    rng = np.random.default_rng(3)
    m = len(tets)
    pick = rng.integers(0, m, 200)
    corners = pts[tets[pick]]
    w_face = rng.dirichlet(np.ones(3), 200)                  # exactly on face opposite vertex 3
    on_face = np.einsum("ni,nij->nj", w_face, corners[:, :3])
    s = rng.random(200)[:, None]
    on_edge = s * corners[:, 0] + (1 - s) * corners[:, 1]
    on_vertex = corners[:, 2]
    interior = rng.random((400, 3))
    outside = rng.random((100, 3)) + np.array([1.5, 0, 0])
    q = np.concatenate([interior, on_face, on_edge, on_vertex, outside])
    tet, bary = locate(q, pts, tets, tet_neighbors(tets), start=0)
    n_in = len(q) - 100
    assert np.all(tet[:n_in] >= 0)
    assert np.all(tet[n_in:] == -1)
    _check(q, pts, tets, tet, bary)
    # the located tet really contains the point (scipy agrees up to ties on faces)
    ref = d.find_simplex(interior)
    agree = tet[:400] == ref
    w_ref = barycentric(pts[tets[ref]], interior)
    assert np.all(agree | (w_ref.min(1) > -1e-9))


def test_locate_clamp_outside_and_cached_start():
    pts, tets, _ = _mesh()
    loc = TetLocator(pts, tets)
    q = np.array([[2.0, 0.5, 0.5], [0.5, -1.0, 0.5], [0.5, 0.5, 0.5]])
    tet, bary = loc.locate(q, clamp=True)
    assert np.all(tet >= 0)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1.0)
    # the clamped position lies on the hull near the query (x ~ 1 for the first point)
    rec = np.einsum("ni,nij->nj", bary, pts[tets[tet]])
    assert rec[0, 0] > 0.8 and rec[1, 1] < 0.2
    # a second call with the same count starts from the cached tets: same answer
    tet2, bary2 = loc.locate(q + 1e-4, clamp=True)
    assert tet2[2] >= 0 and np.allclose(bary2.sum(1), 1.0)


def test_locate_walk_fallback_on_nonconvex_mesh():
    # an L-shaped (non-convex) mesh: drop the tets of one octant of a Delaunay mesh.
    pts, tets, d = _mesh(400, seed=5)
    c = pts[tets].mean(1)
    keep = ~((c[:, 0] > 0.5) & (c[:, 1] > 0.5))
    rng = np.random.default_rng(6)
    q = rng.random((500, 3))
    truth = keep[d.find_simplex(q)]                 # covered by a kept tet
    tets = tets[keep]
    # start every walk on the far side of the notch so walks must go around it
    start_pt = np.array([[0.9, 0.1, 0.5]])
    loc = TetLocator(pts, tets)
    st = loc.locate(start_pt)[0][0]
    tet, bary = loc.locate(q, start=st, max_steps=8)
    assert np.array_equal(tet >= 0, truth)
    assert (~truth).sum() > 50 and truth.sum() > 300
    _check(q, pts, tets, tet, bary)


def test_convex_mesh_skips_fallback_with_the_same_answer():
    # a Delaunay mesh fills its hull: walks that leave it are outside (no fallback search);
    # the answers equal the fallback path's, and a mesh with a notch is not taken as convex
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(400, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)       # a ball: its box corners are outside
    pts *= rng.random((400, 1)) ** (1 / 3)
    tets = Delaunay(pts).simplices.astype(np.int32)
    loc = TetLocator(pts, tets)
    assert loc.convex
    q = rng.random((3000, 3)) * 2.0 - 1.0                   # about half outside the hull
    calls = []
    orig = TetLocator._search
    TetLocator._search = lambda self, *a, **k: calls.append(1) or orig(self, *a, **k)
    try:
        tet, bary = loc.locate(q)
        assert not calls
        slow = TetLocator(pts, tets)
        slow._convex = False                                 # force the fallback path
        tet_s, bary_s = slow.locate(q)
        assert calls
    finally:
        TetLocator._search = orig
    assert 0.2 < (tet < 0).mean() < 0.9
    np.testing.assert_array_equal(tet >= 0, tet_s >= 0)
    _check(q, pts, tets, tet, bary)
    c = pts[tets].mean(1)
    assert not TetLocator(pts, tets[~((c[:, 0] > 0.5) & (c[:, 1] > 0.5))]).convex


def test_fallback_search_bounds_its_candidates():
    # the brute-force search holds at most `budget` candidates at once (a coarse mesh has a
    # large bounding radius): a tiny budget gives the same answer as an unbounded one
    pts, tets, _ = _mesh(300, seed=9)
    c = pts[tets].mean(1)
    tets = tets[~((c[:, 0] > 0.5) & (c[:, 1] > 0.5))]
    rng = np.random.default_rng(10)
    q = rng.random((400, 3))
    idx = np.arange(len(q))
    out = []
    for budget in (1 << 30, 64):
        loc = TetLocator(pts, tets)
        tet = np.full(len(q), -1, np.int64)
        bary = np.zeros((len(q), 4))
        loc._search(q, idx, tet, bary, 1e-9, 4096, budget=budget)
        out.append((tet, bary))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert (out[0][0] >= 0).sum() > 200
