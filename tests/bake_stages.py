"""Small stages for end-to-end bake tests, built with the authoring helpers.

Each returns the path of a .usda written into ``folder``.
"""
from __future__ import annotations

import os

import numpy as np

from pxr import Usd, UsdGeom

from uberbake.usd_io import authoring, shapes


def _new(folder, name, meters_per_unit=1.0):
    path = os.path.join(str(folder), name)
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    return stage, path


def furnace(folder, *, rho=0.5, Le=1.0, size=2.0, meters_per_unit=1.0, name="furnace.usda"):
    """Closed inward-facing box, every surface albedo rho and emission Le."""
    stage, path = _new(folder, name, meters_per_unit)
    mat = shapes.add_preview_material(stage, "/World/Looks/F", (rho,) * 3, (Le,) * 3)
    h = size / 2
    shapes.add_box_mesh(stage, "/World/Room", (-h, -h, -h), (h, h, h), inward=True, material=mat)
    stage.Save()
    return path


def floor_with_light(folder, kind, *, name=None, height=1.0, floor=4.0, albedo=0.0, **light):
    """A single-sided floor quad (facing +Y) under a light of ``kind`` aimed down."""
    stage, path = _new(folder, name or f"{kind}_floor.usda")
    mat = shapes.add_preview_material(stage, "/World/Looks/Floor", (albedo,) * 3)
    h = floor / 2
    shapes.add_quad(stage, "/World/Floor", [(-h, 0, h), (h, 0, h), (h, 0, -h), (-h, 0, -h)], material=mat)
    rot = (-90.0, 0.0, 0.0) if kind in ("rect", "disk") else None   # local -Z -> world -Y
    shapes.add_light(stage, "/World/Light", kind, translate=(0, height, 0), rotate_xyz=rot, **light)
    stage.Save()
    return path


def emitting_plane(folder, *, size=40.0, height=1.0, Le=1.0, name="plane.usda"):
    """A floor under a large emissive plane facing down (no UsdLux light)."""
    stage, path = _new(folder, name)
    black = shapes.add_preview_material(stage, "/World/Looks/Black", (0.0,) * 3)
    glow = shapes.add_preview_material(stage, "/World/Looks/Glow", (0.0,) * 3, (Le,) * 3)
    shapes.add_quad(stage, "/World/Floor", [(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)], material=black)
    h = size / 2
    shapes.add_quad(stage, "/World/Sky", [(-h, height, -h), (h, height, -h), (h, height, h), (-h, height, h)],
                    material=glow)
    authoring.set_lightmap_settings(stage.GetPrimAtPath("/World/Sky"), receive="none")
    stage.Save()
    return path


def room_with_sets(folder, *, name="sets.usda", weights=None, dynamic=True, threshold=None):
    """A closed grey room (6 x 3 x 6) with a base light and three overlapping light sets.

    ``weights`` (list of 3 RGB) scales each set's light intensity (for reference bakes
    with ``dynamic=False``).
    """
    stage, path = _new(folder, name)
    grey = shapes.add_preview_material(stage, "/World/Looks/Grey", (0.5,) * 3)
    shapes.add_box_mesh(stage, "/World/Room", (-3, 0, -3), (3, 3, 3), inward=True, material=grey)
    shapes.add_box_mesh(stage, "/World/Block", (-0.5, 0, -0.5), (0.5, 1, 0.5), material=grey)
    shapes.add_light(stage, "/World/Lights/Base", "sphere", radius=0.1, intensity=20.0, translate=(2, 2.5, 2))
    spots = [(-2, 1.5, -2), (0, 2.5, -1.5), (-1.5, 1.0, 1.5)]
    for k, pos in enumerate(spots):
        w = np.ones(3) if weights is None else np.asarray(weights[k], float) * np.ones(3)
        color = w / w.max() if w.max() > 0 else np.ones(3)
        shapes.add_light(stage, f"/World/Lights/L{k}", "sphere", radius=0.1, intensity=30.0 * float(w.max()),
                         color=tuple(color), translate=pos)
        authoring.define_light_set(stage, f"/World/Sets/S{k}", [f"/World/Lights/L{k}"], dynamic=dynamic,
                                   receiver_threshold=threshold)
    stage.Save()
    return path
