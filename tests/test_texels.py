"""Texel rasterisation, receivers, buried texels and dilation (uberbake.bake.texels)."""
import numpy as np
import pytest

from scene_builders import box, grid, make_mesh, material, quad, rotate_z, scale, scene_from_meshes, translate
from uberbake.bake.texels import SNAP_NUDGE, dilate, rasterize_texels
from uberbake.bake.unwrap import build_atlas
from uberbake.raytrace import RayTracer
from uberbake.settings import BakeSettings

S8 = BakeSettings(texels_per_metre=8.0)


def small_scene():
    pb, tb = box((0, 0, 0), (1, 1, 1))
    inst = [translate(3, 0, 0), translate(-3, 1, 0) @ np.eye(4), scale(1.5) @ rotate_z(30) @ translate(0, 3, 0)]
    p, t = grid(6, 8.0)
    p[:, 2] = 0.3 * np.sin(p[:, 0]) * np.cos(p[:, 1])                      # a curved floor
    mats = [material("/Looks/Red", (0.8, 0.1, 0.1)), material("/Looks/Lamp", (0.2, 0.2, 0.2), (5, 4, 3))]
    return scene_from_meshes([make_mesh("/Floor", p, t, material=0),
                              make_mesh("/Crate", pb, tb, instances=inst, material=1)], materials=mats)


@pytest.fixture(scope="module")
def baked():
    scene = small_scene()
    atlas = build_atlas(scene, S8)
    return scene, atlas, rasterize_texels(scene, atlas)


def test_positions_on_triangles_and_frames_orthonormal(baked):
    scene, atlas, tx = baked
    assert tx.n > 0
    c = scene.tri_vertices[tx.tri]
    b = tx.bary.astype(np.float64)
    assert (b >= 0).all() and np.allclose(b.sum(1), 1, atol=1e-5)
    np.testing.assert_allclose(tx.position, np.einsum("nk,nkc->nc", b, c), atol=1e-5)
    for v in (tx.normal, tx.geo_normal, tx.tangent, tx.bitangent):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1, atol=1e-5)
    assert np.abs((tx.normal * tx.tangent).sum(1)).max() < 1e-5
    assert np.abs((tx.normal * tx.bitangent).sum(1)).max() < 1e-5
    assert np.abs((tx.tangent * tx.bitangent).sum(1)).max() < 1e-5
    ng = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    np.testing.assert_allclose(tx.geo_normal, ng / np.linalg.norm(ng, axis=1, keepdims=True), atol=1e-5)
    assert np.isfinite(tx.position).all() and np.isfinite(tx.albedo).all()


def test_tangent_follows_lightmap_u(baked):
    scene, atlas, tx = baked
    q = atlas.tri_uv_px[tx.tri].astype(np.float64)
    c = scene.tri_vertices[tx.tri]
    # world-space derivative of position along +pixel x (u), from the affine map of each triangle
    A = np.stack([q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]], 1)          # (n, 2 edges, 2)
    dbary = np.linalg.solve(np.transpose(A, (0, 2, 1)), np.tile([[1.0], [0.0]], (tx.n, 1, 1)))[..., 0]
    dpdu = dbary[:, 0, None] * (c[:, 1] - c[:, 0]) + dbary[:, 1, None] * (c[:, 2] - c[:, 0])
    dpdu /= np.linalg.norm(dpdu, axis=1, keepdims=True)
    flat = np.abs((tx.normal * tx.geo_normal).sum(1)) > 0.9999         # crate faces: flat shading
    assert flat.sum() > 100
    assert ((dpdu * tx.tangent).sum(1)[flat] > 0.999).all()


def test_shading_normals_follow_instance_rotation(baked):
    scene, atlas, tx = baked
    crate = scene.tri_mesh[tx.tri] == 1
    third = crate & (scene.tri_instance[tx.tri] == 2)
    # the rotated instance's normals are the object normals rotated by 30 degrees about z
    m = scene.meshes[1]
    n_obj = m.normals[scene.tri_local[tx.tri[third]], 0]
    np.testing.assert_allclose(tx.normal[third], n_obj @ rotate_z(30)[:3, :3], atol=1e-5)
    # the curved floor interpolates per-corner normals: they equal Ng only on flat floors
    assert (tx.normal[~crate][:, 2] > 0.5).all()


def test_materials(baked):
    scene, atlas, tx = baked
    crate = scene.tri_mesh[tx.tri] == 1
    np.testing.assert_allclose(tx.albedo[~crate], np.broadcast_to([0.8, 0.1, 0.1], (int((~crate).sum()), 3)),
                               atol=1e-7)
    np.testing.assert_allclose(tx.emission[crate], np.broadcast_to([5.0, 4.0, 3.0], (int(crate.sum()), 3)))
    assert (tx.emission[~crate] == 0).all()


def test_every_touched_pixel_has_a_texel(baked):
    scene, atlas, tx = baked
    rng = np.random.default_rng(0)
    on = np.flatnonzero(atlas.tri_page >= 0)
    # random points inside every triangle, and its corners / edge midpoints
    r = rng.random((on.size, 64, 2))
    r = np.where(r.sum(-1, keepdims=True) > 1, 1 - r, r)
    bary = np.concatenate([np.stack([1 - r[..., 0] - r[..., 1], r[..., 0], r[..., 1]], -1),
                           np.broadcast_to(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [.5, .5, 0],
                                                     [0, .5, .5], [.5, 0, .5]]) * 0.9999 + 1e-4 / 3,
                                           (on.size, 6, 3))], 1)
    pts = np.einsum("tsk,tkc->tsc", bary, atlas.tri_uv_px[on].astype(np.float64))
    page = np.repeat(atlas.tri_page[on], bary.shape[1])
    x = np.floor(pts[..., 0]).astype(int).ravel()
    y = np.floor(pts[..., 1]).astype(int).ravel()
    for p, im in enumerate(tx.index_maps):
        sel = page == p
        assert (im[y[sel], x[sel]] >= 0).all(), "hole inside or along a chart"
    assert len(tx.index_maps) == atlas.page_sizes.shape[0]
    # index maps and texel arrays agree
    for i in range(tx.n)[:: max(1, tx.n // 500)]:
        assert tx.index_maps[tx.page[i]][tx.y[i], tx.x[i]] == i


def test_partly_covered_texels_snap_to_their_triangle(baked):
    scene, atlas, tx = baked
    q = atlas.tri_uv_px[tx.tri].astype(np.float64)
    p = np.einsum("nk,nkc->nc", tx.bary.astype(np.float64), q)          # receiver in pixels
    centre = np.stack([tx.x + 0.5, tx.y + 0.5], 1)
    d = np.linalg.norm(p - centre, axis=1)
    partial = tx.coverage < 1
    assert partial.sum() > 50 and (tx.coverage > 0).all() and (tx.coverage <= 1).all()
    assert d.max() <= np.sqrt(0.5) + 1e-4                               # within the pixel square
    full = tx.coverage == 1
    # fully covered: the centre, unless the centre lies on a triangle edge, which
    # is pulled inside by SNAP_NUDGE (a sub-texel move, see rasterize_texels)
    on_edge = tx.bary.min(1) < 2 * SNAP_NUDGE / 3 + 1e-6   # (1-v) b + v/3 for b < v/3
    assert (d[full & ~on_edge] < 1e-3).all()
    assert (d[full] < 0.05).all()


def test_determinism():
    scene = small_scene()
    a, b = [rasterize_texels(scene, build_atlas(scene, S8)) for _ in range(2)]
    for f in ("page", "x", "y", "position", "normal", "tangent", "tri", "bary", "coverage"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    order = np.lexsort((a.x, a.y, a.page))
    np.testing.assert_array_equal(order, np.arange(a.n))


def test_buried_texels_under_a_box_are_moved_or_invalid():
    pb, tb = box((-0.5, -0.5, 0), (0.5, 0.5, 1.0))
    floor = make_mesh("/Floor", *quad(4.0, 4.0))
    scene = scene_from_meshes([floor, make_mesh("/Box", pb, tb)])
    atlas = build_atlas(scene, BakeSettings(texels_per_metre=10.0))
    plain = rasterize_texels(scene, atlas)
    tx = rasterize_texels(scene, atlas, tracer=RayTracer(scene.tri_vertices))
    np.testing.assert_array_equal(plain.tri, tx.tri)
    on_floor = scene.tri_mesh[tx.tri] == 0
    p0 = plain.position
    under = on_floor & (np.abs(p0[:, :2]) < 0.5 - 0.02).all(1)      # centre under the box
    assert under.sum() > 50
    p = tx.position
    inside_after = (np.abs(p[:, :2]) < 0.5).all(1) & (p[:, 2] < 1.0)
    assert not (under & tx.valid & inside_after).any()
    moved = under & tx.valid
    assert moved.sum() > 0 and (np.linalg.norm(p[moved] - p0[moved], axis=1) <= 2 * 0.1 * 1.01).all()
    far = on_floor & (np.abs(p0[:, :2]) > 0.5 + 0.2).any(1)
    assert tx.valid[far].all()
    np.testing.assert_array_equal(tx.position[far], plain.position[far])
    assert tx.valid[~on_floor].all()                                   # the box's own faces are fine


def test_dilate_fills_padding_and_keeps_filled():
    rng = np.random.default_rng(1)
    img = rng.random((16, 20, 3)).astype(np.float32)
    filled = np.zeros((16, 20), bool)
    filled[5:9, 6:12] = True
    img[~filled] = np.nan                                              # empty pixels may hold junk
    out = dilate(img, filled, 2)
    np.testing.assert_array_equal(out[filled], img[filled])
    ring = np.zeros_like(filled)
    ring[3:11, 4:14] = True
    assert np.isfinite(out[ring]).all()
    assert np.isnan(out[~ring]).all()                                  # only 2 rings were grown
    # the first ring is the mean of its filled neighbours: e.g. the pixel left of (5, 6)
    np.testing.assert_allclose(out[6, 5], img[5:8, 6].mean(0), rtol=1e-6)
    const = dilate(np.ones((8, 8, 1)), np.eye(8, dtype=bool), 8)
    np.testing.assert_array_equal(const, 1.0)


def test_normals_under_nonuniform_and_negative_scale():
    # a tilted flat quad: with flat per-corner normals the transformed shading normal must
    # equal the world geometric normal, which needs the inverse transpose
    p = np.array([[0, 0, 0], [1, 0, 1], [1, 1, 1], [0, 1, 0]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    pb, tb = box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    scene = scene_from_meshes([make_mesh("/Tilt", p, t, instances=[scale(1.0, 1.0, 3.0)]),
                               make_mesh("/Mirror", pb, tb, instances=[scale(-1.0, 2.0, 1.0) @ translate(5, 0, 0)])])
    tx = rasterize_texels(scene, build_atlas(scene, S8))
    tilt = scene.tri_mesh[tx.tri] == 0
    c = scene.tri_vertices[tx.tri[tilt]]
    ng = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    np.testing.assert_allclose(tx.normal[tilt], ng / np.linalg.norm(ng, axis=1, keepdims=True), atol=1e-5)
    # mirrored box: normals still point out of the box, and Ng agrees with them
    rel = tx.position[~tilt] - [5, 0, 0]
    r = np.sort(np.abs(rel) / [0.5, 1.0, 0.5], axis=1)
    clear = r[:, 2] - r[:, 1] > 0.05                                   # away from the box's edges
    axis = np.argmax(np.abs(rel) / [0.5, 1.0, 0.5], axis=1)
    i = np.arange(rel.shape[0])
    outward = np.sign(rel[i, axis])
    assert clear.sum() > 100
    assert (np.sign(tx.normal[~tilt][i, axis]) == outward)[clear].all()
    assert ((tx.normal[~tilt] * tx.geo_normal[~tilt]).sum(1) > 0.999).all()
