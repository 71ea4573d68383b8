"""Samplers: round trips through the inverses, pdf normalisation, moments and
chi-square tests of samples against their pdfs (seeded, tolerances from N)."""
import numpy as np
import pytest
from scipy import stats

from uberbake import sampling as S

N = 200_000
CHI2_P = 1e-4    # seeded, so deterministic; a wrong pdf gives p ~ 0


def _u(n=N, seed=0):
    return np.random.default_rng(seed).random((n, 2))


def _chi2_dirs(d, pdf_fn, nz=16, nphi=16, zmin=-1.0):
    """Chi-square of directions d (n, 3) binned in (z, phi) against pdf_fn(d)."""
    n = d.shape[0]
    z_edges = np.linspace(zmin, 1.0, nz + 1)
    p_edges = np.linspace(-np.pi, np.pi, nphi + 1)
    obs, _, _ = np.histogram2d(d[:, 2], np.arctan2(d[:, 1], d[:, 0]), [z_edges, p_edges])
    # expected: midpoint quadrature of the pdf over each cell (d omega = dz dphi)
    q = 8
    zz = (np.arange(nz * q) + 0.5) / (nz * q) * (1.0 - zmin) + zmin
    pp = (np.arange(nphi * q) + 0.5) / (nphi * q) * 2 * np.pi - np.pi
    Z, P = np.meshgrid(zz, pp, indexing="ij")
    R = np.sqrt(np.maximum(0, 1 - Z * Z))
    dirs = np.stack([R * np.cos(P), R * np.sin(P), Z], -1)
    dens = pdf_fn(dirs) * ((1.0 - zmin) / (nz * q)) * (2 * np.pi / (nphi * q))
    exp = dens.reshape(nz, q, nphi, q).sum(axis=(1, 3)) * n
    keep = exp > 5
    chi2 = ((obs[keep] - exp[keep]) ** 2 / exp[keep]).sum()
    dof = keep.sum() - 1
    return stats.chi2.sf(chi2, dof), obs.sum() / n, exp.sum() / n


def test_frame_orthonormal_right_handed():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(1000, 3))
    n = np.concatenate([n, [[0, 0, 1], [0, 0, -1], [1e-9, 0, -1], [1, 0, 0]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t, b = S.frame_from_normal(n)
    for a in (t, b):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose((t * b).sum(1), 0, atol=1e-12)
    np.testing.assert_allclose((t * n).sum(1), 0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-12)
    w = S.to_world(np.array([0.3, -0.4, np.sqrt(0.75)]), n)
    np.testing.assert_allclose(S.to_local(w, n), np.tile([0.3, -0.4, np.sqrt(0.75)], (n.shape[0], 1)), atol=1e-12)


@pytest.mark.parametrize("name", ["cosine", "hemi", "sphere", "cone", "disk"])
def test_round_trip(name):
    u = _u(5000, 2)
    if name == "cosine":
        d, _ = S.cosine_hemisphere(u)
        back = S.cosine_hemisphere_inverse(d)
    elif name == "hemi":
        d, _ = S.uniform_hemisphere(u)
        back = S.uniform_hemisphere_inverse(d)
    elif name == "sphere":
        d, _ = S.uniform_sphere(u)
        back = S.uniform_sphere_inverse(d)
    elif name == "cone":
        d, _ = S.uniform_cone(u, np.cos(0.3))
        back = S.uniform_cone_inverse(d, np.cos(0.3))
    else:
        d = S.concentric_disk(u)
        assert (np.hypot(d[:, 0], d[:, 1]) <= 1 + 1e-12).all()
        back = S.concentric_disk_inverse(d)
    if name != "disk":
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-12)
    err = np.abs(back - u)
    err[:, 1] = np.minimum(err[:, 1], 1 - err[:, 1])   # phi wraps
    assert err.max() < 1e-9, f"worst u={u[err.max(1).argmax()]} -> {back[err.max(1).argmax()]}"


def test_tiny_cone_keeps_precision():
    a = 1e-6                                # radians: 1 - cos(a) = 5e-13
    omc = 2 * np.sin(a / 2) ** 2
    d, pdf = S.uniform_cone(_u(1000), np.cos(a), one_minus_cos_max=omc)
    ang = np.arctan2(np.hypot(d[:, 0], d[:, 1]), d[:, 2])
    assert ang.max() <= a * (1 + 1e-9) and ang.max() > 0.9 * a
    np.testing.assert_allclose(pdf * 2 * np.pi * omc, 1.0, rtol=1e-12)
    d0, p0 = S.uniform_cone(_u(3), 1.0)
    assert np.isinf(p0).all() and np.allclose(d0, [0, 0, 1])


@pytest.mark.parametrize("name,pdf_fn,sampler,zmin", [
    ("cosine", lambda d: S.cosine_hemisphere_pdf(d[..., 2]), S.cosine_hemisphere, 0.0),
    ("hemi", lambda d: np.full(d.shape[:-1], S.INV_2PI), S.uniform_hemisphere, 0.0),
    ("sphere", lambda d: np.full(d.shape[:-1], S.INV_4PI), S.uniform_sphere, -1.0),
    ("cone", lambda d: S.uniform_cone_pdf(d[..., 2], np.cos(1.0)), lambda u: S.uniform_cone(u, np.cos(1.0)), np.cos(1.0)),
    ("mixture", lambda d: S.mixture_pdf(d[..., 2], 0.75), S.mixture_hemisphere, 0.0),
])
def test_chi2_and_pdf_normalised(name, pdf_fn, sampler, zmin):
    d, pdf = sampler(_u(N, 3))
    np.testing.assert_allclose(pdf, pdf_fn(d), rtol=1e-12)
    p, obs_frac, exp_frac = _chi2_dirs(d, pdf_fn, zmin=zmin)
    assert abs(exp_frac - 1.0) < 2e-3, f"{name}: pdf integrates to {exp_frac}"
    assert p > CHI2_P, f"{name}: chi2 p={p}"


def test_cosine_moments():
    d, pdf = S.cosine_hemisphere(_u(N, 4))
    z = d[:, 2]
    # E[z] = 2/3, E[z^2] = 1/2 under cos/pi; 5 sigma from the sample variance
    for f, ref in ((z, 2 / 3), (z * z, 0.5)):
        assert abs(f.mean() - ref) < 5 * f.std() / np.sqrt(N)
    # estimator of int cos = pi is exact (zero variance) under cosine sampling
    np.testing.assert_allclose(z / pdf, np.pi, rtol=1e-9)


def test_gather_directions_mixture():
    rng = np.random.default_rng(5)
    nrm = rng.normal(size=(500, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    k, f = 64, 0.75
    d, pdf = S.gather_directions(nrm, k, rng, cosine_fraction=f)
    assert d.shape == (500, k, 3) and pdf.shape == (500, k)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-12)
    c = (d * nrm[:, None]).sum(-1)
    assert (c >= 0).all()
    np.testing.assert_allclose(pdf, f * c / np.pi + (1 - f) / (2 * np.pi), rtol=1e-12)
    # Y00/pdf bounded: at most Y00 * 2 pi / (1-f)
    assert (0.282095 / pdf).max() <= 0.282095 * 2 * np.pi / (1 - f) + 1e-9
    # unbiased: int cos = pi and int 1 = 2 pi over the hemisphere, 5 sigma
    for g, ref in ((c, np.pi), (np.ones_like(c), 2 * np.pi)):
        est = (g / pdf).mean(1)
        assert abs(est.mean() - ref) < 5 * est.std() / np.sqrt(est.size) + 1e-12
    # stratification beats independent sampling for the cosine integral
    iid, ipdf = S.mixture_hemisphere(rng.random((500, k, 2)), f)
    est_iid = (iid[..., 2] / ipdf).mean(1)
    assert (c / pdf).mean(1).std() < 0.7 * est_iid.std()


def test_stratified_2d_grid_and_latin():
    rng = np.random.default_rng(6)
    u = S.stratified_2d(10, 64, rng)
    cells = (u[..., 0] * 8).astype(int) * 8 + (u[..., 1] * 8).astype(int)
    assert all(len(set(r)) == 64 for r in cells)
    u = S.stratified_2d(10, 13, rng)              # prime: Latin hypercube
    for ax in (0, 1):
        bins = np.sort((u[..., ax] * 13).astype(int), axis=1)
        assert (bins == np.arange(13)).all()
    assert ((u >= 0) & (u < 1)).all()


def test_distribution2d_matches_table():
    rng = np.random.default_rng(7)
    w = rng.random((8, 16)) ** 3
    w[2] = 0.0
    w[:, 5] = 0.0
    dist = S.Distribution2D(w)
    uv, pdf = dist.sample(rng.random((N, 2)))
    np.testing.assert_allclose(pdf, dist.pdf(uv), rtol=1e-12)
    c = (uv[:, 0] * 16).astype(int)
    r = (uv[:, 1] * 8).astype(int)
    obs = np.bincount(r * 16 + c, minlength=128).reshape(8, 16)
    exp = w / w.sum() * N
    assert obs[w == 0].sum() == 0
    keep = exp > 5
    chi2 = ((obs[keep] - exp[keep]) ** 2 / exp[keep]).sum()
    assert stats.chi2.sf(chi2, keep.sum() - 1) > CHI2_P
    # density integrates to 1 over the unit square
    np.testing.assert_allclose(dist._density.mean(), 1.0, rtol=1e-12)
