"""Samplers with their pdfs (and inverses where they exist).

Conventions
-----------
* ``u`` arguments are canonical uniforms in [0, 1): shape (..., 2) float64.
* Local directions are expressed in a frame whose +Z is the axis (the surface
  normal for hemispheres, the cone axis for cones); ``to_world`` rotates them.
* Every sampler returns ``(samples, pdf)``; pdfs of directions are with respect
  to solid angle, pdfs of points with respect to area, all float64.
* Stratification: ``stratified_2d`` gives one jittered sample per cell of a
  near-square grid (or a Latin hypercube when ``k`` factors badly), per row.
* Random numbers come only from the ``rng: np.random.Generator`` argument.

Nothing here traces rays: these are the ground-floor maths helpers used by
``bake.direct`` (light sampling), the transport (gather rays) and the probes.
"""
from __future__ import annotations

import numpy as np

INV_PI = 1.0 / np.pi
INV_2PI = 0.5 / np.pi
INV_4PI = 0.25 / np.pi
# Largest float64 below 1: keeps u in [0, 1) after jittering.
ONE_MINUS_EPS = float(np.nextafter(1.0, 0.0))


# -- frames ---------------------------------------------------------------------
def frame_from_normal(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent frame around unit vectors (Duff et al. 2017, branchless).

    n : (..., 3) float unit normals.
    Returns (t, b), each (..., 3) float64, with (t, b, n) right-handed
    (t x b = n) and continuous except across n.z = 0 where the sign flips.
    """
    n = np.asarray(n, dtype=np.float64)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = np.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b_ = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b_, -sign * x], axis=-1)
    b = np.stack([b_, sign + y * y * a, -y], axis=-1)
    return t, b


def to_world(local: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Rotate local directions (..., 3) (+Z = axis) into the frame of unit axes n.

    ``n`` broadcasts against ``local`` (e.g. n (m, 1, 3) with local (m, k, 3)).
    """
    local = np.asarray(local, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    t, b = frame_from_normal(n)
    return local[..., 0:1] * t + local[..., 1:2] * b + local[..., 2:3] * n


def to_local(w: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_world`: world directions (..., 3) into the frame of n."""
    w = np.asarray(w, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    t, b = frame_from_normal(n)
    return np.stack([(w * t).sum(-1), (w * b).sum(-1), (w * n).sum(-1)], axis=-1)


# -- stratified uniforms -----------------------------------------------------------
def _grid_shape(k: int) -> tuple[int, int] | None:
    a = int(np.floor(np.sqrt(k)))
    while a > 1 and k % a:
        a -= 1
    b = k // a
    if a * b != k or b > 4 * a:
        return None
    return a, b


def stratified_2d(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """(n, k, 2) float64 jittered uniforms: k stratified samples for each of n rows.

    k = a*b with a near-square factorisation: one jittered point per cell of an
    a x b grid. Otherwise a Latin hypercube (each axis stratified into k bins,
    independently permuted per row). Samples of a row are in no particular order.
    """
    n, k = int(n), int(k)
    if n == 0 or k == 0:
        return np.zeros((n, k, 2), np.float64)
    shape = _grid_shape(k)
    jitter = rng.random((n, k, 2))
    if shape is not None:
        a, b = shape
        ix = np.repeat(np.arange(a), b)
        iy = np.tile(np.arange(b), a)
        u = np.empty((n, k, 2), np.float64)
        u[..., 0] = (ix[None, :] + jitter[..., 0]) / a
        u[..., 1] = (iy[None, :] + jitter[..., 1]) / b
    else:
        p0 = np.argsort(rng.random((n, k)), axis=1)
        p1 = np.argsort(rng.random((n, k)), axis=1)
        u = np.empty((n, k, 2), np.float64)
        u[..., 0] = (p0 + jitter[..., 0]) / k
        u[..., 1] = (p1 + jitter[..., 1]) / k
    return np.minimum(u, ONE_MINUS_EPS)


# -- hemisphere / sphere / cone -------------------------------------------------------
def cosine_hemisphere(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-weighted hemisphere around +Z (polar mapping, invertible).

    u : (..., 2) float uniforms. Returns dirs_local (..., 3) float64, pdf (...,) = cos/pi.
    """
    u = np.asarray(u, dtype=np.float64)
    r = np.sqrt(u[..., 0])
    phi = 2.0 * np.pi * u[..., 1]
    z = np.sqrt(np.maximum(0.0, 1.0 - u[..., 0]))
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    return d, z * INV_PI


def cosine_hemisphere_pdf(cos_theta: np.ndarray) -> np.ndarray:
    """pdf of :func:`cosine_hemisphere` (0 below the horizon)."""
    return np.maximum(np.asarray(cos_theta, dtype=np.float64), 0.0) * INV_PI


def _phi_u(d: np.ndarray) -> np.ndarray:
    phi = np.arctan2(d[..., 1], d[..., 0])
    return np.mod(phi * INV_2PI, 1.0)


def cosine_hemisphere_inverse(d: np.ndarray) -> np.ndarray:
    """(..., 2) uniforms that :func:`cosine_hemisphere` maps to local dirs d (..., 3)."""
    d = np.asarray(d, dtype=np.float64)
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2
    return np.stack([np.clip(r2, 0.0, 1.0), _phi_u(d)], axis=-1)


def uniform_hemisphere(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform hemisphere around +Z. Returns dirs_local (..., 3), pdf (...,) = 1/(2 pi)."""
    u = np.asarray(u, dtype=np.float64)
    z = u[..., 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[..., 1]
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    return d, np.full(z.shape, INV_2PI)


def uniform_hemisphere_inverse(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return np.stack([np.clip(d[..., 2], 0.0, 1.0), _phi_u(d)], axis=-1)


def uniform_sphere(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform sphere. Returns dirs (..., 3), pdf (...,) = 1/(4 pi)."""
    u = np.asarray(u, dtype=np.float64)
    z = 1.0 - 2.0 * u[..., 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[..., 1]
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    return d, np.full(z.shape, INV_4PI)


def uniform_sphere_inverse(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return np.stack([np.clip(0.5 * (1.0 - d[..., 2]), 0.0, 1.0), _phi_u(d)], axis=-1)


def uniform_cone(u: np.ndarray, cos_max, *, one_minus_cos_max=None) -> tuple[np.ndarray, np.ndarray]:
    """Uniform directions in the cone of half-angle acos(cos_max) around +Z.

    u : (..., 2) uniforms; cos_max : float or array broadcasting to u[..., 0].
    one_minus_cos_max : optional precise 1 - cos_max (use sin^2/(1+cos) for tiny
        cones: 1 - cos loses all digits below ~1e-8 rad^2).
    Returns dirs_local (..., 3), pdf (...,) = 1 / (2 pi (1 - cos_max)). A
    degenerate cone (1 - cos_max <= 0) returns +Z with pdf = inf: it is a delta
    and the caller must treat it as one.
    """
    u = np.asarray(u, dtype=np.float64)
    if one_minus_cos_max is None:
        omc = 1.0 - np.asarray(cos_max, dtype=np.float64)
    else:
        omc = np.asarray(one_minus_cos_max, dtype=np.float64)
    omc = np.broadcast_to(np.clip(omc, 0.0, 2.0), u.shape[:-1])
    t = u[..., 0] * omc                      # 1 - z
    z = 1.0 - t
    r = np.sqrt(np.maximum(0.0, t * (2.0 - t)))
    phi = 2.0 * np.pi * u[..., 1]
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    with np.errstate(divide="ignore"):
        pdf = np.where(omc > 0.0, INV_2PI / np.where(omc > 0.0, omc, 1.0), np.inf)
    return d, pdf


def uniform_cone_pdf(cos_theta, cos_max, *, one_minus_cos_max=None) -> np.ndarray:
    """pdf of :func:`uniform_cone` at local cos_theta (0 outside the cone)."""
    cos_theta = np.asarray(cos_theta, dtype=np.float64)
    omc = (1.0 - np.asarray(cos_max, dtype=np.float64)) if one_minus_cos_max is None \
        else np.asarray(one_minus_cos_max, dtype=np.float64)
    cos_max = 1.0 - omc
    inside = (cos_theta >= cos_max) & (omc > 0)
    return np.where(inside, INV_2PI / np.where(omc > 0, omc, 1.0), 0.0)


def uniform_cone_inverse(d: np.ndarray, cos_max, *, one_minus_cos_max=None) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    omc = (1.0 - np.asarray(cos_max, dtype=np.float64)) if one_minus_cos_max is None \
        else np.asarray(one_minus_cos_max, dtype=np.float64)
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2
    # 1 - z computed from r^2 keeps precision for tiny cones: 1 - z = r^2 / (1 + z)
    opz = 1.0 + d[..., 2]
    t = np.where(opz > 1e-12, r2 / np.where(opz > 1e-12, opz, 1.0), 2.0)
    u0 = np.where(omc > 0, t / np.where(omc > 0, omc, 1.0), 0.0)
    return np.stack([np.clip(u0, 0.0, 1.0), _phi_u(d)], axis=-1)


# -- the defensive mixture the transport uses -----------------------------------------
def mixture_pdf(cos_theta, cosine_fraction: float = 0.75) -> np.ndarray:
    """pdf of :func:`gather_directions`: f cos/pi + (1-f)/(2 pi) (0 below the horizon)."""
    c = np.asarray(cos_theta, dtype=np.float64)
    f = float(cosine_fraction)
    return np.where(c > 0.0, f * c * INV_PI + (1.0 - f) * INV_2PI, 0.0)


def mixture_hemisphere(u: np.ndarray, cosine_fraction: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    """One-sample mixture of cosine and uniform hemisphere sampling around +Z.

    u[..., 0] < f picks the cosine lobe (u0 rescaled to [0, 1) so stratification
    survives), otherwise the uniform lobe. Returns dirs_local (..., 3) and the
    mixture pdf (...,) = f cos/pi + (1-f)/(2 pi), which is >= (1-f)/(2 pi) > 0
    so that any bounded integrand over pdf stays bounded.
    """
    u = np.asarray(u, dtype=np.float64)
    f = float(np.clip(cosine_fraction, 0.0, 1.0))
    u0 = u[..., 0]
    pick_cos = u0 < f
    ua = np.where(pick_cos, u0 / max(f, 1e-300), (u0 - f) / max(1.0 - f, 1e-300))
    uu = np.stack([np.minimum(ua, ONE_MINUS_EPS), u[..., 1]], axis=-1)
    dc, _ = cosine_hemisphere(uu)
    du, _ = uniform_hemisphere(uu)
    d = np.where(pick_cos[..., None], dc, du)
    return d, mixture_pdf(d[..., 2], f)


def gather_directions(normals: np.ndarray, k: int, rng: np.random.Generator, *,
                      cosine_fraction: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    """Stratified gather directions around each normal (the transport's sampler).

    normals : (n, 3) float unit normals; k : rays per receiver.
    Returns dirs (n, k, 3) float64 unit world directions and pdf (n, k) float64
    w.r.t. solid angle, pdf = f cos/pi + (1-f)/(2 pi) with f = cosine_fraction.
    The uniform part keeps SH projection weights Y/pdf bounded at grazing angles
    (pure cosine sampling gives Y00/pdf ~ 1/cos, of infinite variance).
    """
    normals = np.asarray(normals, dtype=np.float64)
    n = normals.shape[0]
    u = stratified_2d(n, k, rng)
    d, pdf = mixture_hemisphere(u, cosine_fraction)
    return to_world(d, normals[:, None, :]), pdf


# -- shapes ------------------------------------------------------------------------
def concentric_disk(u: np.ndarray) -> np.ndarray:
    """Shirley-Chiu concentric map of u (..., 2) onto the unit disk: (..., 2) float64.

    Uniform with respect to area: pdf = 1/pi on the unit disk.
    """
    u = np.asarray(u, dtype=np.float64)
    a = 2.0 * u[..., 0] - 1.0
    b = 2.0 * u[..., 1] - 1.0
    first = np.abs(a) > np.abs(b)
    r = np.where(first, a, b)
    safe_a = np.where(a == 0.0, 1.0, a)
    safe_b = np.where(b == 0.0, 1.0, b)
    theta = np.where(first, (np.pi / 4.0) * (b / safe_a),
                     np.pi / 2.0 - (np.pi / 4.0) * (a / safe_b))
    theta = np.where((a == 0.0) & (b == 0.0), 0.0, theta)
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)


def concentric_disk_inverse(p: np.ndarray) -> np.ndarray:
    """Inverse of :func:`concentric_disk` for points p (..., 2) on the unit disk."""
    p = np.asarray(p, dtype=np.float64)
    x, y = p[..., 0], p[..., 1]
    rad = np.hypot(x, y)
    wide = np.abs(x) >= np.abs(y)
    sx = np.where(x >= 0.0, 1.0, -1.0)
    sy = np.where(y >= 0.0, 1.0, -1.0)
    safe_x = np.where(x == 0.0, 1.0, x)
    safe_y = np.where(y == 0.0, 1.0, y)
    a_w = sx * rad
    b_w = a_w * np.arctan(y / safe_x) / (np.pi / 4.0)
    b_n = sy * rad
    a_n = b_n * np.arctan(x / safe_y) / (np.pi / 4.0)
    a = np.where(wide, a_w, a_n)
    b = np.where(wide, b_w, b_n)
    return np.stack([np.clip(0.5 * (a + 1.0), 0.0, ONE_MINUS_EPS),
                     np.clip(0.5 * (b + 1.0), 0.0, ONE_MINUS_EPS)], axis=-1)


# -- piecewise-constant 2-D distribution (environment maps) ---------------------------
class Distribution2D:
    """Piecewise-constant density over [0,1)^2 from a non-negative (rows, cols) table.

    Row index is v (image y, top row first), column index is u (image x).
    ``sample(u) -> (uv (..., 2), pdf (...,))`` with pdf w.r.t. the unit square;
    ``pdf(uv)`` evaluates the same density. An all-zero table is treated as uniform.
    """

    def __init__(self, weights: np.ndarray):
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 2 or w.size == 0:
            raise ValueError("Distribution2D needs a non-empty 2-D table")
        w = np.where(np.isfinite(w) & (w > 0.0), w, 0.0)
        if not w.any():
            w = np.ones_like(w)
        self.rows, self.cols = w.shape
        row_sum = w.sum(axis=1)
        total = row_sum.sum()
        self._marg_cdf = np.concatenate([[0.0], np.cumsum(row_sum) / total])
        safe = np.where(row_sum > 0, row_sum, 1.0)
        cond = np.cumsum(w, axis=1) / safe[:, None]
        self._cond_cdf = np.concatenate([np.zeros((self.rows, 1)), cond], axis=1)
        self._flat_cdf = (self._cond_cdf + 2.0 * np.arange(self.rows)[:, None]).ravel()
        # density on the unit square: w * rows * cols / total
        self._density = w * (self.rows * self.cols / total)

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, dtype=np.float64)
        u0 = u[..., 0].ravel()
        u1 = u[..., 1].ravel()
        r = np.clip(np.searchsorted(self._marg_cdf, u1, side="right") - 1, 0, self.rows - 1)
        c0, c1 = self._marg_cdf[r], self._marg_cdf[r + 1]
        fv = np.where(c1 > c0, (u1 - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.5)
        # Conditional row CDFs laid end to end, row r shifted by 2r: one searchsorted.
        shifted = u0 + 2.0 * r
        k = np.searchsorted(self._flat_cdf, shifted, side="right") - 1
        c = np.clip(k - r * (self.cols + 1), 0, self.cols - 1)
        a0 = self._cond_cdf[r, c]
        a1 = self._cond_cdf[r, c + 1]
        fu = np.where(a1 > a0, (u0 - a0) / np.where(a1 > a0, a1 - a0, 1.0), 0.5)
        uv = np.stack([(c + np.clip(fu, 0, ONE_MINUS_EPS)) / self.cols,
                       (r + np.clip(fv, 0, ONE_MINUS_EPS)) / self.rows], axis=-1)
        pdf = self._density[r, c]
        return uv.reshape(u.shape), pdf.reshape(u.shape[:-1])

    def pdf(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        c = np.clip((uv[..., 0] * self.cols).astype(np.int64), 0, self.cols - 1)
        r = np.clip((uv[..., 1] * self.rows).astype(np.int64), 0, self.rows - 1)
        return self._density[r, c]
