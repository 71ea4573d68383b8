"""Direct light against closed forms (DESIGN.md section 3).

Every statistical check uses R identical receivers, each an independent
estimator with n_samples stratified samples, and a tolerance of 5 standard
errors of their mean computed from the samples themselves (plus a tiny
absolute floor for zero-variance cases).
"""
import numpy as np
import pytest

from uberbake.bake.direct import direct_light, sh_basis, sky_radiance, shaping_factor
from uberbake.raytrace import RayTracer
from uberbake.scene import Light

R = 400          # receivers per configuration
K = 64           # samples per receiver
EMPTY = RayTracer(np.zeros((0, 3, 3)))


def frame(t=(0, 0, 0), rot=None):
    m = np.eye(4)
    if rot is not None:
        m[:3, :3] = rot
    m[3, :3] = t
    return m


def rot_x(deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])   # row-vector: v @ R


def light(kind, m, L=1.0, **kw):
    return Light(path=f"/{kind}", kind=kind, world_from_light=m, radiance=np.full(3, float(L)), **kw)


def receivers(p=(0, 0, 0), n=(0, 0, 1), count=R):
    n = np.asarray(n, float)
    n = n / np.linalg.norm(n)
    return np.tile(np.asarray(p, float), (count, 1)), np.tile(n, (count, 1)), np.zeros(count, int)


def run(lights, p=(0, 0, 0), n=(0, 0, 1), tracer=EMPTY, seed=0, k=K, **kw):
    pts, nrm, rm = receivers(p, n)
    kw.setdefault("receiver_mesh", rm)
    rm = kw.pop("receiver_mesh")
    return direct_light(lights, list(range(len(lights))), tracer, pts, nrm, rm,
                        n_samples=k, rng=np.random.default_rng(seed), **kw)


def assert_mc(values, ref, what=""):
    """values (R,) independent estimates; |mean - ref| <= 5 standard errors."""
    se = values.std() / np.sqrt(values.size)
    tol = 5 * se + 1e-9 * max(1.0, abs(ref))
    assert abs(values.mean() - ref) <= tol, f"{what}: {values.mean()} vs {ref} (tol {tol}, se {se})"
    return se


def lambert_polygon(p, n, verts):
    """E / L = 1/2 sum_i theta_i (n . g_i) for a polygon wholly above the horizon."""
    a = verts - p
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = np.roll(a, -1, axis=0)
    th = np.arccos(np.clip((a * b).sum(1), -1, 1))
    g = np.cross(a, b)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return 0.5 * abs((th * (g @ n)).sum())


def quad(center, ex, ey):
    c, ex, ey = map(np.asarray, (center, ex, ey))
    v = [c - ex - ey, c + ex - ey, c + ex + ey, c - ex + ey]
    return np.array([[v[0], v[1], v[2]], [v[0], v[2], v[3]]], float)


# -- area lights -------------------------------------------------------------------------
@pytest.mark.parametrize("p,n", [((0, 0, 0), (0, 0, 1)), ((1.5, -0.3, 0), (0, 0, 1)),
                                 ((0.2, 0.1, 0.3), (0.3, 0.2, 1.0)), ((0, 0, 0.95), (0, 0, 1))])
def test_rect_matches_lambert(p, n):
    L = light("rect", frame((0.3, 0.2, 1.0)), 2.0, width=2.0, height=1.0)
    res = run([L], p, n)
    v = np.array([[-0.7, -0.3, 1], [1.3, -0.3, 1], [1.3, 0.7, 1], [-0.7, 0.7, 1]])
    nn = np.asarray(n, float) / np.linalg.norm(n)
    ref = 2.0 * lambert_polygon(np.asarray(p, float), nn, v)
    assert_mc(res.E[:, 0], ref, "rect")
    np.testing.assert_array_equal(res.E[:, 0], res.E[:, 2])
    assert res.rays == R * K


def test_rect_rotated_sheared_and_tiny():
    # rotated 30 deg about X: emitting face tilts; sheared frame: area-sampling fallback
    m = frame((0, 0, 2.0), rot_x(30))
    L = light("rect", m, 1.0, width=1.5, height=0.8)
    c = np.array([0, 0, 2.0])
    ex, ey = rot_x(30)[0] * 0.75, rot_x(30)[1] * 0.4
    v = np.array([c - ex - ey, c + ex - ey, c + ex + ey, c - ex + ey])
    assert_mc(run([L]).E[:, 0], lambert_polygon(np.zeros(3), np.array([0, 0, 1.]), v), "rotated")
    sh = np.array([[1.0, 0, 0], [0.4, 1.0, 0], [0, 0, 1.0]])       # y axis leans along x
    L = light("rect", frame((0, 0, 1.0), sh), 1.0, width=1.0, height=1.0)
    ex, ey = sh[0] * 0.5, sh[1] * 0.5
    c = np.array([0, 0, 1.0])
    v = np.array([c - ex - ey, c + ex - ey, c + ex + ey, c - ex + ey])
    assert_mc(run([L]).E[:, 0], lambert_polygon(np.zeros(3), np.array([0, 0, 1.]), v), "sheared")
    L = light("rect", frame((0, 0, 50.0)), 1.0, width=0.2, height=0.1)   # omega ~ 8e-6
    assert_mc(run([L]).E[:, 0], 0.02 / 2500, "tiny")


def test_rect_one_sided_and_occluded():
    L = light("rect", frame((0, 0, 1.0)), 1.0, width=2, height=2)
    above = run([L], (0, 0, 2.0), (0, 0, -1))          # behind the emitting face
    assert np.all(above.E == 0) and np.all(above.sh == 0) and above.rays == 0
    blocker = RayTracer(quad((0, 0, 0.5), (5, 0, 0), (0, 5, 0)))
    res = run([L], tracer=blocker)
    assert np.all(res.E == 0) and res.rays == R * K
    # a per-light shadow tracer (shadow_link without the blocker) is used instead
    res = run([L], tracer=blocker, shadow_tracers={0: EMPTY})
    assert res.E[:, 0].mean() > 1.0
    # receiver facing away: below the horizon of every sample
    res = run([L], (0, 0, 0), (0, 0, -1))
    assert np.all(res.E == 0) and res.rays == 0


def test_rect_flush_with_ceiling_is_not_self_shadowed():
    # a rect light lying on a ceiling mesh: shadow rays stop short of the ceiling
    L = light("rect", frame((0, 0, 1.0)), 1.0, width=1, height=1)
    ceiling = RayTracer(quad((0, 0, 1.0), (3, 0, 0), (0, 3, 0)))
    a = run([L], tracer=ceiling).E[:, 0]
    b = run([L]).E[:, 0]
    np.testing.assert_allclose(a, b)


def test_disk_on_axis():
    r, h = 1.5, 2.0
    L = light("disk", frame((0, 0, h)), 3.0, radius=r)
    assert_mc(run([L]).E[:, 0], 3.0 * np.pi * r * r / (r * r + h * h), "disk")
    assert np.all(run([L], (0, 0, 3.0), (0, 0, -1)).E == 0)       # back side


def test_sphere_point_like_and_sh():
    Rr, c = 0.2, np.array([1.0, 0.5, 2.0])
    L = light("sphere", frame(c), 5.0, radius=Rr)
    res = run([L])
    d = np.linalg.norm(c)
    cos = c[2] / d
    assert_mc(res.E[:, 0], 5.0 * np.pi * (Rr / d) ** 2 * cos, "sphere E")
    # SH of a uniform spherical cap of half-angle a around w: exact zonal coefficients
    sin2 = (Rr / d) ** 2
    cap0 = 2 * np.pi * (1 - np.sqrt(1 - sin2))          # solid angle
    w = c / d
    ref = 5.0 * np.array([0.282095 * cap0, *(0.488603 * np.pi * sin2 * w[[1, 2, 0]])])
    for j in range(4):
        assert_mc(res.sh[:, j, 1], ref[j], f"sphere sh[{j}]")
    # L1 SH irradiance from those coefficients: E_sh(n) = L (omega/4 + pi sin^2(a) cos / 2),
    # which tends to Phi (1/4 + cos/2) for a small light (L1 keeps 3/4 of a delta's E at n)
    n = np.array([0, 0, 1.0])
    Y = sh_basis(n)
    e_sh = np.pi * res.sh[:, 0, 0] * Y[0] + 2 * np.pi / 3 * (res.sh[:, 1:, 0] @ Y[1:])
    assert_mc(e_sh, 5.0 * (cap0 / 4 + 0.5 * np.pi * sin2 * cos), "sh irradiance")
    # inside the sphere: nothing (it emits outward), no NaN
    inside = run([L], c, (0, 0, 1))
    assert np.all(inside.E == 0) and np.isfinite(inside.sh).all()


def test_cylinder_far_field():
    # a thin cylinder along X, far away: E ~ L * projected area / d^2 (2 r len) * cos
    L = light("cylinder", frame((0, 0, 20.0)), 1.0, radius=0.05, length=1.0)
    res = run([L])
    # seen side-on from afar: projected area 2 r len; the far-field error is ~ (len/2d)^2 ~ 1e-3
    ref = 2 * 0.05 * 1.0 / 400.0
    se = res.E[:, 0].std() / np.sqrt(R)
    assert abs(res.E[:, 0].mean() - ref) < 5 * se + 2e-3 * ref, (res.E[:, 0].mean(), ref, se)


# -- distant and dome ----------------------------------------------------------------------
def test_distant_with_angle_and_delta():
    # light emits along its -Z; rotate so it comes from 40 deg off the normal
    m = frame(rot=rot_x(-40))
    axis = m[2, :3]
    ang = 8.0
    L = light("distant", m, 1000.0, angle=ang)
    res = run([L])
    a = np.radians(ang / 2)
    ref = 1000.0 * np.pi * np.sin(a) ** 2 * axis[2]      # cap irradiance, wholly above horizon
    assert_mc(res.E[:, 0], ref, "distant")
    L0 = light("distant", m, 3.0, angle=0.0)              # delta: radiance read as normal irradiance
    res = run([L0])
    np.testing.assert_allclose(res.E[:, 0], 3.0 * axis[2], rtol=1e-12)
    np.testing.assert_allclose(res.sh[:, :, 0], 3.0 * np.tile(sh_basis(axis), (R, 1)), rtol=1e-12)
    assert res.rays == R


def test_constant_dome_and_half_space_blocker():
    D = light("dome", frame(), 2.0)
    res = run([D])
    se = assert_mc(res.E[:, 0], 2.0 * np.pi, "dome E")
    assert se < 0.01
    assert_mc(res.sh[:, 0, 0], 2.0 * 0.282095 * 2 * np.pi, "dome sh00")
    assert_mc(res.sh[:, 2, 0], 2.0 * 0.488603 * np.pi, "dome sh10")
    # a huge wall at x = 0.01 blocks the x > 0 half of the hemisphere: E = pi L / 2
    wall = RayTracer(quad((0.01, 0, 0), (0, 1e4, 0), (0, 0, 1e4)))
    res = run([D], tracer=wall)
    assert_mc(res.E[:, 0], np.pi, "dome half")
    # int over {z > 0, x < 0} of x = -pi/2
    assert_mc(res.sh[:, 3, 0], 2.0 * 0.488603 * (-np.pi / 2), "dome half sh11")
    # include_dome=False leaves it to gather-ray misses: sky_radiance gives L
    assert np.all(run([D], include_dome=False).E == 0)
    np.testing.assert_allclose(sky_radiance([D], np.array([[0, 0, 1.0], [1, 0, 0]])), 2.0)


def test_probe_receiver_whole_sphere():
    D = light("dome", frame(), 1.0)
    pts = np.zeros((R, 3))
    res = direct_light([D], [0], EMPTY, pts, np.zeros((R, 3)), -np.ones(R, int), n_samples=K,
                       rng=np.random.default_rng(3))
    assert np.all(res.E == 0)
    np.testing.assert_allclose(res.sh[:, 0, 0], 0.282095 * 4 * np.pi, rtol=1e-9)   # uniform: exact
    assert np.abs(res.sh[:, 1:, 0].mean(0)).max() < 5 * res.sh[:, 1:, 0].std(0).max() / np.sqrt(R)


def _write_latlong(path, img):
    import OpenImageIO as oiio
    h, w, _ = img.shape
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    out.write_image(img.astype(np.float32))
    out.close()


def test_textured_dome_orientation_and_importance(tmp_path):
    h, w = 32, 64
    img = np.full((h, w, 3), 0.05, np.float32)
    # bright block around latitude 0, longitude +pi/2 (= +X): columns near u = 0.25
    img[14:18, 14:18] = 200.0
    f = tmp_path / "sky.exr"
    _write_latlong(f, img)
    D = light("dome", frame(), 1.0, texture=str(f))
    # reference by quadrature over pixels (8x8 sub-samples each)
    q = 8
    uu = (np.arange(w * q) + 0.5) / (w * q)
    vv = (np.arange(h * q) + 0.5) / (h * q)
    U, V = np.meshgrid(uu, vv)
    lon, th = np.pi - 2 * np.pi * U, np.pi * V
    dirs = np.stack([np.sin(th) * np.sin(lon), np.cos(th), np.sin(th) * np.cos(lon)], -1)
    rad = np.repeat(np.repeat(img[..., 0], q, 0), q, 1)
    dom = 2 * np.pi ** 2 * np.sin(th) / (w * q * h * q)
    np.testing.assert_allclose(sky_radiance([D], dirs.reshape(-1, 3))[:, 0], rad.ravel(), rtol=1e-6)
    for n in ([1, 0, 0], [0, 1, 0], [-1, 0, 0], [0.3, -0.2, 0.9]):
        nn = np.asarray(n, float) / np.linalg.norm(n)
        ref = (rad * np.maximum(0, dirs @ nn) * dom).sum()
        res = run([D], n=nn, seed=4)
        assert_mc(res.E[:, 0], ref, f"textured dome n={n}")
    # importance sampling pays: facing the sun block, relative error well below 2%
    res = run([D], n=(1, 0, 0))
    assert res.E[:, 0].std() / np.sqrt(R) < 0.01 * res.E[:, 0].mean()


# -- linking, shaping, plumbing ----------------------------------------------------------------
def test_light_link():
    link = np.array([False, True])
    L = light("disk", frame((0, 0, 1.0)), 1.0, radius=0.5, light_link=link)
    pts, nrm, _ = receivers()
    rm = np.repeat([0, 1, -1, 5], R // 4)
    res = direct_light([L], [0], EMPTY, pts, nrm, rm, n_samples=16, rng=np.random.default_rng(0))
    assert np.all(res.E[rm == 0] == 0) and np.all(res.E[rm == 5] == 0)
    assert np.all(res.E[rm == 1] > 0) and np.all(res.E[rm == -1] > 0)
    assert res.rays == (R // 2) * 16


def test_shaping_cone_and_focus():
    # a small disk aimed down; receivers on a line at emission angles 0..60 degrees
    h = 10.0
    L = light("disk", frame((0, 0, h)), 1.0, radius=0.05, shaping_cone_angle=30.0)
    ang = np.radians(np.array([0.0, 20.0, 29.0, 31.0, 45.0]))
    pts = np.stack([h * np.tan(ang), np.zeros_like(ang), np.zeros_like(ang)], 1)
    nrm = np.tile([0, 0, 1.0], (ang.size, 1))
    base = np.pi * 0.05 ** 2 * np.cos(ang) ** 4 / h ** 2      # small disk: A cos_l cos_r / d^2
    res = direct_light([L], [0], EMPTY, pts, nrm, np.zeros(ang.size, int), n_samples=256,
                       rng=np.random.default_rng(0))
    np.testing.assert_allclose(res.E[:3, 0], base[:3], rtol=2e-3)
    assert np.all(res.E[3:] == 0)
    # softness 0.5: smoothstep between 15 and 30 degrees; focus 2 with tint 0.5
    Ls = light("disk", frame((0, 0, h)), 1.0, radius=0.01, shaping_cone_angle=30.0,
               shaping_cone_softness=0.5, shaping_focus=2.0, shaping_focus_tint=np.full(3, 0.5))
    e = np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], 1)
    x = np.clip((np.degrees(ang) - 15) / 15, 0, 1)
    cone = np.where(np.degrees(ang) > 30, 0, 1 - x * x * (3 - 2 * x))
    foc = 0.5 + 0.5 * np.cos(ang) ** 2
    np.testing.assert_allclose(shaping_factor(Ls, e)[:, 0], cone * foc, atol=1e-12)
    res = direct_light([Ls], [0], EMPTY, pts, nrm, np.zeros(ang.size, int), n_samples=256,
                       rng=np.random.default_rng(0))
    np.testing.assert_allclose(res.E[:, 0], base * (0.01 / 0.05) ** 2 * cone * foc, rtol=5e-3, atol=1e-14)


def test_reproducible_chunked_and_finite():
    lights = [light("rect", frame((0, 0, 1.0)), 1.0), light("sphere", frame((0, 0, 0.0)), 1.0, radius=0.5),
              light("dome", frame(), 0.5), light("distant", frame(), 1.0, angle=2.0)]
    rng = np.random.default_rng(9)
    pts = rng.uniform(-1, 1, (300, 3))
    pts[0] = [0, 0, 1.0]                                  # on the rect's plane centre
    pts[1] = [0, 0, 0.0]                                  # at the sphere's centre
    nrm = rng.normal(size=(300, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    args = (lights, [0, 1, 2, 3], EMPTY, pts, nrm, np.zeros(300, int))
    a = direct_light(*args, n_samples=16, rng=np.random.default_rng(1), sh_order=2)
    b = direct_light(*args, n_samples=16, rng=np.random.default_rng(1), sh_order=2, chunk_rays=100)
    np.testing.assert_allclose(a.E, b.E, rtol=1e-12)
    np.testing.assert_allclose(a.sh, b.sh, rtol=1e-12)
    assert a.sh.shape == (300, 9, 3) and a.E.dtype == np.float64
    assert np.isfinite(a.E).all() and np.isfinite(a.sh).all()
    assert (a.E >= 0).all()


def _reference_direct(light_, tracer, pts, nrm, k, rng, sh_order=1):
    """The per-sample (bincount) estimator direct_light used before its dense rewrite."""
    from uberbake import sampling
    from uberbake.bake import direct as D

    u = sampling.stratified_2d(pts.shape[0], k, rng)
    wi, dist, L, pdf, valid, xl = D._SAMPLERS[light_.kind](light_, pts, u)
    L = np.array(np.broadcast_to(L, wi.shape))
    cos = (wi * nrm[:, None, :]).sum(-1)
    active = valid & (pdf > 0) & (cos > 0) & (L.max(-1) > 0)
    ri, si = np.nonzero(active)
    o = tracer.offset(pts, nrm)[ri]
    tfar = None
    if xl is not None:
        eps = 2.0 * tracer.epsilon(xl[ri, si]) + tracer.epsilon(o)
        tfar = np.maximum(np.linalg.norm(xl[ri, si] - o, axis=-1) - eps, 0.0)
    vis = ~tracer.occluded(o, wi[ri, si], tfar)
    ri, si = ri[vis], si[vis]
    w = L[ri, si] / pdf[ri, si][:, None] / k
    c = np.maximum(cos[ri, si], 0.0)
    Y = sh_basis(wi[ri, si], sh_order)
    n = pts.shape[0]
    E = np.stack([np.bincount(ri, w[:, ch] * c, minlength=n) for ch in range(3)], -1)
    sh = np.stack([np.stack([np.bincount(ri, Y[:, j] * w[:, ch], minlength=n) for ch in range(3)], -1)
                   for j in range(Y.shape[1])], 1)
    return E, sh


@pytest.mark.parametrize("kind", ["sphere", "rect", "disk"])
def test_dense_accumulation_matches_per_sample_reference(kind):
    # a half-blocking slab between receivers and light: visibility varies per sample
    slab = np.array([[[-3, 0.0, 0.5], [0, 0.0, 0.5], [0, 3.0, 0.5]], [[-3, 0.0, 0.5], [0, 3.0, 0.5], [-3, 3.0, 0.5]]])
    tracer = RayTracer(slab)
    extra = dict(radius=0.3) if kind in ("sphere", "disk") else dict(width=0.6, height=0.4)
    lt = light(kind, frame((0.1, 0.2, 1.0)), 2.0, **extra)
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), np.zeros(200)])
    nrm = np.tile([0.0, 0.0, 1.0], (200, 1))
    got = direct_light([lt], [0], tracer, pts, nrm, np.zeros(200, int), n_samples=16, rng=np.random.default_rng(7))
    E, sh = _reference_direct(lt, tracer, pts, nrm, 16, np.random.default_rng(7))
    assert 0 < (E[:, 0] > 0).mean() < 1                    # some receivers shadowed, some lit
    np.testing.assert_allclose(got.E, E, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(got.sh, sh, rtol=1e-10, atol=1e-14)


def test_fused_sphere_sampler_matches_sampling_module():
    from uberbake import sampling
    from uberbake.bake import direct as D

    lt = light("sphere", frame((0.3, -0.2, 2.0)), 1.0, radius=0.4)
    rng = np.random.default_rng(2)
    p = rng.uniform(-1, 1, (50, 3))
    u = sampling.stratified_2d(50, 8, rng)
    wi, dist, L, pdf, valid, x = D._sample_sphere(lt, p, u)
    dc = np.array([0.3, -0.2, 2.0]) - p
    d = np.linalg.norm(dc, axis=-1)
    sin2 = (0.4 / d) ** 2
    cm = np.sqrt(1 - sin2)
    loc, pdf_ref = sampling.uniform_cone(u, cm[:, None], one_minus_cos_max=(sin2 / (1 + cm))[:, None])
    np.testing.assert_array_equal(wi, sampling.to_world(loc, (dc / d[:, None])[:, None, :]))
    np.testing.assert_array_equal(pdf, pdf_ref)
    np.testing.assert_allclose(np.linalg.norm(x - np.array([0.3, -0.2, 2.0]), axis=-1), 0.4, rtol=1e-9)
    assert L.shape == wi.shape and (L == 1.0).all()
