"""UsdLux radiometry: emitted radiance and world-space size factors (docs/radiometry.md).

Pure numpy helpers (no ``pxr``) used by ``uberbake.usd_io.read``; they follow the text of
``pxr/pluginfo/usdLux/resources/usdLux/schema.usda`` (``inputs:normalize``):

    L = intensity * 2^exposure * color * blackbody(T if enableColorTemperature) / sizeFactor

with ``sizeFactor`` = 1 unless ``normalize`` is on, then the world-space surface area of the
light (rect, disk, sphere, cylinder side, mesh), the solid-angle factor of a distant light, and 1
for a dome light. Transforms are row-vector 4x4 (``p_world = [p, 1] @ M``) as in USD.
"""
from __future__ import annotations

import math

import numpy as np


def _linear_part(world_from_light: np.ndarray) -> np.ndarray:
    """(3, 3) float64 linear part; row i is the world image of local axis i."""
    return np.asarray(world_from_light, dtype=np.float64)[:3, :3]


def rect_area(width: float, height: float, world_from_light: np.ndarray) -> float:
    """World-space area of a RectLight (local XY rectangle width x height)."""
    a = _linear_part(world_from_light)
    return float(abs(width * height) * np.linalg.norm(np.cross(a[0], a[1])))


def disk_area(radius: float, world_from_light: np.ndarray) -> float:
    """World-space area of a DiskLight (local XY disk): pi r^2 |a_x x a_y| (an ellipse)."""
    a = _linear_part(world_from_light)
    return float(math.pi * radius * radius * np.linalg.norm(np.cross(a[0], a[1])))


def ellipsoid_area(a: float, b: float, c: float) -> float:
    """Exact surface area of an ellipsoid with semi-axes a, b, c >= 0 (Legendre's formula)."""
    a, b, c = sorted((abs(float(a)), abs(float(b)), abs(float(c))), reverse=True)
    if a <= 0.0:
        return 0.0
    if a - c <= 1e-12 * a:
        return 4.0 * math.pi * a * a
    if b <= 0.0:
        return 0.0
    if c <= 1e-15 * a:
        return 2.0 * math.pi * a * b        # flat ellipse, both faces
    from scipy.special import ellipeinc, ellipkinc

    phi = math.acos(min(1.0, c / a))
    denom = b * b * (a * a - c * c)
    m = min(1.0, (a * a * (b * b - c * c)) / denom) if denom > 0 else 1.0
    s = math.sin(phi)
    return float(2.0 * math.pi * c * c
                 + 2.0 * math.pi * a * b / s * (ellipeinc(phi, m) * s * s + ellipkinc(phi, m) * (1.0 - s * s)))


def sphere_area(radius: float, world_from_light: np.ndarray) -> float:
    """World-space area of a SphereLight: the ellipsoid r * (singular values of the transform).

    A rotation times a uniform scale s (rows orthogonal, of equal length to 1e-12: the usual
    light transform) has every singular value s, so the area is 4 pi (r s)^2 without an SVD."""
    a = _linear_part(world_from_light)
    r0, r1, r2 = a.tolist()

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    n2 = (dot(r0, r0), dot(r1, r1), dot(r2, r2))
    hi = max(n2)
    if hi > 0.0 and min(n2) >= hi * (1.0 - 1e-12) and \
            max(abs(dot(r0, r1)), abs(dot(r0, r2)), abs(dot(r1, r2))) <= 1e-12 * hi:
        s = math.sqrt(hi)
        return ellipsoid_area(radius * s, radius * s, radius * s)
    sv = np.linalg.svd(a, compute_uv=False)
    return ellipsoid_area(*(radius * sv))


def ellipse_perimeter(a: float, b: float) -> float:
    """Perimeter of an ellipse (Ramanujan's second approximation, rel. error < 1e-9 for b/a > 0.1)."""
    a, b = abs(float(a)), abs(float(b))
    if a + b <= 0.0:
        return 0.0
    h = ((a - b) / (a + b)) ** 2
    return float(math.pi * (a + b) * (1.0 + 3.0 * h / (10.0 + math.sqrt(4.0 - 3.0 * h))))


def cylinder_area(radius: float, length: float, world_from_light: np.ndarray) -> float:
    """World-space side area of a CylinderLight (axis local X; UsdLux: the end caps do not emit).

    The side is swept along the world axis a_x over length * |a_x|; its area is that length times
    the perimeter of the cross-section projected perpendicular to the axis (exact for shears too).
    """
    a = _linear_part(world_from_light)
    ax_len = float(np.linalg.norm(a[0]))
    if ax_len <= 0.0:
        return 0.0
    u = a[0] / ax_len
    cross = np.stack([a[1] - np.dot(a[1], u) * u, a[2] - np.dot(a[2], u) * u])
    sv = np.linalg.svd(cross, compute_uv=False)
    return float(abs(length) * ax_len * ellipse_perimeter(radius * sv[0], radius * sv[1]))


def distant_size_factor(angle_degrees: float) -> float:
    """UsdLux sizeFactor of a DistantLight with normalize on (angle = angular diameter)."""
    theta = min(max(math.radians(float(angle_degrees)) / 2.0, 0.0), math.pi)
    if theta == 0.0:
        return 1.0
    s2 = math.sin(theta) ** 2
    return math.pi * s2 if theta <= math.pi / 2.0 else math.pi * (2.0 - s2)


def triangle_area(tri_vertices: np.ndarray) -> float:
    """Total area of (t, 3, 3) float64 triangles."""
    v = np.asarray(tri_vertices, dtype=np.float64)
    if v.shape[0] == 0:
        return 0.0
    return float(0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum())


def emitted_radiance(intensity: float, exposure: float, color, temperature_rgb=None,
                     size_factor: float = 1.0) -> np.ndarray:
    """(3,) float64 UsdLux emitted radiance: intensity * 2^exposure * color * temp_rgb / size_factor.

    ``temperature_rgb`` is UsdLuxBlackbodyTemperatureAsRgb(T) (or None when disabled);
    ``size_factor`` must be > 0 (the caller rejects zero-size normalized lights).
    """
    rgb = np.asarray(color, dtype=np.float64).reshape(3) * (float(intensity) * 2.0 ** float(exposure))
    if temperature_rgb is not None:
        rgb = rgb * np.asarray(temperature_rgb, dtype=np.float64).reshape(3)
    return rgb / float(size_factor)
