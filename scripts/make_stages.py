#!/usr/bin/env python
"""Generate the sample stages in stages/ (deterministically) or check they are current.

    python scripts/make_stages.py            # rewrite stages/*.usda and stages/level/**
    python scripts/make_stages.py -o DIR     # write them under DIR instead
    python scripts/make_stages.py --check    # regenerate into a temp dir, compare, exit 1 if stale

stages/README.md documents what each stage holds; tests/test_stages.py checks it.
"""
from __future__ import annotations

import argparse
import filecmp
import math
import os
import sys
import tempfile

import uberbake  # noqa: F401  (registers the schema plugin before any stage is opened)
from pxr import Sdf, Usd, UsdGeom

from uberbake import levelgen
from uberbake.usd_io import authoring as ub
from uberbake.usd_io import shapes

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = (
    "cornell_box.usda",
    "two_rooms.usda",
    "furnace.usda",
    "level/level.usda",
    "level/assets/crate.usda",
    "level/assets/barrel.usda",
    "level/assets/lamp.usda",
    "level/assets/furniture.usda",
    "scatter.usda",
)

WHITE = (0.725, 0.71, 0.68)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.091)


def _new_stage(path, default_prim="World", kind="assembly", up="Y") -> tuple:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if os.path.exists(path):
        os.remove(path)
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, f"/{default_prim}").GetPrim()
    stage.SetDefaultPrim(root)
    if kind:
        Usd.ModelAPI(root).SetKind(kind)
    return stage, root


def _outward_polys(polys, center):
    """Flip each polygon (list of 3D points) so its normal points away from ``center``."""
    out = []
    for poly in polys:
        p = [tuple(float(c) for c in v) for v in poly]
        e1 = [p[1][i] - p[0][i] for i in range(3)]
        e2 = [p[2][i] - p[0][i] for i in range(3)]
        n = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0])
        c = [sum(v[i] for v in p) / len(p) - center[i] for i in range(3)]
        out.append(p if sum(n[i] * c[i] for i in range(3)) > 0 else p[::-1])
    return out


def _poly_mesh(stage, path, polys, **kw):
    pts, counts, idx = [], [], []
    for poly in polys:
        counts.append(len(poly))
        idx.extend(range(len(pts), len(pts) + len(poly)))
        pts.extend(poly)
    return shapes.add_mesh(stage, path, pts, counts, idx, **kw)


# --------------------------------------------------------------------------- cornell box

def make_cornell(path):
    """The Cornell box in metres (the classic 556 x 548.8 x 559.2 mm data, scaled x 0.01)."""
    stage, world = _new_stage(path)
    X, Y, Z = 5.56, 5.488, 5.592
    looks = "/World/Looks"
    white = shapes.add_preview_material(stage, f"{looks}/White", WHITE)
    red = shapes.add_preview_material(stage, f"{looks}/Red", RED)
    green = shapes.add_preview_material(stage, f"{looks}/Green", GREEN)
    g = "/World/Geom"
    UsdGeom.Xform.Define(stage, g)
    shapes.add_quad(stage, f"{g}/Floor", [(0, 0, Z), (X, 0, Z), (X, 0, 0), (0, 0, 0)],
                    material=white, display_color=WHITE)
    shapes.add_quad(stage, f"{g}/Ceiling", [(0, Y, 0), (X, Y, 0), (X, Y, Z), (0, Y, Z)],
                    material=white, display_color=WHITE)
    shapes.add_quad(stage, f"{g}/BackWall", [(X, 0, Z), (0, 0, Z), (0, Y, Z), (X, Y, Z)],
                    material=white, display_color=WHITE)
    # seen from the open front (z = 0, looking toward +z): +x is on the left
    shapes.add_quad(stage, f"{g}/LeftWall", [(X, 0, Z), (X, Y, Z), (X, Y, 0), (X, 0, 0)],
                    material=red, display_color=RED)
    shapes.add_quad(stage, f"{g}/RightWall", [(0, 0, 0), (0, Y, 0), (0, Y, Z), (0, 0, Z)],
                    material=green, display_color=GREEN)
    s = 0.01
    short = [[(130, 165, 65), (82, 165, 225), (240, 165, 272), (290, 165, 114)],
             [(290, 0, 114), (290, 165, 114), (240, 165, 272), (240, 0, 272)],
             [(130, 0, 65), (130, 165, 65), (290, 165, 114), (290, 0, 114)],
             [(82, 0, 225), (82, 165, 225), (130, 165, 65), (130, 0, 65)],
             [(240, 0, 272), (240, 165, 272), (82, 165, 225), (82, 0, 225)]]
    tall = [[(423, 330, 247), (265, 330, 296), (314, 330, 456), (472, 330, 406)],
            [(423, 0, 247), (423, 330, 247), (472, 330, 406), (472, 0, 406)],
            [(472, 0, 406), (472, 330, 406), (314, 330, 456), (314, 0, 456)],
            [(314, 0, 456), (314, 330, 456), (265, 330, 296), (265, 0, 296)],
            [(265, 0, 296), (265, 330, 296), (423, 330, 247), (423, 0, 247)]]
    for name, block, c in (("ShortBlock", short, (186, 82.5, 169)), ("TallBlock", tall, (368.5, 165, 351))):
        polys = [[tuple(round(v * s, 6) for v in p) for p in poly] for poly in block]
        _poly_mesh(stage, f"{g}/{name}", _outward_polys(polys, [v * s for v in c]),
                   material=white, display_color=WHITE)
    # the 1.30 x 1.05 m light just under the ceiling; RectLight emits toward local -Z,
    # rotateX -90 turns that to -Y (width along X, height along Z)
    light = shapes.add_light(stage, "/World/Lights/CeilingLight", "rect", intensity=17.0,
                             color=(1.0, 12.0 / 17.0, 4.0 / 17.0), width=1.3, height=1.05,
                             translate=(2.78, Y - 0.01, 2.795), rotate_xyz=(-90, 0, 0))
    ub.set_light_direct(light, "baked")
    ub.define_bake_settings(stage, "/UberBakeSettings", quality="medium", seed=0)
    stage.GetRootLayer().Save()


# --------------------------------------------------------------------------- two rooms

def make_two_rooms(path):
    """Two 5 x 5 x 3 m rooms side by side (x), a doorway with a door, a window and sky."""
    stage, world = _new_stage(path)
    looks = "/World/Looks"
    wall = shapes.add_preview_material(stage, f"{looks}/Wall", (0.75, 0.75, 0.75))
    floor = shapes.add_preview_material(stage, f"{looks}/Floor", (0.5, 0.42, 0.35))
    wood = shapes.add_preview_material(stage, f"{looks}/Wood", (0.45, 0.3, 0.18))
    blue = shapes.add_preview_material(stage, f"{looks}/Blue", (0.2, 0.3, 0.6))
    t, H = 0.2, 3.0
    xa0, xa1, xb0, xb1, z0, z1 = 0.0, 5.0, 5.2, 10.2, 0.0, 5.0
    s = "/World/Structure"
    UsdGeom.Xform.Define(stage, s)
    box = shapes.add_box_mesh
    box(stage, f"{s}/FloorSlab", (xa0 - t, -t, z0 - t), (xb1 + t, 0, z1 + t), material=floor)
    box(stage, f"{s}/Roof", (xa0 - t, H, z0 - t), (xb1 + t, H + t, z1 + t), material=wall)
    box(stage, f"{s}/WestWall", (xa0 - t, 0, z0), (xa0, H, z1), material=wall)
    box(stage, f"{s}/EastWall", (xb1, 0, z0), (xb1 + t, H, z1), material=wall)
    box(stage, f"{s}/NorthWall", (xa0 - t, 0, z1), (xb1 + t, H, z1 + t), material=wall)
    # south wall with a window in room A: x in [1.5, 3.5], y in [1.0, 2.2]
    wx0, wx1, wy0, wy1 = 1.5, 3.5, 1.0, 2.2
    box(stage, f"{s}/SouthWall_Left", (xa0 - t, 0, z0 - t), (wx0, H, z0), material=wall)
    box(stage, f"{s}/SouthWall_Right", (wx1, 0, z0 - t), (xb1 + t, H, z0), material=wall)
    box(stage, f"{s}/SouthWall_Sill", (wx0, 0, z0 - t), (wx1, wy0, z0), material=wall)
    box(stage, f"{s}/SouthWall_Lintel", (wx0, wy1, z0 - t), (wx1, H, z0), material=wall)
    # shared wall with a doorway: z in [2, 3], y in [0, 2.1]
    dz0, dz1, dh = 2.0, 3.0, 2.1
    box(stage, f"{s}/SharedWall_South", (xa1, 0, z0), (xb0, H, dz0), material=wall)
    box(stage, f"{s}/SharedWall_North", (xa1, 0, dz1), (xb0, H, z1), material=wall)
    box(stage, f"{s}/SharedWall_Lintel", (xa1, dh, dz0), (xb0, H, dz1), material=wall)
    # furniture
    box(stage, "/World/RoomA/Table", (2.0, 0, 3.0), (3.2, 0.75, 3.8), material=wood)
    box(stage, "/World/RoomB/Shelf", (8.8, 0, 4.4), (10.0, 1.8, 4.9), material=blue)

    # the door: local x across the wall, opening box spanning the wall's thickness
    door_path = "/World/Door"
    leaf = box(stage, f"{door_path}/Leaf", (-0.025, 0, -0.49), (0.025, dh - 0.01, 0.49),
               material=wood)
    door = ub.define_door(stage, door_path, [leaf.GetPrim()], (-t / 2, 0, -0.5), (t / 2, dh, 0.5),
                          default_opening=0.0, receiver_threshold=0.002)
    shapes.set_transform(door, translate=(xa1 + t / 2, 0, 0.5 * (dz0 + dz1)))

    la = [shapes.add_light(stage, f"/World/RoomA/Lights/Bulb_{i}", "sphere", intensity=60.0,
                           radius=0.08, color=(1.0, 0.9, 0.75), translate=(x, 2.6, 2.5))
          for i, x in enumerate((1.5, 3.5))]
    for light in la:
        ub.set_light_direct(light, "runtime")
    lb = [shapes.add_light(stage, "/World/RoomB/Lights/Panel", "rect", intensity=8.0,
                           width=1.0, height=0.5, translate=(7.7, H - 0.01, 2.5),
                           rotate_xyz=(-90, 0, 0)),
          shapes.add_light(stage, "/World/RoomB/Lights/FloorLamp", "sphere", intensity=40.0,
                           radius=0.1, color=(1.0, 0.8, 0.6), translate=(9.0, 1.2, 1.0))]
    for light in lb:
        ub.set_light_direct(light, "baked")
    ub.define_light_set(stage, "/World/LightSets/RoomA", la, dynamic=True)
    ub.define_light_set(stage, "/World/LightSets/RoomB", lb, dynamic=True, receiver_threshold=0.002)

    # sun through the window (toward +z and down) and a blue sky; both static, baked
    sun = shapes.add_light(stage, "/World/Sky/Sun", "distant", intensity=5.0, normalize=True,
                           angle=0.53, color=(1.0, 0.95, 0.85),
                           rotate_xyz=shapes.aim_rotation((0.2, -0.5, 1.0)))
    sky = shapes.add_light(stage, "/World/Sky/Dome", "dome", intensity=0.5, color=(0.6, 0.75, 1.0))
    for light in (sun, sky):
        ub.set_light_direct(light, "baked")
    ub.define_probe_volume(stage, "/World/Probes/Global", "global", bounds_min=(0, 0, 0),
                           bounds_max=(xb1, H, z1), min_spacing=0.5, max_spacing=2.0)
    ub.define_bake_settings(stage, "/UberBakeSettings", quality="draft")
    stage.GetRootLayer().Save()


# --------------------------------------------------------------------------- furnace

def make_furnace(path):
    """A closed 2 m room where every surface has albedo 0.5 and emits radiance 1."""
    stage, world = _new_stage(path)
    mat = shapes.add_preview_material(stage, "/World/Looks/Furnace", (0.5, 0.5, 0.5),
                                      emissive=(1.0, 1.0, 1.0))
    shapes.add_box_mesh(stage, "/World/Room", (-1, 0, -1), (1, 2, 1), inward=True, material=mat)
    block = shapes.add_box_mesh(stage, "/World/Block", (-0.2, 0, -0.2), (0.2, 0.4, 0.2),
                                omit=("-y",), material=mat)
    ub.set_lightmap_settings(block.GetPrim(), receive="localGrid")
    ub.define_probe_volume(stage, "/World/Probes/BlockGrid", "local", targets=[block.GetPrim()],
                           bounds_min=(-0.3, 0.05, -0.3), bounds_max=(0.3, 0.5, 0.3), spacing=0.15)
    ub.define_probe_volume(stage, "/World/Probes/Global", "global", bounds_min=(-0.9, 0.1, -0.9),
                           bounds_max=(0.9, 1.9, 0.9), min_spacing=0.5, max_spacing=1.0)
    ub.define_bake_settings(stage, "/UberBakeSettings", quality="draft", max_bounces=16)
    stage.GetRootLayer().Save()


# --------------------------------------------------------------------------- level assets

def _asset_stage(path, name, kind="component"):
    stage, root = _new_stage(path, default_prim=name, kind=kind)
    return stage, root


def make_crate(path):
    stage, root = _asset_stage(path, "Crate")
    mat = shapes.add_preview_material(stage, "/Crate/Looks/Wood", (0.55, 0.42, 0.25))
    pts, counts, idx = shapes.box_faces(*levelgen.PROP_BOX)
    p2, c2, i2 = shapes.box_faces(*levelgen.PROP_LID)
    shapes.add_mesh(stage, "/Crate/Geom", list(pts) + list(p2), counts + c2,
                    idx + [i + len(pts) for i in i2], material=mat)
    stage.GetRootLayer().Save()


def make_barrel(path):
    stage, root = _asset_stage(path, "Barrel")
    mat = shapes.add_preview_material(stage, "/Barrel/Looks/Metal", (0.3, 0.35, 0.4))
    n, r, h = 8, 0.3, 0.9
    ring = [(round(r * math.cos(2 * math.pi * k / n), 6), round(r * math.sin(2 * math.pi * k / n), 6))
            for k in range(n)]
    polys = [[(x, h, z) for x, z in ring], [(x, 0.0, z) for x, z in ring]]
    for k in range(n):
        (xa, za), (xb, zb) = ring[k], ring[(k + 1) % n]
        polys.append([(xa, 0.0, za), (xb, 0.0, zb), (xb, h, zb), (xa, h, za)])
    _poly_mesh(stage, "/Barrel/Geom", _outward_polys(polys, (0, h / 2, 0)), material=mat)
    stage.GetRootLayer().Save()


def make_lamp(path):
    """A floor lamp with variantSet "style" (plain | fancy) and a SphereLight bulb."""
    stage, root = _asset_stage(path, "Lamp")
    pole = shapes.add_preview_material(stage, "/Lamp/Looks/Pole", (0.1, 0.1, 0.1))
    shapes.add_box_mesh(stage, "/Lamp/Pole", (-0.03, 0, -0.03), (0.03, 1.5, 0.03), material=pole)
    light = shapes.add_light(stage, "/Lamp/Bulb", "sphere", intensity=30.0, radius=0.06,
                             color=(1.0, 0.85, 0.6), translate=(0, 1.45, 0))
    ub.set_light_direct(light, "runtime")
    vset = root.GetVariantSets().AddVariantSet("style")
    for style in ("plain", "fancy"):
        vset.AddVariant(style)
        vset.SetVariantSelection(style)
        with vset.GetVariantEditContext():
            if style == "plain":
                m = shapes.add_preview_material(stage, "/Lamp/Looks/Shade", (0.8, 0.8, 0.75))
                shapes.add_box_mesh(stage, "/Lamp/Shade", (-0.2, 1.35, -0.2), (0.2, 1.6, 0.2),
                                    omit=("-y", "+y"), material=m)
            else:
                m = shapes.add_preview_material(stage, "/Lamp/Looks/Shade", (0.7, 0.2, 0.15))
                shapes.add_box_mesh(stage, "/Lamp/Shade", (-0.25, 1.3, -0.25), (0.25, 1.65, 0.25),
                                    omit=("-y", "+y"), material=m)
                shapes.add_box_mesh(stage, "/Lamp/Base", (-0.2, 0, -0.2), (0.2, 0.05, 0.2),
                                    material=pole)
    vset.SetVariantSelection("plain")
    stage.GetRootLayer().Save()


def make_furniture(path):
    """Table, two chairs and a shelf (loaded into the level through a payload)."""
    stage, root = _asset_stage(path, "Furniture", kind="group")
    wood = shapes.add_preview_material(stage, "/Furniture/Looks/Wood", (0.5, 0.33, 0.2))
    box = shapes.add_box_mesh
    box(stage, "/Furniture/Table", (-0.8, 0.7, -0.5), (0.8, 0.76, 0.5), material=wood)
    for i, x in enumerate((-1.2, 1.2)):
        box(stage, f"/Furniture/Chair_{i}", (x - 0.22, 0, -0.22), (x + 0.22, 0.45, 0.22),
            material=wood)
    box(stage, "/Furniture/Shelf", (-1.0, 0, 1.6), (1.0, 1.9, 1.95), material=wood)
    stage.GetRootLayer().Save()


# --------------------------------------------------------------------------- level

ROOM_NAMES = {(0, 0): "Hall", (0, 1): "Storage", (1, 0): "Lounge", (1, 1): "Workshop"}


def make_level(path):
    """Four rooms (2 x 2, from uberbake.levelgen's layout) with two doors, two archways,
    instanced crates, referenced barrels, variant lamps, a furniture payload,
    8 light sets and two probe volumes."""
    layout = levelgen.layout_level((2, 2), props_per_room=0, lights_per_room=0, light_sets=0,
                                   doors=[(0, 2), (0, 1)], archways=True)
    stage, world = _new_stage(path)
    looks = "/World/Looks"
    wall = shapes.add_preview_material(stage, f"{looks}/Wall", (0.7, 0.7, 0.7))
    floor = shapes.add_preview_material(stage, f"{looks}/Floor", (0.45, 0.38, 0.3))
    wood = shapes.add_preview_material(stage, f"{looks}/Door", (0.4, 0.26, 0.15))
    cloth = shapes.add_preview_material(stage, f"{looks}/Banner", (0.6, 0.1, 0.1))
    pipe = shapes.add_preview_material(stage, f"{looks}/Pipe", (0.3, 0.3, 0.3))
    rooms = {}
    for r, (ix, iz) in enumerate(layout.room_index.tolist()):
        rp = f"/World/Rooms/{ROOM_NAMES[(ix, iz)]}"
        rooms[(ix, iz)] = rp
        xf = UsdGeom.Xform.Define(stage, rp).GetPrim()
        shapes.set_transform(xf, translate=layout.room_lo[r])
        f = shapes.add_mesh(stage, f"{rp}/Floor", *layout.floor, material=floor)
        shapes.add_mesh(stage, f"{rp}/Walls", *layout.walls[r], material=wall)
        if (ix, iz) == (0, 0):
            ub.set_lightmap_settings(f.GetPrim(), texel_density_scale=2.0)
    # doors
    for d in range(layout.door_connection.size):
        a, b = layout.connections[layout.door_connection[d]].tolist()
        na = ROOM_NAMES[tuple(layout.room_index[a])]
        nb = ROOM_NAMES[tuple(layout.room_index[b])]
        dp = f"/World/Doors/{na}_{nb}"
        leaf = shapes.add_box_mesh(stage, f"{dp}/Leaf", layout.leaf_min, layout.leaf_max,
                                   material=wood)
        door = ub.define_door(stage, dp, [leaf.GetPrim()], layout.opening_min, layout.opening_max)
        shapes.set_transform(door, translate=layout.door_center[d],
                             rotate_xyz=(0, float(layout.door_rotate_y[d]), 0))
    sets = []

    def ceiling_lights(room, kind, n, **kw):
        rp = rooms[room]
        out = []
        for i in range(n):
            x = 1.5 + 3.0 * i if n > 1 else 3.0
            rot = (-90, 0, 0) if kind in ("rect", "disk") else None
            out.append(shapes.add_light(stage, f"{rp}/Lights/Ceiling_{i}", kind,
                                        translate=(x, 2.98 if rot else 2.7, 3.0),
                                        rotate_xyz=rot, **kw))
        return out

    # Hall (0,0): two ceiling panels, a fancy lamp, a banner that casts no shadow,
    # one crate, and a static night light in no set
    hall = rooms[(0, 0)]
    hl = ceiling_lights((0, 0), "rect", 2, intensity=6.0, width=0.8, height=0.8)
    sets.append(ub.define_light_set(stage, "/World/LightSets/Hall_Ceiling", hl))
    lamp = stage.DefinePrim(f"{hall}/Lamp")
    lamp.GetReferences().AddReference("./assets/lamp.usda")
    shapes.set_transform(lamp, translate=(0.6, 0, 0.6))
    lamp.GetVariantSets().GetVariantSet("style").SetVariantSelection("fancy")
    sets.append(ub.define_light_set(stage, "/World/LightSets/Hall_Lamp", [f"{hall}/Lamp/Bulb"],
                                    default_weight=(1.0, 0.8, 0.6)))
    banner = shapes.add_quad(stage, f"{hall}/Banner",
                             [(2.0, 1.0, 5.95), (4.0, 1.0, 5.95), (4.0, 2.6, 5.95), (2.0, 2.6, 5.95)][::-1],
                             material=cloth)
    ub.set_lightmap_settings(banner.GetPrim(), casts_shadows=False)
    night = shapes.add_light(stage, f"{hall}/Lights/NightLight", "sphere", intensity=5.0,
                             radius=0.05, translate=(5.5, 0.3, 5.5))
    ub.set_light_direct(night, "baked")

    # Storage (0,1): crates (instanced), two ceiling spheres, a red alarm light that starts off
    storage = rooms[(0, 1)]
    crate_pos = [(1.2, 1.2, 0), (2.4, 1.2, 30), (1.2, 2.4, 15), (4.8, 4.8, 45), (4.8, 1.2, 0)]
    for i, (x, z, ry) in enumerate(crate_pos):
        c = stage.DefinePrim(f"{storage}/Crates/Crate_{i}")
        c.GetReferences().AddReference("./assets/crate.usda")
        c.SetInstanceable(True)
        shapes.set_transform(c, translate=(x, 0, z), rotate_xyz=(0, ry, 0))
    c = stage.DefinePrim(f"{hall}/Crate")
    c.GetReferences().AddReference("./assets/crate.usda")
    c.SetInstanceable(True)
    shapes.set_transform(c, translate=(4.8, 0, 1.2))
    sl = ceiling_lights((0, 1), "sphere", 2, intensity=40.0, radius=0.1)
    sets.append(ub.define_light_set(stage, "/World/LightSets/Storage_Ceiling", sl))
    alarm = shapes.add_light(stage, f"{storage}/Lights/Alarm", "sphere", intensity=80.0,
                             radius=0.05, color=(1.0, 0.05, 0.02), translate=(3.0, 2.5, 5.9))
    ub.set_light_direct(alarm, "runtime")
    sets.append(ub.define_light_set(stage, "/World/LightSets/Storage_Alarm", [alarm],
                                    default_weight=0.0, receiver_threshold=0.005))

    # Lounge (1,0): furniture behind a payload, a disk light, a plain lamp
    lounge = rooms[(1, 0)]
    furn = stage.DefinePrim(f"{lounge}/Furniture")
    furn.GetPayloads().AddPayload("./assets/furniture.usda")
    shapes.set_transform(furn, translate=(3.0, 0, 2.5))
    ll = ceiling_lights((1, 0), "disk", 1, intensity=10.0, radius=0.4)
    sets.append(ub.define_light_set(stage, "/World/LightSets/Lounge_Ceiling", ll,
                                    max_dropped_energy=0.02))
    lamp2 = stage.DefinePrim(f"{lounge}/Lamp")
    lamp2.GetReferences().AddReference("./assets/lamp.usda")
    shapes.set_transform(lamp2, translate=(5.4, 0, 5.4))
    lamp2.GetVariantSets().GetVariantSet("style").SetVariantSelection("plain")
    sets.append(ub.define_light_set(stage, "/World/LightSets/Lounge_Lamp", [f"{lounge}/Lamp"]))

    # Workshop (1,1): barrel cluster on a local light grid, pipes that receive nothing,
    # ceiling lights found by a path expression, and a static (non-dynamic) tube light
    ws = rooms[(1, 1)]
    barrels = []
    for i, (x, z) in enumerate(((4.3, 4.3), (4.95, 4.3), (4.6, 4.9))):
        b = stage.DefinePrim(f"{ws}/Barrels/Barrel_{i}")
        b.GetReferences().AddReference("./assets/barrel.usda")
        shapes.set_transform(b, translate=(x, 0, z))
        ub.set_lightmap_settings(stage.GetPrimAtPath(f"{ws}/Barrels/Barrel_{i}/Geom"),
                                 receive="localGrid")
        barrels.append(b)
    probe = ub.define_probe_volume(stage, f"{ws}/Probes/BarrelGrid", "local", targets=barrels,
                                   bounds_min=(-1.0, 0.0, -1.0), bounds_max=(1.0, 1.2, 1.0),
                                   spacing=0.25)
    shapes.set_transform(probe, translate=(4.6, 0, 4.5))
    pipes = shapes.add_box_mesh(stage, f"{ws}/Pipes", (0.2, 2.6, 0.3), (5.8, 2.75, 0.45),
                                material=pipe)
    ub.set_lightmap_settings(pipes.GetPrim(), receive="none")
    wl = ceiling_lights((1, 1), "sphere", 2, intensity=40.0, radius=0.1, color=(0.8, 0.9, 1.0))
    del wl
    sets.append(ub.define_light_set(stage, "/World/LightSets/Workshop_Ceiling",
                                    expression=f"{ws}/Lights/Ceiling_*"))
    tube = shapes.add_light(stage, f"{ws}/Lights/Tube", "cylinder", intensity=20.0, radius=0.03,
                            length=1.2, translate=(1.0, 2.5, 3.0))
    sets.append(ub.define_light_set(stage, "/World/LightSets/Workshop_Tube", [tube], dynamic=False,
                                    default_weight=0.5))

    lo, hi = layout.bounds
    ub.define_probe_volume(stage, "/World/Probes/Global", "global", bounds_min=lo,
                           bounds_max=(float(hi[0]), layout.height, float(hi[2])),
                           min_spacing=0.5, max_spacing=3.0)
    ub.define_bake_settings(stage, "/UberBakeSettings", quality="draft", image_dir="lightmaps")
    stage.GetRootLayer().Save()


def make_scatter(path):
    """A 12 x 12 m yard under sun and sky with a pillar and a PointInstancer scattering rocks and
    crates (an instanceable reference to the level's crate asset), lit by a global probe volume."""
    import numpy as np

    stage, world = _new_stage(path)
    ground = shapes.add_preview_material(stage, "/World/Looks/Ground", (0.45, 0.42, 0.38))
    stone = shapes.add_preview_material(stage, "/World/Looks/Stone", (0.5, 0.5, 0.52))
    rock = shapes.add_preview_material(stage, "/World/Looks/Rock", (0.35, 0.3, 0.27))
    shapes.add_quad(stage, "/World/Ground", [(-6, 0, -6), (-6, 0, 6), (6, 0, 6), (6, 0, -6)], material=ground)
    shapes.add_box_mesh(stage, "/World/Pillar", (-0.4, 0, -0.4), (0.4, 3.0, 0.4), omit=("-y",), material=stone)
    shapes.add_light(stage, "/World/Sky/Sun", "distant", intensity=5.0, normalize=True, angle=0.53,
                     rotate_xyz=shapes.aim_rotation((-0.4, -1.0, -0.3)))
    shapes.add_light(stage, "/World/Sky/Dome", "dome", intensity=0.5, color=(0.6, 0.75, 1.0))
    pi = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    shapes.add_box_mesh(stage, "/World/Scatter/Protos/Rock", (-0.2, 0, -0.15), (0.2, 0.25, 0.15),
                        omit=("-y",), material=rock)
    crate = stage.DefinePrim("/World/Scatter/Protos/Crate")
    crate.GetReferences().AddReference("./level/assets/crate.usda")
    crate.SetInstanceable(True)
    pi.CreatePrototypesRel().SetTargets(["/World/Scatter/Protos/Rock", "/World/Scatter/Protos/Crate"])
    rng = np.random.default_rng(7)
    cells = [(x, z) for x in range(-5, 6, 2) for z in range(-5, 6, 2) if (x, z) not in ((-1, -1), (-1, 1), (1, -1), (1, 1))]
    pos = [(round(x + float(rng.uniform(-0.6, 0.6)), 4), 0.0, round(z + float(rng.uniform(-0.6, 0.6)), 4))
           for x, z in cells]
    yaw = rng.uniform(0, 2 * np.pi, len(pos))
    from pxr import Gf

    pi.CreatePositionsAttr([Gf.Vec3f(*p) for p in pos])
    pi.CreateOrientationsAttr([Gf.Quath(float(np.cos(a / 2)), 0.0, float(np.sin(a / 2)), 0.0) for a in yaw])
    sc = [round(float(v), 3) for v in rng.uniform(0.7, 1.3, len(pos))]
    pi.CreateScalesAttr([Gf.Vec3f(v, v, v) for v in sc])
    pi.CreateProtoIndicesAttr([int(i % 4 == 0) for i in range(len(pos))])      # every 4th a crate
    ub.define_probe_volume(stage, "/World/Probes/Global", "global", bounds_min=(-6, 0.05, -6),
                           bounds_max=(6, 3.5, 6), min_spacing=0.5, max_spacing=3.0)
    ub.define_bake_settings(stage, "/UberBakeSettings", quality="draft", image_dir="lightmaps")
    stage.GetRootLayer().Save()


def write_all(out_dir: str) -> list[str]:
    """Write every sample stage under ``out_dir``; returns the relative paths written."""
    j = os.path.join
    # assets first (the level's references are resolved as it is authored)
    make_crate(j(out_dir, "level/assets/crate.usda"))
    make_barrel(j(out_dir, "level/assets/barrel.usda"))
    make_lamp(j(out_dir, "level/assets/lamp.usda"))
    make_furniture(j(out_dir, "level/assets/furniture.usda"))
    make_level(j(out_dir, "level/level.usda"))
    make_cornell(j(out_dir, "cornell_box.usda"))
    make_two_rooms(j(out_dir, "two_rooms.usda"))
    make_furnace(j(out_dir, "furnace.usda"))
    make_scatter(j(out_dir, "scatter.usda"))
    return list(FILES)


def check(stages_dir: str) -> list[str]:
    """Regenerate into a temp dir; return the files that differ from ``stages_dir``."""
    with tempfile.TemporaryDirectory() as tmp:
        write_all(tmp)
        stale = []
        for rel in FILES:
            ours = os.path.join(stages_dir, rel)
            if not os.path.exists(ours) or not filecmp.cmp(ours, os.path.join(tmp, rel),
                                                           shallow=False):
                stale.append(rel)
        return stale


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="make_stages.py", description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=os.path.join(REPO, "stages"),
                    help="output folder (default: the repository's stages/)")
    ap.add_argument("--check", action="store_true",
                    help="regenerate into a temporary folder and compare with --out; exit 1 if stale")
    args = ap.parse_args(argv)
    if args.check:
        stale = check(args.out)
        for rel in stale:
            print(f"make_stages.py: stale: {rel} (run scripts/make_stages.py)", file=sys.stderr)
        return 1 if stale else 0
    for rel in write_all(args.out):
        print(os.path.join(args.out, rel))
    return 0


if __name__ == "__main__":
    sys.exit(main())
