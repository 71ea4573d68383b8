"""Ask a bake a question: irradiance at world-space points with normals.

Evaluated the way the run time would: find the surface under the point (a
short ray along -n, then +n), its lightmap texels (the triangle's atlas UVs),
bilinear filter the encoded page, decode for the query normal. Points off the
lightmaps are answered by a local light grid that covers them, else by the
global grid's volume; points nothing covers answer 0 with source "none" —
never NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uberbake.errors import UberBakeError


@dataclass(frozen=True)
class SampleResult:
    """irradiance : (n, 3) float64; source : (n,) str ('lightmap' | 'localGrid' | 'globalGrid' | 'none')."""

    irradiance: np.ndarray
    source: np.ndarray


def parse_weights(text: str) -> dict:
    """'NAME=W[,NAME=W...]' with W a float or r:g:b -> {name: (3,) float}."""
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        if "=" not in item:
            raise UberBakeError(f"bad weight {item!r}: expected NAME=W or NAME=r:g:b")
        name, w = item.split("=", 1)
        try:
            vals = [float(v) for v in w.split(":")]
        except ValueError:
            raise UberBakeError(f"bad weight {item!r}: {w!r} is not a number or r:g:b")
        if len(vals) not in (1, 3) or not np.all(np.isfinite(vals)) or min(vals) < 0:
            raise UberBakeError(f"bad weight {item!r}: expected one value or three (r:g:b), finite and >= 0")
        out[name.strip()] = np.array(vals * 3 if len(vals) == 1 else vals, np.float64)
    return out


class Bake:
    """A bake layer opened for queries (``open_bake(path)``)."""

    def __init__(self, data):
        from uberbake.raytrace import RayTracer

        self.data = data
        scene = data.scene
        self.tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
        names = list(data.pages[0].keys()) if data.pages else []
        self.channel_names = names
        self.page_stack = [np.stack([pg[n] for n in names], axis=-1) for pg in data.pages]

    def find_surface(self, points: np.ndarray, normals: np.ndarray):
        """(tri (n,) int64 -1 = none, bary (n,3)) of the surface under each point."""
        n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
        delta = np.maximum(self.tracer.epsilon(points) * 16, 1e-4 * self.tracer.diagonal)
        best_tri = np.full(len(points), -1, np.int64)
        best_t = np.full(len(points), np.inf)
        best_uv = np.zeros((len(points), 2))
        for sign in (1.0, -1.0):
            o = points + sign * n * delta[:, None]
            h = self.tracer.intersect(o, -sign * n, tfar=2 * delta)
            better = h.hit & (np.abs(h.t - delta) < best_t)
            best_tri[better] = h.tri[better]
            best_t[better] = np.abs(h.t[better] - delta[better])
            best_uv[better] = np.stack([h.u, h.v], 1)[better]
        bary = np.stack([1 - best_uv[:, 0] - best_uv[:, 1], best_uv[:, 0], best_uv[:, 1]], 1)
        return best_tri, bary

    def _surface_normal(self, tri, bary):
        scene = self.data.scene
        out = np.zeros((len(tri), 3))
        for mi, mesh in enumerate(scene.meshes):
            sel = np.flatnonzero((tri >= 0) & (scene.tri_mesh[np.maximum(tri, 0)] == mi))
            if sel.size == 0:
                continue
            t = tri[sel]
            nrm = mesh.normals[scene.tri_local[t]]  # (k,3,3) object space
            n_obj = (nrm * bary[sel][:, :, None]).sum(1)
            M = mesh.instances[scene.tri_instance[t]][:, :3, :3]
            # row vectors: p_world = p @ M, so n_world = n @ inv(M).T
            n_w = np.einsum("kj,kij->ki", n_obj, np.linalg.inv(M))
            out[sel] = n_w
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)

    def pages_for(self, weights: dict | None = None, *, base_only: bool = False):
        """Encoded page stacks (list of (H, W, C)) for a state of the sets.

        ``weights`` maps a set's or door's prim path (or its name, where unique) to an
        RGB weight; sets not named keep their default weight (doors: their default
        opening), so ``weights=None`` is the state a level loads in. ``base_only``
        gives L_B (every set off, every door closed): the stored EXR pages.
        """
        sets = self.data.sets
        if base_only or sets is None or not sets.contributions:
            if weights:
                raise UberBakeError("this bake has no dynamic light sets or doors to weight",
                                    file=self.data.bake_path)
            return self.page_stack
        weights = weights or {}
        check_weight_names(sets.contributions, weights, self.data.bake_path)
        from uberbake.bake.lightsets import combine
        from uberbake.bake.texels import scatter_pages
        from uberbake.encode import encode_texels

        sh = combine(sets.base_sh, sets.contributions, weights)
        names, values = encode_texels(self.data.encoding, sh, sets.normal.astype(np.float64))
        pages = scatter_pages(names, values, sets.page, sets.x, sets.y, sets.valid,
                              [st.shape[:2] for st in self.page_stack], channel_order=self.channel_names)
        return [np.stack([pg[n] for n in self.channel_names], axis=-1) for pg in pages]

    def probes_for(self, weights: dict | None = None, *, base_only: bool = False):
        """The probe grids (a ProbeBake) for a state of the sets (see ``pages_for``): the
        stored base probes plus each set's stored probe values times its weight."""
        return probes_for_state(self.data, weights, base_only=base_only)

    def sample(self, points, normals, weights=None, *, base_only: bool = False) -> SampleResult:
        """Irradiance (n,3) at points (n,3) for normals (n,3), plus which storage answered.

        weights / base_only: the state of the light sets and doors (see ``pages_for``).
        """
        from uberbake.encode import decode_channels

        stacks = self.pages_for(weights, base_only=base_only)

        points = np.asarray(points, np.float64)
        normals = np.asarray(normals, np.float64)
        nq = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
        tri, bary = self.find_surface(points, nq)
        d = self.data
        page = np.where(tri >= 0, d.tri_page[np.maximum(tri, 0)], -1)
        out = np.zeros((len(points), 3))
        src = np.array(["none"] * len(points), dtype=object)
        ok = page >= 0
        if ok.any():
            px = (d.tri_uv_px[tri[ok]] * bary[ok][:, :, None]).sum(1)
            vals = np.zeros((ok.sum(), len(self.channel_names)))
            for p in np.unique(page[ok]):
                m = page[ok] == p
                vals[m] = bilinear(stacks[p], px[m])
            n_surf = self._surface_normal(tri[ok], bary[ok])
            out[ok] = decode_channels(d.encoding, self.channel_names, vals, nq[ok], n_surf)
            src[ok] = "lightmap"
        rest = ~ok
        if rest.any() and d.probes is not None and not d.probes.empty:
            from uberbake.probes.query import sample_probes

            out[rest], src[rest] = sample_probes(self.probes_for(weights, base_only=base_only), points[rest],
                                                 nq[rest])
        out = np.where(np.isfinite(out), out, 0.0)
        return SampleResult(irradiance=out, source=src.astype(str))


def probes_for_state(data, weights: dict | None = None, *, base_only: bool = False):
    """The probe grids (a ProbeBake, or None) of a read bake (``read_bake.BakeData``) for a state
    of its sets: the stored base probes plus each set's stored probe values times its weight."""
    sets = data.sets
    if data.probes is None or base_only or sets is None or \
            not any(getattr(c, "probes", None) is not None for c in sets.contributions):
        return data.probes
    weights = weights or {}
    check_weight_names(sets.contributions, weights, data.bake_path)
    from uberbake.bake.probe_sets import combine_probes

    return combine_probes(data.probes, sets.contributions, weights)


def check_weight_names(contributions, weights: dict, file=None) -> None:
    """Every weight must name exactly one set or door (by prim path, or by name where unique)."""
    paths = {c.path for c in contributions}
    names = {}
    for c in contributions:
        names.setdefault(c.name, []).append(c.path)
    for key in weights:
        if key in paths:
            continue
        if key in names:
            if len(names[key]) > 1:
                raise UberBakeError(f"weight name {key!r} is ambiguous: {', '.join(names[key])}; use the prim path",
                                    file=file)
            continue
        known = ", ".join(sorted(paths)) or "none"
        raise UberBakeError(f"no light set or door named {key!r} in this bake (known: {known})", file=file)


def bilinear(img: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear lookup of img (H, W, C) at pixel coordinates px (n, 2) (centres at +0.5), clamped."""
    h, w = img.shape[:2]
    x = px[:, 0] - 0.5
    y = px[:, 1] - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    return ((1 - fx) * (1 - fy) * img[y0c, x0c] + fx * (1 - fy) * img[y0c, x1c]
            + (1 - fx) * fy * img[y1c, x0c] + fx * fy * img[y1c, x1c])


def open_bake(path: str) -> Bake:
    from uberbake.usd_io.read_bake import load_bake

    return Bake(load_bake(path))
