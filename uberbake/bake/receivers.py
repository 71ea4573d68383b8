"""Contract between the lightmap layout (unwrap/texels) and the light transport.

``Atlas`` says where every lightmapped triangle lives in the lightmap pages;
``Texels`` is one receiver per covered atlas texel. The transport maps a ray hit
(triangle, barycentrics) to atlas pixel coordinates through ``Atlas.tri_uv_px``
and to the (up to 4) texels that bilinear filtering would read through
``Texels.index_maps``.

Atlas pixel convention: page pixel (x, y) covers [x, x+1) x [y, y+1) in pixel
coordinates; its centre is (x+0.5, y+0.5). UV (u, v) in [0,1]^2 maps to pixel
coordinates (u * width, (1 - v) * height): v up in UV, rows down in the image,
as EXR/OpenImageIO store scanlines top first.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Atlas:
    """Lightmap atlas layout.

    page_sizes : (P, 2) int32 (width, height) of each page.
    mesh_uv : tuple over BakeScene.meshes of (t, 3, 2) float32 per-corner chart UVs in
        [0,1]^2 shared by every instance of the mesh (the primvar written for a
        prototype), or None for meshes that are not lightmapped.
    mesh_uv_authored : tuple of bool, True when mesh_uv came from an authored primvar.
    placement_page : (I,) int32 page of each placement (I = total instances of
        lightmapped meshes, in BakeScene order: mesh 0's instances, then mesh 1's...).
    placement_scale_offset : (I, 4) float32 (sx, sy, ox, oy): atlas UV = chart UV * s + o.
    placement_mesh, placement_instance : (I,) int32 back-references.
    tri_page : (T,) int32 page of each flat scene triangle, -1 = not lightmapped.
    tri_uv_px : (T, 3, 2) float32 atlas pixel coordinates of each flat triangle's corners.
    texels_per_unit : float, world units -> texels (after metersPerUnit).
    utilisation : (P,) float fraction of each page covered by charts.
    """

    page_sizes: np.ndarray
    mesh_uv: tuple
    mesh_uv_authored: tuple
    placement_page: np.ndarray
    placement_scale_offset: np.ndarray
    placement_mesh: np.ndarray
    placement_instance: np.ndarray
    tri_page: np.ndarray
    tri_uv_px: np.ndarray
    texels_per_unit: float
    utilisation: np.ndarray


@dataclass(frozen=True)
class Texels:
    """One receiver per covered atlas texel (n texels over all pages).

    page, x, y : (n,) int32 location of the texel.
    position : (n, 3) float64 world-space point on the surface (texel centre, or the
        nearest covered point for partly covered texels).
    normal : (n, 3) float32 unit shading normal (interpolated, world space).
    geo_normal : (n, 3) float32 unit geometric normal of the triangle.
    tangent, bitangent : (n, 3) float32 unit tangent frame (from the lightmap UV
        gradients, orthonormalised against ``normal``).
    tri : (n,) int64 flat scene triangle under the texel; bary : (n, 3) float32.
    albedo, emission : (n, 3) float32 material values at the texel.
    valid : (n,) bool; False for texels buried inside geometry that could not be moved out.
    coverage : (n,) float32 fraction of the texel covered by geometry (0..1].
    index_maps : tuple over pages of (H, W) int32 texel index, -1 = empty (padding).
    """

    page: np.ndarray
    x: np.ndarray
    y: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    geo_normal: np.ndarray
    tangent: np.ndarray
    bitangent: np.ndarray
    tri: np.ndarray
    bary: np.ndarray
    albedo: np.ndarray
    emission: np.ndarray
    valid: np.ndarray
    coverage: np.ndarray
    index_maps: tuple

    @property
    def n(self) -> int:
        return int(self.page.shape[0])
