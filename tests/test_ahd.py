"""AHD encoding: exactness along n, degenerate cases, optimality, interpolation."""
import numpy as np
import pytest

from uberbake.encode import ahd, sh


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_unit(rng, n):
    return unit(rng.normal(size=(n, 3)))


def tilt(n, angle, rng):
    """Unit vectors at `angle` (radians) from each n, random azimuth."""
    p = unit(np.cross(n, rng.normal(size=n.shape)))
    return np.cos(angle) * n + np.sin(angle) * p


def random_lighting(rng, n_texels, normals):
    """Radiance SH of a sky term plus 1-3 delta lights above each texel's horizon."""
    L = sh.sh_from_direction(normals, rng.random((n_texels, 3)) * 0.3)  # soft sky-ish lobe
    L[:, 0] += rng.random((n_texels, 3))                                 # ambient
    for _ in range(3):
        d = unit(normals + rng.normal(size=(n_texels, 3)) * 0.8)
        L += sh.sh_from_direction(d, rng.random((n_texels, 3)) * 5.0)
    return L


def test_round_trip_at_n_reproduces_sh_irradiance_exactly():
    rng = np.random.default_rng(10)
    n_t = 2000
    normals = random_unit(rng, n_t)
    L = random_lighting(rng, n_t, normals)
    L[:50] = rng.normal(size=(50, 4, 3))                 # arbitrary SH, incl. negative E
    enc = ahd.fit_ahd(L, normals)
    target = sh.irradiance_at(L, normals)
    np.testing.assert_allclose(enc.irradiance_n, target, rtol=1e-14, atol=1e-15)
    got = ahd.decode_ahd(enc, normals, normals)
    np.testing.assert_allclose(got, target, rtol=1e-12, atol=1e-14)
    assert np.all(enc.ambient >= 0) and np.all(ahd.highlight(enc, normals) >= 0)
    np.testing.assert_allclose(np.linalg.norm(enc.direction, axis=-1), 1, atol=1e-12)
    assert np.all(np.sum(enc.direction * normals, -1) >= ahd.MIN_COS - 1e-12)
    # L2 input: bands 0-1 are used
    L2 = np.concatenate([L, rng.normal(size=(n_t, 5, 3))], axis=1)
    enc2 = ahd.fit_ahd(L2, normals)
    np.testing.assert_array_equal(enc2.irradiance_n, enc.irradiance_n)


def test_pure_ambient_gives_zero_highlight():
    rng = np.random.default_rng(11)
    normals = random_unit(rng, 10)
    L = np.zeros((10, 4, 3))
    L[:, 0] = rng.random((10, 3)) * 2 * np.sqrt(np.pi)     # constant radiance
    enc = ahd.fit_ahd(L, normals)
    E = sh.irradiance_at(L, normals)
    np.testing.assert_allclose(enc.ambient, E, rtol=1e-12)
    np.testing.assert_allclose(ahd.highlight(enc, normals), 0, atol=1e-12)
    np.testing.assert_allclose(enc.direction, normals, atol=1e-12)
    # any perturbed normal sees the same irradiance
    np.testing.assert_allclose(ahd.decode_ahd(enc, tilt(normals, 0.7, rng), normals), E,
                               rtol=1e-12)


@pytest.mark.parametrize("light_deg", [0.0, 20.0, 45.0])
def test_single_delta_light_direction_and_nearby_normals(light_deg):
    rng = np.random.default_rng(12)
    n_t = 64
    normals = random_unit(rng, n_t)
    d_light = tilt(normals, np.radians(light_deg), rng)
    I = np.array([4.0, 2.0, 1.0])
    L = sh.sh_from_direction(d_light, I)
    enc = ahd.fit_ahd(L, normals)
    np.testing.assert_allclose(enc.direction, d_light, atol=1e-12)
    # Within 30 degrees of n the fitted model stays within 0.1 I of the L1 SH
    # irradiance (measured worst case 0.0428 I at 40-45 degrees; 0 at 0 deg,
    # where A = I/4, H = I/2 reproduce the SH exactly).
    for tilt_deg, tol in [(10.0, 0.03), (30.0, 0.1)]:
        n_p = tilt(normals, np.radians(tilt_deg), rng)
        err = ahd.decode_ahd(enc, n_p, normals) - sh.irradiance_at(L, n_p)
        assert np.max(np.abs(err) / I) <= tol, (tilt_deg, np.max(np.abs(err) / I))
    if light_deg == 0.0:
        np.testing.assert_allclose(enc.ambient, np.broadcast_to(I / 4, (n_t, 3)), rtol=1e-12)
        np.testing.assert_allclose(ahd.highlight(enc, normals),
                                   np.broadcast_to(I / 2, (n_t, 3)), rtol=1e-12)


def test_fit_is_the_constrained_least_squares_optimum_over_the_hemisphere():
    # Brute force: dense quadrature over z > 0 (n = +z), grid search on H.
    rng = np.random.default_rng(13)
    z, wz = np.polynomial.legendre.leggauss(200)
    z, wz = 0.5 * (z + 1), 0.5 * wz                       # [0, 1]
    phi = (np.arange(400) + 0.5) * 2 * np.pi / 400
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz**2)
    w_dirs = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    w_q = (wz[:, None] * np.full(400, 2 * np.pi / 400)).reshape(-1)
    n = np.array([0.0, 0.0, 1.0])
    for trial in range(6):
        L = random_lighting(rng, 1, n[None])[0][:, :1]    # one channel
        enc = ahd.fit_ahd(L[None], n[None])
        d = enc.direction[0]
        k = max(d @ n, ahd.MIN_COS)
        e_n = enc.irradiance_n[0, 0]
        target = sh.eval_irradiance(L, w_dirs)[:, 0]
        c = np.maximum(w_dirs @ d, 0)
        # cost(h) = sum w (r + h g)^2 is quadratic: numeric minimiser, then clip
        r_ = e_n - target
        g = c - k
        h_best = np.clip(-np.sum(w_q * r_ * g) / np.sum(w_q * g * g), 0, e_n / k)
        h_fit = ahd.highlight(enc, n[None])[0, 0]
        assert abs(h_fit - h_best) <= 1e-3 * e_n, (trial, h_fit, h_best, e_n)


def test_direction_perpendicular_to_n_is_finite_and_keeps_E_n():
    n = np.array([[0.0, 0.0, 1.0]] * 3)
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -0.6, -0.8]])   # on and below the horizon
    L = sh.sh_from_direction(d, np.array([2.0, 1.0, 0.5]))
    enc = ahd.fit_ahd(L, n)
    for arr in (enc.ambient, enc.irradiance_n, enc.direction):
        assert np.all(np.isfinite(arr))
    np.testing.assert_allclose(enc.irradiance_n, sh.irradiance_at(L, n), atol=1e-15)
    np.testing.assert_allclose(ahd.decode_ahd(enc, n, n), sh.irradiance_at(L, n), rtol=1e-12)
    np.testing.assert_allclose(enc.direction @ [0, 0, 1], ahd.MIN_COS * ahd.BEND_MARGIN,
                               atol=1e-12)
    # horizon light bends towards n keeping its azimuth
    assert enc.direction[0, 0] > 0.99 and enc.direction[1, 1] > 0.99
    assert enc.direction[2, 1] < -0.99
    # perturbed normals towards the light see more light than along n
    n_p = unit([[0.5, 0, 1.0]])
    assert np.all(ahd.decode_ahd(ahd.AHD(enc.ambient[:1], enc.irradiance_n[:1],
                                         enc.direction[:1]), n_p, n[:1])
                  > enc.irradiance_n[0])


def test_zero_light_gives_zeros_and_no_nan():
    n = random_unit(np.random.default_rng(14), 5)
    enc = ahd.fit_ahd(np.zeros((5, 4, 3)), n)
    np.testing.assert_array_equal(enc.ambient, 0)
    np.testing.assert_array_equal(enc.irradiance_n, 0)
    np.testing.assert_allclose(enc.direction, n, atol=1e-15)   # d defaults to n
    out = ahd.decode_ahd(enc, tilt(n, 0.5, np.random.default_rng(0)), n)
    np.testing.assert_array_equal(out, 0)
    # an interpolated (shortened, even zero) direction still decodes
    zero_d = ahd.AHD(enc.ambient, enc.irradiance_n, np.zeros_like(n))
    assert np.all(np.isfinite(ahd.decode_ahd(zero_d, n, n)))


def test_hdr_beyond_half_range_in_float32():
    rng = np.random.default_rng(15)
    n_t = 500
    normals = random_unit(rng, n_t).astype(np.float32)
    L = (random_lighting(rng, n_t, normals) * 1e6).astype(np.float32)
    enc = ahd.fit_ahd(L, normals)
    assert enc.ambient.dtype == np.float32 and enc.direction.dtype == np.float32
    target = sh.irradiance_at(L, normals)
    assert target.max() > 65504 * 10
    got = ahd.decode_ahd(enc, normals, normals)
    np.testing.assert_allclose(got, target, rtol=2e-5, atol=1e-7 * target.max())
    assert np.all(np.isfinite(got))


def test_tangent_space_matches_world_space():
    rng = np.random.default_rng(16)
    n_t = 100
    normals = random_unit(rng, n_t)
    tangents = rng.normal(size=(n_t, 3))
    bitangents = rng.normal(size=(n_t, 3))
    L = random_lighting(rng, n_t, normals)
    enc_w = ahd.fit_ahd(L, normals)
    enc_t = ahd.fit_ahd(L, normals, tangents=tangents, bitangents=bitangents)
    assert enc_t.frame == "tangent" and enc_w.frame == "world"
    t, b, nn = ahd.tangent_frame(normals, tangents, bitangents)
    n_p = tilt(normals, 0.4, rng)
    n_p_ts = np.stack([np.sum(n_p * t, -1), np.sum(n_p * b, -1), np.sum(n_p * nn, -1)], -1)
    np.testing.assert_allclose(ahd.decode_ahd(enc_t, n_p_ts),
                               ahd.decode_ahd(enc_w, n_p, normals), rtol=1e-10, atol=1e-12)
    assert np.all(enc_t.direction[:, 2] >= ahd.MIN_COS - 1e-12)


def bilerp(q, u, v):
    """q: (4, ...) texels (00, 10, 01, 11); u, v in [0, 1]."""
    return ((1 - u) * (1 - v) * q[0] + u * (1 - v) * q[1]
            + (1 - u) * v * q[2] + u * v * q[3])


def test_interpolation_property_at_a_shadow_edge():
    """Filtering (A, E_n, d) filters irradiance along n; filtering (A, H, d) does not."""
    rng = np.random.default_rng(17)
    n_quads = 300
    worst_naive = []
    for _ in range(n_quads):
        n = random_unit(rng, 1)
        normals = np.repeat(n, 4, axis=0)                  # flat surface: shared n
        sun = tilt(n, np.radians(rng.uniform(30, 80)), rng)[0]
        L = np.zeros((4, 4, 3))
        L[:, 0] = rng.random((4, 3)) * 0.2 + 0.05          # dim sky everywhere
        lit = rng.random(4) < 0.6
        lit[0], lit[1] = True, False                       # a shadow edge in every quad
        L[lit] += sh.sh_from_direction(sun, rng.uniform(5, 20) * np.ones(3))
        enc = ahd.fit_ahd(L, normals)
        E_tex = sh.irradiance_at(L, normals)               # (4, 3)
        u, v = rng.random(2)
        interp = ahd.AHD(bilerp(enc.ambient, u, v), bilerp(enc.irradiance_n, u, v),
                         bilerp(enc.direction, u, v))
        expected = bilerp(E_tex, u, v)
        got = ahd.decode_ahd(interp, n[0], n[0])
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-14)
        # naive: filter A, H, d then evaluate
        H = ahd.highlight(enc, normals)
        d_i = unit(bilerp(enc.direction, u, v))
        naive = bilerp(enc.ambient, u, v) + bilerp(H, u, v) * max(float(d_i @ n[0]), 0.0)
        worst_naive.append(np.max(np.abs(naive - expected) / expected))
    # The naive scheme is badly off at shadow edges (seeded run: median 24%,
    # worst 128% relative error) while the stored-E_n scheme is exact.
    assert np.median(worst_naive) > 0.1, np.median(worst_naive)
    assert np.max(worst_naive) > 0.5, np.max(worst_naive)


def test_channels_round_trip_and_validation():
    rng = np.random.default_rng(18)
    normals = random_unit(rng, 12).reshape(3, 4, 3)
    L = random_lighting(rng, 12, normals.reshape(-1, 3)).reshape(3, 4, 4, 3)
    enc = ahd.fit_ahd(L, normals)
    ch = ahd.ahd_to_channels(enc)
    assert tuple(ch) == ahd.AHD_CHANNELS
    back = ahd.ahd_from_channels(ch, frame="world")
    np.testing.assert_array_equal(back.direction, enc.direction)
    np.testing.assert_array_equal(back.irradiance_n, enc.irradiance_n)
    with pytest.raises(ValueError):
        ahd.fit_ahd(np.zeros((2, 3, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError):
        ahd.fit_ahd(np.zeros((2, 4, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        ahd.decode_ahd(enc, normals)                        # world space needs n
