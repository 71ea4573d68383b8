"""Preview renderer (uberbake.runtime.preview) on hand-built bakes with known answers.

* Constant AHD page (A, E_n, d with n.d = 0.6): every covered pixel is
  rho E_n / pi to float32 rounding (decoding at n' = n returns E_n).
* Constant radiance L in SH (L1 and L2): every covered pixel is rho L.
* Gradient page: each pixel equals rho / pi * uberbake.query.bilinear(E_n) at
  the pixel's exact UV (ray through the pixel centre), within GL_LINEAR's
  sub-texel weight precision (8 bits on common GPUs: 2^-8 of the local texel
  range); a half-texel convention error would be 64x larger and is checked
  to be caught.
* Depth: the nearer quad wins in either draw order; back faces are black.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
from scene_builders import make_mesh, material, quad, scene_from_meshes

from uberbake.query import bilinear
from uberbake.usd_io.read_bake import BakeData

EPS32 = 2.0 ** -23
W_IMG, H_IMG = 64, 48
FOV = 60.0
CAM = dict(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=FOV)
PAGE = 8




def quad_uv_px(points, tris, size=2.0, page=PAGE):
    """Atlas pixel coords of a centred size x size XY quad mapped onto the whole page (top row = +y)."""
    c = points[tris]
    u = (c[..., 0] / size + 0.5) * page
    v = (0.5 - c[..., 1] / size) * page
    return np.stack([u, v], -1).astype(np.float32)


def make_bake(pages, encoding="ahd", *, albedo=(0.8, 0.6, 0.4), emissive=(0, 0, 0), extra=()):
    """A 2x2 quad at z = 0 facing the camera (+Z), lightmapped on page 0, plus ``extra``
    (mesh, albedo) pairs (page -1; mesh i of extra must use material index i + 1)."""
    p, t = quad(2.0, 2.0)
    meshes = [make_mesh("/Quad", p, t, material=0)] + [m for m, _ in extra]
    mats = [material("/M0", albedo, emissive)] + [material(f"/M{i + 1}", a) for i, (_, a) in enumerate(extra)]
    scene = scene_from_meshes(meshes, materials=mats, up_axis="Y")
    T = scene.n_triangles
    tri_page = np.full(T, -1, np.int32)
    tri_uv = np.zeros((T, 3, 2), np.float32)
    tri_page[:2] = 0
    tri_uv[:2] = quad_uv_px(p, t)
    return BakeData(bake_path="<test>", stage_path="<test>", info={}, scene=scene, encoding=encoding,
                    pages=pages, tri_page=tri_page, tri_uv_px=tri_uv)


def ahd_page(A, En, d):
    A, En, d = (np.broadcast_to(np.asarray(x, np.float32), (PAGE, PAGE, 3)) for x in (A, En, d))
    out = {}
    for i, c in enumerate("RGB"):
        out[f"A.{c}"] = np.ascontiguousarray(A[..., i])
        out[f"En.{c}"] = np.ascontiguousarray(En[..., i])
    for i, c in enumerate("XYZ"):
        out[f"D.{c}"] = np.ascontiguousarray(d[..., i])
    return out


def pixel_uv_px(size=2.0, page=PAGE):
    """(H, W, 2) exact atlas pixel coords under each pixel centre (plane z = 0, camera CAM), and inside mask."""
    j = (np.arange(W_IMG) + 0.5) / W_IMG * 2 - 1
    i = 1 - (np.arange(H_IMG) + 0.5) / H_IMG * 2
    t = np.tan(np.radians(FOV) / 2) * 3.0
    x = j[None, :] * t * W_IMG / H_IMG
    y = i[:, None] * t
    x, y = np.broadcast_arrays(x, y)
    uv = np.stack([(x / size + 0.5) * page, (0.5 - y / size) * page], -1)
    inside = (np.abs(x) < size / 2) & (np.abs(y) < size / 2)
    # Pixels within a hair of the edge may go either way under the rasteriser's rules.
    margin = (np.abs(np.abs(x) - size / 2) < 2 * t / H_IMG) | (np.abs(np.abs(y) - size / 2) < 2 * t / H_IMG)
    return uv, inside, margin


def render(bake, ctx, **kw):
    from uberbake.runtime.preview import render_preview

    kw.setdefault("camera", CAM)
    return render_preview(bake, width=W_IMG, height=H_IMG, ctx=ctx, **kw)


def check_coverage(img, value, rtol):
    _, inside, margin = pixel_uv_px()
    lit = np.any(img > 0, axis=-1)
    assert np.array_equal(lit[~margin], inside[~margin]), "covered pixels are not the quad's"
    ref = np.broadcast_to(np.asarray(value, np.float64), img[inside & ~margin].shape)
    np.testing.assert_allclose(img[inside & ~margin], ref, rtol=rtol)
    assert np.all(img[~inside & ~margin] == 0.0)


def test_constant_ahd_page_gives_rho_e_over_pi(ctx):
    rho = np.array([0.8, 0.6, 0.4])
    En = np.array([3.0, 2.0, 5.0])
    A = 0.25 * En
    n = np.array([0.0, 0.0, 1.0])
    d = 0.6 * n + 0.8 * np.array([1.0, 0.0, 0.0])            # n.d = 0.6
    img = render(make_bake([ahd_page(A, En, d)], albedo=rho), ctx)
    assert img.shape == (H_IMG, W_IMG, 3) and img.dtype == np.float32
    # float32: decode (4 ulp) and albedo / pi * E (3 ulp).
    check_coverage(img, rho * En / np.pi, rtol=16 * EPS32)


def test_emissive_is_added(ctx):
    rho, em = np.array([0.5, 0.5, 0.5]), np.array([0.1, 0.2, 0.3])
    En = np.array([1.0, 1.0, 1.0])
    img = render(make_bake([ahd_page(0.2 * En, En, (0, 0, 1))], albedo=rho, emissive=em), ctx)
    check_coverage(img, rho * En / np.pi + em, rtol=16 * EPS32)


@pytest.mark.parametrize("nc", [4, 9])
def test_constant_radiance_sh_gives_rho_l(ctx, nc):
    """Radiance SH of constant L: L_0 = 2 sqrt(pi) L, others 0 -> E = pi L, pixel rho L."""
    L = np.array([0.7, 1.3, 2.0])
    page = {}
    for c in range(nc):
        for i, ch in enumerate("RGB"):
            v = 2 * np.sqrt(np.pi) * L[i] if c == 0 else 0.0
            page[f"SH{c}.{ch}"] = np.full((PAGE, PAGE), v, np.float32)
    rho = np.array([0.8, 0.6, 0.4])
    img = render(make_bake([page], "sh", albedo=rho), ctx)
    check_coverage(img, rho * L, rtol=16 * EPS32)


def test_gradient_page_matches_query_bilinear(ctx):
    rng = np.random.default_rng(5)
    En = rng.uniform(0.5, 2.0, (PAGE, PAGE, 3)).astype(np.float32)
    En[..., 1] = np.linspace(0, 1, PAGE)[None, :] + 2 * np.linspace(0, 1, PAGE)[:, None]   # smooth ramp
    A = (0.3 * En).astype(np.float32)
    rho = np.array([1.0, 1.0, 1.0])
    img = render(make_bake([ahd_page(A, En, (0, 0, 1))], albedo=rho), ctx).astype(np.float64)
    uv, inside, margin = pixel_uv_px()
    sel = inside & ~margin
    ref = bilinear(En.astype(np.float64), uv[sel]) / np.pi
    # Sub-texel precision bound: 2^-8 of the largest difference among neighbouring texels.
    span = float(np.abs(np.diff(En, axis=0)).max() + np.abs(np.diff(En, axis=1)).max()) / np.pi
    tol = span * 2.0 ** -8 + 1e-5
    err = np.abs(img[sel] - ref)
    assert err.max() <= tol, f"max |GL - bilinear| {err.max():.3g} > {tol:.3g}"
    # The check is sensitive to the pixel-centre convention: a half-texel shift fails it.
    shifted = bilinear(En.astype(np.float64), uv[sel] + 0.5) / np.pi
    assert np.abs(img[sel] - shifted).max() > 16 * tol


def test_nearer_quad_wins_in_either_order(ctx):
    p, t = quad(1.0, 1.0, z=1.0)
    near = make_mesh("/Near", p, t, material=1)
    En = np.array([np.pi, np.pi, np.pi])
    for flip in (False, True):
        bake = make_bake([ahd_page(0.5 * En, En, (0, 0, 1))], albedo=(0.0, 1.0, 0.0),
                         extra=[(near, (1.0, 0.0, 0.0))])
        if flip:   # draw the near quad first
            order = np.r_[2:bake.scene.n_triangles, 0:2]
            sc = bake.scene
            import dataclasses
            sc = dataclasses.replace(sc, tri_vertices=sc.tri_vertices[order], tri_mesh=sc.tri_mesh[order],
                                     tri_local=sc.tri_local[order], tri_instance=sc.tri_instance[order],
                                     tri_material=sc.tri_material[order])
            bake = dataclasses.replace(bake, scene=sc, tri_page=bake.tri_page[order],
                                       tri_uv_px=bake.tri_uv_px[order])
        img = render(bake, ctx, unlit_irradiance=np.pi)
        cy, cx = H_IMG // 2, W_IMG // 2
        np.testing.assert_allclose(img[cy, cx], [1.0, 0.0, 0.0], rtol=1e-6)       # near: unlit * rho / pi
        np.testing.assert_allclose(img[cy, 3 * W_IMG // 4 - 6], [0.0, 1.0, 0.0], rtol=1e-5)  # far only
        assert not np.any(img[cy - 2:cy + 3, cx - 2:cx + 3, 1] > 0), "far quad shows through the near one"


def test_back_faces_are_black(ctx):
    En = np.ones(3)
    bake = make_bake([ahd_page(0.5 * En, En, (0, 0, 1))])
    img = render(bake, ctx, camera=dict(CAM, eye=(0.0, 0.0, -3.0)))
    assert np.all(img == 0.0)


def test_unlit_triangles_and_auto_camera(ctx):
    bake = make_bake([ahd_page(0.5, 1.0, (0, 0, 1))])
    bake = BakeData(**{**bake.__dict__, "tri_page": np.full(bake.scene.n_triangles, -1, np.int32)})
    img = render(bake, ctx, camera=CAM, unlit_irradiance=0.0)
    assert np.all(img == 0.0)
    img = render(bake, ctx, camera=CAM, unlit_irradiance=(np.pi, np.pi, np.pi))
    check_coverage(img, (0.8, 0.6, 0.4), rtol=16 * EPS32)
    for cam in (None, "auto"):
        img = render(bake, ctx, camera=cam, unlit_irradiance=np.pi)
        assert np.all(np.isfinite(img)) and np.any(img > 0)


def test_grid_lit_meshes_are_shaded_from_their_probes(ctx, monkeypatch):
    """A mesh without a lightmap that receives from a grid gets the probes' irradiance at its
    corners, interpolated: with a field E(x) linear across the quad, every pixel is
    albedo / pi * E at the pixel's x (the quad faces the camera, so perspective-correct
    interpolation is linear on screen). A lightmap-receive mesh without a page stays unlit, and
    unlit_irradiance is added on top of the probes'."""
    import uberbake.probes.query as pq

    calls = []

    def field(probes, points, normals, **kw):
        assert probes == "probes-of-the-state"
        calls.append(len(points))
        x = np.asarray(points)[:, 0]
        E = np.stack([1.0 + 0.5 * x, 2.0 + 0.25 * x, 0.5 + 0.0 * x], 1) * np.pi
        return E, np.array(["globalGrid"] * len(points))

    monkeypatch.setattr(pq, "sample_probes", field)
    p, t = quad(2.0, 2.0)
    for receive, lit in (("globalGrid", True), ("localGrid", True), ("lightmap", False)):
        scene = scene_from_meshes([make_mesh("/Q", p, t, material=0, receive=receive)],
                                  materials=[material("/M0", (0.8, 0.6, 0.4))], up_axis="Y")
        T = scene.n_triangles
        bake = BakeData(bake_path="<test>", stage_path="<test>", info={}, scene=scene, encoding="ahd",
                        pages=[ahd_page(0.5, 1.0, (0, 0, 1))], tri_page=np.full(T, -1, np.int32),
                        tri_uv_px=np.zeros((T, 3, 2), np.float32))
        img = render(bake, ctx, probes="probes-of-the-state")
        _, inside, margin = pixel_uv_px()
        j = (np.arange(W_IMG) + 0.5) / W_IMG * 2 - 1
        x = np.broadcast_to(j[None, :] * np.tan(np.radians(FOV) / 2) * 3.0 * W_IMG / H_IMG, inside.shape)
        want = np.stack([1.0 + 0.5 * x, 2.0 + 0.25 * x, 0.5 + 0.0 * x], -1) * np.array([0.8, 0.6, 0.4])
        sel = inside & ~margin
        if lit:
            np.testing.assert_allclose(img[sel], want[sel], rtol=1e-4, atol=1e-5)
            assert np.all(img[~inside & ~margin] == 0.0)
            more = render(bake, ctx, probes="probes-of-the-state", unlit_irradiance=np.pi)
            np.testing.assert_allclose(more[sel], want[sel] + np.array([0.8, 0.6, 0.4]), rtol=1e-4, atol=1e-5)
        else:
            assert np.all(img == 0.0)
    assert calls and all(n == 2 * 3 for n in calls)        # one query per corner of the 2 triangles


def test_bad_inputs_raise(ctx):
    from uberbake.errors import UberBakeError

    bake = make_bake([ahd_page(0.5, 1.0, (0, 0, 1))])
    with pytest.raises(UberBakeError, match="camera"):
        render(bake, ctx, camera=dict(eye=(0, 0, 1), target=(0, 0, 1), up=(0, 1, 0), fov_deg=45))
    with pytest.raises(UberBakeError, match="lacks channels"):
        render(make_bake([{"A.R": np.zeros((PAGE, PAGE), np.float32)}]), ctx)
    with pytest.raises(UberBakeError, match="weights"):
        render(bake, ctx, weights={"Lamp": np.ones(3)})


def test_save_png_round_trip(tmp_path):
    import OpenImageIO as oiio

    from uberbake.errors import OutputError
    from uberbake.runtime.preview import save_png

    img = np.zeros((4, 6, 3), np.float32)
    img[:, :3] = 0.5
    img[:, 3:] = 4.0
    path = tmp_path / "p.png"
    assert save_png(img, path, exposure=1.0) == 1.0
    px = np.asarray(oiio.ImageBuf(str(path)).get_pixels(oiio.UINT8)).reshape(4, 6, 3)
    assert np.all(px[:, :3] == 188) and np.all(px[:, 3:] == 255)     # sRGB(0.5) = 0.7354
    k = save_png(img, path)                                            # auto: p99 luminance -> 1
    assert k == pytest.approx(0.25)
    assert sorted(os.listdir(tmp_path)) == ["p.png"]                   # no temp files left
    with pytest.raises(OutputError):
        save_png(img, tmp_path / "missing" / "p.png")


def test_contact_sheet_tiles():
    from uberbake.runtime.preview import contact_sheet

    ims = [np.full((10, 12, 3), i + 1, np.float32) for i in range(3)]
    sheet = contact_sheet(ims, gap=2)
    assert sheet.shape == (10 * 2 + 2, 12 * 2 + 2, 3)
    assert np.all(sheet[:10, :12] == 1) and np.all(sheet[:10, 14:26] == 2) and np.all(sheet[12:, :12] == 3)
    assert np.all(sheet[12:, 14:] == 0)
    labelled = contact_sheet(ims, ["a", "b", "c"], gap=2)
    assert labelled.shape == (2 * (10 + 20) + 2, 26, 3)
    assert np.all(labelled[20:30, :12] == 1)                             # image below its label strip


def test_world_normals_follow_instance_transforms():
    """Per-corner normals go to world space by the inverse transpose: on flat
    quads they equal the world geometric normal under rotation + non-uniform scale."""
    from scene_builders import rotate_z, scale

    from uberbake.runtime.preview import _world_normals

    p, t = quad(1.0, 1.0)
    tilt = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    tilt[1, 1:3], tilt[2, 1:3] = (c, s), (-s, c)          # rotate about x (row vectors)
    inst = [tilt @ scale(1.0, 3.0, 0.5) @ rotate_z(30.0), rotate_z(-50.0) @ tilt @ scale(0.2, 1.0, 4.0)]
    scene = scene_from_meshes([make_mesh("/Q", p, t, instances=inst)])
    n = _world_normals(scene)
    tv = scene.tri_vertices
    g = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    np.testing.assert_allclose(n, np.repeat(g[:, None], 3, 1), atol=1e-6)


def test_auto_camera_sees_into_an_open_room(ctx):
    """Five inward-facing walls (open at -Z): 'auto' must not look at the back faces from outside."""
    from scene_builders import box

    from uberbake.runtime.preview import render_preview

    p, t = box((0, 0, 0), (4, 3, 4))
    c = p[t]
    centre = c.mean(1)
    keep = centre[:, 2] > 1e-9                           # drop the -Z face (z = 0)
    t = t[keep][:, ::-1]                                 # flip: normals point inwards
    room = make_mesh("/Room", p, t, material=0)
    scene = scene_from_meshes([room], materials=[material("/M", (0.5, 0.5, 0.5))], up_axis="Y")
    bake = BakeData(bake_path="", stage_path="", info={}, scene=scene, encoding="ahd", pages=[],
                    tri_page=np.full(scene.n_triangles, -1, np.int32),
                    tri_uv_px=np.zeros((scene.n_triangles, 3, 2), np.float32))
    img = render_preview(bake, camera="auto", width=80, height=60, unlit_irradiance=np.pi, ctx=ctx)
    lit = np.mean(img[..., 0] > 0)
    assert lit > 0.25, f"only {lit:.0%} of the image shows lit front faces"
