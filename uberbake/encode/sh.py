"""Real spherical harmonics, bands 0-1 (L1) and 0-2 (L2), for irradiance.

Conventions (see docs/encoding.md):

* Directions are unit vectors ``(x, y, z)`` in whatever frame the caller uses
  (the baker uses world space). No Condon-Shortley phase: every basis function
  is written with a **positive** constant, so a light from +x gives ``Y11 > 0``,
  from +y gives ``Y1-1 > 0`` and from +z gives ``Y10 > 0``.
* Coefficient order (index ``c``)::

      0: Y00  = 0.282095                 (1 / (2 sqrt(pi)))
      1: Y1-1 = 0.488603 y               (sqrt(3 / (4 pi)))
      2: Y10  = 0.488603 z
      3: Y11  = 0.488603 x
      4: Y2-2 = 1.092548 x y             (sqrt(15 / pi) / 2)
      5: Y2-1 = 1.092548 y z
      6: Y20  = 0.315392 (3 z^2 - 1)     (sqrt(5 / pi) / 4)
      7: Y21  = 1.092548 x z
      8: Y22  = 0.546274 (x^2 - y^2)     (sqrt(15 / pi) / 4)

  so ``n_coeffs = (order + 1) ** 2`` (4 for L1, 9 for L2) and the band of
  coefficient ``c`` is ``floor(sqrt(c))``.
* Colour is the **last** axis: coefficient arrays are ``(..., n_coeffs, C)``
  (``C = 3`` for RGB).
* *Radiance SH* are the projection of incident radiance L(w):
  ``L_c = integral L(w) Y_c(w) dw``. *Irradiance SH* are radiance SH with the
  clamped-cosine convolution applied per band (``A0 = pi, A1 = 2 pi / 3,
  A2 = pi / 4``), so that ``E(n) = sum_c E_c Y_c(n)``. Every function here that
  returns irradiance takes **radiance SH** and applies the convolution itself;
  only `eval_sh` evaluates arbitrary coefficients as they are.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "Y00", "Y1", "Y2_XY", "Y20", "Y22", "BAND_CONV",
    "n_coeffs", "order_of", "sh_basis", "project_samples", "sh_from_direction",
    "irradiance_sh", "eval_sh", "eval_irradiance", "irradiance_at",
    "sh_channel_names", "sh_to_channels", "sh_from_channels",
]

#: Basis constants, exact values of the rounded numbers above.
Y00 = 0.5 / np.sqrt(np.pi)               # 0.282095
Y1 = np.sqrt(3.0 / (4.0 * np.pi))        # 0.488603
Y2_XY = 0.5 * np.sqrt(15.0 / np.pi)      # 1.092548 (xy, yz, xz)
Y20 = 0.25 * np.sqrt(5.0 / np.pi)        # 0.315392 (times 3z^2 - 1)
Y22 = 0.25 * np.sqrt(15.0 / np.pi)       # 0.546274 (times x^2 - y^2)

#: Clamped-cosine convolution per band: A_0, A_1, A_2.
BAND_CONV = (np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0)


def n_coeffs(order: int) -> int:
    """Number of coefficients of SH bands 0..order: ``(order + 1) ** 2``."""
    if order not in (0, 1, 2):
        raise ValueError(f"SH order must be 0, 1 or 2, got {order!r}")
    return (order + 1) ** 2


def order_of(nc: int) -> int:
    """SH order for a coefficient count (1 -> 0, 4 -> 1, 9 -> 2)."""
    table = {1: 0, 4: 1, 9: 2}
    if nc not in table:
        raise ValueError(f"coefficient count must be 1, 4 or 9, got {nc!r}")
    return table[nc]


def _band_of(nc: int) -> np.ndarray:
    return np.floor(np.sqrt(np.arange(nc))).astype(np.int64)


def sh_basis(dirs, order: int = 1) -> np.ndarray:
    """Real SH basis values at unit directions.

    Parameters
    ----------
    dirs : (..., 3) float
        Unit directions (not renormalised; pass unit vectors).
    order : int
        0, 1 or 2.

    Returns
    -------
    (..., (order + 1) ** 2) float64
        Basis values in the coefficient order of this module.
    """
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape[-1:] != (3,):
        raise ValueError(f"dirs must be (..., 3), got {d.shape}")
    nc = n_coeffs(order)
    out = np.empty(d.shape[:-1] + (nc,), dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out[..., 0] = Y00
    if order >= 1:
        out[..., 1] = Y1 * y
        out[..., 2] = Y1 * z
        out[..., 3] = Y1 * x
    if order >= 2:
        out[..., 4] = Y2_XY * x * y
        out[..., 5] = Y2_XY * y * z
        out[..., 6] = Y20 * (3.0 * z * z - 1.0)
        out[..., 7] = Y2_XY * x * z
        out[..., 8] = Y22 * (x * x - y * y)
    return out


def project_samples(dirs, values, weights, order: int = 1) -> np.ndarray:
    """Monte-Carlo projection ``sum_k w_k v_k Y(d_k)`` of radiance samples.

    For an unbiased estimate of ``integral L(w) Y(w) dw`` use
    ``w_k = 1 / (n_samples * pdf(d_k))`` (``4 pi / k`` for uniform sphere
    samples, ``pi / (k cos)`` for cosine-weighted hemisphere samples).

    Parameters
    ----------
    dirs : (k, 3) or (..., k, 3) float
        Sample directions, shared by all receivers when (k, 3).
    values : (..., k, C) float
        Radiance carried along each direction (C channels, usually 3).
    weights : (..., k) or (k,) float
        Per-sample weights (broadcast against ``values[..., 0]``).
    order : int
        0, 1 or 2.

    Returns
    -------
    (..., (order + 1) ** 2, C) float64
        Radiance SH coefficients.
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if v.ndim < 2:
        raise ValueError(f"values must be (..., k, C), got {v.shape}")
    basis = sh_basis(dirs, order)                  # (..., k, nc)
    wv = v * w[..., None]                          # (..., k, C)
    # Broadcast the sample axis; einsum over k.
    return np.einsum("...kc,...kj->...cj", basis, wv)


def sh_from_direction(direction, intensity, order: int = 1) -> np.ndarray:
    """Radiance SH of a delta (directional) light: ``L_c = I Y_c(d)``.

    A directional light of irradiance ``I`` (W/m^2 on a facing plane) has
    radiance ``I delta(w - d)``; its exact irradiance is ``I max(0, n.d)``.

    Parameters
    ----------
    direction : (..., 3) float
        Unit direction *towards* the light.
    intensity : (..., C) float or scalar
        Irradiance the light gives a surface facing it.
    order : int
        0, 1 or 2.

    Returns
    -------
    (..., n_coeffs, C) float64
    """
    basis = sh_basis(direction, order)             # (..., nc)
    i = np.asarray(intensity, dtype=np.float64)
    if i.ndim == 0:
        i = i.reshape(1)
    return basis[..., :, None] * i[..., None, :]


def irradiance_sh(radiance_sh) -> np.ndarray:
    """Apply the clamped-cosine convolution: radiance SH -> irradiance SH.

    Parameters
    ----------
    radiance_sh : (..., n_coeffs, C) float, n_coeffs in {1, 4, 9}

    Returns
    -------
    (..., n_coeffs, C) float64
        ``E_c = A_band(c) L_c`` with ``A = (pi, 2 pi/3, pi/4)``; evaluate with
        `eval_sh` to get irradiance ``E(n)``.
    """
    r = np.asarray(radiance_sh, dtype=np.float64)
    if r.ndim < 2:
        raise ValueError(f"SH coefficients must be (..., n_coeffs, C), got {r.shape}")
    nc = r.shape[-2]
    order_of(nc)
    conv = np.asarray(BAND_CONV)[_band_of(nc)]
    return r * conv[:, None]


def eval_sh(coeffs, normals) -> np.ndarray:
    """Evaluate an SH expansion ``sum_c coeffs_c Y_c(n)`` (no convolution).

    Parameters
    ----------
    coeffs : (..., n_coeffs, C) float, n_coeffs in {1, 4, 9}
    normals : (..., 3) float
        Unit directions, broadcast against ``coeffs[..., 0, 0]``.

    Returns
    -------
    (..., C) float64
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim < 2:
        raise ValueError(f"SH coefficients must be (..., n_coeffs, C), got {c.shape}")
    basis = sh_basis(normals, order_of(c.shape[-2]))   # (..., nc)
    return np.einsum("...jc,...j->...c", c, basis)


def eval_irradiance(radiance_sh, normals) -> np.ndarray:
    """Irradiance ``E(n)`` of radiance SH (convolution + evaluation, unclamped).

    The truncated expansion can go negative (L1 of a single delta light does
    for ``n.d < -1/2``); use `irradiance_at` for a value safe to shade with.

    Parameters
    ----------
    radiance_sh : (..., n_coeffs, C) float
    normals : (..., 3) float, unit

    Returns
    -------
    (..., C) float64
    """
    return eval_sh(irradiance_sh(radiance_sh), normals)


def irradiance_at(radiance_sh, normals) -> np.ndarray:
    """Irradiance of radiance SH, clamped at 0: ``max(0, eval_irradiance)``.

    This is the value every receiver format must agree on (lightmap AHD
    stores it exactly along the surface normal; probes return it).

    Parameters
    ----------
    radiance_sh : (..., n_coeffs, C) float
    normals : (..., 3) float, unit

    Returns
    -------
    (..., C) float64, >= 0
    """
    return np.maximum(eval_irradiance(radiance_sh, normals), 0.0)


_CH_RGB = ("R", "G", "B")


def sh_channel_names(order: int = 1) -> tuple[str, ...]:
    """EXR channel names of an RGB SH image: ``SH<c>.R/G/B``, c in coefficient order.

    L1: ``SH0.R, SH0.G, SH0.B, SH1.R, ..., SH3.B`` (12 channels); L2 adds
    ``SH4..SH8`` (27 channels). The stored values are **radiance** SH.
    """
    return tuple(f"SH{c}.{ch}" for c in range(n_coeffs(order)) for ch in _CH_RGB)


def sh_to_channels(coeffs) -> dict[str, np.ndarray]:
    """EXR channels of an (H, W) image of RGB SH.

    Parameters
    ----------
    coeffs : (H, W, n_coeffs, 3) float

    Returns
    -------
    dict name -> (H, W) array (names from `sh_channel_names`)
    """
    c = np.asarray(coeffs)
    if c.ndim != 4 or c.shape[-1] != 3:
        raise ValueError(f"sh_to_channels needs (H, W, n_coeffs, 3), got {c.shape}")
    order_of(c.shape[2])
    return {f"SH{j}.{ch}": c[:, :, j, i] for j in range(c.shape[2]) for i, ch in enumerate(_CH_RGB)}


def sh_from_channels(channels: dict) -> np.ndarray:
    """Inverse of `sh_to_channels`: (H, W, n_coeffs, 3); order from the names present."""
    order = 2 if "SH8.R" in channels else 1
    names = sh_channel_names(order)
    missing = [k for k in names if k not in channels]
    if missing:
        raise ValueError(f"SH image lacks channels {missing}")
    nc = n_coeffs(order)
    return np.stack([np.stack([channels[f"SH{j}.{ch}"] for ch in _CH_RGB], axis=-1)
                     for j in range(nc)], axis=-2)
