"""Directional encodings of baked irradiance: real SH (``sh``) and AHD (``ahd``).

``encode_texels`` / ``decode_channels`` are the two ends used by the baker and
by queries; the channel layouts are in docs/encoding.md. Lightmap AHD
directions are stored in **world space** (as Unity's directional lightmaps do),
so a query needs no tangent frame; ``ahd.fit_ahd(tangents=...)`` offers
tangent space for engines that want it.
"""
from __future__ import annotations

import numpy as np

from uberbake.encode import ahd as _ahd
from uberbake.encode import sh as _sh


def match_irradiance(radiance_sh: np.ndarray, normals: np.ndarray, E_n: np.ndarray) -> np.ndarray:
    """Shift the DC term of radiance SH (n, nc, 3) so its irradiance at ``normals`` equals E_n (n, 3).

    The gather estimates E_n with cosine-weighted rays, which is unbiased; L1 SH
    truncation is not (it keeps 3/4 of a delta light's E along the normal). The
    shift keeps the SH's directional part and makes every encoding agree with
    the unbiased estimate along the unperturbed normal.
    """
    sh = np.array(radiance_sh, dtype=np.float64, copy=True)
    e_sh = _sh.eval_irradiance(sh[:, :4], normals)
    sh[:, 0, :] += (np.asarray(E_n, np.float64) - e_sh) / (np.pi * _sh.Y00)
    return sh


def encode_texels(encoding: str, radiance_sh: np.ndarray, normals: np.ndarray):
    """Encode (n, nc, 3) radiance SH at (n, 3) normals -> (names tuple, (n, C) float32)."""
    if encoding == "ahd":
        a = _ahd.fit_ahd(radiance_sh[:, :4], normals)
        vals = np.concatenate([a.ambient, a.irradiance_n, a.direction], axis=1)
        return _ahd.AHD_CHANNELS, vals.astype(np.float32)
    if encoding == "sh":
        nc = radiance_sh.shape[1]
        names = _sh.sh_channel_names(_sh.order_of(nc))
        return names, radiance_sh.reshape(len(radiance_sh), -1).astype(np.float32)
    raise ValueError(f"unknown encoding {encoding!r}")


def decode_channels(encoding: str, names, values: np.ndarray, normals_query: np.ndarray,
                    normals_surface: np.ndarray) -> np.ndarray:
    """Irradiance (n, 3) from (possibly filtered) channel values (n, C) named ``names``."""
    idx = {n: i for i, n in enumerate(names)}
    if encoding == "ahd":
        g = lambda keys: values[:, [idx[k] for k in keys]]  # noqa: E731
        a = _ahd.AHD(g(("A.R", "A.G", "A.B")), g(("En.R", "En.G", "En.B")), g(("D.X", "D.Y", "D.Z")), "world")
        return _ahd.decode_ahd(a, normals_query, normals_surface)
    if encoding == "sh":
        nc = sum(1 for n in names if n.endswith(".R"))
        coeffs = np.stack([np.stack([values[:, idx[f"SH{c}.{ch}"]] for ch in "RGB"], -1) for c in range(nc)], 1)
        return _sh.irradiance_at(coeffs, normals_query)
    raise ValueError(f"unknown encoding {encoding!r}")
