"""Local light grids (LLG): sparse Euclidean probe grids around props, with SH gradients.

Structure (docs/probes.md has the formulas and measured figures):

* A box ``origin + [0, dims - 1] * spacing`` holding a lattice of ``dims``
  probe sites. Only cells within one cell of the prop's surfaces are kept
  (sparse); ``index`` (dims, int32) maps a site to its probe (-1 = absent) and
  ``positions`` is the compact probe list. A probe that sat inside solid
  geometry is moved just outside it (``positions`` then differs from its
  lattice site ``lattice_positions``) or removed.
* Each probe stores radiance SH ``sh (p, nc, C)`` and their spatial gradients
  ``grad (p, nc, C, 3)`` (d/dx, d/dy, d/dz in world units).
* Reconstruction in the cell around x from its present corners c with
  renormalised trilinear weights w_c, probe positions x_c and lattice sites y_c::

      x_hat = sum_c w_c y_c
      L(x)  = sum_c w_c [ L_c + g_c . (x - x_c) - 1/2 g_c . (x_hat - y_c) ]

  Any linearly varying field is reproduced exactly (with missing corners and
  moved probes too: the last term cancels exactly for a constant gradient).
  In a full cell with probes on their sites it reads
  ``sum_c w_c [L_c + 1/2 g_c . (x - y_c)]``, which is also exact for every
  quadratic field: the first-order-Taylor blend ``sum w (L_c + g_c.(x - x_c))``
  and plain trilinear have second-order errors of equal size and opposite sign,
  and this is their mean. ``mode='taylor'`` and ``mode='trilinear'`` give those
  two for comparison.
* Gradients come from `fit_gradients`: a least-squares fit over each probe's
  present axis neighbours (central differences on a full lattice, one-sided at
  holes and borders, exact for linear fields even with moved probes). An
  analytic gradient of the Monte-Carlo gather was not implemented.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..encode.sh import irradiance_at
from .global_grid import push_out_of_geometry, sample_surface

__all__ = ["LocalGrid", "build_local_grids", "build_local_grid", "fit_gradients", "DEFAULT_CELLS",
           "local_grid_jobs", "estimate_local_probes", "MAX_LATTICE_SITES", "target_pairs"]

#: Dense lattice sites (the ``index`` array, int32) one local grid may span before it is refused.
MAX_LATTICE_SITES = 64_000_000
#: Kept sites per (area / spacing^2): cells within one cell of a surface (a 3-cell shell).
_LLG_SHELL_FACTOR = 4.0

#: Cells along the longest axis of a grid made for a ``localGrid`` mesh no volume covers.
DEFAULT_CELLS = 8
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
_AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.int64)
_CHUNK = 1 << 15


@dataclass
class LocalGrid:
    """A sparse local probe grid.

    path : the ProbeVolume's path, or the mesh path (plus instance) it was made for.
    origin : (3,) float64 world position of lattice site (0, 0, 0).
    spacing : (3,) float64 site spacing per axis.
    dims : (3,) int64 sites per axis (>= 2).
    index : dims-shaped int32 probe index per site, -1 = absent.
    positions : (p, 3) float64 probe positions (moved out of geometry where needed).
    sites : (p, 3) int64 lattice coordinates of each probe.
    meshes : tuple of mesh indices the grid serves.
    """

    path: str
    origin: np.ndarray
    spacing: np.ndarray
    dims: np.ndarray
    index: np.ndarray
    positions: np.ndarray
    sites: np.ndarray
    meshes: tuple = ()

    @property
    def n_probes(self) -> int:
        return int(self.positions.shape[0])

    @property
    def lattice_positions(self) -> np.ndarray:
        """(p, 3) float64 lattice site of each probe."""
        return self.origin + self.sites * self.spacing

    # -- lookup ---------------------------------------------------------------------------
    def _corners(self, x):
        rel = (x - self.origin) / self.spacing
        base = np.clip(np.floor(rel).astype(np.int64), 0, self.dims - 2)
        t = np.clip(rel - base, 0.0, 1.0)                                    # (n, 3)
        sites = base[:, None, :] + _CORNERS[None]                            # (n, 8, 3)
        idx = self.index[sites[..., 0], sites[..., 1], sites[..., 2]]      # (n, 8)
        wt = np.prod(np.where(_CORNERS[None] == 1, t[:, None, :], 1.0 - t[:, None, :]), axis=2)
        wt = np.where(idx >= 0, wt, 0.0)
        s = wt.sum(1, keepdims=True)
        ok = s[:, 0] > 1e-12
        wt = np.where(ok[:, None], wt / np.where(ok, s[:, 0], 1.0)[:, None], 0.0)
        return sites, idx, wt, ok

    def covers(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: inside the grid box and the enclosing cell has at least one probe."""
        x = np.asarray(points, np.float64).reshape(-1, 3)
        hi = self.origin + (self.dims - 1) * self.spacing
        inside = np.all((x >= self.origin) & (x <= hi), axis=1)
        sel = np.flatnonzero(inside)
        if sel.size:                      # the lattice lookup only for points in the box
            inside[sel] = self._corners(x[sel])[3]
        return inside

    def interpolate(self, sh: np.ndarray, grad: np.ndarray | None, points: np.ndarray, *,
                    mode: str = "gradient") -> np.ndarray:
        """(n, nc, C) float64 SH reconstructed at points (zeros where no corner probe exists).

        sh : (p, nc, C) float; grad : (p, nc, C, 3) float (None only for 'trilinear').
        points : (n, 3) float. Points outside the box use the nearest cell (weights
        clamped, gradients extrapolate).
        mode : 'gradient' (default, see module docstring), 'taylor' (sum w (L_c +
            g_c.(x - x_c))) or 'trilinear' (sum w L_c).
        """
        if mode not in ("gradient", "taylor", "trilinear"):
            raise ValueError(f"mode must be 'gradient', 'taylor' or 'trilinear', got {mode!r}")
        sh = np.asarray(sh, np.float64)
        x = np.asarray(points, np.float64).reshape(-1, 3)
        n = x.shape[0]
        out = np.zeros((n,) + sh.shape[1:])
        if self.n_probes == 0 or n == 0:
            return out
        g = None if mode == "trilinear" else np.asarray(grad, np.float64)
        for s in range(0, n, _CHUNK):
            xs = x[s:s + _CHUNK]
            sites, idx, wt, _ = self._corners(xs)
            safe = np.maximum(idx, 0)
            f = sh[safe]                                                     # (b, 8, nc, C)
            if mode == "trilinear":
                out[s:s + _CHUNK] = np.einsum("bc,bc...->b...", wt, f)
                continue
            gc = g[safe]                                                     # (b, 8, nc, C, 3)
            d = xs[:, None, :] - self.positions[safe]                        # x - x_c
            if mode == "gradient":
                y = self.origin + sites * self.spacing                       # (b, 8, 3)
                x_hat = np.einsum("bc,bcj->bj", wt, y)
                d = d - 0.5 * (x_hat[:, None, :] - y)
            term = f + np.einsum("bcijk,bck->bcij", gc, d)
            out[s:s + _CHUNK] = np.einsum("bc,bcij->bij", wt, term)
        return out

    def evaluate(self, sh: np.ndarray, grad: np.ndarray | None, points: np.ndarray, normals: np.ndarray,
                 *, mode: str = "gradient") -> np.ndarray:
        """(n, C) float64 irradiance >= 0 at points (n, 3) for unit normals (n, 3).

        sh, grad : radiance SH (p, nc, C) and gradients (p, nc, C, 3); see `interpolate`.
        """
        nrm = np.asarray(normals, np.float64).reshape(-1, 3)
        return irradiance_at(self.interpolate(sh, grad, points, mode=mode), nrm)

    def fit_gradients(self, values: np.ndarray) -> np.ndarray:
        """See module-level `fit_gradients`."""
        return fit_gradients(self, values)


def fit_gradients(grid: LocalGrid, values: np.ndarray) -> np.ndarray:
    """Least-squares spatial gradients of per-probe values from their axis neighbours.

    For probe i with present neighbours j among the 6 axis sites:
    ``g_i = argmin sum_j |v_j - v_i - g . (x_j - x_i)|^2`` (a tiny ridge keeps an
    axis with no neighbour at zero slope). On a full lattice this is the central
    difference; it is exact for any linear field.

    Parameters
    ----------
    grid : LocalGrid.
    values : (p, ...) float per-probe values (e.g. SH (p, nc, C)).

    Returns
    -------
    (p, ..., 3) float64 gradients (d/dx, d/dy, d/dz).
    """
    v = np.asarray(values, np.float64)
    p = grid.n_probes
    tail = v.shape[1:]
    vf = v.reshape(p, -1)
    if p == 0:
        return np.zeros(v.shape + (3,))
    nb_sites = grid.sites[:, None, :] + _AXES[None]                          # (p, 6, 3)
    valid = np.all((nb_sites >= 0) & (nb_sites < grid.dims), axis=2)
    cl = np.clip(nb_sites, 0, grid.dims - 1)
    nb = np.where(valid, grid.index[cl[..., 0], cl[..., 1], cl[..., 2]], -1)
    ok = nb >= 0
    safe = np.maximum(nb, 0)
    dx = np.where(ok[..., None], grid.positions[safe] - grid.positions[:, None, :], 0.0)   # (p, 6, 3)
    dv = np.where(ok[..., None], vf[safe] - vf[:, None, :], 0.0)                          # (p, 6, k)
    ata = np.einsum("pja,pjb->pab", dx, dx)
    atb = np.einsum("pja,pjk->pak", dx, dv)
    ridge = 1e-9 * float(np.max(grid.spacing)) ** 2
    g = np.linalg.solve(ata + ridge * np.eye(3), atb)                                      # (p, 3, k)
    return np.moveaxis(g, 1, -1).reshape((p,) + tail + (3,))


# -- building ----------------------------------------------------------------------------
def _tri_bounds(tv):
    return tv.min(axis=(0, 1)), tv.max(axis=(0, 1))


def _lattice(lo, hi, spacing, resolution):
    """(ext (3,), dims (3,) int64, step (3,) float64) of the lattice `build_local_grid` makes."""
    ext = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    if spacing is None:
        spacing = max(float(ext.max()), 1e-9) / DEFAULT_CELLS
    spacing = max(float(spacing), 1e-12)
    res = np.asarray(resolution, np.int64)
    n = np.minimum(np.ceil(ext / spacing - 1e-9), 2.0**40).astype(np.int64) + 1
    dims = np.where(res >= 2, res, np.maximum(n, 2))
    step = np.where(res >= 2, ext / np.maximum(dims - 1, 1), spacing)
    step = np.where(step > 0, step, spacing)
    return ext, dims, step


def estimate_local_probes(job: dict) -> tuple[int, int]:
    """(estimated probes, dense lattice sites) of one `local_grid_jobs` entry, before building.

    Probes: about ``_LLG_SHELL_FACTOR * area / spacing^2`` (the kept shell), capped by the lattice.
    """
    _, dims, step = _lattice(job["lo"], job["hi"], job["spacing"], job["resolution"])
    sites = float(np.prod(dims.astype(np.float64)))
    tv = np.asarray(job["tri"], np.float64).reshape(-1, 3, 3)
    area = float(0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum()) \
        if tv.shape[0] else 0.0
    est = min(sites, _LLG_SHELL_FACTOR * area / float(step.min()) ** 2 + 8.0)
    return int(min(est, 2.0**62)), int(min(sites, 2.0**62))


def build_local_grid(tracer, tri_vertices: np.ndarray, lo, hi, *, rng: np.random.Generator,
                     spacing: float | None = None, resolution=(0, 0, 0), path: str = "",
                     meshes: tuple = (), dilate: int = 1) -> LocalGrid:
    """One sparse grid over the box [lo, hi] around the triangles (T, 3, 3) it serves.

    spacing : site spacing (used for every axis whose ``resolution`` is 0); None =
        the longest extent / DEFAULT_CELLS.
    resolution : (3,) sites per axis, 0 = derive from spacing.
    dilate : keep cells within this many cells of a surface sample.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    ext, dims, step = _lattice(lo, hi, spacing, resolution)
    # centre the lattice on the box when derived from spacing (it may overhang by < 1 cell)
    origin = lo - 0.5 * ((dims - 1) * step - ext)
    tv = np.asarray(tri_vertices, np.float64).reshape(-1, 3, 3)
    ncell = dims - 1
    keep_cell = np.zeros(tuple(ncell), bool)
    if tv.shape[0]:
        area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum()
        n = int(np.clip(16.0 * area / float(step.min()) ** 2, 256, 500_000))
        pts = np.concatenate([sample_surface(tv, n, rng), tv.reshape(-1, 3), tv.mean(1)])
        c = np.floor((pts - origin) / step).astype(np.int64)
        inb = np.all((c >= -dilate) & (c < ncell + dilate), axis=1)
        c = c[inb]
        r = np.arange(-dilate, dilate + 1)
        off = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        cc = (c[:, None, :] + off[None]).reshape(-1, 3)
        cc = cc[np.all((cc >= 0) & (cc < ncell), axis=1)]
        keep_cell[cc[:, 0], cc[:, 1], cc[:, 2]] = True
    site = np.zeros(tuple(dims), bool)
    kc = np.argwhere(keep_cell)
    if kc.size:
        s = (kc[:, None, :] + _CORNERS[None]).reshape(-1, 3)
        site[s[:, 0], s[:, 1], s[:, 2]] = True
    sites = np.argwhere(site).astype(np.int64)
    pos = origin + sites * step
    if sites.shape[0]:
        placed = sites.shape[0]
        pos, keep, _ = push_out_of_geometry(tracer, pos, rng, margin=0.1 * float(step.min()))
        sites, pos = sites[keep], pos[keep]
        if sites.shape[0] == 0:
            from ..errors import BakeInputError
            raise BakeInputError(f"probe volume contains no free space: all {placed} probes placed lie inside "
                                 "solid geometry; move its bounds into open space", prim=path or None)
    index = np.full(tuple(dims), -1, np.int32)
    index[sites[:, 0], sites[:, 1], sites[:, 2]] = np.arange(sites.shape[0], dtype=np.int32)
    return LocalGrid(path=path, origin=origin, spacing=step.astype(np.float64), dims=dims.astype(np.int64),
                     index=index, positions=pos, sites=sites, meshes=tuple(meshes))


def build_local_grids(scene, volumes, tracer, *, rng: np.random.Generator | None = None,
                      default_spacing: float | None = None,
                      progress: Callable[[float], None] | None = None) -> list[LocalGrid]:
    """Sparse local grids for the 'local' ProbeVolumes and the uncovered ``localGrid`` meshes.

    * A 'local' volume with targets: the targets' world bounds plus one cell of
      margin (the reader already turns target bounds into the volume bounds);
      kept cells follow the targets' triangles. Without targets: the volume's
      bounds, kept cells follow every triangle touching them.
    * A mesh with ``receive == 'localGrid'`` that is neither a target of a local
      volume nor (per instance) inside an untargeted one gets one grid per
      instance, spacing ``default_spacing`` (None: longest extent / DEFAULT_CELLS).

    Parameters
    ----------
    scene : BakeScene; volumes : iterable of ProbeVolume (non-'local' ignored);
    tracer : RayTracer (inside-geometry test); rng : Generator (default seed 0).

    Returns
    -------
    list of LocalGrid, volumes first (in order), then meshes (mesh, instance order).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    jobs = local_grid_jobs(scene, volumes, default_spacing=default_spacing)
    grids = []
    for k, j in enumerate(jobs):
        grids.append(build_local_grid(tracer, j["tri"], j["lo"], j["hi"], rng=rng, spacing=j["spacing"],
                                      resolution=j["resolution"], path=j["path"], meshes=j["meshes"]))
        if progress is not None:
            progress((k + 1) / len(jobs))
    return grids


def target_pairs(scene, volume) -> set:
    """{(mesh, instance)} a volume's targets select (all instances of each target mesh
    when ``target_instances`` is empty, as for hand-built scenes)."""
    inst = tuple(volume.target_instances) or (None,) * len(volume.target_meshes)
    out = set()
    for m, ii in zip(volume.target_meshes, inst):
        ii = range(len(scene.meshes[int(m)].instances)) if ii is None else ii
        out.update((int(m), int(i)) for i in ii)
    return out


def local_grid_jobs(scene, volumes, *, default_spacing: float | None = None) -> list[dict]:
    """The grids `build_local_grids` will build, as dicts (tri (t, 3, 3), lo, hi, spacing,
    resolution, path, meshes), without building them. An untargeted 'local' volume of
    zero size raises BakeInputError naming it."""
    from .global_grid import check_volume_size
    tv = np.asarray(scene.tri_vertices, np.float64).reshape(-1, 3, 3)
    tri_mesh = np.asarray(scene.tri_mesh)
    tri_inst = np.asarray(scene.tri_instance)
    local = [v for v in volumes if v.kind == "local"]
    jobs = []
    targeted = set()
    for v in local:
        lo, hi = np.asarray(v.bounds_min, float), np.asarray(v.bounds_max, float)
        res = tuple(int(r) for r in v.resolution)
        if v.target_meshes:
            pairs = target_pairs(scene, v)
            targeted.update(pairs)
            sel = np.zeros(tri_mesh.shape[0], dtype=bool)
            for m in v.target_meshes:
                ii = sorted(i for mm, i in pairs if mm == int(m))
                sel |= (tri_mesh == int(m)) & np.isin(tri_inst, np.asarray(ii, np.int64))
            if sel.any():
                tlo, thi = _tri_bounds(tv[sel])
                lo, hi = np.minimum(lo, tlo), np.maximum(hi, thi)
            if not any(res):
                lo, hi = lo - v.spacing, hi + v.spacing
        else:
            check_volume_size(v)
            tmin, tmax = tv.min(1), tv.max(1)
            sel = np.all((tmax >= lo) & (tmin <= hi), axis=1)
        jobs.append(dict(tri=tv[sel], lo=lo, hi=hi, spacing=v.spacing, resolution=res, path=v.path,
                         meshes=tuple(int(m) for m in v.target_meshes)))
    boxes = [(np.asarray(v.bounds_min, float), np.asarray(v.bounds_max, float))
             for v in local if not v.target_meshes]
    for mi, mesh in enumerate(scene.meshes):
        if mesh.receive != "localGrid":
            continue
        for ii in range(len(mesh.instances)):
            if (mi, ii) in targeted:
                continue
            sel = (tri_mesh == mi) & (tri_inst == ii)
            if not sel.any():
                continue
            tlo, thi = _tri_bounds(tv[sel])
            if any(np.all(tlo >= blo) and np.all(thi <= bhi) for blo, bhi in boxes):
                continue
            sp = default_spacing if default_spacing is not None else max(float((thi - tlo).max()), 1e-9) / DEFAULT_CELLS
            suffix = f"[{ii}]" if len(mesh.instances) > 1 else ""
            jobs.append(dict(tri=tv[sel], lo=tlo - sp, hi=thi + sp, spacing=sp, resolution=(0, 0, 0),
                             path=mesh.path + suffix, meshes=(mi,)))
    return jobs
