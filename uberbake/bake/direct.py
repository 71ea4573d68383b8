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

from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Callable, Sequence

import numpy as np

from uberbake import sampling
from uberbake.bake.error import strata_variance
from uberbake.errors import LightError
from uberbake.raytrace import ordered_map

# Shadow rays per occluded() call (receivers are chunked to stay below this; chunks this
# size keep the temporaries near the caches and give the threads enough jobs to overlap).
CHUNK_RAYS = 1 << 16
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


def _sh_into(out: np.ndarray, d: np.ndarray, order: int) -> None:
    """``np.moveaxis(sh_basis(d, order), -1, 1)`` written into out (m, nc, k) for dirs (m, k, 3)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out[:, 0] = 0.282095
    if order >= 1:
        np.multiply(y, 0.488603, out=out[:, 1])
        np.multiply(z, 0.488603, out=out[:, 2])
        np.multiply(x, 0.488603, out=out[:, 3])
    if order >= 2:
        out[:, 4] = 1.092548 * x * y
        out[:, 5] = 1.092548 * y * z
        out[:, 6] = 0.315392 * (3.0 * z * z - 1.0)
        out[:, 7] = 1.092548 * x * z
        out[:, 8] = 0.546274 * (x * x - y * y)
    if order > 2:
        raise ValueError(f"sh_order {order} not supported (0, 1 or 2)")


# -- light helpers -----------------------------------------------------------------
def _absmax(x: np.ndarray) -> np.ndarray:
    """(n, 1) float64 largest |component| of points (n, 3): ``RayTracer.epsilon`` accepts it
    in place of the points (it reduces over the last axis) and skips a slow 3-wide reduce."""
    a = np.abs(x)
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])[:, None]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row dot products of (..., 3) arrays without a 3-wide ufunc reduce."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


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


def _shaped_radiance(light, wi: np.ndarray) -> np.ndarray:
    """(m, k, 3) radiance arriving along -wi (unit dirs toward the light, (m, k, 3)).

    Without shaping it is a read-only broadcast of the constant radiance (no per-sample
    array is built); otherwise radiance * ``shaping_factor(light, -wi)``.
    """
    Le = _light_radiance(light)
    if float(light.shaping_cone_angle) >= 180.0 and float(light.shaping_focus) <= 0.0:
        return np.broadcast_to(Le, wi.shape)
    return Le * shaping_factor(light, -wi)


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


# -- per-kind samplers -----------------------------------------------------------------
# Each returns (wi (m,k,3) unit dirs toward the light, dist (m,k) distance to the
# sample or inf, Le (m,k,3) radiance arriving along -wi, pdf (m,k) solid-angle pdf,
# valid (m,k) bool, lpos (m,k,3) sample point or None). Delta samplers return
# pdf = 1 and Le = the irradiance normal to wi.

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


def _area_to_solid(p, x, n_light, area_pdf):
    """Convert area samples x (m,k,3) with unit normals to (wi, dist, pdf, cos_l)."""
    d = x - p[:, None, :]
    dist = np.sqrt(_dot3(d, d))
    wi = d / np.where(dist > 0, dist, 1.0)[..., None]
    cos_l = -_dot3(wi, n_light)         # cosine at the light between its normal and -wi
    ok = (cos_l > 1e-12) & (dist > 0)
    pdf = np.where(ok, area_pdf * dist * dist / np.where(ok, cos_l, 1.0), 0.0)
    return wi, dist, pdf, ok


def _sample_rect(light, p, u):
    m3, o = _frame(light)
    ex = m3[0] * float(light.width)
    ey = m3[1] * float(light.height)
    s = o - 0.5 * ex - 0.5 * ey
    nz = np.cross(ex, ey)
    area = float(np.linalg.norm(nz))
    if area <= 0:
        return None
    n_emit = nz / area
    if np.dot(n_emit, -m3[2]) < 0:
        n_emit = -n_emit
    m, k = u.shape[:2]
    front = (p - o) @ n_emit > 0                       # receivers on the emitting side
    wi = np.zeros((m, k, 3))
    dist = np.zeros((m, k))
    pdf = np.zeros((m, k))
    ok = np.zeros((m, k), bool)
    x = np.zeros((m, k, 3))
    use = np.zeros(m, bool)
    ortho = abs(np.dot(ex, ey)) <= 1e-9 * np.linalg.norm(ex) * np.linalg.norm(ey)
    idx = np.flatnonzero(front)
    if ortho and idx.size:
        xs, pdf_s, omega = _spherical_rect(p[idx], s, ex, ey, u[idx])
        good = omega > _MIN_SPHERICAL_RECT
        gi = idx[good]
        use[gi] = True
        d = xs[good] - p[gi][:, None, :]
        dd = np.linalg.norm(d, axis=-1)
        wi[gi] = d / np.where(dd > 0, dd, 1.0)[..., None]
        dist[gi] = dd
        pdf[gi] = pdf_s[good][:, None]
        ok[gi] = dd > 0
        x[gi] = xs[good]
    ai = np.flatnonzero(front & ~use)                   # area sampling (tiny or sheared)
    if ai.size:
        xa = s + u[ai, :, 0:1] * ex + u[ai, :, 1:2] * ey
        wi[ai], dist[ai], pdf[ai], ok[ai] = _area_to_solid(p[ai], xa, n_emit, 1.0 / area)
        x[ai] = xa
    L = _shaped_radiance(light, wi)
    return wi, dist, L, pdf, ok, x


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


def _sample_disk(light, p, u):
    m3, o = _frame(light)
    r = float(light.radius)
    nz = np.cross(m3[0], m3[1])
    jac = float(np.linalg.norm(nz))
    area = np.pi * r * r * jac
    if area <= 0:
        return None
    n_emit = nz / jac
    if np.dot(n_emit, -m3[2]) < 0:
        n_emit = -n_emit
    front = (p - o) @ n_emit > 0
    q = sampling.concentric_disk(u) * r
    x = o + q[..., 0:1] * m3[0] + q[..., 1:2] * m3[1]
    wi, dist, pdf, ok = _area_to_solid(p, x, n_emit, 1.0 / area)
    valid = ok & front[:, None]
    L = _shaped_radiance(light, wi)
    return wi, dist, L, pdf, valid, x


def _sample_sphere(light, p, u):
    m3, c = _frame(light)
    scale = float(np.cbrt(abs(np.linalg.det(m3))))
    R = float(light.radius) * scale
    if R <= 0:
        return None        # a zero-radius sphere has no area: it emits nothing
    dc = c[None, :] - p
    d = np.linalg.norm(dc, axis=-1)
    outside = d > R * (1.0 + 1e-9)
    axis = dc / np.where(d > 0, d, 1.0)[:, None]
    sin2 = np.where(outside, (R / np.where(d > 0, d, 1.0)) ** 2, 0.0)
    cos_max = np.sqrt(np.maximum(0.0, 1.0 - sin2))
    omc = sin2 / (1.0 + cos_max)
    # sampling.uniform_cone + to_world, fused (same arithmetic, fewer (m, k, 3) temporaries)
    omc = np.clip(omc, 0.0, 2.0)
    tt = u[..., 0] * omc[:, None]                     # 1 - cos
    cos_t = 1.0 - tt
    r = np.sqrt(np.maximum(0.0, tt * (2.0 - tt)))
    phi = 2.0 * np.pi * u[..., 1]
    lx = r * np.cos(phi)
    ly = r * np.sin(phi)
    with np.errstate(divide="ignore"):
        pdf = np.broadcast_to(np.where(omc > 0.0, sampling.INV_2PI / np.where(omc > 0.0, omc, 1.0), np.inf)[:, None],
                              cos_t.shape)
    tv, bv = sampling.frame_from_normal(axis)
    wi = np.empty(cos_t.shape + (3,))
    for j in range(3):
        wi[..., j] = lx * tv[:, None, j] + ly * bv[:, None, j] + cos_t * axis[:, None, j]
    sin2_t = lx ** 2 + ly ** 2
    dist = d[:, None] * cos_t - np.sqrt(np.maximum(0.0, R * R - (d * d)[:, None] * sin2_t))
    dist = np.maximum(dist, 0.0)
    x = p[:, None, :] + wi * dist[..., None]
    valid = outside[:, None] & np.isfinite(pdf) & (pdf > 0)
    pdf = np.where(valid, pdf, 0.0)
    L = _shaped_radiance(light, wi)
    return wi, dist, L, pdf, valid, x


def _sample_cylinder(light, p, u):
    m3, o = _frame(light)
    r, ln = float(light.radius), float(light.length)
    if r <= 0 or ln <= 0:
        return None
    xl = (u[..., 0] - 0.5) * ln
    phi = 2.0 * np.pi * u[..., 1]
    cp, sp = np.cos(phi), np.sin(phi)
    rc, rs = r * cp, r * sp
    x = np.empty(xl.shape + (3,))
    for j in range(3):                    # o + xl m3[0] + r cos m3[1] + r sin m3[2]
        x[..., j] = o[j] + xl * m3[0, j] + rc * m3[1, j] + rs * m3[2, j]
    # normal: local (0, cos, sin) through the inverse transpose; the area Jacobian
    # |d/dx x d/dphi| = 2 pi r ln |cos (e0 x e2) - sin (e0 x e1)|: both as quadratic forms
    # in (cos, sin), so no per-sample (m, k, 3) cross product or norm is needed
    a = np.linalg.inv(m3).T
    a1, a2 = a[1], a[2]
    nn = np.sqrt(np.maximum(cp * cp * (a1 @ a1) + 2.0 * cp * sp * (a1 @ a2) + sp * sp * (a2 @ a2), 0.0))
    inv_nn = 1.0 / np.where(nn > 0, nn, 1.0)
    n_w = np.empty(x.shape)
    for j in range(3):
        n_w[..., j] = (cp * a1[j] + sp * a2[j]) * inv_nn
    c02 = np.cross(m3[0], m3[2])
    c01 = np.cross(m3[0], m3[1])
    jac2 = cp * cp * (c02 @ c02) - 2.0 * cp * sp * (c02 @ c01) + sp * sp * (c01 @ c01)
    jac = (2.0 * np.pi * r * ln) * np.sqrt(np.maximum(jac2, 0.0))
    area_pdf = np.where(jac > 0, 1.0 / np.where(jac > 0, jac, 1.0), 0.0)
    wi, dist, pdf, ok = _area_to_solid(p, x, n_w, area_pdf)
    L = _shaped_radiance(light, wi)
    return wi, dist, L, pdf, ok, x


def _sample_distant(light, p, u):
    m3, _ = _frame(light)
    axis = _unit(m3[2])                               # toward the light (it emits along -Z)
    m, k = u.shape[:2]
    half = 0.5 * np.radians(float(np.clip(light.angle, 0.0, 360.0)))
    omc = 2.0 * np.sin(0.5 * half) ** 2
    if omc <= 0.0:
        wi = np.broadcast_to(axis, (m, k, 3)).copy()
        pdf = np.ones((m, k))
    else:
        loc, pdf = sampling.uniform_cone(u, 1.0 - omc, one_minus_cos_max=omc)
        wi = sampling.to_world(loc, axis)
    dist = np.full((m, k), np.inf)
    L = _shaped_radiance(light, wi)
    return wi, dist, L, pdf, np.ones((m, k), bool), None


def _sample_dome(light, p, u, normals, probe):
    m, k = u.shape[:2]
    nrm = np.where(probe[:, None], np.array([0.0, 0.0, 1.0]), normals)
    f = DOME_COSINE_FRACTION

    def hemi_pdf(w):
        c = (w * nrm[:, None, :]).sum(-1)
        return np.where(probe[:, None], sampling.INV_4PI, sampling.mixture_pdf(c, f))

    def hemi_sample(uu):
        dh, _ = sampling.mixture_hemisphere(uu, f)
        ds, _ = sampling.uniform_sphere(uu)
        d = np.where(probe[:, None, None], ds, dh)
        return sampling.to_world(d, nrm[:, None, :])

    if not light.texture:
        wi = hemi_sample(u)
        pdf = hemi_pdf(wi)
        L = np.broadcast_to(_light_radiance(light), (m, k, 3))
    else:
        dm = _dome_map(light)
        a = DOME_IMPORTANCE_FRACTION
        pick = u[..., 0] < a
        ua = np.where(pick, u[..., 0] / a, (u[..., 0] - a) / (1.0 - a))
        uu = np.stack([np.minimum(ua, sampling.ONE_MINUS_EPS), u[..., 1]], -1)
        w_imp, _ = dm.sample(uu)
        w_hem = hemi_sample(uu)
        wi = np.where(pick[..., None], w_imp, w_hem)
        pdf = a * dm.pdf(wi) + (1.0 - a) * hemi_pdf(wi)
        L = _light_radiance(light) * dm.lookup(wi)
    valid = pdf > 0
    return wi, np.full((m, k), np.inf), L, np.where(valid, pdf, 0.0), valid, None


_SAMPLERS = {"rect": _sample_rect, "disk": _sample_disk, "sphere": _sample_sphere,
             "cylinder": _sample_cylinder, "distant": _sample_distant}


def _is_delta(light) -> bool:
    return light.kind == "distant" and float(light.angle) <= 0.0


def _shadow_chunk(points, normals, probe, origins, sh_order, job):
    """Shadow rays of one receiver chunk of one light (a ``direct_light`` job).

    job : (light, tracer, sel (m,) receiver indices, u (m, k, 2) uniforms, done).
    Returns (sel, acc (m, 1 + nc, 3) [E, SH...] sums, E_var part (m, 3) or None, rays, done).
    """
    light, tr, sel, u, done = job
    nc = (int(sh_order) + 1) ** 2
    if light is None:
        return None, None, None, 0, done
    k = u.shape[1]
    p, nr, pr = points[sel], normals[sel], probe[sel]
    if light.kind == "dome":
        smp = _sample_dome(light, p, u, nr, pr)
    else:
        smp = _SAMPLERS[light.kind](light, p, u)
    if smp is None:
        return None, None, None, 0, None
    wi, dist, L, pdf, valid, xl = smp
    m = sel.size
    nr_ = nr[:, None, :]
    cos = wi[..., 0] * nr_[..., 0] + wi[..., 1] * nr_[..., 1] + wi[..., 2] * nr_[..., 2]
    active = valid & (pdf > 0) & (pr[:, None] | (cos > 0))
    if L.strides[:2] != (0, 0):               # radiance varies per sample (shaping, texture)
        active &= L.max(-1) > 0
    fi = np.flatnonzero(active)               # flat (receiver, sample) index, receiver-major
    if fi.size == 0:
        return None, None, None, 0, None
    ri = fi // k
    o = np.take(origins, np.take(sel, ri), axis=0)
    d = np.take(wi.reshape(-1, 3), fi, axis=0)
    if xl is None:
        tfar = None
    else:
        xs = np.take(xl.reshape(-1, 3), fi, axis=0)
        eps = 2.0 * tr.epsilon(_absmax(xs)) + tr.epsilon(_absmax(o))
        diff = xs - o
        tfar = np.maximum(np.sqrt(_dot3(diff, diff)) - eps, 0.0)
    blocked = tr.occluded(o, d, tfar)
    # dense per-sample weight: 1/(pdf k) where the sample is active and unblocked
    wgt = np.zeros(m * k)
    vis = fi[~blocked]
    wgt[vis] = 1.0 / (np.take(pdf.reshape(-1), vis) * k)
    wgt = wgt.reshape(m, k)
    off = (wgt == 0.0)[..., None]           # inactive/blocked samples: exact zeros, so a
    Lw = L * wgt[..., None]                 # non-finite value there cannot leak (0 * inf)
    np.copyto(Lw, 0.0, where=off)                                  # (m, k, 3)
    F = np.empty((m, 1 + nc, k))                                   # [cos+, Y_0, Y_1, ...]
    F[:, 0] = np.where(pr[:, None], 0.0, np.maximum(cos, 0.0))
    _sh_into(F[:, 1:], wi, sh_order)
    np.copyto(F, 0.0, where=np.moveaxis(off, -1, 1))
    acc = np.matmul(F, Lw)                                         # (m, 1 + nc, 3)
    var = None
    if k > 1 or not _is_delta(light):
        var = strata_variance(Lw * (F[:, 0] * k)[..., None])        # of (m, k, 3) cos L / pdf
    return sel, acc, var, int(fi.size), None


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
        an entry for the light id: a tracer built with that light's shadow_link).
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
    nc = (int(sh_order) + 1) ** 2
    E = np.zeros((n, 3))
    E_var = np.zeros((n, 3))
    sh = np.zeros((n, nc, 3))
    rays = 0
    k_req = max(int(n_samples), 1)
    probe = np.linalg.norm(normals, axis=-1) < 0.5
    origins = tracer.offset(points, np.where(probe[:, None], 0.0, _unit(gn)))
    shadow_tracers = shadow_tracers or {}
    ids = list(light_ids)
    def jobs():
        """(light, tracer, sel, u, done) per receiver chunk, in order: the rng is drawn here only."""
        for done, li in enumerate(ids):
            light = lights[li]
            if light.kind == "dome" and not include_dome:
                continue
            if light.kind not in _SAMPLERS and light.kind != "dome":
                raise LightError(f"unsupported light kind {light.kind!r}", prim=light.path)
            if not np.any(_light_radiance(light) > 0):
                continue
            tr = shadow_tracers.get(li, tracer)
            lit = _linked(light, receiver_mesh)
            bound = _bound(light)
            if bound is not None:
                # cull receivers whose hemisphere cannot see the light's bounding sphere
                c, rb = bound
                lit &= probe | (((c - points) * normals).sum(-1) > -rb)
            k = 1 if _is_delta(light) else k_req
            step = max(1, int(chunk_rays) // k)
            for s in range(0, n, step):
                e = min(n, s + step)
                sel = np.flatnonzero(lit[s:e]) + s
                if sel.size == 0:
                    continue
                yield light, tr, sel, sampling.stratified_2d(sel.size, k, rng), None
            yield None, None, None, None, done + 1       # end of this light: progress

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
        E[sel] += acc[:, 0]
        sh[sel] += acc[:, 1:]
        if var is not None:
            E_var[sel] += var
    E = np.where(np.isfinite(E), E, 0.0)
    sh = np.where(np.isfinite(sh), sh, 0.0)
    E_var = np.where(np.isfinite(E_var), E_var, 0.0)
    return DirectResult(E=E, sh=sh, rays=rays, E_var=E_var)
