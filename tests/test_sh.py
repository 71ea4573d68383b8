"""Spherical harmonics: closed forms, exact-quadrature round trips, conventions."""
import numpy as np
import pytest

from uberbake.encode import sh


def gauss_sphere(n_z=8, n_phi=16):
    """Product quadrature (Gauss-Legendre in z, uniform in phi): exact for
    polynomials of degree < min(2 n_z, n_phi) on the sphere.
    Returns dirs (k, 3), weights (k,) summing to 4 pi."""
    z, wz = np.polynomial.legendre.leggauss(n_z)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz**2)
    dirs = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    w = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).reshape(-1)
    return dirs, w


def fibonacci_sphere(k):
    i = np.arange(k) + 0.5
    z = 1 - 2 * i / k
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_constants_match_the_brief():
    assert sh.Y00 == pytest.approx(0.282095, abs=1e-6)
    assert sh.Y1 == pytest.approx(0.488603, abs=1e-6)
    assert sh.Y2_XY == pytest.approx(1.092548, abs=1e-6)
    assert sh.Y20 == pytest.approx(0.315392, abs=1e-6)
    assert sh.Y22 == pytest.approx(0.546274, abs=1e-6)


def test_sign_convention_and_order():
    b = sh.sh_basis(np.eye(3), order=1)       # rows: +x, +y, +z
    # +x lobe -> Y11 (index 3) > 0; +y -> Y1-1 (index 1); +z -> Y10 (index 2)
    assert b[0, 3] > 0.48 and abs(b[0, 1]) < 1e-15 and abs(b[0, 2]) < 1e-15
    assert b[1, 1] > 0.48 and abs(b[1, 2]) < 1e-15 and abs(b[1, 3]) < 1e-15
    assert b[2, 2] > 0.48 and abs(b[2, 1]) < 1e-15 and abs(b[2, 3]) < 1e-15
    d = np.array([[1, 1, 1]]) / np.sqrt(3)
    b2 = sh.sh_basis(d, order=2)[0]
    assert np.all(b2[[4, 5, 7]] > 0)           # xy, yz, xz all positive
    assert b2[6] == pytest.approx(0.0, abs=1e-12) and b2[8] == pytest.approx(0.0, abs=1e-12)
    # a delta light from +x projects to a positive Y11 coefficient
    c = sh.sh_from_direction(np.array([1.0, 0, 0]), [1.0, 2.0, 3.0])
    assert c.shape == (4, 3) and np.all(c[3] > 0)


@pytest.mark.parametrize("order", [1, 2])
def test_basis_orthonormal_under_exact_quadrature(order):
    dirs, w = gauss_sphere()
    b = sh.sh_basis(dirs, order)
    gram = np.einsum("ki,kj,k->ij", b, b, w)
    np.testing.assert_allclose(gram, np.eye(sh.n_coeffs(order)), atol=1e-13)


def test_constant_radiance_gives_pi_L_for_every_normal():
    rng = np.random.default_rng(1)
    L = np.array([0.5, 1.0, 2.0])
    dirs, w = gauss_sphere()
    values = np.broadcast_to(L, (len(dirs), 3))
    coeffs = sh.project_samples(dirs, values, w, order=2)
    assert coeffs.shape == (9, 3)
    np.testing.assert_allclose(coeffs[0], L * 2 * np.sqrt(np.pi), rtol=1e-13)
    np.testing.assert_allclose(coeffs[1:], 0, atol=1e-13)
    normals = random_unit(rng, 50)
    E = sh.eval_irradiance(coeffs, normals)
    np.testing.assert_allclose(E, np.broadcast_to(np.pi * L, (50, 3)), rtol=1e-12)


@pytest.mark.parametrize("order", [1, 2])
def test_project_then_eval_round_trip_band_limited(order):
    rng = np.random.default_rng(2)
    nc = sh.n_coeffs(order)
    true = rng.normal(size=(5, nc, 3))           # 5 receivers
    dirs, w = gauss_sphere()
    values = sh.eval_sh(true[:, None], dirs[None])      # (5, k, 3)
    got = sh.project_samples(dirs, values, w, order=order)
    np.testing.assert_allclose(got, true, atol=1e-12)
    # Fibonacci lattice: not exact, error shrinks with the point count
    fib = fibonacci_sphere(20000)
    got_f = sh.project_samples(fib, sh.eval_sh(true[:, None], fib[None]),
                               np.full(len(fib), 4 * np.pi / len(fib)), order=order)
    np.testing.assert_allclose(got_f, true, atol=2e-3)


def test_project_samples_per_receiver_directions_and_weights():
    rng = np.random.default_rng(3)
    dirs = random_unit(rng, 2 * 7).reshape(2, 7, 3)
    values = rng.random((2, 7, 3))
    w = rng.random((2, 7))
    got = sh.project_samples(dirs, values, w)
    brute = np.einsum("rk,rkj,rkc->rjc", w, sh.sh_basis(dirs), values)
    np.testing.assert_allclose(got, brute, rtol=1e-13)


@pytest.mark.parametrize("order", [1, 2])
def test_delta_light_irradiance_closed_form(order):
    rng = np.random.default_rng(4)
    d = random_unit(rng, 1)[0]
    intensity = np.array([3.0, 2.0, 1.0])
    coeffs = sh.sh_from_direction(d, intensity, order)
    normals = random_unit(rng, 200)
    c = normals @ d
    # Addition theorem: sum_m Y_lm(d) Y_lm(n) = (2l+1)/(4 pi) P_l(cos)
    expected = 0.25 + 0.5 * c
    if order == 2:
        expected = expected + (np.pi / 4) * (5 / (4 * np.pi)) * 0.5 * (3 * c**2 - 1)
    E = sh.eval_irradiance(coeffs, normals)
    np.testing.assert_allclose(E, expected[:, None] * intensity, rtol=1e-12, atol=1e-12)
    # clamped version never negative; the L1 expansion is negative behind the light
    Ec = sh.irradiance_at(coeffs, normals)
    assert np.all(Ec >= 0)
    assert np.any(E < 0) and np.all(Ec[E >= 0] == E[E >= 0])


def test_hemisphere_sky_monte_carlo_within_sampling_error():
    # Uniform sky L over z > 0: the L1 irradiance at n = +z equals the exact pi L.
    rng = np.random.default_rng(5)
    k = 4096
    dirs = random_unit(rng, k)
    L = 1.7
    values = np.where(dirs[:, 2:3] > 0, L, 0.0) * np.ones(3)
    coeffs = sh.project_samples(dirs, values, np.full(k, 4 * np.pi / k))
    E = sh.eval_irradiance(coeffs, np.array([0.0, 0, 1]))
    # per-sample estimator of E(z): 4 pi L(w) (1/4 + w_z/2); its std / sqrt(k)
    per = 4 * np.pi * values[:, 0] * (0.25 + 0.5 * dirs[:, 2])
    sigma = per.std() / np.sqrt(k)
    assert abs(E[0] - np.pi * L) < 5 * sigma, (E[0], np.pi * L, sigma)


def test_irradiance_sh_band_factors_and_validation():
    c = np.ones((9, 1))
    e = sh.irradiance_sh(c)[:, 0]
    np.testing.assert_allclose(e, [np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)
    with pytest.raises(ValueError):
        sh.irradiance_sh(np.ones((5, 3)))
    with pytest.raises(ValueError):
        sh.sh_basis(np.ones((3, 2)))


def test_sh_channels_round_trip():
    rng = np.random.default_rng(6)
    img = rng.normal(size=(4, 5, 4, 3))
    ch = sh.sh_to_channels(img)
    assert list(ch) == list(sh.sh_channel_names(1)) and len(ch) == 12
    np.testing.assert_array_equal(sh.sh_from_channels(ch), img)
