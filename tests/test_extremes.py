"""Numerical stability at the extremes: stages generated on the fly, no NaN/Inf anywhere,
closed forms with stated tolerances (docs/stability.md lists every case, limit and figure).

Categories: intensities (1e-6 .. 1e6, lights 12 decades apart, channels 6 decades apart,
values beyond half range); scale (metersPerUnit 0.001 .. 1000, a 0.3 m shoebox to a 5 km
level, far from the origin, thin occluders); geometry (slivers, 1e-6 triangles, coplanar
overlaps, lights touching / cut by / inside geometry, grazing light); encodings (AHD and SH
at their degenerate points, flat tets, probes exactly on walls); light sets (weights 0, 1,
1e6, empty and dark sets, no dynamic sets, many sets).

Most cases use black surfaces so that the baked irradiance is direct light only and has a
closed form per texel. A sphere light of radius R and radiance L whose centre is at
distance d from a receiver, entirely above its horizon, gives E = pi L (R/d)^2 cos(theta)
exactly. At 64 light samples the measured per-texel spread of E/closed form is 0.1%
(1 sigma); per-texel tolerances below are >= 10 sigma plus bilinear filtering error where
values go through the query.
"""
from __future__ import annotations

import glob
import itertools

import numpy as np
import pytest

import bake_stages as bs
from uberbake.bake.pipeline import bake_scene, bake_stage
from uberbake.errors import UberBakeError
from uberbake.images import HALF_MAX, read_exr
from uberbake.query import open_bake
from uberbake.settings import BakeSettings
from uberbake.usd_io import authoring, shapes
from uberbake.usd_io.read import read_stage

UP = np.array([0.0, 1.0, 0.0])


def _settings(**kw):
    base = dict(light_samples=64, texels_per_metre=8.0)
    base.update(kw)
    return BakeSettings.from_preset("draft", **base)


def _bake(path, **kw):
    """In-memory bake of a stage: (result dict, texels)."""
    res = bake_scene(read_stage(path), _settings(**kw))
    assert np.isfinite(res["E"]).all() and np.isfinite(res["sh"]).all()
    for page in res["pages"].channels:
        assert all(np.isfinite(v).all() for v in page.values())
    return res, res["texels"]


def sphere_E(p, n, centre, R, L):
    """Irradiance (k,) from a sphere light at points p (k,3) with normals n (k,3), and where it is exact.

    Returns (E, exact): ``exact`` marks receivers whose horizon plane does not cut the sphere.
    """
    v = np.asarray(centre, float) - p
    d = np.linalg.norm(v, axis=1)
    h = np.einsum("ij,ij->i", v, n)
    return np.pi * L * (R / d) ** 2 * np.maximum(h / d, 0.0), h >= R * (1 - 1e-9)


def _floor_pts(n, half, y=0.0, seed=0, origin=(0.0, 0.0, 0.0)):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-half, half, n), np.full(n, y), rng.uniform(-half, half, n)] + origin
    return p, np.tile(UP, (n, 1))


def _ratio_ok(E, exact, per_texel, mean):
    r = E / exact
    assert np.isfinite(r).all()
    assert abs(r.mean() - 1) < mean, (r.mean(), r.min(), r.max())
    assert np.abs(r - 1).max() < per_texel, (r.mean(), r.min(), r.max())


# ======================================================================= intensities
@pytest.mark.parametrize("encoding", ["ahd", "sh"])
@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_intensity_extremes_match_closed_form_through_storage(tmp_path, scale, encoding):
    """1e-6 and 1e6 times a unit light: the queried irradiance (EXR pages, bilinear, decode) equals
    pi L (R/d)^2 cos within 2% per point; 1e6 stores values above half range unclipped, 1e-6 values
    that half floats would flush (below 6e-5) unrounded."""
    R, L = 0.1, 10.0 * scale
    stage = bs.floor_with_light(tmp_path, "sphere", name="s.usda", radius=R, intensity=L, height=1.0)
    out = str(tmp_path / "b.usda")
    bake_stage(stage, out, settings=_settings(encoding=encoding))
    p, n = _floor_pts(100, 1.5)
    got = open_bake(out).sample(p, n)
    assert (got.source == "lightmap").all()
    want, exact = sphere_E(p, n, (0, 1, 0), R, L)
    assert exact.all()
    _ratio_ok(got.irradiance[:, 0], want, per_texel=0.02, mean=0.005)
    np.testing.assert_allclose(got.irradiance[:, 1:], got.irradiance[:, :1].repeat(2, 1), rtol=1e-6)
    chans, _ = read_exr(glob.glob(str(tmp_path / "lightmaps" / "b.*.exr"))[0])
    assert all(np.isfinite(v).all() for v in chans.values())
    peak = np.pi * L * R * R          # E right under the light
    key = "En.R" if encoding == "ahd" else "SH0.R"
    top = float(chans[key].max()) * (1.0 if encoding == "ahd" else 2.0 * 0.282095 * np.pi / 2)
    if scale > 1:
        assert peak > HALF_MAX and top > HALF_MAX      # beyond half range, not clipped to it
    else:
        assert peak < 2.0 ** -14                        # below half's normal range


def test_lights_twelve_decades_apart_in_one_stage(tmp_path):
    """Two closed black rooms, lights of radiance 1e7 and 1e-5: each floor follows its own closed form
    (no threshold, cull or storage policy loses the weak room next to the strong one)."""
    R = 0.1
    La, Lb = 1e7, 1e-5
    out = str(tmp_path / "b.usda")
    bake_stage(bs.two_dark_rooms(tmp_path, Le_a=La, Le_b=Lb, radius=R), out, settings=_settings())
    b = open_bake(out)
    for cx, L in ((-2.1, La), (2.1, Lb)):
        p, n = _floor_pts(80, 1.6, origin=(cx, 0, 0), seed=int(cx > 0))
        got = b.sample(p, n)
        assert (got.source == "lightmap").all()
        want, exact = sphere_E(p, n, (cx, 1, 0), R, L)
        _ratio_ok(got.irradiance[:, 0], want, per_texel=0.02, mean=0.005)


def test_colour_channels_six_decades_apart(tmp_path):
    """Light colour (1, 1e-3, 1e-6): per-channel ratios survive fitting, storage and decoding to 1e-4."""
    stage = bs.floor_with_light(tmp_path, "sphere", radius=0.1, intensity=10.0, color=(1.0, 1e-3, 1e-6))
    out = str(tmp_path / "b.usda")
    bake_stage(stage, out, settings=_settings())
    p, n = _floor_pts(60, 1.5)
    E = open_bake(out).sample(p, n).irradiance
    assert (E[:, 0] > 0).all()
    np.testing.assert_allclose(E[:, 1] / E[:, 0], 1e-3, rtol=1e-4)
    np.testing.assert_allclose(E[:, 2] / E[:, 0], 1e-6, rtol=1e-4)


# ======================================================================= scale
ROOF_CASES = {
    # name: (size in units, metersPerUnit, origin, roof thickness in units or None = size/200)
    "shoebox_in_mm": (300.0, 0.001, (0, 0, 0), None),
    "shoebox_in_m": (0.3, 1.0, (0, 0, 0), None),
    "5km_in_m_10cm_roof": (5000.0, 1.0, (0, 0, 0), 0.1),
    "5km_in_km": (5.0, 1000.0, (0, 0, 0), None),
    "5km_far_from_origin": (5000.0, 1.0, (2e4, 0.0, -2e4), 0.1),
}


@pytest.mark.parametrize("case", list(ROOF_CASES))
def test_thin_roof_at_every_scale(tmp_path, case):
    """A black floor under a thin black roof, a sphere light above, from a 0.3 m shoebox to a 5 km level
    (in mm, m, km, and 28 km from the origin): texels in the umbra and under a slab floating 2e-4 of the
    level's size above the floor are exactly 0 (no leak through the roof, offsets below the gap), lit floor texels and the roof's top follow the closed form within 1.5% per texel, 0.3% mean
    (no self-shadowing: ray offsets scale with the scene)."""
    S, mpu, origin, t = ROOF_CASES[case]
    o = np.asarray(origin, float)
    stage = bs.thin_roof(tmp_path, size=S, meters_per_unit=mpu, origin=o, thickness=t, name=f"{case}.usda")
    res, tx = _bake(stage, texels_per_metre=24.0 / (S * mpu))
    E = res["E"][:, 0]
    q = tx.position - o
    up = tx.normal[:, 1] > 0.999
    floor = up & (np.abs(q[:, 1]) < 1e-6 * S)
    cheb = np.abs(q[:, [0, 2]]).max(1)
    umbra = floor & (cheb < 0.18 * S)
    under_slab = floor & (np.abs(q[:, 0] - 0.39 * S) < 0.06 * S) & (np.abs(q[:, 2]) < 0.06 * S)
    near_slab = (np.abs(q[:, 0] - 0.39 * S) < 0.1 * S) & (np.abs(q[:, 2]) < 0.1 * S)
    lit = floor & (cheb > 0.31 * S) & ~near_slab
    roof_top = up & (q[:, 1] > 0.25 * S)
    assert umbra.sum() >= 20 and under_slab.sum() >= 4 and lit.sum() >= 100 and roof_top.sum() >= 4
    assert E[umbra].max() == 0.0 and E[under_slab].max() == 0.0
    for sel in (lit, roof_top):
        want, exact = sphere_E(tx.position[sel], tx.normal[sel].astype(float), o + (0, S / 2, 0), S / 40, 10.0)
        assert exact.all()
        _ratio_ok(E[sel], want, per_texel=0.015, mean=0.003)


# ======================================================================= geometry
R_G, L_G, H_G = 0.1, 10.0, 1.0


def _floor_case(tmp_path, name, build, **kw):
    """Bake a stage with black geometry from ``build(stage, black)`` under a sphere light at (0, 1, 0)."""
    st, path = bs.new_stage(tmp_path, name + ".usda")
    black = shapes.add_preview_material(st, "/World/Looks/Black", (0.0,) * 3)
    build(st, black)
    shapes.add_light(st, "/World/Light", "sphere", radius=R_G, intensity=L_G, translate=(0, H_G, 0))
    st.Save()
    return _bake(path, **{"texels_per_metre": 16.0, **kw})


def _check_floor(res, tx, n_min):
    up = (tx.normal[:, 1] > 0.999) & (np.abs(tx.position[:, 1]) < 1e-6)
    assert up.sum() >= n_min
    want, exact = sphere_E(tx.position[up], tx.normal[up].astype(float), (0, H_G, 0), R_G, L_G)
    _ratio_ok(res["E"][up, 0], want, per_texel=0.01, mean=0.002)


def _quad(st, path, m, x0=-1.0, x1=1.0):
    shapes.add_quad(st, path, [(x0, 0, 1), (x1, 0, 1), (x1, 0, -1), (x0, 0, -1)], material=m)


def test_sliver_triangles(tmp_path):
    """A floor cut into 2000 slivers (aspect 2000:1): every texel follows the closed form (1%)."""
    N = 1000
    xs = np.linspace(-1, 1, N + 1)
    pts = np.concatenate([np.c_[xs, np.zeros(N + 1), np.ones(N + 1)], np.c_[xs, np.zeros(N + 1), -np.ones(N + 1)]])
    i = np.arange(N)
    a, b, c, e = i, i + 1, N + 2 + i, N + 1 + i
    idx = np.stack([a, b, c, a, c, e], 1).reshape(-1)

    def build(st, m):
        shapes.add_mesh(st, "/World/Floor", pts, [3] * (2 * N), idx, material=m)

    res, tx = _floor_case(tmp_path, "sliver", build)
    _check_floor(res, tx, 1000)


def test_micro_triangles_inside_a_mesh(tmp_path):
    """A floor face plus a 1e-6-unit triangle in the same mesh: the floor is unaffected, all finite."""
    def build(st, m):
        e = 1e-6
        pts = [(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1), (0.3, 0, 0.3), (0.3 + e, 0, 0.3), (0.3, 0, 0.3 - e)]
        shapes.add_mesh(st, "/World/Floor", pts, [4, 3], [0, 1, 2, 3, 4, 5, 6], material=m)

    res, tx = _floor_case(tmp_path, "micro_in_mesh", build)
    _check_floor(res, tx, 1000)


def test_micro_mesh_scaled_by_its_transform(tmp_path):
    """A separate lightmapped mesh 1e-6 units across (unit triangle, xform scale 1e-6) bakes; floor unchanged."""
    def build(st, m):
        _quad(st, "/World/Floor", m)
        t = shapes.add_mesh(st, "/World/Tiny", [(0, 0, 0), (1, 0, 0), (0, 0, -1)], [3], [0, 1, 2], material=m)
        shapes.set_transform(t.GetPrim(), translate=(0.3, 0.5, 0.3), scale=(1e-6,) * 3)

    res, tx = _floor_case(tmp_path, "micro_scaled", build)
    _check_floor(res, tx, 1000)


def test_micro_mesh_in_object_coordinates(tmp_path):
    """A separate lightmapped mesh whose points are 1e-6 units apart bakes; the floor is unchanged."""
    def build(st, m):
        _quad(st, "/World/Floor", m)
        e = 1e-6
        shapes.add_mesh(st, "/World/Tiny", [(0.3, 0.5, 0.3), (0.3 + e, 0.5, 0.3), (0.3, 0.5, 0.3 - e)], [3],
                        [0, 1, 2], material=m)

    res, tx = _floor_case(tmp_path, "micro_coords", build)
    _check_floor(res, tx, 1000)


def test_coplanar_overlapping_faces(tmp_path):
    """Two overlapping coplanar floor meshes and a face duplicated inside one mesh: no z-fighting
    self-shadow, every texel of every copy follows the closed form (1%)."""
    def build(st, m):
        _quad(st, "/World/FloorA", m)
        _quad(st, "/World/FloorB", m, -0.5, 1.5)
        pts = [(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)]
        shapes.add_mesh(st, "/World/FloorC", pts, [4, 4], [0, 1, 2, 3, 0, 1, 2, 3], material=m)

    res, tx = _floor_case(tmp_path, "coplanar", build)
    _check_floor(res, tx, 3000)


def test_sphere_light_resting_on_the_floor(tmp_path):
    """Sphere light tangent to the floor (centre at height R): E = pi L (R/d)^3 is exact everywhere,
    from a full hemisphere of light at the contact point to grazing 2 m away."""
    R, L = 0.2, 1.0
    stage = bs.floor_with_light(tmp_path, "sphere", radius=R, intensity=L, height=R, floor=4.0)
    res, tx = _bake(stage, texels_per_metre=16.0, light_samples=128)
    up = tx.normal[:, 1] > 0.999
    want, exact = sphere_E(tx.position[up], tx.normal[up].astype(float), (0, R, 0), R, L)
    assert exact.all()
    d = np.linalg.norm(tx.position[up] - (0, R, 0), axis=1)
    assert d.min() < 1.1 * R and d.max() > 2.5            # from next to the contact point to far out
    E = res["E"][up, 0]
    # samples spread over a cone up to a hemisphere wide: per-texel spread grows near contact
    _ratio_ok(E, want, per_texel=0.05, mean=0.005)


def test_sphere_light_cut_in_half_by_the_floor(tmp_path):
    """Sphere light centred in the floor plane: E = L (a - sin a cos a), sin a = R / rho, outside its
    footprint (only the upper half is seen); inside the footprint finite and within [0, pi L]."""
    R, L = 0.2, 1.0
    stage = bs.floor_with_light(tmp_path, "sphere", radius=R, intensity=L, height=0.0, floor=4.0)
    res, tx = _bake(stage, texels_per_metre=16.0, light_samples=128)
    up = tx.normal[:, 1] > 0.999
    rho = np.linalg.norm(tx.position[up][:, [0, 2]], axis=1)
    E = res["E"][up, 0]
    out = rho > 1.5 * R
    a = np.arcsin(R / rho[out])
    want = L * (a - np.sin(a) * np.cos(a))
    # half the cone is below the horizon: measured per-texel spread 1.9% (1 sigma, 128 samples), 4k texels
    _ratio_ok(E[out], want, per_texel=0.12, mean=0.005)
    assert (E >= 0).all() and E.max() <= np.pi * L


def test_light_inside_a_closed_box(tmp_path):
    """A sphere light inside a closed black box over a black floor: every inner face texel follows the
    closed form (1%), the floor outside is exactly 0 in storage and in queries (AHD and SH at zero light)."""
    R, L = 0.2, 10.0
    stage = bs.light_in_box(tmp_path, radius=R, Le=L)
    res, tx = _bake(stage, texels_per_metre=16.0)
    E = res["E"][:, 0]
    inner = tx.position[:, 1] > 0.5
    want, exact = sphere_E(tx.position[inner], tx.normal[inner].astype(float), (0, 2, 0), R, L)
    assert exact.all() and inner.sum() > 1000
    _ratio_ok(E[inner], want, per_texel=0.01, mean=0.002)
    floor = ~inner
    assert floor.sum() > 1000 and E[floor].max() == 0.0
    for enc in ("ahd", "sh"):
        out = str(tmp_path / f"b_{enc}.usda")
        bake_stage(stage, out, settings=_settings(encoding=enc, texels_per_metre=4.0))
        p, n = _floor_pts(100, 2.9)
        got = open_bake(out).sample(p, n)
        assert (got.source == "lightmap").all()
        under = np.abs(p[:, [0, 2]]).max(1) < 1.0
        assert np.all(got.irradiance[~under] == 0.0)     # zero light decodes to exactly 0
        # a perturbed normal at zero light decodes to 0 too (AHD d = n fallback, SH all zero)
        tilt = n + np.array([0.7, 0.0, 0.0])
        assert np.all(open_bake(out).sample(p, tilt).irradiance[~under] == 0.0)


@pytest.mark.parametrize("encoding", ["ahd", "sh"])
def test_grazing_distant_light(tmp_path, encoding):
    """A delta distant light from 30 deg down to 0.001 deg above the horizon: E = I sin(elevation) to
    float32 precision through the query; 0.01 deg below the horizon: exactly 0."""
    elevations = [30.0, 1.0, 0.1, 0.01, 0.001, -0.01]
    for el in elevations:
        st, path = bs.new_stage(tmp_path, f"g{el}.usda")
        black = shapes.add_preview_material(st, "/World/Looks/Black", (0.0,) * 3)
        _quad(st, "/World/Floor", black)
        w = np.radians(el)
        shapes.add_light(st, "/World/Sun", "distant", intensity=1.0, angle=0.0,
                         rotate_xyz=shapes.aim_rotation((np.cos(w), -np.sin(w), 0.0)))
        st.Save()
        out = str(tmp_path / f"g{el}_{encoding}.usda")
        bake_stage(path, out, settings=_settings(encoding=encoding, texels_per_metre=4.0))
        p, n = _floor_pts(20, 0.9)
        E = open_bake(out).sample(p, n).irradiance
        want = max(np.sin(w), 0.0)
        if want == 0:
            assert np.all(E == 0.0)
        else:
            np.testing.assert_allclose(E, want, rtol=2e-6 if encoding == "ahd" else 1e-5)


# ======================================================================= encodings
def _delta_sh(direction, intensity):
    from uberbake.encode.sh import sh_from_direction

    d = np.asarray(direction, float)
    return np.asarray(sh_from_direction(d / np.linalg.norm(d), np.asarray(intensity, float)), float)


def _ambient_sh(L):
    r = np.zeros((4, 3))
    r[0] = 2.0 * np.sqrt(np.pi) * L                   # constant radiance L: L00 = L * sqrt(4 pi)
    return r


def _degenerate_sh():
    """Radiance SH (k, 4, 3) at AHD's and SH's degenerate points for normal +z."""
    z = np.array([0.0, 0.0, 1.0])
    out = [
        _ambient_sh(1.0) + _delta_sh(-z, [5.0] * 3),                                 # light exactly behind
        _ambient_sh(1.0) + _delta_sh(-z + [1e-12, 0, 0], [5.0] * 3),                 # behind, 1e-12 off
        _ambient_sh(1.0) + _delta_sh(-z + [1e-7, 0, 0], [5.0] * 3),                  # behind, 1e-7 off
        _delta_sh([1.0, 0, 0], [1.0] * 3),                                           # exactly on the horizon
        _delta_sh([1.0, 0, -1e-9], [1.0] * 3),                                       # just below it
        _delta_sh(-z, [1.0] * 3),                                                    # only light from behind
        _delta_sh([0.3, 0.2, 0.9], [1.0, 0.0, 0.0]) + _delta_sh([-0.3, 0, 0.9], [0.0, 0.0, 1.0]),  # luma 0 on B
        _delta_sh([0.6, 0, 0.8], [1.0] * 3) + _delta_sh([-0.6, 0, 0.8], [1.0] * 3),   # directions cancel
        np.zeros((4, 3)),                                                           # no light
    ]
    return np.stack(out), z


@pytest.mark.parametrize("k", [1e-300, 1e-100, 1e-40, 1.0, 1e40, 1e100, 1e300])
def test_ahd_at_degenerate_points_and_any_magnitude(k):
    """AHD fit at its degenerate points (light behind n, on the horizon, cancelling, none) times 1e-300 ..
    1e300: finite, A and E_n >= 0, |d| = 1, n.d >= min_cos, decode at n == SH irradiance at n (1e-9).
    Within 1e-150 .. 1e150 the fit is scale-invariant (A, E_n scale by k, d unchanged); beyond, the
    direction's length (np.linalg.norm squares it) under/overflows and d falls back to n (documented
    limit, still exact along n)."""
    from uberbake.encode import ahd, sh

    r, z = _degenerate_sh()
    n = np.tile(z, (len(r), 1))
    a1 = ahd.fit_ahd(r, n)
    with np.errstate(over="ignore", under="ignore"):     # |SH| > 1e154: norm squares overflow (see above)
        a = ahd.fit_ahd(r * k, n)
    for arr in (a.ambient, a.irradiance_n, a.direction):
        assert np.isfinite(arr).all()
    assert (a.ambient >= 0).all() and (a.irradiance_n >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(a.direction, axis=1), 1.0, rtol=1e-12)
    assert (a.direction @ z >= ahd.MIN_COS).all()
    e_sh = sh.irradiance_at(r * k, n)
    dec = ahd.decode_ahd(a, n, n)
    np.testing.assert_allclose(dec, e_sh, rtol=1e-9, atol=1e-9 * k * np.abs(r).max())
    np.testing.assert_allclose(a.irradiance_n, a1.irradiance_n * k, rtol=1e-9, atol=1e-12 * k)
    if 1e-150 < k < 1e150:
        np.testing.assert_allclose(a.ambient, a1.ambient * k, rtol=1e-9, atol=1e-12 * k)
        np.testing.assert_allclose(a.direction, a1.direction, atol=1e-9)
    # any shading normal: finite, >= 0, <= A + H (cosine at most 1)
    rng = np.random.default_rng(0)
    npert = rng.normal(size=(len(r), 3)) * 0.5 + z
    with np.errstate(over="ignore", under="ignore"):
        e_p = ahd.decode_ahd(a, npert, n)
    hmax = a.ambient + ahd.highlight(a, n)
    assert np.isfinite(e_p).all() and (e_p >= 0).all() and (e_p <= hmax * (1 + 1e-12) + 1e-300).all()


def test_ahd_float32_near_its_range():
    """float32 texels up to E = 3e37 (float32 max 3.4e38) and down to subnormals fit without overflow."""
    from uberbake.encode import ahd, sh

    r, z = _degenerate_sh()
    n = np.tile(z, (len(r), 1)).astype(np.float32)
    for k in (1e-38, 1e-42, 1e37):
        rk = (r * k).astype(np.float32)
        a = ahd.fit_ahd(rk, n)
        assert a.ambient.dtype == np.float32
        assert all(np.isfinite(x).all() for x in (a.ambient, a.irradiance_n, a.direction))
        assert (a.irradiance_n >= 0).all() and (a.ambient >= 0).all()
        np.testing.assert_allclose(ahd.decode_ahd(a, n, n), sh.irradiance_at(rk.astype(float), n.astype(float)),
                                   rtol=1e-5, atol=2e-45)


def test_ahd_filtering_opposite_directions():
    """Bilinear mix of texels lit from opposite sides (d1 = -d2 in the tangent plane's horizon):
    the mixed d is ~0 and falls back to n; E_n of the mix is the mix of E_n (irradiance is filtered)."""
    from uberbake.encode import ahd

    z = np.array([0.0, 0.0, 1.0])
    r = np.stack([_delta_sh([1.0, 0, 0.05], [1.0] * 3), _delta_sh([-1.0, 0, 0.05], [1.0] * 3)])
    n = np.tile(z, (2, 1))
    a = ahd.fit_ahd(r, n)
    np.testing.assert_allclose(a.direction[0], -a.direction[1] * [1, 1, -1], atol=1e-12)
    for t in (0.5, 0.5 + 1e-12, 0.3):
        mix = ahd.AHD((1 - t) * a.ambient[0] + t * a.ambient[1], (1 - t) * a.irradiance_n[0] + t * a.irradiance_n[1],
                      (1 - t) * a.direction[0] + t * a.direction[1], "world")
        e = ahd.decode_ahd(mix, z, z)
        np.testing.assert_allclose(e, (1 - t) * a.irradiance_n[0] + t * a.irradiance_n[1], rtol=1e-9)
        for npert in ([1.0, 0, 0.2], [-1.0, 0, 0.2], [0, 1.0, 0.01]):
            v = ahd.decode_ahd(mix, np.array(npert), z)
            assert np.isfinite(v).all() and (v >= 0).all()


def test_sh_irradiance_never_negative_and_finite():
    """L1 SH irradiance is clamped at 0 (delta behind n rings negative) and finite at 1e-300 .. 1e300."""
    from uberbake.encode import sh

    r, z = _degenerate_sh()
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for k in (1e-300, 1.0, 1e300):
        E = sh.irradiance_at(np.repeat(r[:, None] * k, 200, 1).reshape(-1, 4, 3), np.tile(dirs, (len(r), 1)))
        assert np.isfinite(E).all() and (E >= 0).all()
    # the raw (unclamped) L1 irradiance of a delta from -n is negative along n; clamped to exactly 0
    assert sh.eval_irradiance(r[5:6], z[None])[0, 0] < 0
    assert sh.irradiance_at(r[5:6], z[None])[0, 0] == 0.0


def test_query_degenerate_inputs(tmp_path):
    """Queries with zero normals, NaN or Inf points, or far from anything: finite, 0 where nothing answers."""
    stage = bs.floor_with_light(tmp_path, "sphere", radius=0.1, intensity=1.0, albedo=0.5)
    out = str(tmp_path / "b.usda")
    bake_stage(stage, out, settings=_settings())
    b = open_bake(out)
    p = np.array([[0.3, 0.0, 0.2], [np.nan, 0, 0], [np.inf, 0, 0], [1e30, 0, 0], [0.3, 0.0, 0.2]])
    n = np.array([[0.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0], [0, 1e-300, 0]])
    with np.errstate(invalid="ignore", over="ignore"):
        r = b.sample(p, n)
    assert r.irradiance.shape == (5, 3) and np.isfinite(r.irradiance).all()
    assert list(r.source[1:4]) == ["none"] * 3 and np.all(r.irradiance[1:4] == 0)


# ======================================================================= tets and probes
def test_flat_tets_of_an_exact_lattice():
    """Delaunay of an exact 5^3 probe lattice (co-spherical points) has zero-volume tets; location still
    finds every point, weights stay in [0, 1] and reproduce a linear field to 1e-12."""
    from scipy.spatial import Delaunay

    from uberbake.probes.tetra import TetLocator, inverse_matrices

    g = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    tets = Delaunay(g).simplices
    _, flat, _ = inverse_matrices(g[tets], return_flat=True)
    assert flat.any()                                         # the degenerate case is really there
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.uniform(0, 4, (3000, 3)), g, (g[:-1] + g[1:]) / 2, rng.integers(0, 9, (500, 3)) / 2])
    t, w = TetLocator(g, tets).locate(q)
    assert (t >= 0).all() and np.isfinite(w).all()
    assert w.min() >= -1e-9 and w.max() <= 1 + 1e-9
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    f = lambda x: x @ np.array([0.3, -1.2, 2.0]) + 0.7  # noqa: E731
    np.testing.assert_allclose((w * f(g[tets[t]])).sum(1), f(q), atol=1e-12)


def test_global_grid_on_an_exact_lattice_constant_light():
    """A global grid over the exact lattice (flat tets included) gives E = pi L for constant light everywhere."""
    from scipy.spatial import Delaunay

    from uberbake.probes.global_grid import GlobalGrid, sample_lattice
    from uberbake.probes.tetra import tet_neighbors

    g = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    tets = Delaunay(g).simplices.astype(np.int32)
    lat = sample_lattice(3)
    full = np.uint64((1 << lat.shape[0]) - 1)
    grid = GlobalGrid(g, tets, tet_neighbors(tets), np.full((len(tets), 4), full, np.uint64), lat)
    sh = np.repeat(_ambient_sh(2.0)[None], len(g), 0)
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.uniform(0, 3, (500, 3)), g])
    nrm = rng.normal(size=q.shape)
    E = grid.evaluate(sh, q, nrm / np.linalg.norm(nrm, axis=1, keepdims=True))
    np.testing.assert_allclose(E, 2.0 * np.pi, rtol=1e-9)


def _room_and_box():
    from scene_builders import box, make_mesh, scene_from_meshes

    rp, rt = box((0, 0, 0), (4, 4, 4))
    bp, bt = box((1, 1, 1), (2, 2, 2))
    scene = scene_from_meshes([make_mesh("/Room", rp, rt[:, ::-1].copy()), make_mesh("/Box", bp, bt)])
    from uberbake.raytrace import RayTracer

    return RayTracer(scene.tri_vertices)


def _furnace_probe_check(points):
    """push_out_of_geometry then gather in a furnace (front faces radiance 1): every kept probe sees E = pi
    for every normal, within 5 sigma of the (unstratified) L1 estimator at 1024 rays (18%)."""
    from uberbake.encode.sh import eval_irradiance
    from uberbake.probes.global_grid import gather_probes, push_out_of_geometry

    tr = _room_and_box()
    pos, keep, _ = push_out_of_geometry(tr, points, np.random.default_rng(1), margin=0.05)

    def radiance(h, d):
        front = h.hit & (np.einsum("ij,ij->i", d, h.ng.astype(float)) < 0)
        return np.repeat(front[:, None].astype(float), 3, 1)

    sh = gather_probes(tr, pos[keep], 1024, np.random.default_rng(2), radiance)
    assert np.isfinite(sh).all()
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    E = eval_irradiance(np.repeat(sh, 6, 0), np.tile(dirs, (len(sh), 1)))[:, 0].reshape(-1, 6) / np.pi
    sigma = (2 / 3) * np.sqrt(4 * np.pi / 1024) * 0.488603
    bad = np.abs(E - 1).max(1) > 5 * sigma
    assert keep.mean() > 0.5
    assert not bad.any(), np.c_[points[keep][bad], pos[keep][bad], E[bad]]


def test_probes_exactly_on_faces_see_the_room():
    """Probes exactly on the faces of a closed emitting room and of a solid box inside it, and on the
    box's edges and corners, see the furnace (E = pi) after push_out_of_geometry."""
    room_faces = np.array([[2, 2, 0], [2, 2, 4], [0, 2, 2], [4, 3, 1], [2, 0, 3], [1, 4, 2]], float)
    c = np.array(list(itertools.product([1.0, 2.0], repeat=3)))
    box_pts = np.concatenate([[[1.5, 1.5, 1], [2, 1.5, 1.5], [1.5, 2, 1.5]], c, (c[:1] + c[1:4]) / 2])
    _furnace_probe_check(np.concatenate([room_faces, box_pts]))


def test_probes_exactly_on_room_edges_and_corners_see_the_room():
    """Probes exactly on the 12 edges and 8 corners of a closed emitting room see the furnace after
    push_out_of_geometry (or are dropped)."""
    corners = np.array(list(itertools.product([0.0, 4.0], repeat=3)))
    edges = np.array([(a + b) / 2 for a, b in itertools.combinations(corners, 2) if np.sum(a != b) == 1])
    _furnace_probe_check(np.concatenate([corners, edges]))


# ======================================================================= light sets
@pytest.fixture(scope="module")
def sets_bake(tmp_path_factory):
    d = tmp_path_factory.mktemp("ext_sets")
    path = bs.room_with_sets(d)
    from pxr import Usd

    st = Usd.Stage.Open(path)
    authoring.define_light_set(st, "/World/Sets/Empty", [])
    shapes.add_light(st, "/World/Lights/Dark", "sphere", radius=0.1, intensity=0.0, translate=(1, 1, 1))
    authoring.define_light_set(st, "/World/Sets/Dark", ["/World/Lights/Dark"])
    st.Save()
    out = str(d / "bake.usda")
    rep = bake_stage(path, out, settings=_settings(texels_per_metre=3.0, gather_samples=64, light_samples=16))
    return out, rep


def _room_pts(n=200):
    rng = np.random.default_rng(5)
    p = np.c_[rng.uniform(-2.8, 2.8, n), np.zeros(n), rng.uniform(-2.8, 2.8, n)]
    keep = ~((np.abs(p[:, 0]) < 0.6) & (np.abs(p[:, 2]) < 0.6))
    return p[keep], np.tile(UP, (keep.sum(), 1))


def test_set_weights_linear_over_twelve_decades(sets_bake):
    """E(w) = E(0) + w (E(1) - E(0)) for one set's weight w in 1e-6 .. 1e6 (float32 storage: 1e-5
    relative of the total), and an RGB weight (1, 0, 0) moves only the red channel."""
    out, _ = sets_bake
    b = open_bake(out)
    p, n = _room_pts()
    off = {f"S{k}": np.zeros(3) for k in range(3)}
    E0 = b.sample(p, n, weights=off).irradiance
    E1 = b.sample(p, n, weights={**off, "S0": np.ones(3)}).irradiance
    dE = E1 - E0
    assert dE.sum() > 0.1 * E0.sum()                # S0 matters here
    for w in (1e-6, 1e-3, 1e3, 1e6):
        Ew = b.sample(p, n, weights={**off, "S0": np.full(3, w)}).irradiance
        assert np.isfinite(Ew).all() and (Ew >= E0 - 1e-5 * E0).all()
        np.testing.assert_allclose(Ew, E0 + w * dE, rtol=1e-4, atol=1e-5 * (E0 + w * E1).max())
    Er = b.sample(p, n, weights={**off, "S0": np.array([1.0, 0.0, 0.0])}).irradiance
    np.testing.assert_allclose(Er[:, 0], E1[:, 0], rtol=1e-5)
    np.testing.assert_allclose(Er[:, 1:], E0[:, 1:], rtol=1e-5)


def test_empty_and_dark_sets_store_nothing(sets_bake):
    """A set with no lights and a set whose light has intensity 0 store no receivers; weighting them
    by 1e6 changes nothing."""
    out, rep = sets_bake
    by = {c.path: c for c in rep.contributions}
    assert by["/World/Sets/Empty"].n_receivers == 0 and by["/World/Sets/Dark"].n_receivers == 0
    assert all(np.isfinite(c.sh).all() and np.isfinite(c.E).all() for c in rep.contributions)
    b = open_bake(out)
    p, n = _room_pts(100)
    a = b.sample(p, n).irradiance
    big = b.sample(p, n, weights={"Empty": np.full(3, 1e6), "Dark": np.full(3, 1e6)}).irradiance
    np.testing.assert_array_equal(a, big)


def test_no_dynamic_sets(tmp_path):
    """Sets that are all static (dynamic = False): no contributions, no weights to set, the base is the state."""
    out = str(tmp_path / "b.usda")
    rep = bake_stage(bs.room_with_sets(tmp_path, dynamic=False), out,
                     settings=_settings(texels_per_metre=2.0, gather_samples=32, light_samples=8))
    assert rep.contributions == []
    b = open_bake(out)
    p, n = _room_pts(50)
    np.testing.assert_array_equal(b.sample(p, n).irradiance, b.sample(p, n, base_only=True).irradiance)
    with pytest.raises(UberBakeError):
        b.sample(p, n, weights={"S0": np.ones(3)})


def _many_sets(tmp_path, n_sets):
    kw = dict(texels_per_metre=1.5, gather_samples=32, light_samples=16)
    dyn = str(tmp_path / "dyn.usda")
    rep = bake_stage(bs.room_with_many_sets(tmp_path, n_sets), dyn, settings=_settings(**kw))
    ref = str(tmp_path / "ref.usda")
    bake_stage(bs.room_with_many_sets(tmp_path, n_sets, dynamic=False), ref, settings=_settings(**kw))
    assert len(rep.contributions) == n_sets
    assert all(c.n_receivers > 0 and np.isfinite(c.sh).all() for c in rep.contributions)
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-5.8, 5.8, 300), np.zeros(300), rng.uniform(-5.8, 5.8, 300)]
    n = np.tile(UP, (300, 1))
    b = open_bake(dyn)
    got = b.sample(p, n).irradiance
    want = open_bake(ref).sample(p, n).irradiance
    rel = np.abs(got - want) / want
    # every set on at its default weight == the same lights baked static (independent streams per set)
    assert np.median(rel) < 0.01 and abs(got.sum() / want.sum() - 1) < 0.005, (np.median(rel), got.sum() / want.sum())
    off = {c.path: np.zeros(3) for c in rep.contributions}
    # base_only reads the stored (half-float) pages: 2^-11 relative rounding
    np.testing.assert_allclose(b.sample(p, n, weights=off).irradiance, b.sample(p, n, base_only=True).irradiance,
                               rtol=1e-3, atol=1e-7)


def test_many_sets_fast(tmp_path):
    """24 one-light sets: all stored, finite, sum at default weights == the static bake, all off == base."""
    _many_sets(tmp_path, 24)


@pytest.mark.slow
def test_paper_scale_132_sets(tmp_path):
    """132 one-light sets (the paper's largest level): same checks as the fast variant (~12 s)."""
    _many_sets(tmp_path, 132)
