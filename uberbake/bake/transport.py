"""Series-expansion light transport: gather rays traced once, bounces as sparse products.

DESIGN.md section 4. Every receiver (a lightmap texel, later a probe) shoots
``n_rays`` gather rays once, and what each ray hit is recorded:

* a hit on a lightmapped, front-facing triangle -> the (up to) 4 texels that
  bilinear filtering of the atlas reads at the hit's atlas pixel coordinate,
  with their bilinear weights;
* the hit surface's **emission** (material ``emissive``, looked up exactly at the
  hit triangle, not through texels) -> a dense per-receiver term;
* a ray that escapes -> ``sky(dir)`` -> another dense per-receiver term.

The operator is stored **factored**, ``T_c = R_c B``:

* ``B`` (n_recv * n_rays, n_texels + 1) csr float32, exactly 4 entries per ray:
  the bilinear taps (column ``n_texels`` is a zero "no tap" column, so rays that
  miss or hit something unlit need no compaction);
* ``R_c`` block-diagonal per-ray weights ``ray_w`` (n_recv, 1 + n_coeffs, n_rays)
  float32: channel 0 is ``cos(theta)/pdf/N`` (irradiance along the receiver
  normal), channel 1 + c is ``Y_c(dir)/pdf/N`` (incident-radiance SH, world
  directions, coefficient order of ``uberbake.encode.sh``).

``R_c B L`` is one sparse product ``B @ L`` (shared by every channel) and a
batched (n_rays x 3) matmul per receiver. Building it costs no sort or merge, so
the bake runs close to raw ray throughput; the explicit (n_recv, n_texels)
matrices ``Transport.E`` / ``Transport.SH`` are materialised on first use
(duplicates merged by scipy) for code that wants them.

With ``L_out`` the outgoing (reflected) radiance of each texel (Lambertian:
albedo/pi * irradiance), the irradiance along receiver normals is ``E @ L_out``
and bounce k+1 is ``E @ (albedo/pi * bounce_k)``: sparse products, not a new
trace, and every light set reuses the same operator.

Rules (counted in ``Transport.stats``):

* rays below the receiver's *geometric* horizon (possible when the shading
  normal tilts away from it) are not traced and contribute nothing
  (``below_horizon``);
* a hit on the back of a triangle (dot(dir, ng) > 0) reflects and emits nothing:
  every surface is one-sided for now (the bake scene carries no doubleSided flag),
  and a back-face hit means the ray leaked inside geometry (``back_face``);
* a hit on a triangle that is not lightmapped (``atlas.tri_page == -1``: meshes
  with receive = none/localGrid/globalGrid) reflects nothing; its emission still
  counts (``unmapped``);
* bilinear taps on empty atlas pixels (index -1) or on invalid (buried) texels are
  dropped and the remaining weights renormalised; when none remain the nearest
  non-empty texel within ``search_radius`` pixels takes weight 1 (``rescued``),
  otherwise the hit reflects nothing (``lost``).

Determinism: the caller's ``rng`` is asked for one 63-bit root seed. The uniforms of
gather ray j of receiver i are outputs ``(i * n_rays + j) * 2 + d`` of SplitMix64 seeded
with it (``gather_kernels.uniform``, computed where they are used), jittered on the a x b
grid of ``sampling.stratified_2d``; sample counts without a near-square grid use its Latin
hypercube, drawn per block of ``RNG_BLOCK`` receivers from ``SeedSequence(root,
spawn_key=(b,))``. Results are therefore bit-identical for a given seed whatever
``chunk_receivers`` or the thread count is, and any receiver range can be baked as an
independent task.

The per-ray work on either side of the Embree call (ray generation and operator weights,
front-face test, hit -> texel footprint) is compiled (``uberbake.bake.gather_kernels``); with
the compiled Embree path the trace runs inside the same kernel, sub-batch by sub-batch
(``gather_trace``), so rays and hits never leave the caches (docs/transport.md,
docs/bake-benchmark.md has the before/after).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property, partial

import numpy as np
import scipy.sparse as sp

from uberbake import buffers
from uberbake.bake.error import contrast_plan
from uberbake.encode.sh import n_coeffs
from uberbake.bake.gather_kernels import (dense_terms, emissive_hits, footprints, front_hits, gather_rays,
                                          gather_trace, pad_page, receiver_setup, sky_terms_constant, status_counts,
                                          texel_rows)
from uberbake.bake.operator_kernels import apply_taps
from uberbake.jit import zero_non_finite
from uberbake.threads import ordered_map, work_threads
from uberbake.sampling import _grid_shape, frame_from_normal, stratified_2d

RNG_BLOCK = 256          # receivers per random stream (Latin-hypercube sample counts)
_NO_UNIFORMS = np.zeros((0, 0, 2))
_NO_MISS, _NO_MISS_DIRS = np.zeros(0, np.int64), np.zeros((0, 3), np.float32)   # gather_trace: no miss list
_NO_SKY, _NO_SKY_ACC, _NO_SKY_CON = (np.zeros((0, 3), np.float32), np.zeros((0, 0, 3)),   # gather_trace:
                                     np.zeros((0, 0, 3), np.float32))                     # no constant sky
_SUB_RAYS = 2048         # rays per sub-batch of the fused gather kernel (its buffers: ~150 KB)
_GATHER_RAYS = 1 << 20   # rays per block when applying the operator (bounds transient memory)
_CHUNK_RAYS = 1 << 18     # default rays per traced batch
_CHUNKS_PER_THREAD = 4    # with several threads, at least this many batches per thread (if RNG_BLOCK allows)

__all__ = ["Transport", "BounceResult", "TexelLookup", "build_transport", "solve_bounces",
           "project_sh", "RNG_BLOCK"]


def _noop(*_a, **_k):
    pass


# -- results ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Transport:
    """The gather rays of every receiver, as a factored sparse operator over the texels.

    B : csr_matrix (n_recv * n_rays, n_texels + 1) float32, 4 entries per ray (ray
        j of receiver i is row i * n_rays + j): bilinear taps of what the ray hit;
        the last column is the zero "no tap" column.
    ray_w : (n_recv, 1 + n_coeffs, n_rays) float32 per-ray weights: [cos/pdf/N,
        Y_0/pdf/N, Y_1/pdf/N, ...].
    emission_E : (n_recv, 3) float64 irradiance from the emission of the hit surfaces.
    emission_SH : (n_recv, n_coeffs, 3) float64 the same as radiance SH.
    sky_E, sky_SH : the same for escaping rays (zeros when sky is None).
    n_rays : gather rays per receiver (before the horizon cull).
    rays_traced : rays actually traced.
    hit_fraction : fraction of traced rays that hit a triangle (front or back).
    sh_order : 1 (4 coefficients) or 2 (9).
    emission_contrast, sky_contrast : (n_recv, n_blocks, 3) float32 or None (no
        emission / no sky): the stratification block contrasts
        (``error.contrast_plan(n_rays)``) of the per-ray irradiance estimates
        ``cos/pdf * Le`` and ``cos/pdf * sky`` (3 B/ray each); ``error.gather_variance``
        adds the reflected part's contrasts to them for the error estimate.
    stats : dict of counts (traced, hits, escaped, back_face, unmapped, rescued,
        lost, below_horizon) and timings in seconds (t_sample, t_trace, t_map,
        t_assemble, t_total).
    four_taps : True when ``B`` has exactly four entries per row (``build_transport`` makes
        it so and says so: checking its indptr cost 116 ms on a 8.8M-ray operator).

    Derived: ``E`` (n_recv, n_texels) csr float32 with ``(E @ L_out)[i]`` the
    irradiance along receiver i's normal; ``SH`` tuple of n_coeffs such csr with
    ``(SH[c] @ L_out)[i]`` coefficient c of its incident-radiance SH (materialised
    and cached on first access; ``apply`` does the same without them).
    """

    B: sp.csr_matrix
    ray_w: np.ndarray
    emission_E: np.ndarray
    emission_SH: np.ndarray
    sky_E: np.ndarray
    sky_SH: np.ndarray
    n_rays: int
    rays_traced: int
    hit_fraction: float
    sh_order: int = 1
    stats: dict = field(default_factory=dict)
    emission_contrast: np.ndarray | None = None
    sky_contrast: np.ndarray | None = None
    four_taps: bool = False

    @property
    def n_receivers(self) -> int:
        return int(self.ray_w.shape[0])

    @property
    def n_texels(self) -> int:
        return int(self.B.shape[1]) - 1

    @property
    def n_channels(self) -> int:
        return int(self.ray_w.shape[1])

    def apply(self, L_out: np.ndarray, channels=None) -> np.ndarray:
        """Gather texel radiance through the rays: (n_recv, n_sel, 3) float64.

        L_out : (n_texels, 3) float outgoing radiance of the texels.
        channels : None (all: 0 = irradiance E, 1 + c = SH coefficient c), an int
            or a slice of channels.
        """
        L = np.zeros((self.n_texels + 1, 3), np.float32)
        L[:-1] = np.asarray(L_out, np.float64).reshape(-1, 3)
        return self.apply_padded(L, channels)

    def apply_padded(self, L: np.ndarray, channels=None) -> np.ndarray:
        """`apply` with the radiance already as the operator's (n_texels + 1, 3) float32
        column vector (last row zero), e.g. a scratch vector that is sparse in practice."""
        sel = slice(None) if channels is None else (slice(channels, channels + 1)
                                                    if isinstance(channels, (int, np.integer)) else channels)
        w = self.ray_w[:, sel, :]
        out = np.empty((self.n_receivers, w.shape[1], 3))
        N = self.n_rays
        if self._taps4 is not None and w.dtype == np.float32:
            return self.apply_rows(L, np.arange(self.n_receivers), channels)
        step = max(1, _GATHER_RAYS // N)
        for r0 in range(0, self.n_receivers, step):
            r1 = min(self.n_receivers, r0 + step)
            Lr = self._rows(r0 * N, r1 * N) @ L                       # (rays, 3) float32
            out[r0:r1] = np.matmul(w[r0:r1], Lr.reshape(r1 - r0, N, 3))
        return out

    def apply_rows(self, L: np.ndarray, rows: np.ndarray, channels=None) -> np.ndarray:
        """`apply_padded` for receivers ``rows`` (m,) only: (m, n_sel, 3) float64. One
        compiled pass over their rays (operator_kernels.apply_taps) on the work threads;
        a receiver's value is the same whichever rows are asked for."""
        sel = slice(None) if channels is None else (slice(channels, channels + 1)
                                                    if isinstance(channels, (int, np.integer)) else channels)
        w = self.ray_w[:, sel, :]
        rows = np.ascontiguousarray(rows, np.int64)
        out = np.empty((rows.size, w.shape[1], 3))
        taps = self._taps4
        if taps is None or w.dtype != np.float32:
            return self.apply_padded(L, channels)[rows]
        L = np.ascontiguousarray(L, np.float32)
        step = max(256, -(-rows.size // (4 * work_threads())))

        def run(a):
            apply_taps(taps[0], taps[1], L, w, rows[a:a + step], out[a:a + step])

        for _ in ordered_map(run, range(0, rows.size, step)):
            pass
        return out

    @cached_property
    def _taps4(self):
        """(taps (n_rays_total, 4), tap weights (n_rays_total, 4) float32) views of ``B``'s
        arrays when every row has exactly four entries (as ``build_transport`` makes it),
        else None (then ``apply_padded`` uses scipy)."""
        B = self.B
        n = B.shape[0]
        if B.data.dtype != np.float32 or B.indptr.shape[0] != n + 1 or int(B.indptr[-1]) != 4 * n:
            return None
        if not self.four_taps and not np.array_equal(B.indptr, np.arange(0, 4 * n + 1, 4)):
            return None
        return B.indices.reshape(n, 4), B.data.reshape(n, 4)

    def _rows(self, a: int, b: int) -> sp.csr_matrix:
        """Rows a..b of B as a csr view (no copy of its arrays)."""
        B = self.B
        p = B.indptr[a:b + 1]
        return sp.csr_matrix((B.data[p[0]:p[-1]], B.indices[p[0]:p[-1]], p - p[0]),
                             shape=(b - a, B.shape[1]), copy=False)

    def _materialise(self, ch: int) -> sp.csr_matrix:
        n, N = self.n_receivers, self.n_rays
        R = sp.csr_matrix((np.ascontiguousarray(self.ray_w[:, ch, :]).ravel(),
                           np.arange(n * N, dtype=np.int64), np.arange(0, n * N + 1, N, dtype=np.int64)),
                          shape=(n, n * N))
        M = (R @ self.B).tocsr()[:, :self.n_texels].astype(np.float32)
        M.sum_duplicates()
        return M

    @cached_property
    def E(self) -> sp.csr_matrix:
        return self._materialise(0)

    @cached_property
    def SH(self) -> tuple:
        return tuple(self._materialise(c) for c in range(1, self.n_channels))

    @property
    def nbytes(self) -> int:
        """Bytes held by the operator (B and ray_w) and the dense per-receiver terms."""
        B = self.B
        total = B.data.nbytes + B.indices.nbytes + B.indptr.nbytes + self.ray_w.nbytes
        for a in (self.emission_E, self.emission_SH, self.sky_E, self.sky_SH):
            total += a.nbytes
        return int(total)

    @property
    def bytes_per_ray(self) -> float:
        return self.nbytes / max(self.n_receivers * self.n_rays, 1)


@dataclass(frozen=True)
class BounceResult:
    """Output of :func:`solve_bounces`.

    E_total : (n_recv, 3) float64 irradiance along the normal, direct + all bounces.
    per_bounce_energy : [sum of E0, sum of bounce 1, ...] (sum over receivers and channels).
    bounces_done : indirect bounces computed.
    L_out : (n_texels, 3) float64 total outgoing *reflected* radiance of the texels
        (albedo/pi * E_total for texel receivers; the given texel_L_out for probes).
    """

    E_total: np.ndarray
    per_bounce_energy: list
    bounces_done: int
    L_out: np.ndarray


# -- hit -> texel mapping ------------------------------------------------------------------
class TexelLookup:
    """Maps ray hits (triangle, barycentrics) to their bilinear footprint in the atlas.

    atlas : receivers.Atlas (uses ``tri_page``, ``tri_uv_px``).
    texels : receivers.Texels (uses ``index_maps`` and ``valid``; invalid texels
        are treated as empty pixels).
    search_radius : pixels searched for the nearest non-empty texel when all four
        bilinear taps are empty.

    Every page is stored with a one-pixel border of empty pixels, so the four
    taps need no bounds test; per triangle one float row (corner 0 - 0.5, edge
    vectors, page size) and its page's flat offset, padded stride and height are
    read by the compiled ``gather_kernels.footprints``.
    """

    def __init__(self, atlas, texels, *, search_radius: int = 2):
        # two compiled passes (``gather_kernels.pad_page``, ``texel_rows``): the numpy version's
        # ~25 calls on small arrays cost ~0.1 ms a call, a third of the serial part of a small
        # bake's gather (docs/bake-benchmark.md, "Thirteenth session")
        valid = np.ascontiguousarray(texels.valid, dtype=bool)
        maps = [np.ascontiguousarray(m, dtype=np.int32) for m in texels.index_maps]
        n_pages = len(maps)
        offs = np.empty(n_pages, np.int64)
        strides = np.empty(n_pages, np.int64)
        sizes = np.empty((n_pages, 2), np.float32)
        off = 0
        for p, m in enumerate(maps):
            h, w = m.shape
            offs[p], strides[p], sizes[p] = off, w + 2, (w, h)
            off += (h + 2) * (w + 2)
        dummy = off                       # a 2x2 block of empty pixels for unmapped hits
        flat = np.full(off + 4, -1, np.int32)
        for p, m in enumerate(maps):
            pad_page(m, valid, flat[offs[p]:offs[p] + (m.shape[0] + 2) * strides[p]])
        self._flat = flat
        tri_page = np.ascontiguousarray(atlas.tri_page, dtype=np.int32)
        uv = np.ascontiguousarray(atlas.tri_uv_px, dtype=np.float32).reshape(-1, 3, 2)
        T = tri_page.shape[0]
        # one 64-byte row per triangle (and one for misses), aligned to a cache line: 8 float32
        # (the pixel maths) then offset, stride, height, mapped as int64, so a hit reads one line
        raw = np.empty((T + 2) * 8, np.int64)
        start = (-raw.ctypes.data % 64) // 8
        rows = raw[start:start + (T + 1) * 8].reshape(T + 1, 8)
        texel_rows(tri_page, uv, offs, strides, sizes, dummy, rows.view(np.float32), rows)
        self._rows = rows
        self._ftab = rows.view(np.float32)[:, :8]
        self._off, self._stride, self._height = rows[:, 4], rows[:, 5], rows[:, 6]
        self._mapped = rows[:, 7] != 0
        self.n_triangles = T
        self.search_radius = int(search_radius)
        self.n_texels = int(texels.n)

    def pixel_coords(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(m, 2) float32 atlas pixel coordinates of hits on lightmapped triangles."""
        f = self._ftab[np.asarray(tri, np.int64)]
        u = np.asarray(u, np.float32)[:, None]
        v = np.asarray(v, np.float32)[:, None]
        return f[:, 0:2] + 0.5 + u * f[:, 2:4] + v * f[:, 4:6]

    def footprint(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray):
        """Bilinear texel footprint of hits.

        tri : (m,) int global triangle index, -1 = no surface (miss, back face).
        u, v : (m,) float barycentrics of corners 1 and 2.
        Returns cols (m, 4) int32 texel indices (-1 = no tap), w (m, 4) float32
        weights summing to 1 over the taps (0 where none), status (m,) int8:
        0 bilinear, 1 rescued by the nearest-texel search, 2 lost (no texel near),
        3 no lightmapped surface (tri == -1 or tri_page == -1).
        """
        tri = np.asarray(tri, dtype=np.int64)
        m = tri.shape[0]
        cols = np.empty((m, 4), np.int32)
        w = np.empty((m, 4), np.float32)
        status = np.empty(m, np.int8)
        self._footprint_into(tri, u, v, cols, w, status, -1)
        return cols, w, status

    def _footprint_into(self, tri, u, v, cols, w, status, fill: int) -> None:
        """``footprint`` written into caller arrays; taps without weight get column ``fill``
        (one compiled pass: ``gather_kernels.footprints``)."""
        footprints(np.ascontiguousarray(tri, np.int64), np.ascontiguousarray(u, np.float32),
                   np.ascontiguousarray(v, np.float32), self._rows.view(np.float32), self._rows, self._flat,
                   self.search_radius, int(fill), cols, w, status)


# -- sampling ------------------------------------------------------------------------------
def _gather_dirs(normals: np.ndarray, k: int, rng: np.random.Generator, cosine_fraction: float):
    """Same distribution and uniforms as ``sampling.gather_directions``, in float32.

    Returns dirs (n, k, 3) float32 world, cos (n, k) float32 against the normal,
    pdf (n, k) float32 = f cos/pi + (1-f)/(2 pi).
    TODO(lead): fold into sampling.py (its mixture_hemisphere evaluates both lobes in
    float64 for every sample, ~5x slower); test_transport checks they agree.
    """
    n = normals.shape[0]
    u = stratified_2d(n, k, rng)
    f = float(np.clip(cosine_fraction, 0.0, 1.0))
    u0 = u[..., 0]
    pick = u0 < f
    ua = np.where(pick, u0 / max(f, 1e-300), (u0 - f) / max(1.0 - f, 1e-300))
    ua = np.minimum(ua, np.nextafter(1.0, 0.0)).astype(np.float32)
    z = np.where(pick, np.sqrt(1.0 - ua), ua)
    r = np.where(pick, np.sqrt(ua), np.sqrt(np.maximum(0.0, 1.0 - ua * ua)))
    phi = (2.0 * np.pi * u[..., 1]).astype(np.float32)
    x = r * np.cos(phi)
    y = r * np.sin(phi)
    t, b = frame_from_normal(normals)
    t, b, nn = (a.astype(np.float32) for a in (t, b, np.asarray(normals, np.float64)))
    d = np.empty((n, k, 3), np.float32)
    for c in range(3):
        d[..., c] = x * t[:, None, c] + y * b[:, None, c] + z * nn[:, None, c]
    pdf = np.float32(f / np.pi) * z + np.float32((1.0 - f) / (2.0 * np.pi))
    return d, z, pdf


# -- the bake --------------------------------------------------------------------------------
def _tri_emission(scene) -> np.ndarray:
    """(T + 1, 3) float32 emitted radiance of each flat triangle's material (0 for -1; row T = 0)."""
    mats = scene.materials
    table = np.zeros((len(mats) + 1, 3), np.float32)           # the last row (index -1): none
    if mats:
        table[:-1] = np.array([m.emissive for m in mats], np.float32).reshape(-1, 3)
    idx = np.asarray(scene.tri_material, np.int64)
    out = np.zeros((idx.shape[0] + 1, 3), np.float32)
    np.take(table, idx, axis=0, out=out[:-1])                   # -1 reads the last row
    return out


def _chunk_rays(root, s0, ga, gb, u_given, nrm, gnm32, org_pos, tilted, f_cos, sh_order, N):
    """The rays ``gather_trace`` traced for one chunk (the same ``gather_rays`` call on the same
    inputs): (org, dirs, tfar) float32."""
    nr = nrm.shape[0]
    dirs = np.empty((nr * N, 3), np.float32)
    org = np.empty((nr * N, 3), np.float32)
    tfar = np.empty(nr * N, np.float32)
    w = np.empty((nr, 1 + n_coeffs(sh_order), N), np.float32)
    gather_rays(np.uint64(root), s0, ga, gb, u_given, nrm, gnm32, org_pos, tilted, f_cos, sh_order, dirs, org, tfar, w)
    return org, dirs, tfar


def build_transport(tracer, scene, atlas, texels, receivers_pos, receivers_normal, receivers_geo_normal=None,
                    *, n_rays: int, rng: np.random.Generator, sky=None, chunk_receivers: int | None = None,
                    sh_order: int = 1, cosine_fraction: float = 0.75, progress=None,
                    threads: int | None = None) -> Transport:
    """Trace every receiver's gather rays once and record them as a sparse operator.

    Parameters
    ----------
    tracer : raytrace.RayTracer over ``scene.tri_vertices`` (global triangle ids). With its
        ``embree`` backend the chunks trace inside ``gather_kernels.gather_trace`` (one
        compiled pass per sub-batch); any other tracer is called through ``intersect``. A
        tracer with a ``record_rays(make, query="intersect")`` method is handed, per chunk of
        the fused pass, a ``make() -> (org, dirs, tfar)`` that regenerates exactly the rays it
        traced (the bake benchmark's raw replay; ``direct_light`` passes query "occluded").
    scene : BakeScene (``tri_material`` / ``materials`` give the hit emission).
    atlas, texels : receivers.Atlas / receivers.Texels (the operator's columns).
    receivers_pos : (n, 3) float world positions.
    receivers_normal : (n, 3) float unit normals; rays sample the hemisphere around
        them and E is the irradiance along them.
    receivers_geo_normal : (n, 3) float unit geometric normals (ray offset and horizon
        cull), or None to use ``receivers_normal``. A zero row disables both (probes).
    n_rays : int gather rays per receiver.
    rng : np.random.Generator; one integer is drawn from it (see module docstring).
    sky : callable ``sky(dirs (m, 3) float32) -> (m, 3)`` radiance of escaping rays, or
        None (black); ``direct.sky_source`` makes it from the dome lights. A sky with a
        ``radiance`` (3,) attribute (``direct.ConstantSky``) is not called: every escaping ray
        reads that one row.
    chunk_receivers : receivers traced per batch (rounded up to a multiple of
        RNG_BLOCK); None = about 2**18 rays per batch, which keeps temporaries
        near the caches (8192 x 256 rays is ~1.5x slower), and with several threads at
        least 4 batches per thread where RNG_BLOCK allows (with 3 batches on 2 threads the
        last ran alone). Peak transient memory
        is about 250 bytes * chunk * n_rays on top of the operator.
    sh_order : 1 (L1, 4 coefficients) or 2 (L2, 9).
    cosine_fraction : cosine share of the defensive sampling mixture.
    progress : optional ``progress(stage, done, total)`` callback, stage "transport"
        (called from the calling thread, in chunk order).
    threads : threads that trace chunks at once (default ``raytrace.ray_threads()``);
        the result is bit-identical for any value.

    Returns
    -------
    Transport
    """
    progress = progress or _noop
    t_start = time.perf_counter()
    pos = np.ascontiguousarray(receivers_pos, dtype=np.float64).reshape(-1, 3)
    nrm = np.ascontiguousarray(receivers_normal, dtype=np.float64).reshape(-1, 3)
    gnm = nrm if receivers_geo_normal is None else np.ascontiguousarray(receivers_geo_normal, np.float64).reshape(-1, 3)
    n = pos.shape[0]
    N = int(n_rays)
    if N <= 0:
        raise ValueError("n_rays must be positive")
    if sh_order not in (1, 2):
        raise ValueError("sh_order must be 1 or 2")
    nc = n_coeffs(sh_order)
    C = 1 + nc
    n_tex = int(texels.n)
    lookup = TexelLookup(atlas, texels)
    emis = _tri_emission(scene)
    emissive_any = bool(emis.any())
    root = int(rng.integers(0, 2**63 - 1))
    if chunk_receivers is None:
        chunk_receivers = max(1, _CHUNK_RAYS // N)
        t = work_threads() if threads is None else max(1, int(threads))
        if t > 1:     # at least _CHUNKS_PER_THREAD chunks a thread: no thread idles at the end
            chunk_receivers = min(chunk_receivers, -(-n // (_CHUNKS_PER_THREAD * t)))
    chunk = max(RNG_BLOCK, -(-int(chunk_receivers) // RNG_BLOCK) * RNG_BLOCK)
    grid = _grid_shape(N)                 # stratified_2d's a x b cells (None: Latin hypercube)
    f_cos = min(max(float(cosine_fraction), 0.0), 1.0)
    ulp, floor = tracer.epsilon_params()  # the ray origins' offset (``RayTracer.offset``)

    n_all = n * N
    big = n_all * 4 >= 2**31
    # the operator: written once by the gather kernel, then streamed by the bounces (small pages)
    taps = buffers.empty((n_all, 4), np.int64 if big else np.int32)
    tap_w = buffers.empty((n_all, 4), np.float32)
    ray_w = buffers.empty((n, C, N), np.float32)
    emission_E = np.zeros((n, 3))
    emission_SH = np.zeros((n, nc, 3))
    sky_E = np.zeros((n, 3))
    sky_SH = np.zeros((n, nc, 3))
    con_blocks, con_signs, _ = contrast_plan(N)
    n_blocks = con_blocks.shape[0]
    emission_con = np.zeros((n, n_blocks, 3), np.float32) if emissive_any else None
    sky_con = np.zeros((n, n_blocks, 3), np.float32) if sky is not None else None
    # a constant sky is one row that every escaping ray reads (dense_terms' L of one row)
    sky_const = getattr(sky, "radiance", None)
    if sky_const is not None:
        sky_const = np.ascontiguousarray(sky_const, np.float32).reshape(1, 3)
    st = dict(traced=0, hits=0, escaped=0, back_face=0, unmapped=0, rescued=0, lost=0, below_horizon=0,
              t_sample=0.0, t_trace=0.0, t_map=0.0, t_assemble=0.0)
    progress("transport", 0, n)
    stat_keys = ("traced", "hits", "escaped", "back_face", "unmapped", "rescued", "lost", "below_horizon",
                 "t_sample", "t_trace", "t_map")

    # the compiled Embree path traces inside the gather kernel; a tracer may ask how to make
    # each chunk's rays again (``record_rays(make)``, ``make() -> (org, dirs, tfar)``: the bake
    # benchmark's raw replay), which costs the bake nothing per ray
    fused = getattr(tracer, "backend", None) == "embree"
    record = getattr(tracer, "record_rays", None)

    def one_chunk(s0):
        """Trace receivers s0..s0+chunk; writes only their rows of the outputs, returns counts."""
        s1 = min(n, s0 + chunk)
        nr = s1 - s0
        cst = dict.fromkeys(stat_keys, 0)
        t0 = time.perf_counter()
        u_given = _NO_UNIFORMS
        if not grid:                      # Latin hypercube (N has no near-square factors)
            u_given = np.empty((nr, N, 2), np.float64)
            for b0 in range(s0, s1, RNG_BLOCK):
                b1 = min(s1, b0 + RNG_BLOCK)
                brng = np.random.default_rng(np.random.SeedSequence(root, spawn_key=(b0 // RNG_BLOCK,)))
                u_given[b0 - s0:b1 - s0] = stratified_2d(b1 - b0, N, brng)
        w = ray_w[s0:s1]
        # per chunk, on its thread (the serial part of a small bake's gather is what limits it
        # on two threads): receivers whose shading normal leaves the geometric hemisphere need
        # the horizon test; a zero geometric normal (probes) disables it
        org_pos = np.empty((nr, 3), np.float32)
        gnm32 = np.empty((nr, 3), np.float32)
        tilted = np.empty(nr, np.bool_)
        receiver_setup(pos[s0:s1], nrm[s0:s1], gnm[s0:s1], ulp, floor, org_pos, gnm32, tilted)
        a, b = s0 * N, s1 * N
        status = np.empty(nr * N, np.int8)
        tri_s = np.empty(nr * N, np.int64)
        ga, gb = (grid[0], grid[1]) if grid else (0, 1)
        sky_acc = None
        if fused:
            # generation, trace, front test, footprint (and a constant sky's sums) in one
            # compiled pass per sub-batch of rays
            if sky_const is not None:
                sky_acc = np.zeros((nr, C, 3))
                miss, miss_dirs = _NO_MISS, _NO_MISS_DIRS          # summed inside: not needed
                sky_in = (sky_const, con_blocks, con_signs, sky_acc, sky_con[s0:s1])
            else:
                miss, miss_dirs = np.empty(nr * N, np.int64), np.empty((nr * N, 3), np.float32)
                sky_in = (_NO_SKY, con_blocks, con_signs, _NO_SKY_ACC, _NO_SKY_CON)
            n_traced, n_hit, n_front, n_miss = gather_trace(
                tracer._scene.handle, tracer._gid, np.uint64(root), s0, ga, gb, u_given, nrm[s0:s1],
                gnm32, org_pos, tilted, f_cos, sh_order, w, lookup._rows.view(np.float32),
                lookup._rows, lookup._flat, lookup.search_radius, n_tex, taps[a:b], tap_w[a:b], status, tri_s,
                miss, miss_dirs, _SUB_RAYS, *sky_in)
            tracer._count(nr * N)
            if record is not None:          # how to make this chunk's rays again, for a replay
                record(partial(_chunk_rays, root, s0, ga, gb, u_given, nrm[s0:s1], gnm32, org_pos,
                               tilted, f_cos, sh_order, N))
            t1, t2 = t0, time.perf_counter()          # the fused pass is counted as trace time
        else:
            miss = np.empty(nr * N, np.int64)
            dflat = np.empty((nr * N, 3), np.float32)
            org = np.empty((nr * N, 3), np.float32)
            tfar = np.empty(nr * N, np.float32)
            n_traced = int(gather_rays(np.uint64(root), s0, ga, gb, u_given, nrm[s0:s1], gnm32, org_pos,
                                       tilted, f_cos, sh_order, dflat, org, tfar, w))
            t1 = time.perf_counter()
            hits = tracer.intersect(org, dflat, tfar)
            t2 = time.perf_counter()
            del org
            n_hit, n_front, n_miss = front_hits(hits.tri, dflat, hits.ng, tfar, tri_s, miss)
            lookup._footprint_into(tri_s, hits.u, hits.v, taps[a:b], tap_w[a:b], status, n_tex)
            miss_dirs = dflat[miss[:n_miss]]
        cst["traced"] = n_traced
        cst["hits"] = n_hit
        cst["escaped"] = n_traced - n_hit
        cst["back_face"] = n_hit - n_front
        cst["below_horizon"] = nr * N - n_traced
        if n_front:
            cnt = np.zeros(4, np.int64)
            status_counts(status, cnt)
            cst["unmapped"] = int(cnt[3]) - (nr * N - n_front)     # non-front rays are status 3
            cst["rescued"] = int(cnt[1])
            cst["lost"] = int(cnt[2])
        del status
        # dense terms: emission at front hits, sky at misses (summed per receiver, compiled)
        if emissive_any and n_front:
            ei = np.empty(nr * N, np.int64)
            Le = np.empty((nr * N, 3), np.float32)
            ne = emissive_hits(tri_s, emis, ei, Le)
            if ne:
                acc = np.zeros((nr, C, 3))
                dense_terms(w, ei[:ne], Le[:ne], con_blocks, con_signs, acc, emission_con[s0:s1])
                emission_E[s0:s1] = acc[:, 0]
                emission_SH[s0:s1] = acc[:, 1:]
        if sky is not None and n_miss:
            acc = sky_acc
            if acc is None:                 # not summed in the fused pass
                acc = np.zeros((nr, C, 3))
                mi = miss[:n_miss]
                if sky_const is not None:
                    sky_terms_constant(w, mi, sky_const, con_blocks, con_signs, acc, sky_con[s0:s1])
                else:
                    Ls = np.ascontiguousarray(sky(miss_dirs[:n_miss]), np.float32).reshape(-1, 3)
                    dense_terms(w, mi, Ls, con_blocks, con_signs, acc, sky_con[s0:s1])
            sky_E[s0:s1] = acc[:, 0]
            sky_SH[s0:s1] = acc[:, 1:]
        t3 = time.perf_counter()
        cst["t_sample"] = t1 - t0
        cst["t_trace"] = t2 - t1
        cst["t_map"] = t3 - t2
        return s1, cst

    # chunks run on ray_threads() threads (one chunk's numpy overlaps another's trace);
    # each writes only its own rows, and counts are summed here in chunk order
    for s1, cst in ordered_map(one_chunk, range(0, n, chunk), threads):
        for key in stat_keys:
            st[key] += cst[key]
        progress("transport", s1, n)

    t4 = time.perf_counter()
    idx_dtype = np.int64 if big else np.int32
    B = sp.csr_matrix((tap_w.reshape(-1), taps.reshape(-1), np.arange(0, 4 * n_all + 1, 4, dtype=idx_dtype)),
                      shape=(n_all, n_tex + 1), copy=False)
    st["t_assemble"] += time.perf_counter() - t4
    st["t_total"] = time.perf_counter() - t_start
    for arr in (emission_E, emission_SH, sky_E, sky_SH, emission_con, sky_con):
        if arr is not None:
            zero_non_finite(arr.reshape(-1))           # np.nan_to_num in one compiled pass
    hit_fraction = st["hits"] / max(st["traced"], 1)
    return Transport(B=B, ray_w=ray_w, emission_E=emission_E, emission_SH=emission_SH, sky_E=sky_E,
                     sky_SH=sky_SH, n_rays=N, rays_traced=int(st["traced"]), hit_fraction=float(hit_fraction),
                     sh_order=sh_order, stats=st, emission_contrast=emission_con, sky_contrast=sky_con,
                     four_taps=True)


# -- bounces and SH --------------------------------------------------------------------------
def solve_bounces(transport: Transport, albedo, direct_E, *, max_bounces: int, tolerance: float,
                  receiver_is_texel: bool = True, texel_L_out=None, sources: bool = True) -> BounceResult:
    """Sum the bounces of the series expansion with sparse products.

    albedo : (n_texels, 3) float diffuse albedo of the texels (ignored for probes).
    direct_E : (n_recv, 3) float irradiance from the lights sampled directly (shadow
        rays); bounce 0 is ``E0 = direct_E + emission_E + sky_E``.
    max_bounces : K indirect bounces at most after E0 (bounce k+1 = E @ (albedo/pi * bounce k)).
    tolerance : stop after a bounce whose energy is below ``tolerance`` * energy so far.
    receiver_is_texel : True when the receivers are the texels (square operator).
        False for probes: then ``texel_L_out`` (n_texels, 3), the texels' total
        reflected radiance from their own solve, is gathered once:
        E_total = E0 + E @ texel_L_out (bounces_done = 1).
    sources : add the transport's own sources (emission and sky seen by the gather
        rays) to bounce 0. False for a light set's or door's contribution, which
        propagates only its own direct light through the same operator.
    """
    E0 = np.asarray(direct_E, np.float64).reshape(-1, 3)
    if sources:
        E0 = E0 + transport.emission_E + transport.sky_E
    E0 = np.nan_to_num(E0, nan=0.0, posinf=0.0, neginf=0.0)
    energy = [float(E0.sum())]
    if not receiver_is_texel:
        if texel_L_out is None:
            raise ValueError("probes need texel_L_out (the texels' reflected radiance)")
        Lt = np.asarray(texel_L_out, np.float64).reshape(-1, 3)
        ind = transport.apply(Lt, 0)[:, 0]
        energy.append(float(ind.sum()))
        return BounceResult(E_total=E0 + ind, per_bounce_energy=energy, bounces_done=1, L_out=Lt)
    if transport.n_receivers != transport.n_texels:
        raise ValueError("receiver_is_texel=True needs one receiver per texel")
    rho_pi = np.asarray(albedo, np.float64).reshape(-1, 3) / np.pi
    total = E0.copy()
    bounce = E0
    done = 0
    so_far = energy[0]
    for _ in range(int(max_bounces)):
        if so_far == 0.0:
            break
        bounce = np.nan_to_num(transport.apply(rho_pi * bounce, 0)[:, 0], nan=0.0, posinf=0.0, neginf=0.0)
        done += 1
        e = float(bounce.sum())
        energy.append(e)
        total += bounce
        if abs(e) <= tolerance * abs(so_far):
            break
        so_far += e
    return BounceResult(E_total=total, per_bounce_energy=energy, bounces_done=done, L_out=rho_pi * total)


def project_sh(transport: Transport, L_out, direct_sh=None, *, sources: bool = True) -> np.ndarray:
    """Incident-radiance SH of every receiver: direct + emission + sky + reflected.

    L_out : (n_texels, 3) float outgoing reflected radiance (BounceResult.L_out).
    direct_sh : (n_recv, nc', 3) float radiance SH of the directly sampled lights, or
        None. If nc' exceeds the transport's coefficients the extra ones pass through
        unchanged (direct only); if smaller, it is added to the first nc'.
    Returns (n_recv, max(nc, nc'), 3) float64.
    """
    nc = transport.n_channels - 1
    out = transport.apply(L_out, slice(1, None))
    if sources:
        out = out + transport.emission_SH + transport.sky_SH
    if direct_sh is not None:
        d = np.asarray(direct_sh, np.float64)
        if d.shape[1] > nc:
            full = d.copy()
            full[:, :nc] += out
            out = full
        else:
            out[:, :d.shape[1]] += d
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
