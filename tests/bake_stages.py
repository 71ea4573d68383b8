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


# ---------------------------------------------------------------- extremes (tests/test_extremes.py)
def new_stage(folder, name, meters_per_unit=1.0):
    """(stage, path): an empty Y-up stage with /World as default prim (for ad-hoc test stages)."""
    return _new(folder, name, meters_per_unit)


def thin_roof(folder, *, size, meters_per_unit=1.0, origin=(0.0, 0.0, 0.0), thickness=None, radius=None,
              Le=10.0, name="roof.usda"):
    """A black floor (size x size) under a black roof slab over its middle quarter, a sphere light above.

    Floor y = 0 over [-size/2, size/2]^2; roof box over [-size/8, size/8]^2 from y = size/4 up
    ``thickness`` (default size/200); a low slab of the same thickness over
    x in [0.32, 0.46] size, z in [-0.07, 0.07] size, floating ``size * 2e-4`` above the floor (a ray
    offset larger than that gap leaks light under it); sphere light of radius ``radius`` (default
    size/40) and radiance ``Le`` at y = size/2. Everything is shifted by ``origin``. With all albedos 0
    the floor under the roof's middle and under the slab is exactly dark and the rest follows the
    sphere's closed form.
    """
    stage, path = _new(folder, name, meters_per_unit)
    o = np.asarray(origin, float)
    t = size / 200 if thickness is None else thickness
    r = size / 40 if radius is None else radius
    black = shapes.add_preview_material(stage, "/World/Looks/Black", (0.0,) * 3)
    h = size / 2
    shapes.add_quad(stage, "/World/Floor", [o + (-h, 0, h), o + (h, 0, h), o + (h, 0, -h), o + (-h, 0, -h)],
                    material=black)
    q = size / 8
    shapes.add_box_mesh(stage, "/World/Roof", o + (-q, size / 4, -q), o + (q, size / 4 + t, q), material=black)
    g = size * 2e-4
    shapes.add_box_mesh(stage, "/World/Slab", o + (0.32 * size, g, -0.07 * size), o + (0.46 * size, g + t, 0.07 * size),
                        material=black)
    shapes.add_light(stage, "/World/Light", "sphere", radius=r, intensity=Le, translate=tuple(o + (0, size / 2, 0)))
    stage.Save()
    return path


def two_dark_rooms(folder, *, Le_a, Le_b, radius=0.1, name="two_rooms.usda"):
    """Two closed black rooms (4 x 2 x 4, 0.2 apart along x), a sphere light of radiance Le_a / Le_b in each.

    Room A spans x in [-4.1, -0.1], room B x in [0.1, 4.1]; lights at (-2.1, 1, 0) and (2.1, 1, 0).
    """
    stage, path = _new(folder, name)
    black = shapes.add_preview_material(stage, "/World/Looks/Black", (0.0,) * 3)
    shapes.add_box_mesh(stage, "/World/RoomA", (-4.1, 0, -2), (-0.1, 2, 2), inward=True, material=black)
    shapes.add_box_mesh(stage, "/World/RoomB", (0.1, 0, -2), (4.1, 2, 2), inward=True, material=black)
    shapes.add_light(stage, "/World/LightA", "sphere", radius=radius, intensity=Le_a, translate=(-2.1, 1, 0))
    shapes.add_light(stage, "/World/LightB", "sphere", radius=radius, intensity=Le_b, translate=(2.1, 1, 0))
    stage.Save()
    return path


def light_in_box(folder, *, radius=0.2, Le=10.0, half=1.0, name="light_in_box.usda"):
    """A sphere light at the centre of a closed black inward box (side 2 half, centre (0, 2, 0)) over a black floor."""
    stage, path = _new(folder, name)
    black = shapes.add_preview_material(stage, "/World/Looks/Black", (0.0,) * 3)
    shapes.add_quad(stage, "/World/Floor", [(-3, 0, 3), (3, 0, 3), (3, 0, -3), (-3, 0, -3)], material=black)
    c = np.array([0.0, 2.0, 0.0])
    shapes.add_box_mesh(stage, "/World/Box", c - half, c + half, inward=True, material=black)
    shapes.add_light(stage, "/World/Light", "sphere", radius=radius, intensity=Le, translate=tuple(c))
    stage.Save()
    return path


def room_with_many_sets(folder, n_sets, *, dynamic=True, name=None):
    """A closed grey room (12 x 3 x 12) with a base light and ``n_sets`` one-light sets on a grid."""
    stage, path = _new(folder, name or f"many_sets_{n_sets}_{int(dynamic)}.usda")
    grey = shapes.add_preview_material(stage, "/World/Looks/Grey", (0.5,) * 3)
    shapes.add_box_mesh(stage, "/World/Room", (-6, 0, -6), (6, 3, 6), inward=True, material=grey)
    shapes.add_light(stage, "/World/Lights/Base", "sphere", radius=0.1, intensity=5.0, translate=(0, 2.5, 0))
    k = int(np.ceil(np.sqrt(n_sets)))
    for j in range(n_sets):
        x = -5.5 + 11 * (j % k + 0.5) / k
        z = -5.5 + 11 * (j // k + 0.5) / k
        shapes.add_light(stage, f"/World/Lights/L{j}", "sphere", radius=0.05, intensity=20.0,
                         translate=(x, 0.5 + 2 * (j % 3) / 3, z))
        authoring.define_light_set(stage, f"/World/Sets/S{j}", [f"/World/Lights/L{j}"], dynamic=dynamic)
    stage.Save()
    return path
