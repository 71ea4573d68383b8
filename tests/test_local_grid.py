"""Local light grids: sparsity, inside-geometry handling, gradient reconstruction."""
import numpy as np
import pytest

from scene_builders import box, make_mesh, quad, scene_from_meshes, translate
from uberbake.probes.local_grid import LocalGrid, build_local_grid, build_local_grids, fit_gradients
from uberbake.raytrace import RayTracer
from uberbake.scene import ProbeVolume

LO, HI = np.array([1.5, 1.5, 1.5]), np.array([2.5, 2.5, 2.5])      # the prop (a solid box)


@pytest.fixture(scope="module")
def prop_grid():
    scene = scene_from_meshes([make_mesh("/Prop", *box(LO, HI), receive="localGrid")])
    tracer = RayTracer(scene.tri_vertices)
    g = build_local_grid(tracer, scene.tri_vertices, [0, 0, 0], [4, 4, 4], spacing=0.25,
                         rng=np.random.default_rng(0))
    return g


def _dense(n=9, h=0.25, origin=(0.0, 0.0, 0.0)):
    dims = np.array([n, n, n])
    sites = np.argwhere(np.ones((n, n, n), bool)).astype(np.int64)
    index = np.arange(n ** 3, dtype=np.int32).reshape(n, n, n)
    o = np.asarray(origin, float)
    sp = np.full(3, h)
    return LocalGrid("/dense", o, sp, dims, index, o + sites * sp, sites)


def _linear_field(x, rng_seed=7):
    rng = np.random.default_rng(rng_seed)
    a = rng.normal(size=(4, 3))
    B = rng.normal(size=(4, 3, 3))
    return a + np.einsum("ijk,nk->nij", B, x), np.broadcast_to(B, (len(x), 4, 3, 3))


def test_sparse_cells_only_near_surfaces(prop_grid):
    g = prop_grid
    assert g.index.dtype == np.int32 and tuple(g.dims) == (17, 17, 17)
    dense = int(np.prod(g.dims))
    assert 0 < g.n_probes < 0.35 * dense                    # sparse
    # index <-> compact list round trip
    assert np.array_equal(g.index[tuple(g.sites.T)], np.arange(g.n_probes))
    assert (g.index >= 0).sum() == g.n_probes
    # every kept site lies within 2 cells (one kept cell + its corner) of the prop's surface
    y = g.lattice_positions
    gap = np.linalg.norm(np.maximum(np.maximum(LO - y, y - HI), 0), axis=1)
    assert gap.max() <= 2 * np.sqrt(3) * 0.25 + 1e-9
    # sites far from the prop are absent (corners of the volume)
    assert g.index[0, 0, 0] == -1 and g.index[-1, -1, -1] == -1


def test_probes_inside_prop_moved_or_removed(prop_grid):
    g = prop_grid
    P = g.positions
    inside = np.all((P > LO + 1e-6) & (P < HI - 1e-6), axis=1)
    assert not inside.any()
    moved = np.linalg.norm(P - g.lattice_positions, axis=1) > 1e-9
    assert moved.sum() > 0                                  # the interior sites were handled
    # lattice sites strictly inside the box had probes moved out or dropped
    site_in = np.all((g.lattice_positions > LO + 1e-6) & (g.lattice_positions < HI - 1e-6), axis=1)
    assert np.all(moved[site_in])


def test_linear_field_exact_with_holes_and_moved_probes(prop_grid):
    g = prop_grid
    sh, grad = _linear_field(g.positions)
    fitted = fit_gradients(g, sh)
    assert np.allclose(fitted, grad, atol=1e-8)             # LS fit exact for linear fields
    rng = np.random.default_rng(1)
    q = rng.uniform(0, 4, (3000, 3))
    q = q[g.covers(q)]
    assert len(q) > 300
    truth, _ = _linear_field(q)
    for gr in (grad, fitted):
        got = g.interpolate(sh, gr, q)
        assert np.allclose(got, truth, atol=1e-8)
        assert np.allclose(g.interpolate(sh, gr, q, mode="taylor"), truth, atol=1e-8)
    # irradiance evaluation is the clamped SH irradiance of the exact field
    from uberbake.encode.sh import irradiance_at
    nrm = rng.normal(size=(len(q), 3)); nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    assert np.allclose(g.evaluate(sh, grad, q, nrm), irradiance_at(truth, nrm), atol=1e-8)


def _smooth(x):
    """A sum of Gaussians per SH coefficient / channel and its analytic gradient."""
    centres = np.array([[0.5, 0.8, 1.2], [1.6, 0.4, 0.9], [1.0, 1.5, 0.3]])
    amp = np.array([[1.0, 0.6, 0.3, 0.2], [0.5, -0.4, 0.2, 0.1], [0.8, 0.3, -0.5, 0.4]])  # (g, nc)
    s = 0.6
    d = x[:, None, :] - centres[None]                        # (n, g, 3)
    e = np.exp(-(d ** 2).sum(-1) / (2 * s * s))              # (n, g)
    val = np.einsum("ng,gc->nc", e, amp)                     # (n, nc)
    gr = np.einsum("ng,gc,ngk->nck", e, amp, -d / (s * s))   # (n, nc, 3)
    col = np.array([1.0, 0.8, 0.6])
    return 1.0 + val[..., None] * col[None, None, :], gr[:, :, None, :] * col[None, None, :, None]


def test_gradient_reconstruction_beats_trilinear():
    g = _dense(n=9, h=0.25)                                  # 729 probes over [0, 2]^3
    sh, grad_true = _smooth(g.positions)
    grad_fit = fit_gradients(g, sh)
    rng = np.random.default_rng(2)
    q = rng.uniform(0.0, 2.0, (20000, 3))
    truth, _ = _smooth(q)
    rms = {}
    rms["trilinear"] = np.sqrt(np.mean((g.interpolate(sh, None, q, mode="trilinear") - truth) ** 2))
    rms["taylor"] = np.sqrt(np.mean((g.interpolate(sh, grad_true, q, mode="taylor") - truth) ** 2))
    rms["gradient_analytic"] = np.sqrt(np.mean((g.interpolate(sh, grad_true, q) - truth) ** 2))
    rms["gradient_fit"] = np.sqrt(np.mean((g.interpolate(sh, grad_fit, q) - truth) ** 2))
    print("LLG RMS (729 probes, h=0.25):", {k: f"{v:.3e}" for k, v in rms.items()})
    assert rms["gradient_analytic"] < 0.25 * rms["trilinear"], rms
    assert rms["gradient_fit"] < 0.5 * rms["trilinear"], rms


def test_quadratic_exact_in_full_cells():
    g = _dense(n=5, h=0.5)
    A = np.array([[0.3, 0.1, -0.2], [0.1, -0.5, 0.4], [-0.2, 0.4, 0.2]])

    def f(x):
        v = np.einsum("ni,ij,nj->n", x, A, x)
        return np.broadcast_to(v[:, None, None], (len(x), 4, 3)), \
            np.broadcast_to((2 * x @ A)[:, None, None, :], (len(x), 4, 3, 3))

    sh, grad = f(g.positions)
    q = np.random.default_rng(3).uniform(0, 2, (2000, 3))
    assert np.allclose(g.interpolate(sh, grad, q), f(q)[0], atol=1e-10)


def test_missing_corners_renormalised_and_uncovered_zero():
    g = _dense(n=3, h=1.0)
    index = g.index.copy()
    index[1, 1, 1] = -1; index[0, 0, 0] = -1
    keep = index.ravel() >= 0
    sites = g.sites[keep]
    index[index >= 0] = np.arange(keep.sum())
    h = LocalGrid("/holes", g.origin, g.spacing, g.dims, index, g.positions[keep], sites)
    sh, grad = _linear_field(h.positions)
    q = np.random.default_rng(4).uniform(0, 2, (500, 3))
    assert np.allclose(h.interpolate(sh, grad, q), _linear_field(q)[0], atol=1e-9)
    empty = LocalGrid("/e", g.origin, g.spacing, g.dims, np.full_like(index, -1), np.zeros((0, 3)),
                      np.zeros((0, 3), np.int64))
    assert not empty.covers(q).any()
    assert np.all(empty.interpolate(np.zeros((0, 4, 3)), np.zeros((0, 4, 3, 3)), q) == 0)


def test_build_local_grids_volumes_and_uncovered_meshes():
    prop = make_mesh("/Prop", *box((0, 0, 0), (1, 1, 1)), receive="localGrid",
                     instances=[translate(0, 0, 0), translate(5, 0, 0)])
    statue = make_mesh("/Statue", *box((0, 0, 0), (0.5, 0.5, 2)), receive="localGrid",
                       instances=[translate(10, 0, 0)])
    wall = make_mesh("/Wall", *quad(20, 20, z=-0.01))
    scene = scene_from_meshes([prop, statue, wall])
    tracer = RayTracer(scene.tri_vertices)
    vol = ProbeVolume(path="/Vol", kind="local", bounds_min=np.array([10.0, 0, 0]),
                      bounds_max=np.array([10.5, 0.5, 2.0]), world_from_volume=np.eye(4),
                      target_meshes=(1,), spacing=0.25)
    glob = ProbeVolume(path="/G", kind="global", bounds_min=np.zeros(3), bounds_max=np.ones(3),
                       world_from_volume=np.eye(4))
    grids = build_local_grids(scene, [vol, glob], tracer, rng=np.random.default_rng(5))
    assert [gr.path for gr in grids] == ["/Vol", "/Prop[0]", "/Prop[1]"]
    assert grids[0].meshes == (1,) and np.allclose(grids[0].spacing, 0.25)
    assert np.allclose(grids[0].origin, [9.75, -0.25, -0.25])
    # default spacing: longest extent / 8 for an uncovered mesh, centred on it
    assert np.allclose(grids[1].spacing, 1.0 / 8)
    assert all(gr.n_probes > 0 for gr in grids)
    # a point next to the second prop instance is covered by its grid only
    pt = np.array([[5.5, 0.5, 1.1]])
    assert grids[2].covers(pt)[0] and not grids[1].covers(pt)[0]
    # resolution overrides spacing: probes per axis
    vol_r = ProbeVolume(path="/R", kind="local", bounds_min=np.zeros(3), bounds_max=np.array([1.0, 1, 1]),
                        world_from_volume=np.eye(4), resolution=(5, 3, 2))
    gr = build_local_grids(scene, [vol_r], tracer, rng=np.random.default_rng(6))[0]
    assert tuple(gr.dims) == (5, 3, 2) and np.allclose(gr.spacing, [0.25, 0.5, 1.0])
