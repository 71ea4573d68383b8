"""The error a bake reports: per-receiver standard errors from the spread of its own samples.

A texel's stored irradiance is ``E = direct + gather``, where ``direct`` is the
mean of each baked light's stratified light samples (``direct.direct_light``) and
``gather`` the mean over the texel's N stratified gather rays of
``cos/pdf * (reflected + emitted + sky radiance along the ray)``
(``transport.build_transport``). The two use independent random streams, so

    var(E_i) = var_direct_i + var_gather_i,   se_i = sqrt(var(E_i)).

**Stratification.** Both samplers put one jittered sample in each cell of an
a x b grid (``sampling.stratified_2d``). The plain sample variance
``s^2 / N`` then overestimates badly (measured 5-50x for the Cornell box's rect
light, 2.4-2.9x for its gather rays), because it counts the variation *between*
cells, which stratification removes. The estimator here uses the interaction
contrast of each 2 x 2 block of cells,

    c_b = x00 - x01 - x10 + x11,   E[c_b^2] = sum of the 4 cells' variances
                                              + (mixed second difference of their means)^2,

which cancels any locally linear trend across the block, so
``var(mean) ~ sum_b c_b^2 / (4 N n_blocks)`` (measured 1.0-1.3x the true variance,
slightly conservative). A grid with a single row uses pairs (+, -); a Latin
hypercube (N with no near-square factorisation) uses consecutive groups of 4, which
estimates the plain (conservative) variance. Each receiver's estimate has about
``N / 4`` degrees of freedom (4 at 16 samples): the per-texel figure is noisy at
low counts, the bake-wide RMS is not.

**Approximations (stated).**

* The gather rays' values use the bake's final ``L_out`` for every bounce: this is
  the variance of the last gather given the converged radiance. It ignores the
  noise carried in from the neighbours' own estimates (each ray reads 4 bilinear
  taps and a receiver averages N such rays, so that share is ~ rho^2 / N of theirs).
* Bias is not an error the samples can show: truncating the bounce series
  (reported separately as ``bounce_tail_estimate`` when the bounce energies are
  given), texel discretisation and light leaks are not included.
* Luminance: the gather part is exact (contrasts are linear, so they are formed on
  the luminance of each ray). The direct part only has per-channel variances, so
  its luminance variance is bounded by ``(sum_c a_c sigma_c)^2`` (Cauchy-Schwarz;
  exact when every light sample has the same colour, e.g. a single untextured light).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from uberbake.sampling import _grid_shape

# Rec. 709 luminance weights (the accuracy benchmark's quantity).
LUMA = np.array([0.2126, 0.7152, 0.0722])
# Relative errors divide by max(E, REL_FLOOR * median E) (as benchmarks/accuracy.py).
REL_FLOOR = 0.01
_GATHER_RAYS = 1 << 20   # rays per block when gathering per-ray values

__all__ = ["contrast_plan", "strata_contrasts", "strata_variance", "pool_variance", "gather_variance", "texel_variance",
           "estimate_texel_error", "bounce_tail", "LUMA", "REL_FLOOR"]


# -- stratified variance ------------------------------------------------------------------
@lru_cache(maxsize=64)
def contrast_plan(k: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The contrasts that estimate the variance of a mean of k stratified samples.

    Sample j of ``sampling.stratified_2d`` sits in cell (ix, iy) = (j // b, j % b) of
    its a x b grid. Returns ``idx`` (n_blocks, g) int64 sample indices, ``signs``
    (g,) float64 (g = 4: (+, -, -, +) over a 2 x 2 block of cells; g = 2: (+, -) over
    two neighbouring cells) and ``norm`` = g * k * n_blocks, so that
    ``var(mean) ~ sum_b c_b^2 / norm`` with ``c_b = sum_t signs[t] x[idx[b, t]]``.
    k < 2 gives no blocks (the variance is then unknown; see ``strata_variance``).
    """
    k = int(k)
    if k < 2:
        return np.zeros((0, 4), np.int64), np.array([1.0, -1.0, -1.0, 1.0]), 0.0
    shape = _grid_shape(k)
    if shape is None:                               # Latin hypercube: consecutive 4s (or 2s)
        g = 4 if k >= 4 else 2
        idx = np.arange(k // g * g, dtype=np.int64).reshape(-1, g)
    else:
        a, b = shape
        if a >= 2 and b >= 2:
            g = 4
            p, q = np.meshgrid(np.arange(a // 2), np.arange(b // 2), indexing="ij")
            j = (2 * p * b + 2 * q).ravel()
            idx = np.stack([j, j + 1, j + b, j + b + 1], axis=1).astype(np.int64)
        else:                                       # one row of cells: neighbouring pairs
            g = 2
            n = max(a, b)
            idx = np.arange(n // 2 * 2, dtype=np.int64).reshape(-1, 2)
    signs = np.array([1.0, -1.0, -1.0, 1.0]) if g == 4 else np.array([1.0, -1.0])
    return idx, signs, float(g * k * idx.shape[0])


def strata_contrasts(x: np.ndarray, k: int | None = None) -> np.ndarray:
    """Block contrasts of per-sample values: (m, n_blocks, c) in x's float dtype.

    x : (m, k, c) float per-sample values of m estimators in ``stratified_2d`` order.
    Contrasts are linear, so the contrasts of a sum of per-sample terms are the sum
    of their contrasts (``build_transport`` stores those of its dense terms). Computed
    with strided views (no gathers); ``contrast_plan`` gives the same blocks as indices.
    """
    x = np.asarray(x)
    m, k = x.shape[0], x.shape[1] if k is None else int(k)
    rest = x.shape[2:]
    if k < 2:
        return np.zeros((m, 0) + rest, x.dtype)
    shape = _grid_shape(k)
    if shape is not None and min(shape) >= 2:
        a, b = shape
        q = x.reshape((m, a, b) + rest)[:, :a // 2 * 2, :b // 2 * 2]
        q = q.reshape((m, a // 2, 2, b // 2, 2) + rest)
        d = q[:, :, 0] - q[:, :, 1]                                 # (m, a/2, b/2, 2, ...)
        return (d[:, :, :, 0] - d[:, :, :, 1]).reshape((m, -1) + rest)
    g = 2 if shape is not None or k < 4 else 4
    q = x[:, :k // g * g].reshape((m, k // g, g) + rest)
    if g == 2:
        return q[:, :, 0] - q[:, :, 1]
    return (q[:, :, 0] - q[:, :, 1]) - (q[:, :, 2] - q[:, :, 3])


def strata_variance(x: np.ndarray) -> np.ndarray:
    """(m, c) float64 estimated variance of the mean of each row's k stratified samples.

    x : (m, k, c) float per-sample values (``stratified_2d`` order). With k = 1 there
    is no spread to measure; x^2 is returned (a 100% standard error), never 0.
    """
    x = np.asarray(x, np.float64)
    if x.shape[1] < 2:
        return x[:, 0] ** 2
    _, _, norm = contrast_plan(x.shape[1])
    c = strata_contrasts(x)
    return (c * c).sum(axis=1) / norm


def pool_variance(var: np.ndarray, texels, *, radius: int = 1, min_cos: float = 0.9) -> np.ndarray:
    """Average per-texel variance estimates over each texel's atlas neighbourhood.

    A texel's own estimate has only about N / 4 degrees of freedom; its neighbours'
    variances are nearly the same and independently estimated, so the mean over the
    (2 radius + 1)^2 pixels around it has about 9x more (radius 1) at the price of
    blurring the variance over one texel. Neighbours count when they are valid texels
    of the same page whose normal is within acos(min_cos) of the texel's (which keeps
    charts and creases apart); a texel always counts itself.

    var : (n,) or (n, c) float per-texel variances. texels : receivers.Texels (page,
    x, y, normal, valid, index_maps). Returns the pooled variances, same shape, float64.
    """
    v = np.asarray(var, np.float64)
    flat_v = v.reshape(v.shape[0], -1)
    n = flat_v.shape[0]
    if radius <= 0 or n == 0:
        return v.copy()
    r = int(radius)
    maps = [np.pad(np.asarray(m, np.int64), r, constant_values=-1) for m in texels.index_maps]
    offs = np.cumsum([0] + [m.size for m in maps])
    table = np.concatenate([m.ravel() for m in maps])
    widths = np.array([m.shape[1] for m in maps], np.int64)
    page = np.asarray(texels.page, np.int64)
    x = np.asarray(texels.x, np.int64) + r
    y = np.asarray(texels.y, np.int64) + r
    nrm = np.asarray(texels.normal, np.float64)
    ok_tex = np.asarray(texels.valid, bool)
    acc = np.zeros_like(flat_v)
    cnt = np.zeros(n)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            j = table[offs[page] + (y + dy) * widths[page] + (x + dx)]
            jj = np.where(j >= 0, j, 0)
            use = (j >= 0) & ok_tex[jj] & ((nrm * nrm[jj]).sum(1) >= min_cos)
            if dx == 0 and dy == 0:
                use = np.ones(n, bool)
            acc += np.where(use[:, None], flat_v[jj], 0.0)
            cnt += use
    return (acc / cnt[:, None]).reshape(v.shape)


# -- the bake's estimate ------------------------------------------------------------------
def gather_variance(transport, L_out, *, include_emission: bool = True, include_sky: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Variance of every receiver's gathered irradiance (reflected + emission + sky).

    transport : transport.Transport (needs ``emission_contrast`` / ``sky_contrast``
        when the scene has emission / sky; a Transport built before those existed
        counts the reflected part only).
    L_out : (n_texels, 3) float outgoing reflected radiance (BounceResult.L_out).
    include_emission, include_sky : whether the stored irradiance contains those
        terms (the pipeline removes the sky when every dome is a run-time light).
    Returns var (n_recv, 3) float64 per channel and var_lum (n_recv,) float64 of the
    luminance.
    """
    n, N = transport.n_receivers, transport.n_rays
    idx, signs, norm = contrast_plan(N)
    var = np.zeros((n, 3))
    var_lum = np.zeros(n)
    if norm == 0.0:
        return var, var_lum       # one ray per receiver: unknown (see strata_variance)
    L = np.zeros((transport.n_texels + 1, 3), np.float32)
    L[:-1] = np.asarray(L_out, np.float64).reshape(-1, 3)
    reflect = bool(np.any(L))
    dense = []
    if include_emission and getattr(transport, "emission_contrast", None) is not None:
        dense.append(transport.emission_contrast)
    if include_sky and getattr(transport, "sky_contrast", None) is not None:
        dense.append(transport.sky_contrast)
    if not reflect and not dense:
        return var, var_lum
    w0 = transport.ray_w[:, 0, :]
    step = max(1, _GATHER_RAYS // N)
    for r0 in range(0, n, step):
        r1 = min(n, r0 + step)
        c = np.zeros((r1 - r0, idx.shape[0], 3))
        if reflect:
            Lr = (transport._rows(r0 * N, r1 * N) @ L).reshape(r1 - r0, N, 3)          # float32
            Lr *= (np.float32(N) * w0[r0:r1])[..., None]                              # cos L / pdf
            c += strata_contrasts(Lr, N)
        for d in dense:
            c += d[r0:r1]
        var[r0:r1] = (c * c).sum(axis=1) / norm
        cl = c @ LUMA
        var_lum[r0:r1] = (cl * cl).sum(axis=1) / norm
    return var, var_lum


def texel_variance(transport, L_out, direct_E_var=None, *, include_emission: bool = True,
                   include_sky: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Total variance of the stored irradiance: gather + direct (independent streams).

    direct_E_var : (n_recv, 3) float variance of the stored direct light
        (``DirectResult.E_var`` summed over the baked lights' calls), or None.
    Returns var (n_recv, 3) float64 and var_lum (n_recv,) float64 (the direct share of
    the luminance variance is the Cauchy-Schwarz bound, see the module docstring).
    """
    var, var_lum = gather_variance(transport, L_out, include_emission=include_emission, include_sky=include_sky)
    if direct_E_var is not None:
        dv = np.maximum(np.nan_to_num(np.asarray(direct_E_var, np.float64).reshape(-1, 3)), 0.0)
        var = var + dv
        var_lum = var_lum + (np.sqrt(dv) @ LUMA) ** 2
    return var, var_lum


def estimate_texel_error(transport, L_out, direct_E_var=None, *, E=None, texels=None, valid=None,
                         pool_radius: int = 1, include_emission: bool = True, include_sky: bool = True,
                         per_bounce_energy=None) -> tuple[np.ndarray, dict]:
    """Standard error of every receiver's stored irradiance and the bake-wide figures.

    transport, L_out, direct_E_var, include_emission, include_sky : see ``texel_variance``.
    E : (n_recv, 3) float stored irradiance (for the relative figures), or None.
    texels : receivers.Texels of the receivers, or None (probes, or no pooling): the
        variances are then pooled over ``pool_radius`` atlas pixels (``pool_variance``).
    valid : (n_recv,) bool receivers to summarise (default ``texels.valid``, else all).
    per_bounce_energy : BounceResult.per_bounce_energy, or None; gives the
        geometric estimate of the energy the truncated bounce series left out.

    Returns
    -------
    se : (n_recv, 3) float64 one-sigma standard error per channel.
    summary : dict of floats over the valid receivers (luminance):
        ``relative_error_estimate`` sqrt(mean se^2) / mean E (the nRMSE of
        docs/accuracy.md, predicted); ``rms_relative_se`` and ``p95_relative_se``
        of se / max(E, REL_FLOOR * median E); ``direct_variance_share`` the direct
        light's share of the summed variance; ``bounce_tail_estimate`` (when
        per_bounce_energy is given) the left-out energy / the energy summed. With
        E = None only ``rmse_estimate`` (sqrt(mean se^2)) and the share are given.
    """
    var, var_lum = texel_variance(transport, L_out, direct_E_var, include_emission=include_emission,
                                  include_sky=include_sky)
    raw_var = var
    if texels is not None and pool_radius > 0:
        var = pool_variance(var, texels, radius=pool_radius)
        var_lum = pool_variance(var_lum, texels, radius=pool_radius)
        if valid is None:
            valid = texels.valid
    se = np.sqrt(np.maximum(np.nan_to_num(var, nan=0.0, posinf=0.0), 0.0))
    se_lum = np.sqrt(np.maximum(np.nan_to_num(var_lum, nan=0.0, posinf=0.0), 0.0))
    n = se.shape[0]
    v = np.ones(n, bool) if valid is None else np.asarray(valid, bool).reshape(n)
    summary: dict = {}
    if not v.any():
        return se, summary
    s = se_lum[v]
    summary["rmse_estimate"] = float(np.sqrt(np.mean(s * s)))
    dv = 0.0 if direct_E_var is None else np.asarray(direct_E_var, np.float64).reshape(-1, 3)[v]
    total = float(np.sum(raw_var[v]))
    summary["direct_variance_share"] = float(np.sum(dv) / total) if total > 0 else 0.0
    if E is not None:
        y = np.asarray(E, np.float64).reshape(-1, 3)[v] @ LUMA
        mean = float(np.mean(y))
        summary["relative_error_estimate"] = summary["rmse_estimate"] / mean if mean > 0 else 0.0
        floor = REL_FLOOR * float(np.median(y))
        denom = np.maximum(y, floor)
        rel = np.where(denom > 0, s / np.where(denom > 0, denom, 1.0), 0.0)
        summary["rms_relative_se"] = float(np.sqrt(np.mean(rel * rel)))
        summary["p95_relative_se"] = float(np.percentile(rel, 95))
    if per_bounce_energy is not None:
        summary["bounce_tail_estimate"] = bounce_tail(per_bounce_energy)
    return se, summary


def bounce_tail(per_bounce_energy) -> float:
    """Energy a truncated bounce series left out, relative to what it summed.

    Geometric extrapolation of the last two bounces: tail = e_K q / (1 - q), q = e_K / e_{K-1}
    per_bounce_energy : [bounce 0, bounce 1, ...] energies (BounceResult.per_bounce_energy).
    0 when there is no indirect bounce or q is not in [0, 1) (noise; albedo < 1 cannot).
    """
    e = np.asarray(per_bounce_energy, np.float64)
    total = float(e.sum())
    if e.size < 2 or total <= 0 or e[-2] <= 0:
        return 0.0
    q = e[-1] / e[-2]
    if not 0.0 <= q < 1.0:
        return 0.0
    return float(e[-1] * q / (1.0 - q) / total)
