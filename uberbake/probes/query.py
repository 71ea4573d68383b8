"""Answer irradiance queries from baked probe grids (LLG first, then the GLG).

`sample_probes(probe_bake, points, normals)` is what ``uberbake sample`` falls
back to where no lightmap answers, and what the probe bake itself uses to find
the outgoing light of ``localGrid`` props hit by rays. Rules (docs/probe-volumes.md):

* **Local grids first.** The first grid (bake order: volumes, then props) that
  `covers` the point answers, with the gradient reconstruction of
  `LocalGrid.interpolate`. With ``on_surface=True`` (the default: the query
  points lie on surfaces facing their normals, like lightmap texels) corner
  probes *behind* the surface (``(x_c - p) . n < -eps``) are dropped and the
  weights renormalised, so a thin prop is not lit by the probes on its other
  side; if every corner is behind, the plain weights are kept. Dropping corners
  keeps the reconstruction exact for linear fields (the formula renormalises
  over present corners).
* **Then a global grid** whose volume bounds hold the point
  (`GlobalGrid.evaluate`, face visibility on, ``on_surface`` as given).
* Otherwise 0 with source ``'none'``. Outputs are always finite.

The GLSL twins are ``runtime_glsl/probes.glsl`` (tests/test_probes_glsl.py).
"""
from __future__ import annotations

import numpy as np

from ..encode.sh import irradiance_at

__all__ = ["local_weights", "interpolate_local", "evaluate_local", "evaluate_probes", "sample_probes",
           "SIDE_EPS"]

#: Corner probes count as "in front" down to -SIDE_EPS * (smallest cell size) behind the surface plane.
SIDE_EPS = 1e-3
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
_CHUNK = 1 << 15


def local_weights(grid, points: np.ndarray, normals: np.ndarray | None = None):
    """Corner probes and renormalised trilinear weights of the cell around each point.

    grid : LocalGrid. points : (n, 3) float. normals : (n, 3) float or None; when
        given, corners behind the surface plane are dropped (module docstring).
    Returns idx (n, 8) int64 probe index (-1 absent), w (n, 8) float64 (sum 1 where
    ok, else 0), sites (n, 8, 3) int64 lattice sites, ok (n,) bool (a corner exists).
    Corner c has lattice offset ``(i, j, k)`` with ``c = 4 i + 2 j + k``.
    """
    x = np.asarray(points, np.float64).reshape(-1, 3)
    rel = (x - grid.origin) / grid.spacing
    base = np.clip(np.floor(rel).astype(np.int64), 0, grid.dims - 2)
    t = np.clip(rel - base, 0.0, 1.0)
    sites = base[:, None, :] + _CORNERS[None]
    idx = grid.index[sites[..., 0], sites[..., 1], sites[..., 2]].astype(np.int64)
    wt = np.prod(np.where(_CORNERS[None] == 1, t[:, None, :], 1.0 - t[:, None, :]), axis=2)
    wt = np.where(idx >= 0, wt, 0.0)
    if normals is not None and grid.n_probes:
        nrm = np.asarray(normals, np.float64).reshape(-1, 3)
        xc = grid.positions[np.maximum(idx, 0)]
        side = np.einsum("nci,ni->nc", xc - x[:, None, :], nrm)
        front = side >= -SIDE_EPS * float(np.min(grid.spacing))
        wf = np.where(front, wt, 0.0)
        has = wf.sum(1) > 1e-12
        wt = np.where(has[:, None], wf, wt)
    s = wt.sum(1)
    ok = s > 1e-12
    wt = np.where(ok[:, None], wt / np.where(ok, s, 1.0)[:, None], 0.0)
    return idx, wt, sites, ok


def interpolate_local(grid, sh: np.ndarray, grad: np.ndarray, points: np.ndarray,
                      normals: np.ndarray | None = None) -> np.ndarray:
    """(n, nc, C) float64 gradient reconstruction (LocalGrid 'gradient' mode) with optional side drop.

    sh : (p, nc, C); grad : (p, nc, C, 3); points (n, 3); normals (n, 3) or None.
    With normals None this equals ``LocalGrid.interpolate(sh, grad, points)``.
    """
    sh = np.asarray(sh, np.float64)
    g = np.asarray(grad, np.float64)
    x = np.asarray(points, np.float64).reshape(-1, 3)
    n = x.shape[0]
    out = np.zeros((n,) + sh.shape[1:])
    if grid.n_probes == 0 or n == 0:
        return out
    for s in range(0, n, _CHUNK):
        xs = x[s:s + _CHUNK]
        ns = None if normals is None else np.asarray(normals, np.float64).reshape(-1, 3)[s:s + _CHUNK]
        idx, wt, sites, _ = local_weights(grid, xs, ns)
        safe = np.maximum(idx, 0)
        y = grid.origin + sites * grid.spacing
        x_hat = np.einsum("bc,bcj->bj", wt, y)
        d = xs[:, None, :] - grid.positions[safe] - 0.5 * (x_hat[:, None, :] - y)
        term = sh[safe] + np.einsum("bcijk,bck->bcij", g[safe], d)
        out[s:s + _CHUNK] = np.einsum("bc,bcij->bij", wt, term)
    return out


def evaluate_local(grid, sh, grad, points, normals, *, on_surface: bool = True) -> np.ndarray:
    """(n, C) float64 irradiance >= 0 from a local grid (see `interpolate_local`)."""
    nrm = np.asarray(normals, np.float64).reshape(-1, 3)
    L = interpolate_local(grid, sh, grad, points, nrm if on_surface else None)
    return irradiance_at(L, nrm)


def _unit(v):
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(n > 1e-30, v / np.where(n > 1e-30, n, 1.0), 0.0)


def evaluate_probes(local, global_, global_bounds, points: np.ndarray, normals: np.ndarray, *,
                    on_surface: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance from lists of grids: LLG first, then GLG, else 0.

    local : list of (LocalGrid, sh (p,4,3), grad (p,4,3,3)).
    global_ : list of (GlobalGrid, sh (p,4,3)); global_bounds : list of (lo (3,), hi (3,)).
    points, normals : (n, 3) float (normals are normalised; a zero normal answers the
        direction average, the L0 term). Non-finite points answer 0 / 'none'.
    Returns E (n, 3) float64 >= 0 finite, source (n,) '<U10' ('localGrid' | 'globalGrid' | 'none').
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    nrm = _unit(np.asarray(normals, np.float64).reshape(-1, 3))
    n = p.shape[0]
    E = np.zeros((n, 3))
    src = np.full(n, "none", dtype="<U10")
    todo = np.isfinite(p).all(1) & np.isfinite(nrm).all(1)
    for grid, sh, grad in local:
        if not todo.any() or grid.n_probes == 0:
            continue
        cand = np.flatnonzero(todo)
        cov = grid.covers(p[cand])
        sel = cand[cov]
        if sel.size:
            E[sel] = evaluate_local(grid, sh, grad, p[sel], nrm[sel], on_surface=on_surface)
            src[sel] = "localGrid"
            todo[sel] = False
    for (grid, sh), (lo, hi) in zip(global_, global_bounds):
        if not todo.any() or grid.tets.shape[0] == 0:
            continue
        cand = np.flatnonzero(todo)
        tol = 1e-6 * max(float(np.linalg.norm(np.asarray(hi) - np.asarray(lo))), 1e-30)
        inside = np.all((p[cand] >= np.asarray(lo) - tol) & (p[cand] <= np.asarray(hi) + tol), axis=1)
        sel = cand[inside]
        if sel.size:
            E[sel] = grid.evaluate(sh, p[sel], nrm[sel], use_visibility=True, on_surface=on_surface)
            src[sel] = "globalGrid"
            todo[sel] = False
    E = np.where(np.isfinite(E), np.maximum(E, 0.0), 0.0)
    return E, src


def sample_probes(probe_bake, points: np.ndarray, normals: np.ndarray, *,
                  on_surface: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance (n, 3) and source (n,) str at points (n, 3) with normals (n, 3) from a ProbeBake.

    See `evaluate_probes`; ``probe_bake`` is a `uberbake.bake.probes_bake.ProbeBake`
    (as baked, or read back by `uberbake.usd_io.probes_io.read_probes`).
    """
    bounds = [(g.bounds_min, g.bounds_max) for g in probe_bake.global_info]
    return evaluate_probes(probe_bake.local, probe_bake.global_, bounds, points, normals, on_surface=on_surface)


# -- GPU buffer layout: numpy twins of the std430 structs of runtime_glsl/probes.glsl ----------
#: struct UberLLGHeader { vec4 origin (w: min spacing); vec4 spacing; ivec4 dims (w: index offset);
#:                        ivec4 info (x: probe offset, y: probe count) }   64 bytes
LLG_HEADER_DTYPE = np.dtype([("origin", "<f4", 4), ("spacing", "<f4", 4), ("dims", "<i4", 4), ("info", "<i4", 4)])
#: struct UberLLGProbe { vec4 position; float sh[12]; float grad[36]; }    208 bytes
#: sh[3 c + ch], grad[9 c + 3 ch + axis]: coefficient c in [Y00, Y1-1, Y10, Y11], RGB ch.
LLG_PROBE_DTYPE = np.dtype([("position", "<f4", 4), ("sh", "<f4", 12), ("grad", "<f4", 36)])
#: struct UberTet { ivec4 v; ivec4 nb; uvec4 vis_lo; uvec4 vis_hi; }     64 bytes
GLG_TET_DTYPE = np.dtype([("v", "<i4", 4), ("nb", "<i4", 4), ("vis_lo", "<u4", 4), ("vis_hi", "<u4", 4)])
#: struct UberGLGProbe { vec4 position; float sh[12]; }                   64 bytes
GLG_PROBE_DTYPE = np.dtype([("position", "<f4", 4), ("sh", "<f4", 12)])
#: buffer UberGLGMeta { uint n_tets; uint n_samples; uint pad0, pad1; vec4 bary[64]; }  1040 bytes
GLG_META_DTYPE = np.dtype([("n_tets", "<u4"), ("n_samples", "<u4"), ("pad", "<u4", 2), ("bary", "<f4", (64, 4))])


def pack_local_grids(local) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPU buffers of local grids: (headers LLG_HEADER_DTYPE (g,), index int32 (sum sites,),
    probes LLG_PROBE_DTYPE (sum p,)). ``local`` : list of (LocalGrid, sh, grad)."""
    heads = np.zeros(len(local), LLG_HEADER_DTYPE)
    idx_parts, probe_parts = [], []
    i_off = p_off = 0
    for g, (grid, sh, grad) in enumerate(local):
        heads[g]["origin"][:3] = grid.origin
        heads[g]["origin"][3] = float(np.min(grid.spacing))
        heads[g]["spacing"][:3] = grid.spacing
        heads[g]["dims"][:3] = grid.dims
        heads[g]["dims"][3] = i_off
        heads[g]["info"][:2] = (p_off, grid.n_probes)
        idx_parts.append(np.asarray(grid.index, np.int32).reshape(-1))
        rec = np.zeros(grid.n_probes, LLG_PROBE_DTYPE)
        rec["position"][:, :3] = grid.positions
        rec["sh"] = np.asarray(sh, np.float32).reshape(-1, 12)
        rec["grad"] = np.asarray(grad, np.float32).reshape(-1, 36)
        probe_parts.append(rec)
        i_off += idx_parts[-1].size
        p_off += grid.n_probes
    index = np.concatenate(idx_parts) if idx_parts else np.full(1, -1, np.int32)
    probes = np.concatenate(probe_parts) if probe_parts else np.zeros(1, LLG_PROBE_DTYPE)
    return heads, index, probes


def pack_global_grid(grid, sh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPU buffers of one global grid: (meta GLG_META_DTYPE (1,), tets GLG_TET_DTYPE (m,),
    probes GLG_PROBE_DTYPE (p,))."""
    K = grid.sample_bary.shape[0]
    if K > 64:
        raise ValueError(f"at most 64 visibility samples, got {K}")
    meta = np.zeros(1, GLG_META_DTYPE)
    meta["n_tets"], meta["n_samples"] = grid.tets.shape[0], K
    meta["bary"][0, :K] = grid.sample_bary
    tets = np.zeros(max(grid.tets.shape[0], 1), GLG_TET_DTYPE)
    m = grid.tets.shape[0]
    tets["v"][:m] = grid.tets
    tets["nb"][:m] = grid.neighbors
    vis = np.asarray(grid.face_visibility, np.uint64)
    tets["vis_lo"][:m] = (vis & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    tets["vis_hi"][:m] = (vis >> np.uint64(32)).astype(np.uint32)
    probes = np.zeros(max(grid.n_probes, 1), GLG_PROBE_DTYPE)
    probes["position"][:grid.n_probes, :3] = grid.positions
    probes["sh"][:grid.n_probes] = np.asarray(sh, np.float32).reshape(-1, 12)
    return meta, tets, probes
