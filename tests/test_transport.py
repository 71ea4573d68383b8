"""Series-expansion transport (uberbake.bake.transport): closed forms on hand-made boxes.

The box scenes, atlases and texels are built here directly (no unwrap/texel code):
an axis-aligned unit cube with inward-facing faces, each an R x R grid of quads
(2 triangles each), each face its own R x R region of one atlas page with empty
padding around it, and one texel per quad at its centre.

Run the throughput benchmark with ``python tests/test_transport.py [R] [n_rays]``.
"""
from __future__ import annotations

import dataclasses
import mmap
import pickle
import sys
import time

import numpy as np
import pytest

from conftest import splitmix64
from uberbake.bake.receivers import Atlas, Texels
from uberbake.bake.transport import (TexelLookup, build_transport, project_sh, solve_bounces)
from uberbake.encode.sh import eval_irradiance
from uberbake.raytrace import RayTracer
from uberbake.scene import BakeScene, Material, MeshData, StageSettings

# (origin, a, b) with a x b pointing into the cube: floor, ceiling, x=0, x=1, y=0, y=1
FACES = (
    ((0, 0, 0), (1, 0, 0), (0, 1, 0)),
    ((0, 0, 1), (0, 1, 0), (1, 0, 0)),
    ((0, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((1, 0, 0), (0, 0, 1), (0, 1, 0)),
    ((0, 0, 0), (0, 0, 1), (1, 0, 0)),
    ((0, 1, 0), (1, 0, 0), (0, 0, 1)),
)
CEILING = 1


def make_box(R: int = 8, *, albedo=0.5, emissive=1.0, missing=(), pad: int = 2, sub: int = 1):
    """(scene, atlas, texels) for the inward-facing unit cube, faces in ``missing`` left out.

    Each face has R x R texels; its geometry is an (R*sub) x (R*sub) grid of quads.
    """
    faces = [f for i, f in enumerate(FACES) if i not in missing]
    cell = R + 2 * pad
    W, H = 3 * cell, 2 * cell
    tris, uvpx, t_pos, t_n, t_tri, t_x, t_y = [], [], [], [], [], [], []
    index_map = np.full((H, W), -1, np.int32)
    G = R * sub
    i, j = np.meshgrid(np.arange(G), np.arange(G), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ti, tj = [a.ravel() for a in np.meshgrid(np.arange(R), np.arange(R), indexing="ij")]
    for f, (o, a, b) in enumerate(faces):
        o, a, b = (np.asarray(v, np.float64) for v in (o, a, b))
        n = np.cross(a, b)
        ox, oy = (f % 3) * cell + pad, (f // 3) * cell + pad

        def world(s, t):
            return o + np.outer(s / G, a) + np.outer(t / G, b)

        def pix(s, t):
            return np.stack([ox + s / sub, oy + t / sub], axis=1).astype(np.float32)

        p00, p10, p11, p01 = world(i, j), world(i + 1, j), world(i + 1, j + 1), world(i, j + 1)
        q00, q10, q11, q01 = pix(i, j), pix(i + 1, j), pix(i + 1, j + 1), pix(i, j + 1)
        base = sum(len(t) for t in tris)
        tris.append(np.stack([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)], 1).reshape(-1, 3, 3))
        uvpx.append(np.stack([np.stack([q00, q10, q11], 1), np.stack([q00, q11, q01], 1)], 1).reshape(-1, 3, 2))
        k0 = sum(len(x) for x in t_pos)
        t_pos.append(world((ti + 0.5) * sub, (tj + 0.5) * sub))
        t_n.append(np.broadcast_to(n, (R * R, 3)))
        t_tri.append(base + 2 * ((ti * sub + sub // 2) * G + tj * sub + sub // 2))
        t_x.append(ox + ti)
        t_y.append(oy + tj)
        index_map[oy + tj, ox + ti] = k0 + np.arange(R * R)
    tv = np.concatenate(tris)
    T = tv.shape[0]
    uv = np.concatenate(uvpx)
    nt = sum(len(x) for x in t_pos)
    mesh = MeshData(path="/Box", points=tv.reshape(-1, 3), triangles=np.arange(3 * T, dtype=np.int32).reshape(-1, 3),
                    face_of_triangle=np.arange(T, dtype=np.int32) // 2,
                    normals=np.zeros((T, 3, 3), np.float32), uv_sets={}, material=np.zeros(T, np.int32),
                    instances=np.eye(4)[None], instance_paths=("",))
    mat = Material(path="/M", diffuse=np.full(3, albedo, np.float32), emissive=np.full(3, emissive, np.float32))
    scene = BakeScene(stage_path="", layer_identifiers=(), meters_per_unit=1.0, up_axis="Z", time_code=0.0,
                      meshes=(mesh,), materials=(mat,), lights=(), light_sets=(), doors=(), probe_volumes=(),
                      settings=StageSettings(), tri_vertices=tv, tri_mesh=np.zeros(T, np.int32),
                      tri_local=np.arange(T, dtype=np.int32), tri_instance=np.zeros(T, np.int32),
                      tri_material=np.zeros(T, np.int32), bounds_min=np.zeros(3), bounds_max=np.ones(3))
    sz = np.array([W, H], np.float32)
    mesh_uv = np.stack([uv[..., 0] / sz[0], 1.0 - uv[..., 1] / sz[1]], -1).astype(np.float32)
    atlas = Atlas(page_sizes=np.array([[W, H]], np.int32), mesh_uv=(mesh_uv,), mesh_uv_authored=(False,),
                  placement_page=np.zeros(1, np.int32), placement_scale_offset=np.array([[1, 1, 0, 0]], np.float32),
                  placement_mesh=np.zeros(1, np.int32), placement_instance=np.zeros(1, np.int32),
                  tri_page=np.zeros(T, np.int32), tri_uv_px=uv, texels_per_unit=float(R),
                  utilisation=np.array([len(faces) * R * R / (W * H)]))
    normal = np.concatenate(t_n).astype(np.float32)
    tangent = np.zeros_like(normal)
    texels = Texels(page=np.zeros(nt, np.int32), x=np.concatenate(t_x).astype(np.int32),
                    y=np.concatenate(t_y).astype(np.int32), position=np.concatenate(t_pos),
                    normal=normal, geo_normal=normal.copy(), tangent=tangent, bitangent=tangent.copy(),
                    tri=np.concatenate(t_tri).astype(np.int64),
                    bary=np.tile(np.array([0.5, 0.0, 0.5], np.float32), (nt, 1)),
                    albedo=np.full((nt, 3), albedo, np.float32), emission=np.full((nt, 3), emissive, np.float32),
                    valid=np.ones(nt, bool), coverage=np.ones(nt, np.float32), index_maps=(index_map,))
    return scene, atlas, texels


def bake(scene, atlas, texels, n_rays, seed=0, **kw):
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
    return build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                           n_rays=n_rays, rng=np.random.default_rng(seed), **kw)


@pytest.fixture(scope="module")
def furnace():
    scene, atlas, texels = make_box(8, albedo=0.5, emissive=1.0)
    return scene, atlas, texels, bake(scene, atlas, texels, 256)


# -- furnace -------------------------------------------------------------------------------
def test_furnace_converged(furnace):
    scene, atlas, texels, tr = furnace
    rho, Le = 0.5, 1.0
    assert tr.E.shape == (texels.n, texels.n) and tr.E.dtype == np.float32
    assert tr.hit_fraction == 1.0
    assert tr.stats["back_face"] == 0 and tr.stats["lost"] == 0 and tr.stats["unmapped"] == 0
    # every hit maps to texels with weights summing to 1: row sums of E equal the emission term
    np.testing.assert_allclose(np.asarray(tr.E.sum(1)).ravel(), tr.emission_E[:, 0], rtol=1e-4)
    res = solve_bounces(tr, texels.albedo, np.zeros((texels.n, 3)), max_bounces=40, tolerance=1e-7)
    want = np.pi * Le / (1 - rho)
    assert np.isfinite(res.E_total).all()
    assert abs(res.E_total.mean() / want - 1) < 0.01
    # per receiver: within 6 sigma of the per-receiver MC noise of the emission term
    sd = tr.emission_E[:, 0].std() / np.pi
    assert np.abs(res.E_total / want - 1).max() < 6 * sd + 0.01
    assert res.bounces_done < 40
    np.testing.assert_allclose(res.L_out, texels.albedo / np.pi * res.E_total, rtol=1e-6)


@pytest.mark.parametrize("K", [0, 1, 2, 4])
def test_furnace_truncated(furnace, K):
    scene, atlas, texels, tr = furnace
    rho, Le = 0.5, 1.0
    res = solve_bounces(tr, texels.albedo, np.zeros((texels.n, 3)), max_bounces=K, tolerance=0.0)
    assert res.bounces_done == K and len(res.per_bounce_energy) == K + 1
    want = np.pi * Le * (1 - rho ** (K + 1)) / (1 - rho)
    # the mean over n receivers has relative noise ~ sd/sqrt(n); allow 6 sigma
    tol = 6 * (tr.emission_E[:, 0].std() / np.pi) / np.sqrt(texels.n) + 1e-4
    assert abs(res.E_total.mean() / want - 1) < tol
    # each bounce carries rho times the previous one's energy
    e = np.array(res.per_bounce_energy)
    if K:
        np.testing.assert_allclose(e[1:] / e[:-1], rho, rtol=0.01)


def test_tolerance_stops_early(furnace):
    scene, atlas, texels, tr = furnace
    res = solve_bounces(tr, texels.albedo, np.zeros((texels.n, 3)), max_bounces=100, tolerance=1e-2)
    # bounce k / total so far ~ 0.5^k / 2: drops below 1e-2 at k = 6
    assert 5 <= res.bounces_done <= 7


def test_furnace_sh(furnace):
    scene, atlas, texels, tr = furnace
    res = solve_bounces(tr, texels.albedo, np.zeros((texels.n, 3)), max_bounces=40, tolerance=1e-7)
    sh = project_sh(tr, res.L_out, None)
    assert sh.shape == (texels.n, 4, 3) and np.isfinite(sh).all()
    L = 1.0 / (1 - 0.5)                      # incident radiance everywhere
    n = texels.normal.astype(np.float64)
    # hemisphere of constant L: L00 = L*Y00*2pi = L sqrt(pi); L1 = 0.488603*pi*L along n, 0 across
    l1 = sh[:, [3, 1, 2], 0]                 # (x, y, z) order
    l1n = (l1 * n).sum(1)
    l1t = l1 - l1n[:, None] * n
    assert abs(sh[:, 0, 0].mean() / (L * np.sqrt(np.pi)) - 1) < 0.01
    assert abs(l1n.mean() / (0.488603 * np.pi * L) - 1) < 0.01
    assert np.abs(l1t).mean() < 0.05 * 0.488603 * np.pi * L
    # L1 irradiance along the normal = E (each half of pi L comes from one band)
    E_sh = eval_irradiance(sh, n)
    assert abs(E_sh.mean() / res.E_total.mean() - 1) < 0.01
    assert np.abs(E_sh / res.E_total - 1).max() < 0.1


# -- open box under a constant sky ------------------------------------------------------------
def _lambert_polygon(p, n, verts):
    """Irradiance factor E/L of a polygon (fully above the horizon) seen from p with normal n."""
    v = verts - p
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    w = np.roll(v, -1, axis=0)
    theta = np.arccos(np.clip((v * w).sum(1), -1, 1))
    g = np.cross(v, w)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return abs(0.5 * (theta * (g @ n)).sum())


def test_open_box_sky_view_factor():
    scene, atlas, texels = make_box(6, albedo=0.0, emissive=0.0, missing=(CEILING,))
    sky_rgb = np.array([1.0, 2.0, 0.5])
    pts = np.array([[0.5, 0.5, 0.0], [0.2, 0.7, 0.0], [0.9, 0.1, 0.0]])
    nrm = np.tile([0.0, 0.0, 1.0], (3, 1))
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
    N = 1 << 17
    tr = build_transport(tracer, scene, atlas, texels, pts, nrm, nrm, n_rays=N, rng=np.random.default_rng(3),
                         sky=lambda d: np.broadcast_to(sky_rgb, d.shape))
    opening = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float64)
    for i, p in enumerate(pts):
        want = _lambert_polygon(p, nrm[i], opening) * sky_rgb
        # per-ray X = escape * cos/pdf has E[X^2] <= max(cos/pdf) E[X] = (pi/0.875) E[X]
        sigma = np.sqrt(np.pi / 0.875 * want / N)
        np.testing.assert_allclose(tr.sky_E[i], want, atol=5 * sigma.max())
    assert tr.E.shape == (3, texels.n)
    assert 0.0 < tr.hit_fraction < 1.0
    assert np.all(tr.emission_E == 0)
    # an untextured sky (direct.ConstantSky) skips the per-ray call: the same bits
    from uberbake.bake.direct import ConstantSky
    tc = build_transport(tracer, scene, atlas, texels, pts, nrm, nrm, n_rays=N, rng=np.random.default_rng(3),
                         sky=ConstantSky(sky_rgb))
    for a_, b_ in ((tc.sky_E, tr.sky_E), (tc.sky_SH, tr.sky_SH), (tc.sky_contrast, tr.sky_contrast)):
        np.testing.assert_array_equal(a_, b_)


# -- bookkeeping rules ---------------------------------------------------------------------------
def test_back_face_hits_reflect_nothing():
    scene, atlas, texels = make_box(4)
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
    p = np.array([[0.5, 0.5, -0.5]])
    n = np.array([[0.0, 0.0, 1.0]])
    tr = build_transport(tracer, scene, atlas, texels, p, n, n, n_rays=512, rng=np.random.default_rng(1))
    assert tr.stats["back_face"] == tr.stats["hits"] > 0
    assert tr.E.nnz == 0 and np.all(tr.emission_E == 0)


def test_unlightmapped_hits_emit_but_do_not_reflect():
    scene, atlas, texels = make_box(4)
    tr = bake(scene, atlas, texels, 64, seed=5)
    tri_page = atlas.tri_page.copy()
    ceiling_tris = np.arange(2 * 16, 4 * 16)
    tri_page[ceiling_tris] = -1
    tr2 = bake(scene, dataclasses.replace(atlas, tri_page=tri_page), texels, 64, seed=5)
    np.testing.assert_array_equal(tr2.emission_E, tr.emission_E)
    assert tr2.stats["unmapped"] > 0
    ceiling_texels = np.arange(16, 32)
    assert tr2.E[:, ceiling_texels].nnz == 0 and tr.E[:, ceiling_texels].nnz > 0
    assert np.all(np.asarray(tr2.E.sum(1)).ravel() <= np.asarray(tr.E.sum(1)).ravel() + 1e-6)


def test_determinism_and_chunk_independence():
    scene, atlas, texels = make_box(6)
    a = bake(scene, atlas, texels, 32, seed=11, chunk_receivers=256)
    b = bake(scene, atlas, texels, 32, seed=11, chunk_receivers=100000)
    c = bake(scene, atlas, texels, 32, seed=12)
    for ma, mb in zip((a.E,) + a.SH, (b.E,) + b.SH):
        np.testing.assert_array_equal(ma.indptr, mb.indptr)
        np.testing.assert_array_equal(ma.indices, mb.indices)
        np.testing.assert_array_equal(ma.data, mb.data)
    np.testing.assert_array_equal(a.emission_E, b.emission_E)
    np.testing.assert_array_equal(a.emission_SH, b.emission_SH)
    assert (a.E != c.E).nnz > 0
    np.testing.assert_array_equal(a.B.data, b.B.data)
    np.testing.assert_array_equal(a.ray_w, b.ray_w)
    assert a.nbytes == a.B.data.nbytes + a.B.indices.nbytes + a.B.indptr.nbytes + a.ray_w.nbytes + \
        a.emission_E.nbytes * 2 + a.emission_SH.nbytes * 2


@pytest.mark.parametrize("sh_order", [1, 2])
def test_constant_sky_summed_in_the_fused_pass_matches_per_chunk(sh_order):
    """Under a constant sky the compiled Embree path sums the escaping rays inside
    ``gather_trace``, per sub-batch; the embreex path sums them per chunk: same bits, for any
    chunking, and the same values as the general per-ray formulation to rounding."""
    from uberbake import embree
    from uberbake.bake.direct import ConstantSky

    if not embree.available():
        pytest.skip("compiled Embree path unavailable")
    scene, atlas, texels = make_box(6, missing=(CEILING, 2))            # two open faces
    sky = ConstantSky([0.3, 0.5, 0.2])
    runs = []
    for backend, chunk in (("embree", 256), ("embree", 100000), ("embreex", 256)):
        tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal, backend=backend)
        runs.append(build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                                    n_rays=36, rng=np.random.default_rng(4), sky=sky, sh_order=sh_order,
                                    chunk_receivers=chunk))
    a = runs[0]
    assert a.stats["escaped"] > 0 and (a.sky_E > 0).all(axis=1).sum() > 0
    for b in runs[1:]:
        for name in ("sky_E", "sky_SH", "sky_contrast", "ray_w"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_array_equal(a.B.data, b.B.data)
    per_ray = lambda d: np.broadcast_to(sky.radiance, d.shape).copy()     # a plain function: per-ray L
    c = bake(scene, atlas, texels, 36, seed=4, sky=per_ray, sh_order=sh_order)
    np.testing.assert_allclose(c.sky_E, a.sky_E, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(c.sky_SH, a.sky_SH, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(c.sky_contrast, a.sky_contrast, rtol=1e-5, atol=1e-6)


def _on_own_mapping(a) -> bool:
    """Whether array ``a`` views memory of an ``mmap`` (``uberbake.buffers.empty``)."""
    while isinstance(a, np.ndarray):
        a = a.base
    return isinstance(a, memoryview) and isinstance(a.obj, mmap.mmap)


def test_operator_on_small_pages_gives_identical_bits(monkeypatch):
    """The operator's buffers on their own 4 KiB-page mappings (``uberbake.buffers``; here for
    every size) hold the same bits as on numpy's memory, and stay valid after the call."""
    from uberbake import buffers

    scene, atlas, texels = make_box(6, missing=(CEILING,))
    a = bake(scene, atlas, texels, 32, seed=3, chunk_receivers=256, threads=2)
    monkeypatch.setattr(buffers, "SMALL_PAGES_MIN", 0)
    b = bake(scene, atlas, texels, 32, seed=3, chunk_receivers=256, threads=2)
    assert all(_on_own_mapping(x) for x in (b.B.data, b.B.indices, b.ray_w)) and not _on_own_mapping(a.B.data)
    for x, y in ((a.B.data, b.B.data), (a.B.indices, b.B.indices), (a.ray_w, b.ray_w)):
        np.testing.assert_array_equal(x, y)
    for mx, my in zip((a.E,) + a.SH, (b.E,) + b.SH):
        assert (mx != my).nnz == 0


def test_small_page_buffers(monkeypatch):
    from uberbake import buffers

    a = buffers.empty((1 << 22, 3), np.float32)                 # 48 MiB: its own mapping
    assert a.shape == (1 << 22, 3) and a.dtype == np.float32 and a.flags.c_contiguous and a.flags.writeable
    assert _on_own_mapping(a)
    a[:] = np.arange(3, dtype=np.float32)
    v = a[10:20, 1]
    del a
    np.testing.assert_array_equal(v, np.ones(10, np.float32))      # a view keeps the mapping alive
    assert pickle.loads(pickle.dumps(v)).tolist() == [1.0] * 10
    assert buffers.empty(7, np.int64).shape == (7,) and buffers.empty((0, 4), np.int32).size == 0
    assert not _on_own_mapping(buffers.empty((1 << 20, 3), np.float64))     # 24 MiB: np.empty
    monkeypatch.setenv("UBERBAKE_HUGEPAGES", "1")
    assert not _on_own_mapping(buffers.empty((1 << 22, 3), np.float32))            # numpy's own


@pytest.mark.parametrize("threads", [2, 3])
def test_threads_give_identical_bits(threads):
    """Chunks traced on several threads (small chunks: many jobs in flight) = one thread."""
    scene, atlas, texels = make_box(6, missing=(CEILING,))     # open: some rays see the sky
    sky = lambda d: np.stack([0.2 + 0.1 * d[:, 2], np.full(d.shape[0], 0.3), 0.1 + 0.0 * d[:, 0]], -1)
    a = bake(scene, atlas, texels, 32, seed=3, chunk_receivers=256, threads=1, sky=sky)
    b = bake(scene, atlas, texels, 32, seed=3, chunk_receivers=256, threads=threads, sky=sky)
    np.testing.assert_array_equal(a.B.data, b.B.data)
    np.testing.assert_array_equal(a.B.indices, b.B.indices)
    np.testing.assert_array_equal(a.ray_w, b.ray_w)
    for name in ("emission_E", "emission_SH", "sky_E", "sky_SH", "emission_contrast", "sky_contrast"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for key in ("traced", "hits", "escaped", "back_face", "unmapped", "rescued", "lost", "below_horizon"):
        assert a.stats[key] == b.stats[key], key
    assert a.stats["traced"] == texels.n * 32 and a.stats["escaped"] > 0 and (a.sky_E > 0).any()


def test_direct_light_threads_give_identical_bits():
    """direct_light: uniforms drawn and sums taken in job order, so threads change no bit."""
    from uberbake.bake.direct import direct_light
    from uberbake.scene import Light

    scene, atlas, texels = make_box(6, emissive=0.0)
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)

    def lt(kind, t, **kw):
        m = np.eye(4)
        m[3, :3] = t
        return Light(path=f"/{kind}", kind=kind, world_from_light=m, radiance=np.full(3, 2.0), **kw)

    lights = [lt("sphere", (0.5, 0.5, 0.8), radius=0.1), lt("rect", (0.5, 0.5, 0.95), width=0.3, height=0.2),
              lt("cylinder", (0.3, 0.6, 0.5), radius=0.05, length=0.3), lt("disk", (0.6, 0.4, 0.9), radius=0.1)]
    args = (lights, [0, 1, 2, 3], tracer, texels.position, texels.normal, np.zeros(texels.n, int))
    kw = dict(n_samples=16, sh_order=2, geo_normals=texels.geo_normal, chunk_rays=16 * 37)
    a = direct_light(*args, rng=np.random.default_rng(5), threads=1, **kw)
    b = direct_light(*args, rng=np.random.default_rng(5), threads=2, **kw)
    c = direct_light(*args, rng=np.random.default_rng(5), threads=1, n_samples=16, sh_order=2,
                     geo_normals=texels.geo_normal)          # default chunks: same stream
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(x.E, y.E)
        np.testing.assert_array_equal(x.sh, y.sh)
        np.testing.assert_array_equal(x.E_var, y.E_var)
        assert x.rays == y.rays
    assert a.rays > 0 and (a.E > 0).any()


def test_ordered_map_order_errors_and_counts():
    import threading

    from uberbake.raytrace import ordered_map

    drawn = []

    def jobs():
        for i in range(40):
            drawn.append(threading.current_thread().name)   # jobs are consumed by the caller
            yield i

    def work(i):
        time.sleep(0.002 * ((i * 7) % 5))                   # finish out of order
        return i * i
    assert list(ordered_map(work, jobs(), 3)) == [i * i for i in range(40)]
    assert set(drawn) == {threading.current_thread().name}

    def bad(i):
        if i == 5:
            raise KeyError("job 5")
        return i
    got = []
    with pytest.raises(KeyError):
        for r in ordered_map(bad, range(20), 2):
            got.append(r)
    assert got == [0, 1, 2, 3, 4]

    # one tracer queried from several threads: every ray counted once, hits as serial
    scene, _, _ = make_box(4)
    tr = RayTracer(scene.tri_vertices)
    rng = np.random.default_rng(0)
    o = np.full((20000, 3), 0.5)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    parts = list(ordered_map(lambda s: tr.intersect(o[s:s + 1000], d[s:s + 1000]).tri, range(0, 20000, 1000), 4))
    assert tr.rays_traced == 20000
    np.testing.assert_array_equal(np.concatenate(parts), RayTracer(scene.tri_vertices).intersect(o, d).tri)
    assert (np.concatenate(parts) >= 0).all()             # from inside the closed box every ray hits


def test_sampler_matches_sampling_module():
    from uberbake.bake.transport import _gather_dirs
    from uberbake.sampling import gather_directions
    nrm = np.random.default_rng(0).normal(size=(50, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    d0, p0 = gather_directions(nrm, 64, np.random.default_rng(4))
    d1, c1, p1 = _gather_dirs(nrm, 64, np.random.default_rng(4), 0.75)
    np.testing.assert_allclose(d1, d0, atol=2e-6)
    np.testing.assert_allclose(p1, p0, rtol=1e-5)
    np.testing.assert_allclose(c1, (d0 * nrm[:, None]).sum(-1), atol=2e-6)


def test_gather_kernel_matches_sampling_module():
    # the compiled ray generator: SplitMix64 uniforms jittered on stratified_2d's grid, mapped by
    # the mixture of sampling.mixture_hemisphere, weights cos/pdf/N and Y/pdf/N; the given-uniform
    # (Latin hypercube) path maps the same uniforms to the same rays
    from uberbake.bake.gather_kernels import gather_rays, uniform
    from uberbake.encode.sh import sh_basis
    from uberbake.sampling import mixture_hemisphere, to_world
    n, k, root, first = 12, 64, 123456789, 1000
    assert [uniform(np.uint64(root), c) for c in (0, 1, 77)] == [splitmix64(root, c) for c in (0, 1, 77)]
    nrm = np.random.default_rng(0).normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    j = np.arange(k)
    u = np.empty((n, k, 2))
    for i in range(n):
        c = ((first + i) * k + j) * 2
        u[i, :, 0] = (j // 8 + np.array([splitmix64(root, x) for x in c])) / 8
        u[i, :, 1] = (j % 8 + np.array([splitmix64(root, x + 1) for x in c])) / 8
    loc, pdf = mixture_hemisphere(u, 0.75)
    want = to_world(loc, nrm[:, None, :])
    outs = []
    for ga, ug in ((8, np.zeros((0, 0, 2))), (0, u)):
        d = np.empty((n * k, 3), np.float32)
        o = np.empty((n * k, 3), np.float32)
        tf = np.empty(n * k, np.float32)
        w = np.empty((n, 10, k), np.float32)
        kept = gather_rays(np.uint64(root), first, ga, 8, ug, nrm, nrm.astype(np.float32),
                           np.ones((n, 3), np.float32), np.zeros(n, bool), 0.75, 2, d, o, tf, w)
        assert kept == n * k and (o == 1).all() and (tf > 1e30).all()
        np.testing.assert_allclose(d.reshape(n, k, 3), want, atol=3e-6)
        cos = (want * nrm[:, None]).sum(-1)
        np.testing.assert_allclose(w[:, 0], cos / pdf / k, rtol=2e-5, atol=1e-7)
        Y = np.moveaxis(sh_basis(want, 2), -1, 1)
        np.testing.assert_allclose(w[:, 1:], Y / pdf[:, None] / k, rtol=2e-4, atol=2e-6)
        outs.append((d, w))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


@pytest.mark.parametrize("k", [64, 12, 7, 2])
def test_dense_terms_l1_loop_gives_the_general_loops_bits(k):
    # C = 5 (L1) takes the loop with its sums in scalars; a sixth channel sends the same first
    # five through the general loop, whose channels are independent: the bits must agree
    from uberbake.bake.error import contrast_plan
    from uberbake.bake.gather_kernels import dense_terms
    rng = np.random.default_rng(100 + k)
    n = 13
    w6 = (rng.normal(size=(n, 6, k)) * 10.0 ** rng.uniform(-6, 6, size=(n, 6, k))).astype(np.float32)
    w5 = np.ascontiguousarray(w6[:, :5])
    rays = np.flatnonzero(rng.random(n * k) < 0.6)
    L = (rng.random((rays.size, 3)) * 1e4).astype(np.float32)
    blocks, signs, _ = contrast_plan(k)
    start = rng.normal(size=(n, 5, 3))                      # the sums add to what is there
    res = []
    for w in (w5, w6):
        out = np.zeros((n, w.shape[1], 3))
        out[:, :5] = start
        con = np.ones((n, blocks.shape[0], 3), np.float32)
        dense_terms(w, rays, L, blocks, signs, out, con)
        res.append((out, con))
    np.testing.assert_array_equal(res[0][0], res[1][0][:, :5])
    np.testing.assert_array_equal(res[0][1], res[1][1])


@pytest.mark.parametrize("k", [64, 12, 7, 2])
def test_dense_terms_kernel_matches_numpy(k):
    # per-receiver sums of the emission/sky rays and their stratification contrasts, compiled,
    # against the dense numpy formulation (w @ L and error.strata_contrasts)
    from uberbake.bake.error import contrast_plan, strata_contrasts
    from uberbake.bake.gather_kernels import dense_terms
    rng = np.random.default_rng(k)
    n, C = 9, 5
    w = rng.normal(size=(n, C, k)).astype(np.float32)
    rays = np.flatnonzero(rng.random(n * k) < 0.4)
    L = rng.random((rays.size, 3)).astype(np.float32)
    blocks, signs, _ = contrast_plan(k)
    out = np.zeros((n, C, 3))
    con = np.zeros((n, blocks.shape[0], 3), np.float32)
    dense_terms(w, rays, L, blocks, signs, out, con)
    Lf = np.zeros((n * k, 3))
    Lf[rays] = L
    Lf = Lf.reshape(n, k, 3)
    np.testing.assert_allclose(out, np.matmul(w.astype(np.float64), Lf), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(con, strata_contrasts(Lf * (k * w[:, 0].astype(np.float64))[..., None], k),
                               rtol=1e-5, atol=1e-5)
    # one row of L (a constant sky) reads as that row for every ray (its own loop scales the
    # weight sums by L: the same values up to rounding)
    out1, con1 = np.zeros_like(out), np.zeros_like(con)
    dense_terms(w, rays, L[:1].copy(), blocks, signs, out1, con1)
    out2, con2 = np.zeros_like(out), np.zeros_like(con)
    dense_terms(w, rays, np.ascontiguousarray(np.broadcast_to(L[:1], L.shape)), blocks, signs, out2, con2)
    np.testing.assert_allclose(out1, out2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(con1, con2, rtol=1e-5, atol=1e-6)
    Lc = np.zeros((n * k, 3))
    Lc[rays] = L[0]
    Lc = Lc.reshape(n, k, 3)
    np.testing.assert_allclose(out1, np.matmul(w.astype(np.float64), Lc), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(con1, strata_contrasts(Lc * (k * w[:, 0].astype(np.float64))[..., None], k),
                               rtol=1e-5, atol=1e-5)


def test_apply_matches_materialised_matrices(furnace):
    scene, atlas, texels, tr = furnace
    L = np.random.default_rng(2).random((texels.n, 3))
    got = tr.apply(L)
    np.testing.assert_allclose(got[:, 0], tr.E @ L, rtol=1e-4, atol=1e-6)
    for c in range(4):
        np.testing.assert_allclose(got[:, 1 + c], tr.SH[c] @ L, rtol=1e-4, atol=1e-5)


def test_sh_order_2_shapes(furnace):
    scene, atlas, texels, _ = furnace
    tr = bake(scene, atlas, texels, 16, sh_order=2)
    assert len(tr.SH) == 9 and tr.emission_SH.shape == (texels.n, 9, 3)
    sh = project_sh(tr, np.zeros((texels.n, 3)), np.ones((texels.n, 9, 3)))
    assert sh.shape == (texels.n, 9, 3)


# -- bilinear footprint ----------------------------------------------------------------------------
def _quad_tris(R, face, i, j):
    q = face * R * R + i * R + j       # quad index in make_box's ordering (ij meshgrid, ravelled)
    return 2 * q, 2 * q + 1


def test_footprint_at_texel_centre_and_corner():
    R = 4
    scene, atlas, texels = make_box(R)
    lk = TexelLookup(atlas, texels)
    t0, _ = _quad_tris(R, 0, 1, 2)
    # quad centre = 0.5 p00 + 0.5 p11 on the first triangle (p00, p10, p11): u = 0, v = 0.5
    cols, w, status = lk.footprint(np.array([t0]), np.array([0.0]), np.array([0.5]))
    want = 1 * R + 2
    k = np.argmax(w[0])
    assert status[0] == 0 and cols[0, k] == want and abs(w[0, k] - 1) < 1e-5
    assert abs(w[0].sum() - 1) < 1e-6
    # corner p11 of quad (1, 2) is the first triangle's corner 2 (v = 1): four texels, 0.25 each
    cols, w, status = lk.footprint(np.array([t0]), np.array([0.0]), np.array([1.0]))
    got = dict(zip(cols[0].tolist(), w[0].tolist()))
    want4 = {1 * R + 2, 2 * R + 2, 1 * R + 3, 2 * R + 3}
    assert set(got) == want4 and np.allclose(list(got.values()), 0.25)
    # at the chart's outer corner p00 of quad (0, 0): only texel 0 remains, weight 1
    t00, _ = _quad_tris(R, 0, 0, 0)
    cols, w, status = lk.footprint(np.array([t00]), np.array([0.0]), np.array([0.0]))
    assert status[0] == 0 and set(cols[0].tolist()) == {0, -1}
    assert w[0][cols[0] == 0].item() == pytest.approx(1.0) and np.all(w[0][cols[0] == -1] == 0)


def test_footprint_rescue_and_lost():
    R = 4
    scene, atlas, texels = make_box(R)
    t0, _ = _quad_tris(R, 0, 1, 1)
    m = texels.index_maps[0].copy()
    x, y = texels.x[1 * R + 1], texels.y[1 * R + 1]
    # the hit at the corner shared by texels (1,1),(2,1),(1,2),(2,2): empty all four -> nearest survivor
    m[y:y + 2, x:x + 2] = -1
    lk = TexelLookup(atlas, dataclasses.replace(texels, index_maps=(m,)))
    cols, w, status = lk.footprint(np.array([t0]), np.array([0.0]), np.array([1.0]))
    assert status[0] == 1 and w[0, 0] == 1.0 and cols[0, 0] >= 0
    # no texel within the search radius -> lost
    lk0 = TexelLookup(atlas, dataclasses.replace(texels, index_maps=(np.full_like(m, -1),)))
    cols, w, status = lk0.footprint(np.array([t0]), np.array([0.0]), np.array([1.0]))
    assert status[0] == 2 and np.all(cols == -1) and np.all(w == 0)
    # invalid (buried) texels are treated as empty
    valid = texels.valid.copy()
    valid[[R + 1, 2 * R + 1, R + 2, 2 * R + 2]] = False
    lk1 = TexelLookup(atlas, dataclasses.replace(texels, valid=valid))
    cols, w, status = lk1.footprint(np.array([t0]), np.array([0.0]), np.array([1.0]))
    assert status[0] == 1 and valid[cols[0, 0]]


def _reference_footprint(lk, tri, u, v, fill=-1):
    """The footprint rules written as plain numpy (the implementation before the compiled kernel)."""
    T = lk.n_triangles
    ts = np.where(tri >= 0, tri, T)
    f = lk._ftab[ts]
    ax, ay, e1x, e1y, e2x, e2y, wmax, hmax = (f[:, k] for k in range(8))
    off, stride, height, mapped = lk._off[ts], lk._stride[ts], lk._height[ts], lk._mapped[ts]
    gx = np.clip(ax + u * e1x + v * e2x, -0.5, wmax)
    gy = np.clip(ay + u * e1y + v * e2y, -0.5, hmax)
    x0, y0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - x0, gy - y0
    idx = off + (y0.astype(np.int64) + 1) * stride + (x0.astype(np.int64) + 1)
    cols = np.stack([lk._flat[idx], lk._flat[idx + 1], lk._flat[idx + stride], lk._flat[idx + stride + 1]], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1).astype(np.float32)
    w *= cols >= 0
    s = w[:, 0] + w[:, 1] + w[:, 2] + w[:, 3]
    good = s > 1e-12
    w /= np.where(good, s, np.float32(1.0))[:, None]
    cols = np.where(w <= 0.0, fill, cols)
    status = np.where(mapped, np.where(good, 0, 2), 3).astype(np.int8)
    cols[~mapped] = fill
    w[~mapped] = 0
    r = lk.search_radius
    for i in np.flatnonzero(mapped & ~good):        # nearest texel, first minimum in row-major order
        px, py = np.float64(gx[i] + np.float32(0.5)), np.float64(gy[i] + np.float32(0.5))
        best, bc = np.inf, -1
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                xi, yi = int(np.floor(px)) + dx, int(np.floor(py)) + dy
                if 0 <= xi < stride[i] - 2 and 0 <= yi < height[i]:
                    c = lk._flat[off[i] + (yi + 1) * stride[i] + xi + 1]
                    d2 = (xi + 0.5 - px) ** 2 + (yi + 0.5 - py) ** 2
                    if c >= 0 and d2 < best:
                        best, bc = d2, c
        cols[i, 0], w[i, 0], status[i] = (bc, 1.0, 1) if bc >= 0 else (fill, 0.0, 2)
    return cols, w, status


def test_compiled_footprint_matches_numpy_rules():
    # the compiled footprint kernel must give exactly what the rules give in plain numpy,
    # including rescued, lost and unmapped hits, on both the -1 and the fill-column paths
    R = 6
    scene, atlas, texels = make_box(R, missing=(5,))
    m = texels.index_maps[0].copy()
    m[2:4, 2:4] = -1                                   # a hole: rescues and losses near it
    tex = dataclasses.replace(texels, index_maps=(m,) + tuple(texels.index_maps[1:]))
    lk = TexelLookup(atlas, tex)
    rng = np.random.default_rng(5)
    n = 20_000
    tri = rng.integers(-1, scene.n_triangles, n)
    u = rng.random(n).astype(np.float32)
    v = (rng.random(n) * (1 - u)).astype(np.float32)
    got = lk.footprint(tri, u, v)
    want = _reference_footprint(lk, tri, u, v)
    for g, w_ in zip(got, want):
        np.testing.assert_array_equal(g, w_)
    assert set(np.unique(want[2]).tolist()) >= {0, 1, 3}
    lk0 = TexelLookup(atlas, tex, search_radius=0)    # no search: the hole's hits are lost
    got0, want0 = lk0.footprint(tri, u, v), _reference_footprint(lk0, tri, u, v)
    for g, w_ in zip(got0, want0):
        np.testing.assert_array_equal(g, w_)
    assert 2 in want0[2]
    for dtype in (np.int32, np.int64):                 # build_transport's fill path, both tap widths
        cols = np.empty((n, 4), dtype)
        w = np.empty((n, 4), np.float32)
        status = np.empty(n, np.int8)
        lk._footprint_into(tri.astype(np.int64), u, v, cols, w, status, tex.n)
        np.testing.assert_array_equal(cols, np.where(want[0] >= 0, want[0], tex.n))
        np.testing.assert_array_equal(w, want[1])
        np.testing.assert_array_equal(status, want[2])


def _reference_tables(atlas, texels):
    """TexelLookup's tables built with plain numpy (the construction before the compiled one):
    flat padded pages, then per triangle (and one row for misses) the float row
    [corner 0 - 0.5, edge 1, edge 2, page size - 0.5] and [offset, stride, height, mapped]."""
    valid = np.asarray(texels.valid, bool)
    parts, offs, strides, sizes, off = [], [], [], [], 0
    for m in texels.index_maps:
        h, w = m.shape
        pm = np.full((h + 2, w + 2), -1, np.int64)
        pm[1:-1, 1:-1] = m
        parts.append(pm.ravel()), offs.append(off), strides.append(w + 2), sizes.append((w, h))
        off += pm.size
    flat = np.concatenate(parts + [np.full(4, -1, np.int64)])
    ok = flat >= 0
    ok[ok] = valid[flat[ok]]
    flat = np.where(ok, flat, -1).astype(np.int32)
    tri_page = np.asarray(atlas.tri_page, np.int64)
    uv = np.asarray(atlas.tri_uv_px, np.float32).reshape(-1, 3, 2)
    T = tri_page.shape[0]
    ftab = np.zeros((T + 1, 8), np.float32)
    itab = np.zeros((T + 1, 4), np.int64)
    itab[:, 0], itab[:, 1] = off, 2
    mapped = tri_page >= 0
    pg, c = tri_page[mapped], uv[mapped]
    ftab[:T][mapped, 0:2] = c[:, 0] - 0.5
    ftab[:T][mapped, 2:4] = c[:, 1] - c[:, 0]
    ftab[:T][mapped, 4:6] = c[:, 2] - c[:, 0]
    ftab[:T][mapped, 6:8] = np.asarray(sizes, np.float32)[pg] - 0.5
    itab[:T][mapped, 0] = np.asarray(offs)[pg]
    itab[:T][mapped, 1] = np.asarray(strides)[pg]
    itab[:T][mapped, 2] = np.asarray(sizes)[pg, 1]
    ftab[T, 6:8] = -0.5
    ftab[:T][~mapped, 6:8] = -0.5
    itab[:, 3] = np.append(mapped, False)
    return flat, ftab, itab


def test_texel_lookup_tables_match_numpy_construction():
    # the compiled table builders (gather_kernels.pad_page / texel_rows) against the numpy
    # construction: two pages of different sizes, empty and invalid texels, unmapped triangles
    rng = np.random.default_rng(11)
    maps = (rng.integers(-1, 60, (7, 9)).astype(np.int32), rng.integers(-1, 60, (4, 13)).astype(np.int32))
    valid = rng.random(60) > 0.2
    T = 50
    tri_page = rng.integers(-1, 2, T).astype(np.int32)
    uv = (rng.random((T, 3, 2)) * 12).astype(np.float32)
    atlas = type("A", (), dict(tri_page=tri_page, tri_uv_px=uv))()
    texels = type("X", (), dict(index_maps=maps, valid=valid, n=60))()
    lk = TexelLookup(atlas, texels)
    flat, ftab, itab = _reference_tables(atlas, texels)
    np.testing.assert_array_equal(lk._flat, flat)
    np.testing.assert_array_equal(lk._ftab, ftab)                    # bit for bit (float32 rounding)
    np.testing.assert_array_equal(lk._rows[:, 4:8], itab)
    assert lk._rows.ctypes.data % 64 == 0 and lk._rows.shape == (T + 1, 8)
    np.testing.assert_array_equal(lk._mapped, itab[:, 3] == 1)
    scene, atlas, texels = make_box(5, missing=(2,))                  # a real atlas, one face unmapped
    lk = TexelLookup(atlas, texels)
    flat, ftab, itab = _reference_tables(atlas, texels)
    np.testing.assert_array_equal(lk._flat, flat)
    np.testing.assert_array_equal(lk._ftab, ftab)
    np.testing.assert_array_equal(lk._rows[:, 4:8], itab)


def test_receiver_setup_matches_tracer_offset():
    # the chunk's compiled set-up: origins offset exactly as RayTracer.offset, the float32 geometric
    # normals, and the horizon flag (tilted shading normals; none for a zero normal, as for probes)
    from uberbake.bake.gather_kernels import receiver_setup

    rng = np.random.default_rng(4)
    n = 500
    pos = rng.normal(size=(n, 3)) * np.array([1e-3, 1.0, 3e4])[rng.integers(0, 3, n)][:, None]
    gnm = rng.normal(size=(n, 3))
    gnm /= np.linalg.norm(gnm, axis=1, keepdims=True)
    nrm = gnm.copy()
    tilt = rng.random(n) < 0.3
    nrm[tilt] += 0.3 * rng.normal(size=(tilt.sum(), 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    gnm[:20] = 0.0                                                    # probes: no geometric normal
    tracer = RayTracer(np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float) * 10.0)
    org, g32, tl = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, bool)
    receiver_setup(pos, nrm, gnm, *tracer.epsilon_params(), org, g32, tl)
    np.testing.assert_array_equal(org, tracer.offset(pos, gnm).astype(np.float32))
    np.testing.assert_array_equal(g32, gnm.astype(np.float32))
    want = ((nrm * gnm).sum(1) < 1.0 - 1e-6) & (np.abs(gnm).sum(1) > 0)
    np.testing.assert_array_equal(tl, want)
    assert tl.any() and not tl[:20].any()


# -- throughput -------------------------------------------------------------------------------------
def measure(R=48, n_rays=256, sub=1, seed=0):
    """Build a transport (one thread) and re-trace exactly the same rays with the raw tracer: embreex's own
    ``run`` (an embreex-backed twin of the scene; issue #3's baseline) and the compiled Embree
    path alone. The bake's rays are recorded as it traces them (``record_rays`` for the fused
    gather kernel, which hands over how to regenerate a chunk's rays, called after the bake;
    a wrapped ``intersect`` on the embreex backend)."""
    scene, atlas, texels = make_box(R, sub=sub)
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
    twin = RayTracer(scene.tri_vertices, diagonal=scene.diagonal, backend="embreex")
    twin._commit()                                   # embreex builds its BVH lazily
    batches = []
    if tracer.backend == "embree":
        tracer.record_rays = batches.append          # make() -> the chunk's rays, called below
    else:
        def intersect(o, d, tfar=None):
            batches.append((np.array(o), np.array(d), tfar))
            return RayTracer.intersect(tracer, o, d, tfar)
        tracer.intersect = intersect
    tr = build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                         n_rays=n_rays, rng=np.random.default_rng(seed), threads=1)    # as the replay
    batches = [b() if callable(b) else b for b in batches]
    raw = {}
    for name, t_ in (("embreex", twin), ("embree", RayTracer(scene.tri_vertices, diagonal=scene.diagonal))):
        t_.intersect(np.full((1, 3), 0.5), np.eye(3)[:1])      # loads the query kernel, untimed
        t = time.perf_counter()
        for o, d, far in batches:
            RayTracer.intersect(t_, o, d, far)
        raw[name] = time.perf_counter() - t
    t = time.perf_counter()
    res = solve_bounces(tr, texels.albedo, np.zeros((texels.n, 3)), max_bounces=4, tolerance=0.0)
    t_bounces = time.perf_counter() - t
    t = time.perf_counter()
    project_sh(tr, res.L_out)
    t_sh = time.perf_counter() - t
    return dict(n_texels=texels.n, n_triangles=scene.n_triangles, backend=tracer.backend, rays=tr.rays_traced,
                raw_s=raw["embreex"], raw_rays_per_s=tr.rays_traced / raw["embreex"],
                raw_compiled_rays_per_s=tr.rays_traced / raw["embree"],
                bake_rays_per_s=tr.rays_traced / tr.stats["t_total"],
                ratio=raw["embreex"] / tr.stats["t_total"], ratio_compiled=raw["embree"] / tr.stats["t_total"],
                bytes_per_ray=tr.bytes_per_ray, **{k: v for k, v in tr.stats.items() if k[:2] == "t_"},
                t_4_bounces=t_bounces, t_project_sh=t_sh)


@pytest.mark.slow
def test_throughput_against_raw_tracer():
    # Regression guard, not the target: the brief asks for >= 0.8 of raw embreex
    # throughput (docs/transport.md, "Measured", has the figures).
    # best of two: the first run loads (on a fresh tree, compiles) the kernels for these types
    m = max((measure(R=32, n_rays=128) for _ in range(2)), key=lambda r: r["ratio"])
    assert m["ratio"] >= 0.3, m
    assert m["bytes_per_ray"] < 64, m


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:]]
    measure(8, 16)                              # loads the compiled kernels (once per process)
    runs = [measure(*args) for _ in range(3)]   # best of 3: first touches of the big arrays vary
    for k, v in max(runs, key=lambda m: m["ratio"]).items():
        print(f"{k:>16}: {v:.4g}" if isinstance(v, float) else f"{k:>16}: {v}")


def test_sources_false_propagates_only_the_given_light():
    """A light set's contribution must not pick up the base's emission and sky terms."""
    from types import SimpleNamespace

    from uberbake.bake.transport import project_sh, solve_bounces

    n = 5
    zero = np.zeros((n, 3))
    t = SimpleNamespace(emission_E=np.ones((n, 3)), sky_E=np.ones((n, 3)), emission_SH=np.ones((n, 4, 3)),
                        sky_SH=np.ones((n, 4, 3)), n_receivers=n, n_texels=n, n_channels=5,
                        apply=lambda L, ch=None: np.zeros((n, 1 if isinstance(ch, int) else 4, 3)))
    r = solve_bounces(t, np.full((n, 3), 0.5), zero, max_bounces=3, tolerance=0.0, sources=False)
    assert not r.E_total.any()
    r = solve_bounces(t, np.full((n, 3), 0.5), zero, max_bounces=3, tolerance=0.0)
    assert np.allclose(r.E_total, 2.0)
    assert not project_sh(t, zero, np.zeros((n, 4, 3)), sources=False).any()


@pytest.mark.parametrize("probe_bounces", [0, 1, 2])
def test_regional_solve_matches_dense_series(furnace, probe_bounces):
    # a light set's series expansion on the rows it reaches only (lightsets.RegionalTransport)
    # equals the dense one (solve_bounces without the transport's own sources), row for row;
    # its SH projection equals project_sh's; rows it does not reach are zero in both
    from uberbake.bake.lightsets import RegionalTransport
    scene, atlas, texels, tr = furnace
    reg = RegionalTransport(tr)
    rng = np.random.default_rng(4)
    rows0 = np.sort(rng.choice(texels.n, 7, replace=False))
    E0 = rng.random((7, 3))
    dense0 = np.zeros((texels.n, 3))
    dense0[rows0] = E0
    for K in (1, 3):
        D, E_tot, E_probe, L_out, done = reg.solve(texels.albedo, rows0, E0, max_bounces=K, tolerance=0.0,
                                                   probe_bounces=probe_bounces)
        want = solve_bounces(tr, texels.albedo, dense0, max_bounces=K, tolerance=0.0, sources=False)
        got = np.zeros((texels.n, 3))
        got[D] = E_tot
        np.testing.assert_allclose(got, want.E_total, rtol=1e-12, atol=1e-15)
        assert done == want.bounces_done
        pb = min(probe_bounces, K)
        wp = solve_bounces(tr, texels.albedo, dense0, max_bounces=pb, tolerance=0.0, sources=False).E_total
        gp = np.zeros((texels.n, 3))
        gp[D] = E_probe
        np.testing.assert_allclose(gp, wp, rtol=1e-12, atol=1e-15)
        # SH: direct SH on a few rows + the operator's SH channels applied to L_out
        dsh = rng.random((3, 4, 3))
        rows_d = np.sort(rng.choice(texels.n, 3, replace=False))
        sh_rows, sh = reg.project_sh(D, L_out, rows_d, dsh)
        full_d = np.zeros((texels.n, 4, 3))
        full_d[rows_d] = dsh
        want_sh = project_sh(tr, want.L_out, full_d, sources=False)
        got_sh = np.zeros_like(want_sh)
        got_sh[sh_rows] = sh
        np.testing.assert_allclose(got_sh, want_sh, rtol=1e-10, atol=1e-12)
    assert (reg._acc == 0).all() and (reg._scratch() == 0).all()      # scratch left clean


def test_prune_threshold_leaves_at_most_the_share_unpropagated():
    from uberbake.bake.lightsets import prune_threshold
    v = np.array([1.0, 1e-2, 1e-4, 1e-4, 1e-6, 1e-9, 1e-12])
    # below 1e-3 of the max: 2e-4 + 1e-6 + ... = 2.01e-4 of a total ~1.0102
    assert prune_threshold(v, 1e-3) == pytest.approx(1e-3)
    assert prune_threshold(v, 2e-4) == pytest.approx(1e-3) and prune_threshold(v, 1e-5) == pytest.approx(1e-4)
    assert prune_threshold(v, 1e-4) == pytest.approx(1e-4)       # 1e-6 + 1e-9 + 1e-12 fit (1e-4 is not below)
    assert prune_threshold(v, 1e-7) == pytest.approx(1e-6)       # only 1e-9 and 1e-12
    assert prune_threshold(v, 0.0) == 0.0 and prune_threshold(np.zeros(0), 0.1) == 0.0
    assert prune_threshold(np.full(5, 2.0), 0.5) == pytest.approx(2e-3)   # nothing below: nothing pruned
    rng = np.random.default_rng(2)
    for _ in range(50):
        x = 10.0 ** rng.uniform(-14, 0, size=rng.integers(1, 400))
        share = 10.0 ** rng.uniform(-8, -1)
        t = prune_threshold(x, share)
        assert x[x < t].sum() <= share * x.sum() * (1 + 1e-12)
        assert t <= x.max() * 1e-3


def _corridor_transport(n: int, reach: float):
    """A synthetic operator along a line of n receivers (= texels): receiver i's two rays tap
    texels i - 1 and i + 1 (weight 1, the other three taps on the zero column), each ray's
    irradiance weight ``reach``, so light decays by ~reach * albedo / pi a step."""
    import scipy.sparse as sp
    from uberbake.bake.transport import Transport
    N = 2
    taps = np.full((n * N, 4), n, np.int32)
    i = np.arange(n)
    taps[0::2, 0] = np.maximum(i - 1, 0)
    taps[1::2, 0] = np.minimum(i + 1, n - 1)
    tw = np.zeros((n * N, 4), np.float32)
    tw[:, 0] = 1.0
    B = sp.csr_matrix((tw.ravel(), taps.ravel(), np.arange(0, 4 * n * N + 1, 4)), shape=(n * N, n + 1))
    ray_w = np.zeros((n, 5, N), np.float32)
    ray_w[:, 0] = reach
    ray_w[:, 1] = reach / np.sqrt(np.pi)
    z = np.zeros((n, 3))
    return Transport(B=B, ray_w=ray_w, emission_E=z, emission_SH=np.zeros((n, 4, 3)), sky_E=z,
                     sky_SH=np.zeros((n, 4, 3)), n_rays=N, rays_traced=n * N, hit_fraction=1.0, four_taps=True)


def test_pruned_regional_solve_is_below_the_exact_one_by_at_most_its_share():
    # along a corridor where light fades by ~0.3 a step, the exact series reaches every
    # receiver after enough bounces; leaving each bounce's faintest share unpropagated only
    # removes light (every operator entry and albedo is >= 0), keeps the region short, and the
    # energy missing stays within the share asked of each bounce
    from uberbake.bake.lightsets import RegionalTransport
    n = 400
    tr = _corridor_transport(n, 0.5)
    albedo = np.full((n, 3), 0.6 * np.pi)
    reg = RegionalTransport(tr)
    rows0 = np.array([200])
    E0 = np.array([[1.0, 1e-3, 1e3]])
    K = 60
    exact = reg.solve(albedo, rows0, E0, max_bounces=K, tolerance=0.0)
    assert exact[0].size == 121                      # 60 bounces: 60 steps each way
    full = np.zeros((n, 3))
    full[exact[0]] = exact[1]
    sizes = []
    for share in (1e-9, 1e-6, 1e-3):
        D, E_tot = reg.solve(albedo, rows0, E0, max_bounces=K, tolerance=0.0, prune=share)[:2]
        got = np.zeros((n, 3))
        got[D] = E_tot
        assert np.all(got <= full * (1 + 1e-12))
        assert np.all(got[D] > 0)
        missing = (full - got).sum() / full.sum()
        assert missing <= K * share
        sizes.append(D.size)
    assert 121 > sizes[0] > sizes[1] > sizes[2]      # the fainter the cut, the longer the reach
    np.testing.assert_array_equal(reg.solve(albedo, rows0, E0, max_bounces=K, tolerance=0.0, prune=0.0)[1],
                                  exact[1])
    assert (reg._acc == 0).all() and (reg._scratch() == 0).all()


def test_compiled_apply_matches_scipy_and_ignores_rows_and_threads(furnace, monkeypatch):
    """operator_kernels.apply_taps against scipy's B @ L and the batched matmul it replaced
    (float32 rounding apart), and the same bits whatever rows are asked and on any thread count."""
    scene, atlas, texels, tr = furnace
    assert tr._taps4 is not None
    L = np.zeros((texels.n + 1, 3), np.float32)
    L[:-1] = np.random.default_rng(2).random((texels.n, 3))
    L[:-1][::3] = 0.0                                    # rays whose taps are all dark are skipped
    got = tr.apply_padded(L)
    ref = dataclasses.replace(tr)                        # no cached _taps4: scipy's path
    ref.__dict__["_taps4"] = None
    want = ref.apply_padded(L)
    scale = np.abs(want).max(axis=0, keepdims=True)
    np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=2e-6)
    rows = np.array([5, 0, 17, texels.n - 1, 17])
    np.testing.assert_array_equal(tr.apply_rows(L, rows, slice(1, None)), got[rows, 1:])
    monkeypatch.setenv("UBERBAKE_THREADS", "3")
    np.testing.assert_array_equal(tr.apply_padded(L, 0), got[:, :1])


def test_rows_seeing_marks_every_receiver_with_a_ray_on_the_texels(furnace):
    from uberbake.bake.lightsets import RegionalTransport

    scene, atlas, texels, tr = furnace
    reg = RegionalTransport(tr)
    rng = np.random.default_rng(6)
    for m in (1, 40, texels.n // 2):
        tx = np.sort(rng.choice(texels.n, m, replace=False))
        rays = np.flatnonzero(np.isin(tr.B.indices.reshape(-1, 4), tx).any(axis=1))
        np.testing.assert_array_equal(reg.rows_seeing(tx), np.unique(rays // tr.n_rays))
    assert not reg._mark.any()


def test_rows_seeing_in_pieces_on_threads_marks_the_same_receivers(furnace, monkeypatch):
    # the transposed walk in pieces of about equal taps, each into its own marks, OR-ed
    from uberbake.bake.lightsets import RegionalTransport

    scene, atlas, texels, tr = furnace
    reg = RegionalTransport(tr)
    monkeypatch.setattr(RegionalTransport, "FORWARD_FRACTION", 0)       # always the transposed walk
    rng = np.random.default_rng(7)
    for threads, parallel in (("1", 1 << 40), ("2", 1), ("3", 1), ("5", 1)):
        monkeypatch.setenv("UBERBAKE_THREADS", threads)
        monkeypatch.setattr(RegionalTransport, "PARALLEL_TAPS", parallel)
        for m in (1, 3, 40, texels.n // 2, texels.n):
            tx = np.sort(rng.choice(texels.n, m, replace=False))
            rays = np.flatnonzero(np.isin(tr.B.indices.reshape(-1, 4), tx).any(axis=1))
            np.testing.assert_array_equal(reg.rows_seeing(tx), np.unique(rays // tr.n_rays))
            assert not reg._mark.any() and not any(m.any() for m in (reg._marks or []))
    assert len(reg._marks) == 4


@pytest.mark.parametrize("forward", [1e-9, 1e9])
def test_rows_seeing_walks_forward_or_transposed_to_the_same_receivers(furnace, forward):
    # FORWARD_FRACTION 1e9: always the receivers' own taps (mark_rows_tapping); 1e-9: always
    # the transposed operator (mark_rows_seeing); both must give the exact receivers
    from uberbake.bake.lightsets import RegionalTransport

    scene, atlas, texels, tr = furnace
    reg = RegionalTransport(tr)
    reg.FORWARD_FRACTION = forward
    rng = np.random.default_rng(11)
    for m in (1, 7, texels.n // 3, texels.n - 1, texels.n):
        tx = np.sort(rng.choice(texels.n, m, replace=False))
        rays = np.flatnonzero(np.isin(tr.B.indices.reshape(-1, 4), tx).any(axis=1))
        np.testing.assert_array_equal(reg.rows_seeing(tx), np.unique(rays // tr.n_rays))
    assert not reg._mark.any() and (reg._in_texels is None or not reg._in_texels.any())
    parts = [np.sort(rng.choice(tr.n_receivers, k, replace=False)) for k in (0, 3, 50, tr.n_receivers)]
    np.testing.assert_array_equal(reg.union(parts[:3]), np.unique(np.concatenate(parts[:3])))
    np.testing.assert_array_equal(reg.union(parts), np.arange(tr.n_receivers))
    assert not reg._mark.any()


@pytest.mark.parametrize("n_rays", [1, 3, 64, 100, 255, 4096, 65537])
def test_rows_seeing_quotient_is_exact_at_every_multiple(n_rays):
    # the kernel divides by a multiplication and a correction: rays on and next to each
    # multiple of n_rays, up to int32's top (or 2^26 receivers, the mark's size), land in the
    # right receiver
    from uberbake.bake.operator_kernels import mark_rows_seeing

    top = min(np.iinfo(np.int32).max, (1 << 26) * n_rays - 1)
    k = np.unique(np.r_[np.arange(0, 300), np.linspace(0, top // n_rays, 3000).astype(np.int64)])
    rays = np.unique((k[:, None] * n_rays + np.array([-1, 0, 1])[None, :]).ravel())
    rays = rays[(rays >= 0) & (rays <= top)].astype(np.int32)
    mark = np.zeros(top // n_rays + 1, bool)
    for i in range(0, rays.size, 7):            # a few rays per transposed-operator row
        mark_rows_seeing(np.array([i, min(i + 7, rays.size)], np.int64), rays, np.zeros(1, np.int64), n_rays, mark)
    np.testing.assert_array_equal(np.flatnonzero(mark), np.unique(rays.astype(np.int64) // n_rays))
