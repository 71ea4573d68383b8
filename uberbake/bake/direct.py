"""Direct light from UsdLux lights at receivers: light sampling with shadow rays.

``direct_light`` estimates, for every receiver (a point with a normal), the
irradiance along the normal and the SH projection of the incident radiance from
a chosen subset of the scene's lights. Each light is sampled with its own
strategy (docs/lights.md), ``n_samples`` stratified samples per receiver, and
all shadow rays of one light (per receiver chunk) go to Embree in one
``occluded`` call. ``sky_radiance`` gives the dome lights' radiance along
escaping directions, for transports that take the dome from gather-ray misses.

Dome rule (never double count): the dome's direct light comes either from
``direct_light(..., include_dome=True)`` (the default) and the transport then
ignores gather-ray misses, or from ``include_dome=False`` and the transport adds
``sky_radiance`` of its first-segment misses to the direct term. A miss only
ever carries the dome's *direct* light to the receiver that shot the ray, so
there is nothing else a miss could add.

Conventions: world-space points and unit normals (float64 on input is fine);
light frames are row-vector world_from_light (p_world = [p, 1] @ M); rect and
disk emit toward their local -Z only; the shaping axis is local -Z for every
light; SH is real, coefficient order [Y00, Y1-1, Y10, Y11, (band 2 ...)] with
Y1-1 = 0.488603 y, Y10 = 0.488603 z, Y11 = 0.488603 x in world directions.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Callable, Sequence

import numpy as np

from uberbake import sampling
from uberbake.bake.error import contrast_plan
from uberbake.errors import LightError
from uberbake.threads import ordered_map
from uberbake.sampling import _grid_shape

# Shadow rays per occluded() call (receivers are chunked to stay below this; chunks this
# size keep the temporaries near the caches and give the threads enough jobs to overlap).
CHUNK_RAYS = 1 << 16
# Each light's receivers are split into at least this many chunks (of at least _MIN_CHUNK_RAYS
# rays): most calls are one light over a few thousand receivers (a light set's, a probe
# set's), and a call of one or two chunks left every thread but one idle (level.usda's shadow
# kernel ran 1.2x faster on two threads than on one; docs/bake-benchmark.md). The split
# depends on the receivers and k only, never on the thread count, so results stay the same
# for any count.
_MIN_CHUNKS = 8
_MIN_CHUNK_RAYS = 1 << 12
# Rect solid angles below this fall back to area sampling (spherical rectangle
# sampling loses digits in sum(angles) - 2 pi; area sampling is near-ideal there).
_MIN_SPHERICAL_RECT = 1e-4
# Fraction of textured-dome samples drawn from the luminance importance map.
DOME_IMPORTANCE_FRACTION = 0.5
DOME_COSINE_FRACTION = 0.75


@dataclass(frozen=True)
class DirectResult:
    """Direct light at n receivers.

    E : (n, 3) float64 irradiance along each receiver's normal (0 for probe
        receivers, i.e. zero normals).
    sh : (n, nc, 3) float64 SH projection of the incident radiance (upper
        hemisphere of the normal only; the whole sphere for probe receivers),
        nc = (sh_order + 1)^2, order [Y00, Y1-1, Y10, Y11, ...].
    rays : number of shadow rays traced.
    E_var : (n, 3) float64 estimated variance of ``E`` from the spread of its own
        samples (sum over lights, each light's samples being an independent
        stream), by ``error.strata_variance`` (2 x 2 block contrasts of the
        stratified samples). 0 for probes and for delta lights (one exact ray).
    """

    E: np.ndarray
    sh: np.ndarray
    rays: int
    E_var: np.ndarray | None = None


# -- SH ---------------------------------------------------------------------------
def sh_basis(dirs: np.ndarray, order: int = 1) -> np.ndarray:
    """Real SH basis (..., (order+1)^2) float64 at unit dirs (..., 3); order 0, 1 or 2."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    cols = [np.full(x.shape, 0.282095)]
    if order >= 1:
        cols += [0.488603 * y, 0.488603 * z, 0.488603 * x]
    if order >= 2:
        cols += [1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3.0 * z * z - 1.0),
                 1.092548 * x * z, 0.546274 * (x * x - y * y)]
    if order > 2:
        raise ValueError(f"sh_order {order} not supported (0, 1 or 2)")
    return np.stack(cols, axis=-1)


# -- light helpers -----------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _frame(light):
    m = np.asarray(light.world_from_light, dtype=np.float64)
    return m[:3, :3], m[3, :3]


def _light_axis(light) -> np.ndarray:
    """World-space primary (emission) axis: image of local -Z, unit."""
    m3, _ = _frame(light)
    return _unit(-m3[2])


def shaping_factor(light, emit_dirs: np.ndarray) -> np.ndarray:
    """(..., 3) float64 ShapingAPI factor (cone, softness, focus + tint) per emission dir.

    emit_dirs : (..., 3) unit world directions from the light toward the receiver.
    """
    emit_dirs = np.asarray(emit_dirs, dtype=np.float64)
    out = np.ones(emit_dirs.shape[:-1] + (3,))
    cone = float(light.shaping_cone_angle)
    focus = float(light.shaping_focus)
    if cone >= 180.0 and focus <= 0.0:
        return out
    c = np.clip(emit_dirs @ _light_axis(light), -1.0, 1.0)
    if cone < 180.0:
        cutoff = np.radians(max(cone, 0.0))
        soft = float(np.clip(light.shaping_cone_softness, 0.0, 1.0))
        theta = np.arccos(c)
        start = cutoff * (1.0 - soft)
        if cutoff - start > 0.0:
            x = np.clip((theta - start) / (cutoff - start), 0.0, 1.0)
            f = 1.0 - x * x * (3.0 - 2.0 * x)
        else:
            f = np.ones_like(theta)
        f = np.where(theta > cutoff, 0.0, f)
        out = out * f[..., None]
    if focus > 0.0:
        ff = np.abs(c) ** focus
        tint = np.asarray(light.shaping_focus_tint, dtype=np.float64).reshape(3)
        out = out * (tint + (1.0 - tint) * ff[..., None])
    return out


@lru_cache(maxsize=8)
def _load_texture(path: str) -> np.ndarray:
    """(H, W, 3) float32 linear RGB of an image file (OpenImageIO)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(path)
    if buf.has_error:
        raise LightError(f"cannot read light texture: {buf.geterror()}", file=path)
    px = np.asarray(buf.get_pixels(oiio.FLOAT), dtype=np.float32)
    if px.ndim == 2:
        px = px[:, :, None]
    if px.shape[2] == 1:
        px = np.repeat(px, 3, axis=2)
    px = px[:, :, :3]
    return np.where(np.isfinite(px), np.maximum(px, 0.0), 0.0).astype(np.float32)


class _DomeMap:
    """Lat-long dome texture: lookup and luminance * sin(theta) importance sampling.

    Dome local frame: +Y is the top pole, latitude 0 / longitude 0 is +Z,
    longitude +pi/2 is +X (OpenEXR latlong, as UsdLux DomeLight). Pixel column
    0 is longitude +pi, row 0 is latitude +pi/2. Lookups are nearest-pixel so
    the importance pdf matches the piecewise-constant radiance exactly.
    """

    def __init__(self, texture: str, world_from_light: np.ndarray):
        self.img = _load_texture(texture)
        self.h, self.w = self.img.shape[:2]
        m3 = np.asarray(world_from_light, dtype=np.float64)[:3, :3]
        self.m3 = m3
        self.m3_inv = np.linalg.inv(m3)
        lum = self.img @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        theta = (np.arange(self.h) + 0.5) / self.h * np.pi
        self.dist = sampling.Distribution2D(lum * np.sin(theta)[:, None])

    def uv_of(self, w_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = _unit(np.asarray(w_world, np.float64) @ self.m3_inv)
        lon = np.arctan2(d[..., 0], d[..., 2])
        lat = np.arcsin(np.clip(d[..., 1], -1.0, 1.0))
        u = np.mod((np.pi - lon) / (2.0 * np.pi), 1.0)
        v = np.clip((0.5 * np.pi - lat) / np.pi, 0.0, sampling.ONE_MINUS_EPS)
        return np.stack([u, v], axis=-1), np.sqrt(np.maximum(0.0, 1.0 - d[..., 1] ** 2))

    def lookup(self, w_world: np.ndarray) -> np.ndarray:
        uv, _ = self.uv_of(w_world)
        c = np.clip((uv[..., 0] * self.w).astype(np.int64), 0, self.w - 1)
        r = np.clip((uv[..., 1] * self.h).astype(np.int64), 0, self.h - 1)
        return self.img[r, c].astype(np.float64)

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World dirs (..., 3) and solid-angle pdf (...,) from the importance map."""
        uv, pdf_uv = self.dist.sample(u)
        lon = np.pi - 2.0 * np.pi * uv[..., 0]
        theta = np.pi * uv[..., 1]
        st = np.sin(theta)
        d = np.stack([st * np.sin(lon), np.cos(theta), st * np.cos(lon)], axis=-1)
        w = _unit(d @ self.m3)
        return w, self.pdf(w)

    def pdf(self, w_world: np.ndarray) -> np.ndarray:
        uv, sin_t = self.uv_of(w_world)
        p = self.dist.pdf(uv)
        # d(omega) = 2 pi^2 sin(theta) du dv; the inverse Jacobian is only exact for an
        # orthonormal frame (a scaled dome is treated as rotated only).
        return np.where(sin_t > 1e-12, p / (2.0 * np.pi ** 2 * np.maximum(sin_t, 1e-12)), 0.0)


@lru_cache(maxsize=8)
def _dome_map_cached(texture: str, frame_bytes: bytes) -> "_DomeMap":
    return _DomeMap(texture, np.frombuffer(frame_bytes, dtype=np.float64).reshape(4, 4))


def _dome_map(light) -> "_DomeMap":
    m = np.ascontiguousarray(light.world_from_light, dtype=np.float64)
    return _dome_map_cached(light.texture, m.tobytes())


def _light_radiance(light) -> np.ndarray:
    return np.asarray(light.radiance, dtype=np.float64).reshape(3) * float(light.diffuse)


def sky_radiance(lights: Sequence, dirs: np.ndarray, *, light_ids: Sequence[int] | None = None,
                 receiver_mesh: np.ndarray | None = None) -> np.ndarray:
    """(m, 3) float64 radiance of the dome lights seen along escaping world dirs (m, 3).

    light_ids : restrict to these lights (default all); non-dome lights are skipped.
    receiver_mesh : optional (m,) int mesh of the receiver that shot each ray,
        to honour light_link (-1 = not a mesh: always lit).
    Distant lights are not included: they are delta-like and handled only by
    ``direct_light``.
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    out = np.zeros(dirs.shape[:-1] + (3,))
    ids = range(len(lights)) if light_ids is None else light_ids
    for i in ids:
        light = lights[i]
        if light.kind != "dome":
            continue
        L = np.broadcast_to(_light_radiance(light), out.shape)
        if light.texture:
            L = L * _dome_map(light).lookup(dirs)
        if receiver_mesh is not None:
            L = L * _linked(light, np.asarray(receiver_mesh))[..., None]
        out = out + L
    return out


class ConstantSky:
    """An untextured sky: the same radiance along every escaping direction. Called like any
    sky (``sky(dirs) -> (m, 3)``); ``radiance`` (3,) lets a kernel skip the per-ray call."""

    def __init__(self, radiance):
        self.radiance = np.asarray(radiance, np.float64).reshape(3)

    def __call__(self, dirs):
        return np.broadcast_to(self.radiance, np.shape(dirs)[:-1] + (3,)).copy()


def sky_source(domes: Sequence):
    """The ``sky`` of escaping rays (``transport.build_transport``, probes, doors) for these
    dome lights: None (no dome), a ``ConstantSky`` of their summed radiance when none is
    textured, else ``dirs -> sky_radiance(domes, dirs)``."""
    domes = [d for d in domes if d.kind == "dome"]
    if not domes:
        return None
    if not any(d.texture for d in domes):
        return ConstantSky(np.sum([np.broadcast_to(_light_radiance(d), (3,)) for d in domes], axis=0))
    return lambda dirs: sky_radiance(domes, dirs)


def _linked(light, receiver_mesh: np.ndarray) -> np.ndarray:
    """(n,) bool: receivers this light illuminates (light_link; -1 = always)."""
    rm = np.asarray(receiver_mesh, dtype=np.int64)
    if light.light_link is None:
        return np.ones(rm.shape, bool)
    link = np.asarray(light.light_link, dtype=bool)
    ok = (rm >= 0) & (rm < link.size)
    out = np.ones(rm.shape, bool)
    out[ok] = link[rm[ok]]
    out[rm >= link.size] = False
    return out


# -- light sampling: compiled kernels (uberbake/bake/direct_kernels.py) --------------------------
# Each light shape has one compiled emit kernel that samples it (docs/lights.md has the
# strategies) and writes the active shadow rays straight into occluded()'s float32 arrays;
# ``_light_prep`` packs the light's parameters for it once per light. The numpy
# ``_spherical_rect`` below is kept for uberbake/bake/doors.py (the kernel has its own copy).

def _spherical_rect(p, s, ex, ey, u):
    """Ureña et al. 2013 spherical rectangle sampling (after pbrt-v4).

    p (m,3) receivers; s (3,) corner; ex, ey (3,) orthogonal edges; u (m,k,2).
    Returns points (m,k,3), pdf (m,) = 1/solid angle (0 where degenerate), omega (m,).
    """
    exl, eyl = np.linalg.norm(ex), np.linalg.norm(ey)
    rx, ry = ex / exl, ey / eyl
    rz = np.cross(rx, ry)
    dl = s[None, :] - p
    x0 = dl @ rx
    y0 = dl @ ry
    z0 = dl @ rz
    flip = z0 > 0
    z0 = np.where(flip, -z0, z0)                       # (m,)
    rzm = np.where(flip[:, None], -rz, rz)              # (m,3)
    x1, y1 = x0 + exl, y0 + eyl
    v00 = np.stack([x0, y0, z0], -1)
    v01 = np.stack([x0, y1, z0], -1)
    v10 = np.stack([x1, y0, z0], -1)
    v11 = np.stack([x1, y1, z0], -1)
    n0 = _unit(np.cross(v00, v10))
    n1 = _unit(np.cross(v10, v11))
    n2 = _unit(np.cross(v11, v01))
    n3 = _unit(np.cross(v01, v00))

    def angle(a, b):  # robust angle between unit vectors
        dot = (a * b).sum(-1)
        return np.where(dot < 0, np.pi - 2 * np.arcsin(np.clip(np.linalg.norm(a + b, axis=-1) / 2, 0, 1)),
                        2 * np.arcsin(np.clip(np.linalg.norm(b - a, axis=-1) / 2, 0, 1)))

    g0, g1, g2, g3 = angle(-n0, n1), angle(-n1, n2), angle(-n2, n3), angle(-n3, n0)
    omega = g0 + g1 + g2 + g3 - 2.0 * np.pi
    b0, b1 = n0[:, 2:3], n2[:, 2:3]
    u0, u1 = u[..., 0], u[..., 1]
    au = u0 * (g0 + g1 - 2 * np.pi)[:, None] + (u0 - 1) * (g2 + g3)[:, None]
    sin_au = np.sin(au)
    fu = (np.cos(au) * b0 - b1) / np.where(np.abs(sin_au) > 1e-300, sin_au, 1e-300)
    cu = np.copysign(1.0 / np.sqrt(fu * fu + b0 * b0), fu)
    cu = np.clip(cu, -sampling.ONE_MINUS_EPS, sampling.ONE_MINUS_EPS)
    xu = -(cu * z0[:, None]) / np.sqrt(np.maximum(1e-300, 1 - cu * cu))
    xu = np.clip(xu, x0[:, None], x1[:, None])
    dd = np.sqrt(xu * xu + (z0 * z0)[:, None])
    h0 = y0[:, None] / np.sqrt(dd * dd + (y0 * y0)[:, None])
    h1 = y1[:, None] / np.sqrt(dd * dd + (y1 * y1)[:, None])
    hv = h0 + u1 * (h1 - h0)
    hv2 = hv * hv
    yv = np.where(hv2 < 1 - 1e-12, hv * dd / np.sqrt(np.maximum(1e-300, 1 - hv2)), y1[:, None])
    pts = (p[:, None, :] + xu[..., None] * rx + yv[..., None] * ry
           + z0[:, None, None] * rzm[:, None, :])
    pdf = np.where(omega > 0, 1.0 / np.where(omega > 0, omega, 1.0), 0.0)
    return pts, pdf, omega


def _bound(light) -> tuple[np.ndarray, float] | None:
    """World bounding sphere (centre, radius) of a finite light, None for distant/dome."""
    if light.kind not in ("rect", "disk", "sphere", "cylinder"):
        return None
    m3, o = _frame(light)
    sx, sy, sz = np.linalg.norm(m3, axis=1)
    if light.kind == "rect":
        r = 0.5 * np.hypot(sx * light.width, sy * light.height)
    elif light.kind == "disk":
        r = light.radius * max(sx, sy)
    elif light.kind == "sphere":
        r = light.radius * max(sx, sy, sz)
    else:
        r = np.hypot(0.5 * light.length * sx, light.radius * max(sy, sz))
    return o, float(r) * (1.0 + 1e-6)


_KINDS = ("rect", "disk", "sphere", "cylinder", "distant", "dome")


def _is_delta(light) -> bool:
    return light.kind == "distant" and float(light.angle) <= 0.0


def _shaping_params(light) -> np.ndarray:
    """(14,) float64 radiance and ShapingAPI parameters of a light (layout: direct_kernels)."""
    out = np.zeros(14)
    out[0:3] = _light_radiance(light)
    cone = float(light.shaping_cone_angle)
    focus = float(light.shaping_focus)
    if cone >= 180.0 and focus <= 0.0:
        return out
    out[11:14] = _light_axis(light)
    if cone < 180.0:
        cutoff = float(np.radians(max(cone, 0.0)))
        soft = float(np.clip(light.shaping_cone_softness, 0.0, 1.0))
        out[3:6] = 1.0, cutoff, cutoff * (1.0 - soft)
    if focus > 0.0:
        out[6:8] = 1.0, focus
        out[8:11] = np.asarray(light.shaping_focus_tint, dtype=np.float64).reshape(3)
    return out


def _cross(a, b) -> np.ndarray:
    """np.cross of two 3-vectors (the same products and differences, so the same bits) without
    its ~12 us of set-up per call: the light parameters are computed per light per call."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _light_params(light) -> np.ndarray | None:
    """(p,) float64 parameters of the light's emit kernel (None: it emits nothing)."""
    m3, o = _frame(light)
    kind = light.kind
    if kind == "rect":
        ex = m3[0] * float(light.width)
        ey = m3[1] * float(light.height)
        s = o - 0.5 * ex - 0.5 * ey
        nz = _cross(ex, ey)
        area = float(np.linalg.norm(nz))
        if area <= 0:
            return None
        n_emit = nz / area
        if np.dot(n_emit, -m3[2]) < 0:
            n_emit = -n_emit
        exl, eyl = np.linalg.norm(ex), np.linalg.norm(ey)
        rx, ry = ex / exl, ey / eyl
        ortho = abs(np.dot(ex, ey)) <= 1e-9 * exl * eyl
        return np.concatenate([s, rx, ry, _cross(rx, ry), [exl, eyl], ex, ey, n_emit, o,
                               [1.0 / area, float(ortho), _MIN_SPHERICAL_RECT]])
    if kind == "disk":
        r = float(light.radius)
        nz = _cross(m3[0], m3[1])
        jac = float(np.linalg.norm(nz))
        area = np.pi * r * r * jac
        if area <= 0:
            return None
        n_emit = nz / jac
        if np.dot(n_emit, -m3[2]) < 0:
            n_emit = -n_emit
        return np.concatenate([o, m3[0], m3[1], n_emit, [1.0 / area, r]])
    if kind == "sphere":
        R = float(light.radius) * float(np.cbrt(abs(np.linalg.det(m3))))
        if R <= 0:
            return None        # a zero-radius sphere has no area: it emits nothing
        return np.concatenate([o, [R]])
    if kind == "cylinder":
        r, ln = float(light.radius), float(light.length)
        if r <= 0 or ln <= 0:
            return None
        # normal: local (0, cos, sin) through the inverse transpose; the area Jacobian
        # |d/dx x d/dphi| = 2 pi r ln |cos (e0 x e2) - sin (e0 x e1)|: both quadratic forms
        a = np.linalg.inv(m3).T
        a1, a2 = a[1], a[2]
        c02, c01 = _cross(m3[0], m3[2]), _cross(m3[0], m3[1])
        return np.concatenate([o, m3.ravel(), a1, a2,
                               [a1 @ a1, a1 @ a2, a2 @ a2, c02 @ c02, c02 @ c01, c01 @ c01,
                                r, ln, 2.0 * np.pi * r * ln]])
    if kind == "distant":
        half = 0.5 * np.radians(float(np.clip(light.angle, 0.0, 360.0)))
        return np.concatenate([_unit(m3[2]), [2.0 * np.sin(0.5 * half) ** 2]])
    return np.array([DOME_COSINE_FRACTION])       # constant dome


def _light_prep(light, tr):
    """What one light's chunks need, computed once per light in the calling thread:
    (emit kernel or None for a textured dome, params, shaping, has_tfar, ulp, floor,
    eps_light, do_var), or None where the light emits nothing. eps_light = 2 epsilon of the
    largest coordinate on the light's bounding sphere: a bound on the light's share of the
    per-sample ray shortening (``direct_kernels._eps_receiver``)."""
    from uberbake.bake import direct_kernels as K

    if light.kind == "dome" and light.texture:
        emit, lp = None, np.zeros(0)
    else:
        lp = _light_params(light)
        if lp is None:
            return None
        emit = getattr(K, "emit_" + light.kind)
    has_tfar = light.kind not in ("distant", "dome")
    ulp, floor = tr.epsilon_params()      # RayTracer.epsilon, evaluated in the kernel
    bound = _bound(light)
    eps_light = 0.0 if bound is None else 2.0 * max(ulp * (float(np.abs(bound[0]).max()) + bound[1]), floor)
    return emit, lp, _shaping_params(light), has_tfar, ulp, floor, eps_light, not _is_delta(light)


@lru_cache(maxsize=64)
def _plan(k: int):
    """``error.contrast_plan(k)`` with the kernel's contrast mode (4 grid, 5 Latin 4s, 2 pairs)."""
    idx, _, norm = contrast_plan(k)
    shape = _grid_shape(k)
    mode = 4 if shape is not None and min(shape) >= 2 else (5 if shape is None and k >= 4 else 2)
    return np.ascontiguousarray(idx, np.int64), mode, float(norm)


def _draw_strata(n: int, k: int, rng: np.random.Generator):
    """The uniforms a chunk of n receivers with k samples needs from the caller:
    (u, ga, gb). With a ga x gb grid (``sampling._grid_shape(k)``) nothing is drawn: the emit
    kernels compute their jitter from the light's root (``direct_kernels._uv``) and u is
    (0, k, 2). Otherwise u is ``sampling.stratified_2d(n, k, rng)`` (Latin hypercube) and
    ga = gb = 0."""
    shape = _grid_shape(k)
    if n == 0 or k == 0 or shape is None:
        return sampling.stratified_2d(n, k, rng), 0, 0
    return np.empty((0, k, 2)), shape[0], shape[1]


def _light_root(rng: np.random.Generator) -> np.uint64:
    """A light's stream root for the kernels' counter-based jitter (one draw per light)."""
    return np.uint64(rng.integers(0, 2**63 - 1, dtype=np.int64))


_TLS = threading.local()
_NO_VAR = np.zeros((0, 3))


def _new_buffers(n: int):
    """Fresh ray buffers of n rows, in the emit kernels' layout (``_buffers``)."""
    return (np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.float32),
            np.empty(n, np.int32), np.empty(n, np.int32), np.empty((n, 3)), np.empty((n, 3)), np.empty(n))


def _buffers(n: int):
    """Per-thread ray buffers of at least n rows: o32, d32 (n, 3) float32, t32 (n,) float32,
    ri, si (n,) int32, wi, lw (n, 3) float64, cosp (n,) float64. A chunk uses them only
    while it runs (``_shadow_chunk`` returns fresh arrays)."""
    b = getattr(_TLS, "bufs", None)
    if b is not None and b[0].shape[0] >= n:
        return b
    size = max(int(n), 4096)
    b = _new_buffers(size)
    if size <= 4 * CHUNK_RAYS:                   # keep the usual sizes for the next chunk
        _TLS.bufs = b
    return b


def _blocked(n: int) -> np.ndarray:
    """A per-thread (>= n,) bool scratch for ``occlude_accumulate``'s occlusion answers."""
    b = getattr(_TLS, "blocked", None)
    if b is not None and b.shape[0] >= n:
        return b
    b = np.empty(max(int(n), 4096), np.bool_)
    if b.shape[0] <= 4 * CHUNK_RAYS:
        _TLS.blocked = b
    return b


def _shadow_rays(emit, points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light,
                 has_tfar):
    """The shadow rays (org, dirs, tfar or None) that ``occlude_accumulate`` traced for one chunk,
    made again by the same emit kernel (for a tracer's ``record_rays``: the bake benchmark's
    raw replay)."""
    bufs = _new_buffers(sel.shape[0] * u.shape[1])
    c = emit(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light, *bufs)
    return bufs[0][:c], bufs[1][:c], (bufs[2][:c] if has_tfar else None)


def _sample_textured_dome(light, p, u, normals, probe):
    """Textured dome samples (numpy: importance map + hemisphere mixture, one-sample MIS).

    Returns wi (m, k, 3), L (m, k, 3) radiance along -wi, pdf (m, k), valid (m, k) bool.
    """
    nrm = np.where(probe[:, None], np.array([0.0, 0.0, 1.0]), normals)
    f = DOME_COSINE_FRACTION
    dm = _dome_map(light)
    a = DOME_IMPORTANCE_FRACTION
    pick = u[..., 0] < a
    ua = np.where(pick, u[..., 0] / a, (u[..., 0] - a) / (1.0 - a))
    uu = np.stack([np.minimum(ua, sampling.ONE_MINUS_EPS), u[..., 1]], -1)
    w_imp, _ = dm.sample(uu)
    dh, _ = sampling.mixture_hemisphere(uu, f)
    ds, _ = sampling.uniform_sphere(uu)
    w_hem = sampling.to_world(np.where(probe[:, None, None], ds, dh), nrm[:, None, :])
    wi = np.where(pick[..., None], w_imp, w_hem)
    c = (wi * nrm[:, None, :]).sum(-1)
    hemi = np.where(probe[:, None], sampling.INV_4PI, sampling.mixture_pdf(c, f))
    pdf = a * dm.pdf(wi) + (1.0 - a) * hemi
    L = _light_radiance(light) * dm.lookup(wi)
    valid = pdf > 0
    return wi, L, np.where(valid, pdf, 0.0), valid


def _shadow_chunk(points, normals, probe, origins, sh_order, job):
    """Shadow rays of one receiver chunk of one light (a ``direct_light`` job).

    job : (light, tracer, sel (m,) receiver indices, (u, root, ga, gb): ``_draw_strata``'s
    uniforms and the light's stream root, done, prep from ``_light_prep``). Returns (sel, acc (m, 1 + nc, 3) [E, SH...] sums,
    E_var part (m, 3) or None, rays, done).
    """
    from uberbake.bake import direct_kernels as K

    light, tr, sel, strata, done, prep = job
    if light is None:
        return None, None, None, 0, done
    u, root, ga, gb = strata
    emit, lp, shp, has_tfar, ulp, floor, eps_light, do_var = prep
    m, k = sel.shape[0], u.shape[1]
    bufs = _buffers(m * k)
    nc = (int(sh_order) + 1) ** 2
    if emit is not None and getattr(tr, "backend", None) == "embree":
        # sampling, then the shadow rays and the sums in one compiled call (no Python between)
        c = emit(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light, *bufs)
        if c == 0:
            return None, None, None, 0, None
        acc = np.zeros((m, 1 + nc, 3))
        var = np.zeros((m, 3))
        idx, mode, norm = _plan(int(k))
        scene = tr._scene.handle if tr.n_triangles else 0
        o32, d32, t32, ri, si, wi_, lw, cosp = bufs
        K.occlude_accumulate(c, o32, d32, t32, scene, has_tfar, _blocked(c), ri, si, wi_, lw, cosp, int(k),
                             int(sh_order), bool(do_var), idx, mode, norm, acc, var, np.zeros((k, 3)))
        if scene:
            tr._count(c)
            record = getattr(tr, "record_rays", None)
            if record is not None:          # how to make these rays again, for a replay
                record(partial(_shadow_rays, emit, points, normals, probe, origins, sel, u, root, ga, gb, lp, shp,
                               ulp, floor, eps_light, has_tfar), "occluded")
        return sel, acc, (var if do_var else None), int(c), None
    if emit is not None:
        c = emit(points, normals, probe, origins, sel, u, root, ga, gb, lp, shp, ulp, floor, eps_light, *bufs)
    else:
        if ga:
            u = np.empty((m, k, 2))
            K.strata_u(root, sel, k, ga, gb, u)
        wi, L, pdf, valid = _sample_textured_dome(light, points[sel], u, normals[sel], probe[sel])
        c = K.emit_given(normals, probe, origins, sel, np.ascontiguousarray(wi), np.ascontiguousarray(L),
                         pdf, valid, *bufs)
    if c == 0:
        return None, None, None, 0, None
    o32, d32, t32, ri, si, wi_, lw, cosp = bufs
    blocked = tr.occluded(o32[:c], d32[:c], t32[:c] if has_tfar else None)
    acc = np.zeros((m, 1 + nc, 3))
    var = np.zeros((m, 3))
    idx, mode, norm = _plan(int(k))
    K.accumulate(c, np.ascontiguousarray(blocked, np.bool_), ri, si, wi_, lw, cosp, int(k), int(sh_order),
                 bool(do_var), idx, mode, norm, acc, var, np.zeros((k, 3)))
    return sel, acc, (var if do_var else None), int(c), None

# -- the kernel ---------------------------------------------------------------------------
def direct_light(lights: Sequence, light_ids: Sequence[int], tracer, points: np.ndarray,
                 normals: np.ndarray, receiver_mesh: np.ndarray, *, n_samples: int,
                 rng: np.random.Generator, shadow_tracers: dict | None = None, sh_order: int = 1,
                 geo_normals: np.ndarray | None = None, include_dome: bool = True,
                 chunk_rays: int = CHUNK_RAYS,
                 progress: Callable[[int, int], None] | None = None,
                 threads: int | None = None) -> DirectResult:
    """Direct irradiance and incident-radiance SH from lights[i] for i in light_ids.

    lights : the scene's Light records; light_ids : which of them to sum.
    tracer : RayTracer of the shadow-casting scene (used unless shadow_tracers has
        an entry for the light id: a tracer built with that light's shadow_link). With its
        ``embree`` backend each chunk traces in ``direct_kernels.occlude_accumulate``; a tracer
        with a ``record_rays(make, query)`` method is handed, per such chunk, a ``make() ->
        (org, dirs, tfar or None)`` that makes its shadow rays again, and ``"occluded"``.
    points : (n, 3) float world receivers; normals : (n, 3) float unit shading
        normals (rows of zeros = probe receivers: whole sphere, no horizon, E = 0).
    receiver_mesh : (n,) int mesh index of each receiver for light_link (-1 = none:
        always lit).
    n_samples : stratified samples per receiver per light (distant lights with
        angle 0 use one ray); rng : the only source of randomness.
    sh_order : 0, 1 or 2. geo_normals : (n, 3) geometric normals for ray offsets
        (default: normals). include_dome : sample dome lights here (default; the
        transport must then ignore gather-ray misses) or skip them.
    chunk_rays : receivers are processed in chunks of at most this many rays.
    progress : optional callback(done_lights, total_lights), called from the calling thread.
    threads : threads that run receiver chunks at once (default ``raytrace.ray_threads()``);
        the random draws and the sums keep their order, so the result is bit-identical
        for any value.
    Returns DirectResult (E (n,3), sh (n,nc,3), rays). Light ``direct`` mode is
    not consulted: the caller picks light_ids (a runtime light still needs its
    direct term as the source of its baked bounces).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = points.shape[0]
    receiver_mesh = np.broadcast_to(np.asarray(receiver_mesh, dtype=np.int64), (n,))
    gn = normals if geo_normals is None else np.asarray(geo_normals, np.float64).reshape(-1, 3)
    if int(sh_order) not in (0, 1, 2):
        raise ValueError(f"sh_order {sh_order} not supported (0, 1 or 2)")
    nc = (int(sh_order) + 1) ** 2
    E = np.zeros((n, 3))
    E_var = np.zeros((n, 3))
    sh = np.zeros((n, nc, 3))
    rays = 0
    k_req = max(int(n_samples), 1)
    from uberbake.bake import direct_kernels as K

    points = np.ascontiguousarray(points)
    normals = np.ascontiguousarray(normals)
    probe = np.empty(n, bool)
    origins = np.empty((n, 3))
    K.receivers_setup(points, normals, np.ascontiguousarray(gn), *tracer.epsilon_params(), probe, origins)
    shadow_tracers = shadow_tracers or {}
    ids = list(light_ids)

    def jobs():
        """(light, tracer, sel, (u, root, ga, gb), done, prep) per receiver chunk, in order:
        the rng is drawn here only (one root per light, and Latin-hypercube strata)."""
        for done, li in enumerate(ids):
            light = lights[li]
            if light.kind == "dome" and not include_dome:
                continue
            if light.kind not in _KINDS:
                raise LightError(f"unsupported light kind {light.kind!r}", prim=light.path)
            if not np.any(_light_radiance(light) > 0):
                continue
            tr = shadow_tracers.get(li, tracer)
            prep = _light_prep(light, tr)
            lit = _linked(light, receiver_mesh)
            bound = _bound(light)
            if bound is not None:
                # cull receivers whose hemisphere cannot see the light's bounding sphere
                c, rb = bound
                K.cull_bound(points, normals, probe, np.asarray(c, np.float64), float(rb), lit)
            k = 1 if _is_delta(light) else k_req
            root = _light_root(rng)
            step = max(1, min(int(chunk_rays), max(_MIN_CHUNK_RAYS, -(-n * k // _MIN_CHUNKS))) // k)
            # the lit receivers of each range [s, s + step), as views of one index array
            lit_idx = np.flatnonzero(lit)
            cuts = np.searchsorted(lit_idx, np.arange(0, n + step, step)).tolist()
            grid = _grid_shape(k) if k else None
            u_grid = np.empty((0, k, 2))
            for c0, c1 in zip(cuts[:-1], cuts[1:]):
                if c1 == c0:
                    continue
                sel = lit_idx[c0:c1]
                if grid is None:          # Latin hypercube: drawn here, even if prep is None
                    u, ga, gb = _draw_strata(c1 - c0, k, rng)
                else:
                    u, ga, gb = u_grid, grid[0], grid[1]
                if prep is not None:
                    yield light, tr, sel, (u, root, ga, gb), None, prep
            yield None, None, None, None, done + 1, None   # end of this light: progress

    # chunks run on ray_threads() threads (one chunk's sampling overlaps another's shadow
    # rays); the sums are taken here in chunk order, so the result is the same for any count
    for sel, acc, var, nrays, done in ordered_map(partial(_shadow_chunk, points, normals, probe, origins, sh_order), jobs(), threads):
        if done is not None:
            if progress is not None:
                progress(done, len(ids))
            continue
        if sel is None:
            continue
        rays += nrays
        K.scatter_add(E, sh, E_var, sel, acc, var if var is not None else _NO_VAR, var is not None)
    from uberbake.jit import zero_non_finite

    for a in (E, sh, E_var):
        zero_non_finite(a.reshape(-1))
    return DirectResult(E=E, sh=sh, rays=rays, E_var=E_var)
