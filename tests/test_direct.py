"""Direct light against closed forms (DESIGN.md section 3).

Every statistical check uses R identical receivers, each an independent
estimator with n_samples stratified samples, and a tolerance of 5 standard
errors of their mean computed from the samples themselves (plus a tiny
absolute floor for zero-variance cases).
"""
import numpy as np
import pytest

from conftest import splitmix64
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


def _cylinder_quadrature(m, radius, length, p, n, nx=800, nphi=1600):
    """E at p (normal n) from a unit-radiance cylinder side under world_from_light m, by the
    midpoint rule over the whole side (x, phi): independent of the sampler's visible arc."""
    m3, o = m[:3, :3], m[3, :3]
    xl = ((np.arange(nx) + 0.5) / nx - 0.5) * length
    phi = (np.arange(nphi) + 0.5) / nphi * 2 * np.pi
    X, P = np.meshgrid(xl, phi, indexing="ij")
    c, s_ = np.cos(P)[..., None], np.sin(P)[..., None]
    x = o + X[..., None] * m3[0] + radius * c * m3[1] + radius * s_ * m3[2]
    dA = np.linalg.norm(np.cross(m3[0], -radius * s_ * m3[1] + radius * c * m3[2]), axis=-1)
    a = np.linalg.inv(m3).T
    nw = c * a[1] + s_ * a[2]
    nw /= np.linalg.norm(nw, axis=-1, keepdims=True)
    d = x - np.asarray(p, float)
    r2 = (d * d).sum(-1)
    w = d / np.sqrt(r2)[..., None]
    n = np.asarray(n, float) / np.linalg.norm(n)
    cos_r = np.maximum(w @ n, 0.0)
    cos_l = np.maximum(-(w * nw).sum(-1), 0.0)
    return float((cos_r * cos_l / r2 * dA).sum() * (length / nx) * (2 * np.pi / nphi))


@pytest.mark.parametrize("where", ["beside", "off_end", "grazing"])
def test_cylinder_near_field_against_quadrature(where):
    # a scaled, rotated cylinder close to the receiver: the sampler covers only the arc of
    # the side that faces the receiver; the quadrature integrates the whole side
    m = frame((0.0, 0.3, 1.2), rot_x(35) * np.array([[1.0], [1.5], [0.7]]))
    p, n = {"beside": ((0.0, 0.0, 0.0), (0, 0, 1)), "off_end": ((0.9, 0.4, 0.6), (-1, 0, 1)),
            "grazing": ((0.1, 0.0, 1.2), (0, 0, 1))}[where]          # the horizon halves the light
    L = light("cylinder", m, 1.0, radius=0.1, length=0.8)
    res = run([L], p, n)
    ref = _cylinder_quadrature(m, 0.1, 0.8, p, n)
    assert ref > 0
    assert np.isfinite(res.E).all()
    se = assert_mc(res.E[:, 0], ref, f"cylinder {where}")
    assert se < 0.05 * ref                        # the estimator is not degenerate either


def test_cylinder_receiver_inside_the_tube_sees_nothing():
    # past the end of the cylinder, inside its cross-section: every side point faces away
    L = light("cylinder", frame((0, 0, 1.0)), 1.0, radius=0.3, length=1.0)
    res = run([L], (0.8, 0.0, 1.05), (-1, 0, 0))
    assert np.all(res.E == 0) and np.isfinite(res.sh).all()
    assert _cylinder_quadrature(frame((0, 0, 1.0)), 0.3, 1.0, (0.8, 0.0, 1.05), (-1, 0, 0)) == 0.0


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


# -- the numpy reference: the samplers direct_light used before its compiled kernels ---------------
# (uberbake/bake/direct_kernels.py must agree with these to rounding)
from uberbake import sampling  # noqa: E402
from uberbake.bake import direct as D  # noqa: E402
from uberbake.bake.error import strata_variance  # noqa: E402


def _ref_dot3(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _ref_shaped_radiance(light, wi):
    Le = D._light_radiance(light)
    if float(light.shaping_cone_angle) >= 180.0 and float(light.shaping_focus) <= 0.0:
        return np.broadcast_to(Le, wi.shape)
    return Le * shaping_factor(light, -wi)


def _area_to_solid(p, x, n_light, area_pdf):
    """Convert area samples x (m,k,3) with unit normals to (wi, dist, pdf, cos_l)."""
    d = x - p[:, None, :]
    dist = np.sqrt(_ref_dot3(d, d))
    wi = d / np.where(dist > 0, dist, 1.0)[..., None]
    cos_l = -_ref_dot3(wi, n_light)         # cosine at the light between its normal and -wi
    ok = (cos_l > 1e-12) & (dist > 0)
    pdf = np.where(ok, area_pdf * dist * dist / np.where(ok, cos_l, 1.0), 0.0)
    return wi, dist, pdf, ok


def _sample_rect(light, p, u):
    m3, o = D._frame(light)
    ex = m3[0] * float(light.width)
    ey = m3[1] * float(light.height)
    s = o - 0.5 * ex - 0.5 * ey
    nz = np.cross(ex, ey)
    area = float(np.linalg.norm(nz))
    if area <= 0:
        return None
    n_emit = nz / area
    if np.dot(n_emit, -m3[2]) < 0:
        n_emit = -n_emit
    m, k = u.shape[:2]
    front = (p - o) @ n_emit > 0                       # receivers on the emitting side
    wi = np.zeros((m, k, 3))
    dist = np.zeros((m, k))
    pdf = np.zeros((m, k))
    ok = np.zeros((m, k), bool)
    x = np.zeros((m, k, 3))
    use = np.zeros(m, bool)
    ortho = abs(np.dot(ex, ey)) <= 1e-9 * np.linalg.norm(ex) * np.linalg.norm(ey)
    idx = np.flatnonzero(front)
    if ortho and idx.size:
        xs, pdf_s, omega = D._spherical_rect(p[idx], s, ex, ey, u[idx])
        good = omega > D._MIN_SPHERICAL_RECT
        gi = idx[good]
        use[gi] = True
        d = xs[good] - p[gi][:, None, :]
        dd = np.linalg.norm(d, axis=-1)
        wi[gi] = d / np.where(dd > 0, dd, 1.0)[..., None]
        dist[gi] = dd
        pdf[gi] = pdf_s[good][:, None]
        ok[gi] = dd > 0
        x[gi] = xs[good]
    ai = np.flatnonzero(front & ~use)                   # area sampling (tiny or sheared)
    if ai.size:
        xa = s + u[ai, :, 0:1] * ex + u[ai, :, 1:2] * ey
        wi[ai], dist[ai], pdf[ai], ok[ai] = _area_to_solid(p[ai], xa, n_emit, 1.0 / area)
        x[ai] = xa
    L = _ref_shaped_radiance(light, wi)
    return wi, dist, L, pdf, ok, x


def _sample_disk(light, p, u):
    m3, o = D._frame(light)
    r = float(light.radius)
    nz = np.cross(m3[0], m3[1])
    jac = float(np.linalg.norm(nz))
    area = np.pi * r * r * jac
    if area <= 0:
        return None
    n_emit = nz / jac
    if np.dot(n_emit, -m3[2]) < 0:
        n_emit = -n_emit
    front = (p - o) @ n_emit > 0
    q = sampling.concentric_disk(u) * r
    x = o + q[..., 0:1] * m3[0] + q[..., 1:2] * m3[1]
    wi, dist, pdf, ok = _area_to_solid(p, x, n_emit, 1.0 / area)
    valid = ok & front[:, None]
    L = _ref_shaped_radiance(light, wi)
    return wi, dist, L, pdf, valid, x


def _sample_sphere(light, p, u):
    m3, c = D._frame(light)
    scale = float(np.cbrt(abs(np.linalg.det(m3))))
    R = float(light.radius) * scale
    if R <= 0:
        return None        # a zero-radius sphere has no area: it emits nothing
    dc = c[None, :] - p
    d = np.linalg.norm(dc, axis=-1)
    outside = d > R * (1.0 + 1e-9)
    axis = dc / np.where(d > 0, d, 1.0)[:, None]
    sin2 = np.where(outside, (R / np.where(d > 0, d, 1.0)) ** 2, 0.0)
    cos_max = np.sqrt(np.maximum(0.0, 1.0 - sin2))
    omc = sin2 / (1.0 + cos_max)
    # sampling.uniform_cone + to_world, fused (same arithmetic, fewer (m, k, 3) temporaries)
    omc = np.clip(omc, 0.0, 2.0)
    tt = u[..., 0] * omc[:, None]                     # 1 - cos
    cos_t = 1.0 - tt
    r = np.sqrt(np.maximum(0.0, tt * (2.0 - tt)))
    phi = 2.0 * np.pi * u[..., 1]
    lx = r * np.cos(phi)
    ly = r * np.sin(phi)
    with np.errstate(divide="ignore"):
        pdf = np.broadcast_to(np.where(omc > 0.0, sampling.INV_2PI / np.where(omc > 0.0, omc, 1.0), np.inf)[:, None],
                              cos_t.shape)
    tv, bv = sampling.frame_from_normal(axis)
    wi = np.empty(cos_t.shape + (3,))
    for j in range(3):
        wi[..., j] = lx * tv[:, None, j] + ly * bv[:, None, j] + cos_t * axis[:, None, j]
    sin2_t = lx ** 2 + ly ** 2
    dist = d[:, None] * cos_t - np.sqrt(np.maximum(0.0, R * R - (d * d)[:, None] * sin2_t))
    dist = np.maximum(dist, 0.0)
    x = p[:, None, :] + wi * dist[..., None]
    valid = outside[:, None] & np.isfinite(pdf) & (pdf > 0)
    pdf = np.where(valid, pdf, 0.0)
    L = _ref_shaped_radiance(light, wi)
    return wi, dist, L, pdf, valid, x


def _sample_cylinder(light, p, u):
    m3, o = D._frame(light)
    r, ln = float(light.radius), float(light.length)
    if r <= 0 or ln <= 0:
        return None
    a = np.linalg.inv(m3).T
    a1, a2 = a[1], a[2]
    # only the arc of the side that faces the receiver: |phi - phi0| < acos(r / D) in the
    # light's local frame (D, phi0: the receiver's polar coordinates across the axis)
    q1, q2 = (p - o) @ a1, (p - o) @ a2
    dq = np.hypot(q1, q2)
    outside = dq > r * (1.0 + 1e-9)
    half = np.arccos(np.where(outside, r / np.where(outside, dq, 1.0), 1.0))
    phi0 = np.arctan2(q2, q1)
    xl = (u[..., 0] - 0.5) * ln
    phi = phi0[:, None] + half[:, None] * (2.0 * u[..., 1] - 1.0)
    cp, sp = np.cos(phi), np.sin(phi)
    rc, rs = r * cp, r * sp
    x = np.empty(xl.shape + (3,))
    for j in range(3):                    # o + xl m3[0] + r cos m3[1] + r sin m3[2]
        x[..., j] = o[j] + xl * m3[0, j] + rc * m3[1, j] + rs * m3[2, j]
    # normal: local (0, cos, sin) through the inverse transpose; the area Jacobian
    # |d/dx x d/dphi| = 2 pi r ln |cos (e0 x e2) - sin (e0 x e1)|: both as quadratic forms
    # in (cos, sin), so no per-sample (m, k, 3) cross product or norm is needed
    nn = np.sqrt(np.maximum(cp * cp * (a1 @ a1) + 2.0 * cp * sp * (a1 @ a2) + sp * sp * (a2 @ a2), 0.0))
    inv_nn = 1.0 / np.where(nn > 0, nn, 1.0)
    n_w = np.empty(x.shape)
    for j in range(3):
        n_w[..., j] = (cp * a1[j] + sp * a2[j]) * inv_nn
    c02 = np.cross(m3[0], m3[2])
    c01 = np.cross(m3[0], m3[1])
    jac2 = cp * cp * (c02 @ c02) - 2.0 * cp * sp * (c02 @ c01) + sp * sp * (c01 @ c01)
    jac = ((2.0 * np.pi * r * ln) * (half / np.pi))[:, None] * np.sqrt(np.maximum(jac2, 0.0))
    area_pdf = np.where(jac > 0, 1.0 / np.where(jac > 0, jac, 1.0), 0.0)
    wi, dist, pdf, ok = _area_to_solid(p, x, n_w, area_pdf)
    L = _ref_shaped_radiance(light, wi)
    return wi, dist, L, pdf, ok & outside[:, None], x


def _sample_distant(light, p, u):
    m3, _ = D._frame(light)
    axis = D._unit(m3[2])                               # toward the light (it emits along -Z)
    m, k = u.shape[:2]
    half = 0.5 * np.radians(float(np.clip(light.angle, 0.0, 360.0)))
    omc = 2.0 * np.sin(0.5 * half) ** 2
    if omc <= 0.0:
        wi = np.broadcast_to(axis, (m, k, 3)).copy()
        pdf = np.ones((m, k))
    else:
        loc, pdf = sampling.uniform_cone(u, 1.0 - omc, one_minus_cos_max=omc)
        wi = sampling.to_world(loc, axis)
    dist = np.full((m, k), np.inf)
    L = _ref_shaped_radiance(light, wi)
    return wi, dist, L, pdf, np.ones((m, k), bool), None


def _sample_dome(light, p, u, normals, probe):
    m, k = u.shape[:2]
    nrm = np.where(probe[:, None], np.array([0.0, 0.0, 1.0]), normals)
    f = D.DOME_COSINE_FRACTION

    def hemi_pdf(w):
        c = (w * nrm[:, None, :]).sum(-1)
        return np.where(probe[:, None], sampling.INV_4PI, sampling.mixture_pdf(c, f))

    def hemi_sample(uu):
        dh, _ = sampling.mixture_hemisphere(uu, f)
        ds, _ = sampling.uniform_sphere(uu)
        d = np.where(probe[:, None, None], ds, dh)
        return sampling.to_world(d, nrm[:, None, :])

    if not light.texture:
        wi = hemi_sample(u)
        pdf = hemi_pdf(wi)
        L = np.broadcast_to(D._light_radiance(light), (m, k, 3))
    else:
        dm = D._dome_map(light)
        a = D.DOME_IMPORTANCE_FRACTION
        pick = u[..., 0] < a
        ua = np.where(pick, u[..., 0] / a, (u[..., 0] - a) / (1.0 - a))
        uu = np.stack([np.minimum(ua, sampling.ONE_MINUS_EPS), u[..., 1]], -1)
        w_imp, _ = dm.sample(uu)
        w_hem = hemi_sample(uu)
        wi = np.where(pick[..., None], w_imp, w_hem)
        pdf = a * dm.pdf(wi) + (1.0 - a) * hemi_pdf(wi)
        L = D._light_radiance(light) * dm.lookup(wi)
    valid = pdf > 0
    return wi, np.full((m, k), np.inf), L, np.where(valid, pdf, 0.0), valid, None




REF_SAMPLERS = {"rect": _sample_rect, "disk": _sample_disk, "sphere": _sample_sphere,
                "cylinder": _sample_cylinder, "distant": _sample_distant}


def _ref_uniforms(sel, k, rng):
    """The uniforms direct_light gives receivers sel with k samples of one light: a stream
    root per light, then stratified_2d's grid jittered by SplitMix64 (in plain Python
    integers, ``conftest.splitmix64``), or Latin-hypercube strata drawn from rng."""
    root = int(D._light_root(rng))
    shape = sampling._grid_shape(k)
    if shape is None:
        return sampling.stratified_2d(sel.size, k, rng)
    ga, gb = shape
    u = np.empty((sel.size, k, 2))
    for r, g in enumerate(sel):
        for s in range(k):
            c = (int(g) * k + s) * 2
            u[r, s, 0] = min((s // gb + splitmix64(root, c)) / ga, sampling.ONE_MINUS_EPS)
            u[r, s, 1] = min((s % gb + splitmix64(root, c + 1)) / gb, sampling.ONE_MINUS_EPS)
    return u


def reference_direct(lights, tracer, pts, nrm, k, rng, sh_order=1):
    """E, sh, E_var, rays of direct_light by the numpy reference samplers and dense sums."""
    n = pts.shape[0]
    nc = (sh_order + 1) ** 2
    E, sh, var, rays = np.zeros((n, 3)), np.zeros((n, nc, 3)), np.zeros((n, 3)), 0
    probe = np.linalg.norm(nrm, axis=-1) < 0.5
    org = tracer.offset(pts, np.where(probe[:, None], 0.0, D._unit(nrm)))
    for lt in lights:
        kk = 1 if D._is_delta(lt) else k
        b = D._bound(lt)
        lit = np.ones(n, bool) if b is None else probe | (((b[0] - pts) * nrm).sum(-1) > -b[1])
        sel = np.flatnonzero(lit)
        u = _ref_uniforms(sel, kk, rng)
        p, nr, pr = pts[sel], nrm[sel], probe[sel]
        if lt.kind == "dome":
            smp = _sample_dome(lt, p, u, nr, pr)
        else:
            smp = REF_SAMPLERS[lt.kind](lt, p, u)
        if smp is None:
            continue
        wi, dist, L, pdf, valid, xl = smp
        L = np.array(np.broadcast_to(L, wi.shape))
        cos = (wi * nr[:, None, :]).sum(-1)
        active = valid & (pdf > 0) & (pr[:, None] | (cos > 0)) & (L.max(-1) > 0)
        ri, si = np.nonzero(active)
        o = org[sel][ri]
        tfar = None
        if xl is not None:
            # the ray stops short of the sample by the light's bound (2 epsilon of its bounding
            # sphere's largest coordinate), epsilon(o) and |o - p|: never past the per-sample
            # rule |x - o| - 2 epsilon(x) - epsilon(o)
            c_b, r_b = D._bound(lt)
            eps_l = 2.0 * float(tracer.epsilon((np.abs(c_b).max() + r_b) * np.ones((1, 3)))[0])
            p_r = p[ri]
            eps = eps_l + tracer.epsilon(o) + np.linalg.norm(o - p_r, axis=-1)
            tfar = np.maximum(np.linalg.norm(xl[ri, si] - p_r, axis=-1) - eps, 0.0)
            assert (tfar <= np.maximum(np.linalg.norm(xl[ri, si] - o, axis=-1) - 2.0 * tracer.epsilon(xl[ri, si])
                                       - tracer.epsilon(o), 0.0) + 1e-12).all()
        vis = ~tracer.occluded(o, wi[ri, si], tfar)
        rays += ri.size
        w = np.zeros(wi.shape[:2])
        w[ri[vis], si[vis]] = 1.0 / (pdf[ri[vis], si[vis]] * kk)
        Lw = L * w[..., None]
        c = np.where(pr[:, None], 0.0, np.maximum(cos, 0.0)) * (w > 0)
        E[sel] += np.einsum("mk,mkc->mc", c, Lw)
        sh[sel] += np.einsum("mkj,mkc->mjc", sh_basis(wi, sh_order) * (w > 0)[..., None], Lw)
        if not D._is_delta(lt):
            var[sel] += strata_variance(Lw * (c * kk)[..., None])
    return E, sh, var, rays


SLAB = np.array([[[-3, 0.0, 0.5], [0, 0.0, 0.5], [0, 3.0, 0.5]], [[-3, 0.0, 0.5], [0, 3.0, 0.5], [-3, 3.0, 0.5]]])


def _shape_lights():
    m = frame((0.1, 0.2, 1.0), rot_x(20))
    sheared = frame((0.1, 0.2, 1.0), np.array([[1.0, 0, 0], [0.4, 1.0, 0], [0, 0, 1.0]]))
    cyl = frame((0.0, 0.3, 1.2), rot_x(35) * np.array([[1.0], [1.5], [0.7]]))   # scaled and rotated
    return {
        "rect": [light("rect", m, 2.0, width=0.6, height=0.4)],
        "rect_sheared_and_tiny": [light("rect", sheared, 1.0, width=0.5, height=0.5),
                                  light("rect", frame((0, 0, 40.0)), 1.0, width=0.1, height=0.1)],
        "disk": [light("disk", m, 2.0, radius=0.3)],
        "sphere": [light("sphere", frame((0.1, 0.2, 1.0)), 3.0, radius=0.3)],
        "cylinder": [light("cylinder", cyl, 1.5, radius=0.1, length=0.8)],
        "distant": [light("distant", frame(rot=rot_x(-30)), 2.0, angle=5.0),
                    light("distant", frame(rot=rot_x(20)), 1.0, angle=0.0)],
        "dome": [light("dome", frame(), 0.7)],
        "shaped": [light("disk", frame((0, 0, 2.0)), 1.0, radius=0.2, shaping_cone_angle=30.0,
                         shaping_cone_softness=0.5, shaping_focus=2.0, shaping_focus_tint=np.array([0.5, 0.2, 1.0])),
                   light("rect", frame((0.5, 0, 2.0)), 1.0, width=0.5, height=0.3, shaping_cone_angle=40.0),
                   light("sphere", frame((0, 0.5, 2.0)), 1.0, radius=0.1, shaping_focus=3.0)],
    }


@pytest.mark.parametrize("kind", list(_shape_lights()))
def test_compiled_kernel_matches_numpy_reference(kind):
    # random receivers and normals (some probes), a slab that shadows part of the samples
    lights = _shape_lights()[kind]
    rng = np.random.default_rng(4)
    n = 160
    pts = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n)])
    nrm = rng.normal(size=(n, 3)) + [0, 0, 1.5]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[:12] = 0.0                                                   # probes
    tracer = RayTracer(SLAB)
    for k in (16, 7):                                                # grid and Latin hypercube strata
        got = direct_light(lights, list(range(len(lights))), tracer, pts, nrm, np.zeros(n, int), n_samples=k,
                           rng=np.random.default_rng(7), sh_order=2)
        E, sh, var, rays = reference_direct(lights, tracer, pts, nrm, k, np.random.default_rng(7), sh_order=2)
        assert got.rays == rays > 0
        assert (E[:, 0] > 0).any()
        np.testing.assert_allclose(got.E, E, rtol=1e-9, atol=1e-12 * np.abs(E).max())
        np.testing.assert_allclose(got.sh, sh, rtol=1e-9, atol=1e-12 * np.abs(sh).max())
        np.testing.assert_allclose(got.E_var, var, rtol=1e-8, atol=1e-12 * max(np.abs(var).max(), 1e-300))


def test_threads_bit_identical_and_strata_match_sampling():
    from uberbake.bake import direct_kernels as K

    lights = [lt for v in _shape_lights().values() for lt in v]
    rng = np.random.default_rng(5)
    n = 300
    pts = rng.uniform(-1, 1, (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    args = (lights, list(range(len(lights))), RayTracer(SLAB), pts, nrm, np.zeros(n, int))
    a = direct_light(*args, n_samples=16, rng=np.random.default_rng(1), chunk_rays=500, threads=1)
    b = direct_light(*args, n_samples=16, rng=np.random.default_rng(1), chunk_rays=500, threads=2)
    for x, y in ((a.E, b.E), (a.sh, b.sh), (a.E_var, b.E_var)):
        np.testing.assert_array_equal(x, y)
    assert a.rays == b.rays
    # the kernels' grid uniforms: SplitMix64 jitter in stratified_2d's cells, whatever the chunk
    root = D._light_root(np.random.default_rng(3))
    for k in (1, 4, 6, 16):
        ga, gb = sampling._grid_shape(k)
        sel = np.array([0, 3, 4, 50, 51], np.int64)
        u = np.empty((sel.size, k, 2))
        K.strata_u(root, sel, k, ga, gb, u)
        np.testing.assert_array_equal(u, _ref_uniforms(sel, k, _FixedRoot(root)))
        tail = np.empty((2, k, 2))
        K.strata_u(root, sel[3:], k, ga, gb, tail)          # a later chunk: the same numbers
        np.testing.assert_array_equal(tail, u[3:])
        cell = np.floor(u * [ga, gb]).astype(int)            # one sample per cell, in row order
        np.testing.assert_array_equal(cell[..., 0] * gb + cell[..., 1], np.broadcast_to(np.arange(k), (sel.size, k)))


class _FixedRoot:
    """A stand-in rng whose only draw is the given root (for _ref_uniforms)."""

    def __init__(self, root):
        self.root = root

    def integers(self, *a, **k):
        return np.int64(self.root)


def test_sincos_matches_libm():
    from uberbake.jit import kernel, sincos

    @kernel(cache=False)
    def run(x, out):
        for i in range(x.shape[0]):
            out[i, 0], out[i, 1] = sincos(x[i])

    x = np.concatenate([2 * np.pi * np.random.default_rng(0).random(20000), np.linspace(-7, 7, 20001),
                        np.arange(-16, 17) * np.pi / 4, [0.0, -0.0, 1e-300, np.nextafter(2 * np.pi, 0)]])
    out = np.empty((x.size, 2))
    run(x, out)
    assert np.abs(out[:, 0] - np.sin(x)).max() < 4e-16
    assert np.abs(out[:, 1] - np.cos(x)).max() < 4e-16
    # the vectorised block form the emit kernels use gives the same bits, first k only
    from uberbake.jit import sincos_block

    k = x.size - 7
    sn, cs = np.full(x.size, 9.0), np.full(x.size, 9.0)
    sincos_block(x, k, sn, cs)
    np.testing.assert_array_equal(sn[:k], out[:k, 0])
    np.testing.assert_array_equal(cs[:k], out[:k, 1])
    assert (sn[k:] == 9.0).all() and (cs[k:] == 9.0).all()


def test_distant_receivers_facing_away_are_skipped_exactly():
    """emit_distant skips a receiver whose horizon hides the whole cone (its normal more than
    90 degrees + the half angle from the axis) before sampling it: rays and sums are still the
    reference sampler's (which has no such shortcut), with normals on both sides of that
    angle, 1e-7 rad from it too, for a cone, a delta and a cone wider than a hemisphere."""
    rng = np.random.default_rng(5)
    th = np.radians(np.array([30.0, 89.0, 94.0, 95.0 - 5e-6, 95.0 + 5e-6, 96.0, 120.0, 179.0]))
    th = np.concatenate([th, np.radians(95.0) + np.array([-1e-7, 1e-7]), rng.uniform(0, np.pi, 40)])
    ph = rng.uniform(0, 2 * np.pi, th.size)
    nrm = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    pts = np.column_stack([rng.uniform(-1, 1, th.size), rng.uniform(-1, 1, th.size), np.zeros(th.size)])
    tracer = RayTracer(SLAB + np.array([50.0, 50.0, 0.0]))           # far aside: blocks nothing here
    for ang in (10.0, 0.0, 200.0):
        lights = [light("distant", frame(), 2.0, angle=ang)]
        got = direct_light(lights, [0], tracer, pts, nrm, np.zeros(th.size, int), n_samples=16,
                           rng=np.random.default_rng(3))
        E, sh, var, rays = reference_direct(lights, tracer, pts, nrm, 16, np.random.default_rng(3))
        assert got.rays == rays > 0
        np.testing.assert_allclose(got.E, E, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.sh, sh, rtol=1e-12, atol=1e-15)
        if ang == 10.0:
            away = th > np.radians(95.0) + 1e-6
            assert (got.E[away] == 0).all() and (got.E[th < np.radians(94.0)] > 0).all()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_zero_non_finite_is_nan_to_num(dtype):
    from uberbake.jit import zero_non_finite

    a = np.array([1.5, np.nan, np.inf, -np.inf, -0.0, 3e38, -2.0, np.finfo(dtype).tiny], dtype)
    want = np.nan_to_num(a.copy(), nan=0.0, posinf=0.0, neginf=0.0)
    zero_non_finite(a)
    np.testing.assert_array_equal(a, want)
    assert a.dtype == dtype and np.signbit(a[4])          # finite values untouched, -0.0 too
