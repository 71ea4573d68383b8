"""Global light grid: placement, tetrahedralisation, visibility against leaking, probe gather."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from scene_builders import box, make_mesh, scene_from_meshes
from uberbake.probes.global_grid import (GlobalGrid, build_global_grid, gather_probes,
                                         push_out_of_geometry, sample_lattice)
from uberbake.probes.tetra import barycentric
from uberbake.raytrace import RayTracer
from uberbake.scene import ProbeVolume


def _volume(lo, hi, hmin, hmax):
    return ProbeVolume(path="/Vol", kind="global", bounds_min=np.asarray(lo, float),
                       bounds_max=np.asarray(hi, float), world_from_volume=np.eye(4),
                       min_spacing=hmin, max_spacing=hmax)


def _inward(lo, hi):
    p, t = box(lo, hi)
    return p, t[:, ::-1].copy()


@pytest.fixture(scope="module")
def crate_grid():
    scene = scene_from_meshes([make_mesh("/Crate", *box((7.5, 7.5, 0), (8.5, 8.5, 1)))])
    tracer = RayTracer(scene.tri_vertices)
    g = build_global_grid(scene, _volume((0, 0, 0), (16, 16, 8), 0.5, 4.0), tracer,
                          rng=np.random.default_rng(0))
    return g


@pytest.fixture(scope="module")
def two_rooms():
    """Rooms A (x < 3.95) and B (x > 4.05) inside one closed 8x4x3 box, a 0.1 thick wall."""
    meshes = [make_mesh("/Room", *_inward((0, 0, 0), (8, 4, 3))),
              make_mesh("/Wall", *box((3.95, 0, 0), (4.05, 4, 3)))]
    scene = scene_from_meshes(meshes)
    tracer = RayTracer(scene.tri_vertices)
    g = build_global_grid(scene, _volume((0, 0, 0), (8, 4, 3), 0.5, 2.0), tracer,
                          rng=np.random.default_rng(0))
    return g


def test_density_follows_geometry(crate_grid):
    g = crate_grid
    P = g.positions
    nn = cKDTree(P).query(P, k=2)[0][:, 1]
    gap = np.linalg.norm(np.maximum(np.maximum(np.array([7.5, 7.5, 0]) - P, P - [8.5, 8.5, 1]), 0), axis=1)
    near, far = gap < 0.6, gap > 5.0
    assert near.sum() > 30 and far.sum() > 30
    assert np.median(nn[near]) < 0.55                      # ~ min_spacing near the crate
    assert np.median(nn[far]) > 3.0                        # ~ max_spacing in open air
    assert nn.max() <= 4.0 * 1.05 and nn.min() > 0.1       # within [~min, max]
    assert set(np.unique(g.spacing)) <= {0.5, 1.0, 2.0, 4.0}
    # every probe inside the bounds, none inside the crate
    assert np.all((P >= 0) & (P <= [16, 16, 8]))
    assert not np.any(np.all((P > [7.5, 7.5, 0]) & (P < [8.5, 8.5, 1]), axis=1))


def test_tet_mesh_is_valid(crate_grid):
    g = crate_grid
    assert g.tets.dtype == np.int32 and g.neighbors.shape == g.tets.shape
    assert np.array_equal(np.unique(g.tets), np.arange(g.n_probes))
    c = g.positions[g.tets]
    vol = np.abs(np.einsum("ij,ij->i", c[:, 0] - c[:, 3], np.cross(c[:, 1] - c[:, 3], c[:, 2] - c[:, 3]))) / 6
    assert np.isclose(vol.sum(), 16 * 16 * 8, rtol=2e-2)   # tiles the volume (bounds shrunk by 2% jitter)
    # barycentric interpolation reproduces a linear field exactly (no visibility)
    rng = np.random.default_rng(1)
    q = rng.uniform([0.5, 0.5, 0.5], [15.5, 15.5, 7.5], (500, 3))
    a = np.array([0.3, -0.2, 0.7])
    sh = np.zeros((g.n_probes, 4, 3))
    sh[:, 0, :] = (1.0 + g.positions @ a)[:, None]
    got = g.interpolate(sh, q, use_visibility=False)[:, 0, 0]
    assert np.allclose(got, 1.0 + q @ a, atol=1e-9)


def _sorted_tets(t):
    return {tuple(sorted(r)) for r in np.asarray(t).tolist()}


def test_delaunay_without_qz_gives_scipys_tets_on_coplanar_bound_layers():
    """The GLG's qhull options drop Qz (6x faster on the coplanar layers of probes clipped onto
    a bound face); the tetrahedra are those of scipy's default options."""
    import scipy.spatial
    from uberbake.probes.global_grid import DELAUNAY_OPTIONS, _delaunay

    assert "Qz" not in DELAUNAY_OPTIONS.split()
    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in (9, 8, 5)], indexing="ij"), -1).reshape(-1, 3)
    p = np.clip(g + rng.uniform(-0.02, 0.02, g.shape), 0.02, np.array([8, 7, 4]) - 0.02)   # as placed
    assert (p[:, 2] == 0.02).sum() == 72                                       # a coplanar floor layer
    t = _delaunay(p)
    assert t.dtype == np.int32 and t.shape[1] == 4
    assert _sorted_tets(t) == _sorted_tets(scipy.spatial.Delaunay(p).simplices)


def test_delaunay_falls_back_to_scipys_default_options(monkeypatch):
    import scipy.spatial
    from uberbake.probes import global_grid as gg

    real, seen = scipy.spatial.Delaunay, []

    def fake(points, qhull_options=None):
        seen.append(qhull_options)
        if qhull_options is not None:
            raise scipy.spatial.QhullError("QH6154 qhull precision error (test)")
        return real(points)
    monkeypatch.setattr(scipy.spatial, "Delaunay", fake)
    p = np.random.default_rng(5).uniform(0, 1, (40, 3))
    t = gg._delaunay(p)
    assert seen == [gg.DELAUNAY_OPTIONS, None]
    assert _sorted_tets(t) == _sorted_tets(real(p).simplices)


def test_visibility_and_inside_test_ignore_chunks_and_threads(monkeypatch):
    """compute_face_visibility and push_out_of_geometry run their rays in chunks on the worker
    threads: one chunk on one thread and many small chunks on three give the same bits."""
    from uberbake.probes import global_grid as gg

    meshes = [make_mesh("/Room", *_inward((0, 0, 0), (8, 4, 3))),
              make_mesh("/Wall", *box((3.95, 0, 0), (4.05, 4, 3)))]
    tracer = RayTracer(scene_from_meshes(meshes).tri_vertices)
    rng = np.random.default_rng(2)
    pos = rng.uniform((0.1, 0.1, 0.1), (7.9, 3.9, 2.9), (300, 3))
    pos[:20, 0] = 4.0                                            # inside the wall: moved out
    from scipy.spatial import Delaunay
    tets = Delaunay(pos).simplices
    sb = sample_lattice(3)

    def run(threads, vis_chunk, inside_chunk):
        monkeypatch.setenv("UBERBAKE_THREADS", str(threads))
        monkeypatch.setattr(gg, "_VIS_CHUNK", vis_chunk)
        monkeypatch.setattr(gg, "_INSIDE_CHUNK", inside_chunk)
        vis = gg.compute_face_visibility(tracer, pos, tets, sb)
        return vis, gg.push_out_of_geometry(tracer, pos, np.random.default_rng(9), margin=0.05)

    v1, (p1, k1, m1) = run(1, 1 << 30, 1 << 30)
    v3, (p3, k3, m3) = run(3, 4 * 20 * 7, 32 * 11)
    assert (v1 != v1.max()).any() and m1[:20].all()              # the wall blocks; its probes move out
    assert np.array_equal(v1, v3)
    assert np.array_equal(p1, p3) and np.array_equal(k1, k3) and np.array_equal(m1, m3)


def _numpy_face_visibility(tracer, positions, tets, sample_bary):
    """compute_face_visibility as numpy computed it before its kernels (the reference)."""
    K = sample_bary.shape[0]
    corners = positions[tets]
    samples = np.einsum("kj,bjc->bkc", sample_bary, corners)
    o = np.broadcast_to(corners[:, :, None, :], (len(tets), 4, K, 3)).reshape(-1, 3)
    v = (samples[:, None, :, :] - corners[:, :, None, :]).reshape(-1, 3)
    L = np.linalg.norm(v, axis=1)
    occ = tracer.occluded(o, v / np.maximum(L, 1e-300)[:, None], tfar=L * (1.0 - 1e-6))
    return ((~occ).reshape(len(tets), 4, K).astype(np.uint64) * (np.uint64(1) << np.arange(K, dtype=np.uint64))).sum(
        -1, dtype=np.uint64)


def test_visibility_kernels_give_numpys_masks():
    """The masks' rays are written by probe_kernels.visibility_rays in numpy's operation order:
    the same masks as the numpy version, on rays grazing a wall's edges and at level 5 (56
    samples, bits past 32)."""
    from uberbake.probes import global_grid as gg

    meshes = [make_mesh("/Room", *_inward((0, 0, 0), (8, 4, 3))),
              make_mesh("/Wall", *box((3.95, 0, 0), (4.05, 2, 2))), make_mesh("/Crate", *box((1, 1, 0), (2, 2, 1)))]
    tracer = RayTracer(scene_from_meshes(meshes).tri_vertices)
    rng = np.random.default_rng(6)
    pos = np.concatenate([rng.uniform((0.1, 0.1, 0.1), (7.9, 3.9, 2.9), (250, 3)),
                          np.array([3.9, 2.0, 2.0]) + rng.normal(0, 0.08, (50, 3))])   # near the wall's top edge
    from scipy.spatial import Delaunay
    tets = Delaunay(pos).simplices
    for level in (3, 5):
        sb = sample_lattice(level)
        got = gg.compute_face_visibility(tracer, pos, tets, sb)
        ref = _numpy_face_visibility(tracer, pos, tets, sb)
        assert got.dtype == np.uint64 and (ref != ref.max()).any()
        np.testing.assert_array_equal(got, ref)
    assert (ref >> np.uint64(40)).any()                                  # high bits in use


def test_unique_lattice_rows_are_numpys():
    from uberbake.probes.global_grid import _unique_rows

    rng = np.random.default_rng(8)
    c = rng.integers(0, 40, (3000, 3)) * rng.integers(1, 4, (3000, 1))
    c = np.concatenate([c, c[::7], [[0, 0, 0], [2**55, 0, 1]]])            # repeats; an x past the key
    for pts in (c[:-1], c, np.zeros((0, 3), np.int64)):                     # keyed, fallback, empty
        u, inv = _unique_rows(pts)
        ru, rinv = np.unique(pts, axis=0, return_inverse=True)
        np.testing.assert_array_equal(u, ru)
        np.testing.assert_array_equal(inv.ravel(), rinv.ravel())


def test_visibility_stops_leaking_through_thin_wall(two_rooms):
    g = two_rooms
    P = g.positions
    assert not np.any((P[:, 0] > 3.95) & (P[:, 0] < 4.05))   # none inside the wall
    sh = np.zeros((g.n_probes, 4, 3))
    sh[P[:, 0] < 4.0, 0, :] = 1.0                             # room A bright, room B dark
    rng = np.random.default_rng(2)
    n = 4000
    air = np.stack([rng.uniform(4.06, 4.6, n), rng.uniform(0.1, 3.9, n), rng.uniform(0.1, 2.9, n)], 1)
    wall = air.copy()
    wall[:, 0] = 4.05 + 1e-4                                  # receivers on room B's side of the wall
    nx = np.tile([1.0, 0.0, 0.0], (n, 1))
    rnd = rng.normal(size=(n, 3))
    rnd /= np.linalg.norm(rnd, axis=1, keepdims=True)
    for q, nrm, surf in ((air, rnd, False), (wall, nx, True)):
        e0 = g.evaluate(sh, q, nrm, use_visibility=False).mean()
        e1 = g.evaluate(sh, q, nrm, use_visibility=True, on_surface=surf).mean()
        assert e0 > 0.05                                      # there is leaking to remove
        print(f"GLG leak into room B ({'wall receivers, on_surface' if surf else 'air, random normals'}):"
              f" no visibility {e0:.4f}, visibility {e1:.4f}, reduction {100 * (1 - e1 / e0):.1f}%")
        assert 1.0 - e1 / e0 >= 0.90, (e0, e1)
    # room A itself keeps its light (visibility never darkens a room by its own probes)
    qa = air.copy(); qa[:, 0] = 8.0 - qa[:, 0]
    ea = g.evaluate(sh, np.clip(qa, [0.2, 0.1, 0.1], [3.8, 3.9, 2.9]), rnd, use_visibility=True)
    assert np.allclose(ea, np.pi * 0.5 / np.sqrt(np.pi), rtol=1e-6)   # E = pi * L00 * Y00


def test_visibility_masks_and_fallback():
    lat = sample_lattice(3)
    assert lat.shape == (20, 4) and np.allclose(lat.sum(1), 1) and lat.min() > 0
    # one tet, no geometry: all bits set, weights unchanged
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tets = np.array([[0, 1, 2, 3]], np.int32)
    full = np.uint64((1 << 20) - 1)
    g = GlobalGrid(pos, tets, np.full((1, 4), -1, np.int32), np.full((1, 4), full, np.uint64), lat)
    q = np.array([[0.2, 0.2, 0.2]])
    _, w = g.weights(q)
    assert np.allclose(w, barycentric(pos[None], q))
    # a probe that sees nothing is dropped and the rest renormalised
    vis = np.full((1, 4), full, np.uint64); vis[0, 1] = 0
    g2 = GlobalGrid(pos, tets, g.neighbors, vis, lat)
    _, w2 = g2.weights(q)
    assert w2[0, 1] == 0 and np.isclose(w2.sum(), 1)
    # all dropped: fall back to the plain weights (never zero light out of nothing)
    g3 = GlobalGrid(pos, tets, g.neighbors, np.zeros((1, 4), np.uint64), lat)
    assert np.allclose(g3.weights(q)[1], w)


def test_push_out_of_geometry_moves_probes_out_of_a_box():
    scene = scene_from_meshes([make_mesh("/Box", *box((0, 0, 0), (1, 1, 1)))])
    tracer = RayTracer(scene.tri_vertices)
    p = np.array([[0.5, 0.5, 0.1], [0.9, 0.5, 0.5], [2.0, 2.0, 2.0]])
    pos, keep, moved = push_out_of_geometry(tracer, p, np.random.default_rng(3), margin=0.05)
    assert moved.tolist() == [True, True, False] and keep.all()
    assert np.linalg.norm(pos[0] - [0.5, 0.5, -0.05]) < 0.1            # shortest escape (-z)
    assert np.all(np.any((pos[:2] < 0) | (pos[:2] > 1), axis=1))      # out of the box
    assert np.linalg.norm(pos[1] - [1.05, 0.5, 0.5]) < 0.1             # shortest escape (+x)


def test_gather_furnace_and_linear_sky():
    tracer = RayTracer(np.zeros((0, 3, 3)))
    rng = np.random.default_rng(4)
    pos = rng.uniform(-1, 1, (64, 3))
    n_rays = 256
    L = np.array([1.0, 2.0, 0.5])
    sh = gather_probes(tracer, pos, n_rays, rng, lambda hits, d: np.broadcast_to(L, (len(d), 3)))
    nrm = rng.normal(size=(64, 3)); nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    from uberbake.encode.sh import eval_irradiance
    E = eval_irradiance(sh, nrm)
    # DC is exact (sum of weights 4pi); the L1 noise std is (2pi/3) Y1 sqrt(4pi/N) L (stratified: less)
    sigma = (2 * np.pi / 3) * np.sqrt(4 * np.pi / n_rays) * 0.4886 * L
    assert np.allclose(sh[:, 0, :], L * 2 * np.sqrt(np.pi), rtol=1e-12)
    assert np.all(np.abs(E - np.pi * L) < 5 * sigma)
    # sky radiance 1 + d_z: E(n) = pi + 2pi/3 n_z exactly in L1
    sh = gather_probes(tracer, pos, n_rays, rng, lambda hits, d: np.repeat(1.0 + d[:, 2:3], 3, axis=1))
    E = eval_irradiance(sh, nrm)[:, 0]
    assert np.all(np.abs(E - (np.pi + 2 * np.pi / 3 * nrm[:, 2])) < 5 * sigma[0])


def test_gather_sees_geometry():
    # a probe above an emitting floor quad (radiance 1 on hits, 0 sky): E up = pi, E down = 0
    from scene_builders import quad
    scene = scene_from_meshes([make_mesh("/Floor", *quad(200.0, 200.0))])
    tracer = RayTracer(scene.tri_vertices)
    sh = gather_probes(tracer, np.array([[0, 0, 1.0]]), 1024, np.random.default_rng(5),
                       lambda hits, d: np.repeat(hits.hit[:, None].astype(float), 3, axis=1))
    from uberbake.encode.sh import eval_irradiance
    down = eval_irradiance(sh, np.array([[0, 0, -1.0]]))[0, 0]
    up = eval_irradiance(sh, np.array([[0, 0, 1.0]]))[0, 0]
    # L1 of a hemisphere of radiance 1: E(-z) = pi/2 + pi/2 = pi, E(+z) = 0, within MC noise
    assert abs(down - np.pi) < 0.1 and abs(up) < 0.1


@pytest.mark.slow
def test_tetwild_vs_delaunay_report():
    """Measured comparison behind the default (docs/probes.md): pytest -m slow -s -k tetwild."""
    import time
    meshes = [make_mesh("/Room", *_inward((0, 0, 0), (8, 4, 3))),
              make_mesh("/Wall", *box((3.95, 0, 0), (4.05, 4, 3)))]
    scene = scene_from_meshes(meshes)
    vol = _volume((0, 0, 0), (8, 4, 3), 0.5, 2.0)
    rng = np.random.default_rng(2)
    n = 4000
    air = np.stack([rng.uniform(4.06, 4.6, n), rng.uniform(0.1, 3.9, n), rng.uniform(0.1, 2.9, n)], 1)
    rnd = rng.normal(size=(n, 3)); rnd /= np.linalg.norm(rnd, axis=1, keepdims=True)
    for method in ("delaunay", "tetwild"):
        tracer = RayTracer(scene.tri_vertices)
        t0 = time.perf_counter()
        g = build_global_grid(scene, vol, tracer, rng=np.random.default_rng(0), method=method)
        dt = time.perf_counter() - t0
        P = g.positions
        on_surf = (np.abs(P[:, 0] - 3.95) < 1e-4) | (np.abs(P[:, 0] - 4.05) < 1e-4) | \
            np.any((np.abs(P) < 1e-4) | (np.abs(P - [8, 4, 3]) < 1e-4), axis=1)
        sh = np.zeros((g.n_probes, 4, 3)); sh[P[:, 0] < 4.0, 0, :] = 1.0
        e0 = g.evaluate(sh, air, rnd, use_visibility=False).mean()
        e1 = g.evaluate(sh, air, rnd).mean()
        cover = (g.locator.locate(air)[0] >= 0).mean()
        print(f"{method}: {g.n_probes} probes, {len(g.tets)} tets, {dt:.2f} s, {tracer.rays_traced} rays, "
              f"{on_surf.sum()} probes on surfaces, {100 * cover:.0f}% of the queries inside the mesh, leak {e0:.4f} -> {e1:.4f} with visibility")
        assert g.n_probes > 0
