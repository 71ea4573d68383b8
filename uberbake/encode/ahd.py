"""AHD directional lightmap encoding, interpolation-safe form.

Model (per colour channel, direction shared across channels)::

    E(n') = A + H max(0, n'.d)

Following Sloan and Silvennoinen ("Directional Lightmap Encoding Insights",
SIGGRAPH Asia 2018 briefs) a texel stores ``(A, E_n, d)`` where
``E_n = A + H max(0, n.d)`` is the irradiance along the *unperturbed* surface
normal ``n``. ``E_n`` is linear in the lighting, so the texture filter
interpolating ``E_n`` interpolates irradiance itself; ``H`` is recovered at
sampling time as ``(E_n - A) / max(n.d, min_cos)``.

Conventions (derivation and channel layout in docs/encoding.md):

* `fit_ahd` takes **radiance SH** (what `uberbake.encode.sh.project_samples`
  returns), L1 or L2 (only bands 0-1 are used), and convolves them itself.
* ``E_n`` is exactly ``uberbake.encode.sh.irradiance_at(radiance_sh, n)``
  (L1 irradiance at n, clamped at 0).
* ``d`` is the unit luminance-weighted (Rec. 709) linear direction of the L1
  irradiance, bent towards ``n`` so that ``n.d >= 1.02 min_cos`` (min_cos
  defaults to 0.05, 87.1 degrees; the 2% margin keeps half-float storage of
  ``d`` clear of the decode guard ``max(n.d, min_cos)``): light at or below
  the horizon of ``n`` cannot be recovered from ``E_n``, and the bound keeps
  the recovery of ``H`` (and any bilinear interpolant of texels sharing
  ``n``) well conditioned. With no directional light at all, ``d = n``.
* ``A`` vs ``H`` on the line ``A + H (n.d) = E_n`` is the least-squares fit of
  the model to the L1 SH irradiance over the hemisphere of shading normals
  around ``n`` (``n'.n > 0``: the only ones a normal map produces), subject
  to ``A >= 0, H >= 0`` (closed form, no iteration).
* ``d`` is stored in world space, or in tangent space ``(d.t, d.b, d.n)`` when
  a tangent frame is given (``AHD.frame`` says which). Decoding is
  frame-independent as long as ``d``, ``n`` and ``n'`` share a frame; in
  tangent space ``n = (0, 0, 1)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import sh

__all__ = [
    "MIN_COS", "BEND_MARGIN", "LUMA", "AHD_CHANNELS", "AHD",
    "fit_ahd", "decode_ahd", "highlight", "tangent_frame",
    "ahd_to_channels", "ahd_from_channels",
]

#: Smallest n.d a fitted direction may have, and the guard of the H recovery.
MIN_COS = 0.05
#: `fit_ahd` bends d to n.d >= min_cos * BEND_MARGIN (0.051 by default).
BEND_MARGIN = 1.02
#: Rec. 709 luminance weights used to pick the shared direction (RGB input).
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: EXR channel names of an RGB AHD lightmap, in storage order.
AHD_CHANNELS = ("A.R", "A.G", "A.B", "En.R", "En.G", "En.B", "D.X", "D.Y", "D.Z")

_RGB = ("R", "G", "B")
_XYZ = ("X", "Y", "Z")


@dataclass(frozen=True)
class AHD:
    """Encoded texels. Leading shape ``...`` is free: (n,) texels or (H, W).

    Attributes
    ----------
    ambient : (..., C) float
        ``A``, >= 0.
    irradiance_n : (..., C) float
        ``E_n``: irradiance along the unperturbed normal, >= 0.
    direction : (..., 3) float
        ``d``, unit at fit time (interpolation may shorten it; decoding
        renormalises).
    frame : str
        ``'world'`` or ``'tangent'`` (components ``(d.t, d.b, d.n)``).
    """

    ambient: np.ndarray
    irradiance_n: np.ndarray
    direction: np.ndarray
    frame: str = "world"


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"{name} must be (..., 3), got {v.shape}")
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(v)) or np.any(length <= 1e-20):
        raise ValueError(f"{name} must be finite and non-zero")
    return v / length


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit ``n`` (..., 3)."""
    pick_x = np.abs(n[..., 0:1]) < 0.9
    helper = np.where(pick_x, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    p = np.cross(n, helper)
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def tangent_frame(normals, tangents, bitangents=None):
    """Orthonormal (t, b, n) from mesh tangents, keeping handedness.

    Parameters
    ----------
    normals : (..., 3) float
    tangents : (..., 3) float
        Projected onto the plane of ``n`` (Gram-Schmidt); where degenerate
        (parallel to ``n`` or zero) an arbitrary perpendicular is used.
    bitangents : (..., 3) float or None
        Only its side is used: ``b = sign(b_in . (n x t)) (n x t)``
        (``+ (n x t)`` when None).

    Returns
    -------
    t, b, n : three (..., 3) float64 arrays, orthonormal, right- or
        left-handed as the input bitangent says.
    """
    n = _unit(normals, "normals")
    t = np.asarray(tangents, dtype=np.float64)
    t = t - np.sum(t * n, axis=-1, keepdims=True) * n
    tl = np.linalg.norm(t, axis=-1, keepdims=True)
    bad = ~(tl > 1e-12) | ~np.isfinite(tl)
    t = np.where(bad, _any_perpendicular(n), t / np.where(bad, 1.0, tl))
    b = np.cross(n, t)
    if bitangents is not None:
        side = np.sum(np.asarray(bitangents, dtype=np.float64) * b, axis=-1, keepdims=True)
        b = np.where(side < 0, -b, b)
    return t, b, n


def _out_dtype(x) -> np.dtype:
    dt = np.asarray(x).dtype
    return dt if dt in (np.float32, np.float64) else np.dtype(np.float64)


def _hemisphere_lsq_h(k, bd, bn, r0):
    """Unconstrained minimiser H of integral over H(n) of (r0 + H (c - k) - b.w)^2.

    ``c = max(0, w.d)``, ``k = n.d`` in (0, 1]; lune moments (theta = acos k,
    s = sin theta): int 1 = 2 pi, int w = pi n, int c = pi (1 + k) / 2,
    int c^2 = 2/3 (pi - theta + s k), int c w = 2/3 ((pi - theta) d + s n).
    """
    theta = np.arccos(np.clip(k, -1.0, 1.0))
    s = np.sqrt(np.maximum(1.0 - k * k, 0.0))
    num = ((2.0 / 3.0) * ((np.pi - theta) * bd + s * bn) - np.pi * k * bn
           + r0 * np.pi * (3.0 * k - 1.0) / 2.0)
    den = (2.0 / 3.0) * (np.pi - theta + s * k) - np.pi * k + np.pi * k * k
    return num / den


def fit_ahd(radiance_sh, normals, *, tangents=None, bitangents=None,
            min_cos: float = MIN_COS) -> AHD:
    """Fit interpolation-safe AHD texels to L1 radiance SH.

    Parameters
    ----------
    radiance_sh : (..., n_coeffs, C) float, n_coeffs in {4, 9}
        **Radiance** SH of the incident light (coefficient order of
        `uberbake.encode.sh`); only bands 0-1 are used. C = 3 uses Rec. 709
        luminance to pick the direction, other C weight channels equally.
    normals : (..., 3) float
        Unperturbed surface normals (renormalised here).
    tangents, bitangents : (..., 3) float or None
        Give ``tangents`` to store ``d`` in tangent space (see
        `tangent_frame`); otherwise ``d`` is in the frame of ``normals``.
    min_cos : float
        Lower bound on ``n.d`` (0 < min_cos <= 1); must match `decode_ahd`.

    Returns
    -------
    AHD
        Arrays in the input's float dtype (float32 stays float32; others
        float64); all finite, ``A, E_n >= 0``.
    """
    if not 0.0 < min_cos <= 1.0:
        raise ValueError(f"min_cos must be in (0, 1], got {min_cos!r}")
    out_dt = _out_dtype(radiance_sh)
    r = np.asarray(radiance_sh, dtype=np.float64)
    if r.ndim < 2 or r.shape[-2] not in (4, 9):
        raise ValueError(f"radiance_sh must be (..., 4 or 9, C), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("radiance_sh contains NaN or Inf")
    n = _unit(normals, "normals")
    e = sh.irradiance_sh(r[..., :4, :])                     # (..., 4, C)
    n_ch = e.shape[-1]
    # E_SH(w) = a + b.w per channel.
    a = sh.Y00 * e[..., 0, :]                               # (..., C)
    b = sh.Y1 * np.stack([e[..., 3, :], e[..., 1, :], e[..., 2, :]], axis=-2)  # (..., 3, C)
    n = np.broadcast_to(n, b.shape[:-1]).copy()

    # Shared direction: luminance-weighted linear part.
    weights = LUMA if n_ch == 3 else np.full(n_ch, 1.0 / n_ch)
    b_lum = b @ weights                                      # (..., 3)
    b_len = np.linalg.norm(b_lum, axis=-1, keepdims=True)
    ref = np.abs(a @ weights)[..., None] + b_len
    has_dir = b_len > 1e-9 * ref
    d = np.where(has_dir, b_lum / np.where(has_dir, b_len, 1.0), n)

    # Bend towards n so that n.d >= bend_cos (a margin above the decode guard
    # min_cos, so that half-float storage of d never trips the guard).
    bend_cos = min(min_cos * BEND_MARGIN, 1.0)
    k = np.sum(n * d, axis=-1, keepdims=True)
    perp = d - k * n
    p_len = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp = np.where(p_len > 1e-9, perp / np.where(p_len > 1e-9, p_len, 1.0), 0.0)
    bent = bend_cos * n + np.sqrt(1.0 - bend_cos * bend_cos) * perp
    # d (anti)parallel to -n has no horizon direction: fall back to n.
    bent = np.where(p_len > 1e-9, bent, n)
    d = np.where(k < bend_cos, bent, d)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    k = np.clip(np.sum(n * d, axis=-1, keepdims=True), min_cos, 1.0)   # (..., 1)

    # E_n exactly the (clamped) SH irradiance along n.
    e_n = sh.irradiance_at(r[..., :4, :], n)                         # (..., C)
    # 1-D least squares over the hemisphere of normals around n, on the line
    # A = E_n - H k (docs/encoding.md, "Fitting A and H").
    r0 = e_n - a
    bd = np.einsum("...xc,...x->...c", b, d)
    bn = np.einsum("...xc,...x->...c", b, n)
    h = _hemisphere_lsq_h(k, bd, bn, r0)
    h = np.clip(h, 0.0, e_n / k)
    amb = np.clip(e_n - h * k, 0.0, e_n)

    frame = "world"
    if tangents is not None:
        t, bt, nn = tangent_frame(n, tangents, bitangents)
        d = np.stack([np.sum(d * t, -1), np.sum(d * bt, -1), np.sum(d * nn, -1)], axis=-1)
        frame = "tangent"
    return AHD(amb.astype(out_dt), e_n.astype(out_dt), d.astype(out_dt), frame)


def _decode_frame(ahd: AHD, normals):
    d = np.asarray(ahd.direction, dtype=np.float64)
    if normals is None:
        if ahd.frame != "tangent":
            raise ValueError("normals are required to decode world-space AHD")
        normals = np.array([0.0, 0.0, 1.0])
    d, n = np.broadcast_arrays(d, _unit(normals, "normals"))
    d_len = np.linalg.norm(d, axis=-1, keepdims=True)
    ok = d_len > 1e-12
    d = np.where(ok, d / np.where(ok, d_len, 1.0), n)
    return d, n


def highlight(ahd: AHD, normals=None, *, min_cos: float = MIN_COS) -> np.ndarray:
    """Recover ``H = max(0, E_n - A) / max(n.d, min_cos)``.

    Parameters
    ----------
    ahd : AHD
    normals : (..., 3) float or None
        Unperturbed normals in the frame of ``ahd.direction`` (None for
        tangent space, meaning (0, 0, 1)).

    Returns
    -------
    (..., C) float64, >= 0
    """
    d, n = _decode_frame(ahd, normals)
    k = np.maximum(np.sum(n * d, axis=-1, keepdims=True), min_cos)
    e_n = np.asarray(ahd.irradiance_n, dtype=np.float64)
    amb = np.asarray(ahd.ambient, dtype=np.float64)
    return np.maximum(e_n - amb, 0.0) / k


def decode_ahd(ahd: AHD, normals_perturbed, normals=None, *,
               min_cos: float = MIN_COS) -> np.ndarray:
    """Irradiance for a perturbed normal: ``A + H max(0, n'.d)``.

    ``decode_ahd(fit_ahd(L, n), n, n) == irradiance_at(L, n)`` (to rounding),
    also for any bilinear interpolant of texels sharing ``n``.

    Parameters
    ----------
    ahd : AHD
        Possibly interpolated texels (``d`` is renormalised; a zero ``d``
        means ``n``).
    normals_perturbed : (..., 3) float
        Shading normals ``n'`` (renormalised), same frame as ``d``.
    normals : (..., 3) float or None
        Unperturbed normals ``n``; None for tangent-space AHD ((0, 0, 1)).
    min_cos : float
        Must match the value used by `fit_ahd`.

    Returns
    -------
    (..., C) float64, >= 0, finite
    """
    d, _ = _decode_frame(ahd, normals)
    h = highlight(ahd, normals, min_cos=min_cos)
    npert = _unit(normals_perturbed, "normals_perturbed")
    cos_p = np.maximum(np.sum(npert * d, axis=-1, keepdims=True), 0.0)
    return np.asarray(ahd.ambient, dtype=np.float64) + h * cos_p


def ahd_to_channels(ahd: AHD) -> dict[str, np.ndarray]:
    """EXR channels of an (H, W) RGB AHD image: names `AHD_CHANNELS`.

    Parameters
    ----------
    ahd : AHD with ambient/irradiance_n (H, W, 3) and direction (H, W, 3)

    Returns
    -------
    dict name -> (H, W) array (same dtype as the AHD arrays)
    """
    amb, e_n, d = (np.asarray(x) for x in (ahd.ambient, ahd.irradiance_n, ahd.direction))
    if amb.ndim != 3 or amb.shape[-1] != 3 or e_n.shape != amb.shape or d.shape != amb.shape:
        raise ValueError("ahd_to_channels needs (H, W, 3) RGB arrays")
    out = {}
    for i, c in enumerate(_RGB):
        out[f"A.{c}"] = amb[..., i]
    for i, c in enumerate(_RGB):
        out[f"En.{c}"] = e_n[..., i]
    for i, c in enumerate(_XYZ):
        out[f"D.{c}"] = d[..., i]
    return out


def ahd_from_channels(channels: dict, frame: str = "tangent") -> AHD:
    """Inverse of `ahd_to_channels` (``frame`` comes from the image metadata)."""
    missing = [k for k in AHD_CHANNELS if k not in channels]
    if missing:
        raise ValueError(f"AHD image lacks channels {missing}")
    amb = np.stack([channels[f"A.{c}"] for c in _RGB], axis=-1)
    e_n = np.stack([channels[f"En.{c}"] for c in _RGB], axis=-1)
    d = np.stack([channels[f"D.{c}"] for c in _XYZ], axis=-1)
    return AHD(amb, e_n, d, frame)
