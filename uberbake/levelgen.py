"""Synthetic game levels for benchmarks: a grid of rooms, doors, props and light sets.

The layout (this module) is pure numpy; writing it to USD is
:mod:`uberbake.usd_io.levelgen_write` (imported only when a level is written).

Layout, all in metres (metersPerUnit = 1, Y up):

* ``rooms = (nx, nz)`` rooms of ``room_size`` x ``room_size`` interior and
  ``height`` tall, separated by walls ``wall_thickness`` thick. Room (i, k) has its
  interior at x in [i p, i p + s], z in [k p, k p + s] with p = s + t.
* Each room is a "Floor" mesh (one quad facing up) and a "Walls" mesh (ceiling and
  the four inward-facing walls, with a doorway hole where it connects to a
  neighbour, plus the doorway's jambs and lintel in the room on the -x/-z side).
  The level is closed: no sky, no light leaks except through doorways.
* Interior connections (neighbours along x or z) carry a door (an UberDoor with a
  leaf mesh in the middle of the wall and an opening box spanning the wall), an
  open archway (``archways=True``) or a solid wall.
* ``props_per_room`` props per room, instanceable references to one prop asset,
  on distinct cells of a floor grid that keeps doorways clear.
* ``lights_per_room`` sphere lights per room below the ceiling, partitioned into
  ``light_sets`` contiguous, dynamic light sets (default: one set per room).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LevelLayout", "layout_level", "generate_level", "main", "PROP_BOX", "PROP_LID"]

# The shared prop: a crate (body + lid), local space, standing on y = 0.
PROP_BOX = ((-0.4, 0.0, -0.4), (0.4, 0.8, 0.4))
PROP_LID = ((-0.43, 0.8, -0.43), (0.43, 0.86, 0.43))

_DEFAULT_TEXELS_PER_METRE = 8.0  # the 'medium' preset (uberbake.settings.PRESETS)


@dataclass(frozen=True)
class LevelLayout:
    """A level as plain arrays; every position in world space (metres).

    room_index : (R, 2) int32 (ix, iz) per room; room_lo / room_hi : (R, 3) float64
        interior bounds.
    floor / walls : per room, (points (v, 3) float64 in room-local space (origin at
        room_lo), face_counts (f,) int32, face_indices (sum,) int32).
    connections : (C, 2) int32 room pairs (a < b) that are neighbours;
        connection_axis : (C,) '<U1' 'x' or 'z' (the axis the wall is normal to);
        connection_kind : (C,) '<U4' 'door' | 'arch' | 'wall'.
    door_connection : (D,) int32 index into connections of each door;
        door_center : (D, 3) float64 (floor level, wall middle); door_rotate_y :
        (D,) float64 degrees (0 for x walls, 90 for z walls). Door-local opening
        box: opening_min / opening_max (3,); leaf box: leaf_min / leaf_max (3,).
    prop_room : (P,) int32; prop_position : (P, 3) float64; prop_rotate_y : (P,) float64.
    light_room : (L,) int32; light_position : (L, 3) float64; light_color : (L, 3) float64;
        light_set : (L,) int32 set index (-1 = static, in no set).
    n_light_sets : int.
    """

    rooms: tuple
    room_size: float
    height: float
    wall_thickness: float
    door_width: float
    door_height: float
    room_index: np.ndarray
    room_lo: np.ndarray
    room_hi: np.ndarray
    floor: tuple
    walls: tuple
    connections: np.ndarray
    connection_axis: np.ndarray
    connection_kind: np.ndarray
    door_connection: np.ndarray
    door_center: np.ndarray
    door_rotate_y: np.ndarray
    opening_min: np.ndarray
    opening_max: np.ndarray
    leaf_min: np.ndarray
    leaf_max: np.ndarray
    prop_room: np.ndarray
    prop_position: np.ndarray
    prop_rotate_y: np.ndarray
    light_room: np.ndarray
    light_position: np.ndarray
    light_color: np.ndarray
    light_set: np.ndarray
    n_light_sets: int
    light_radius: float = 0.1
    light_intensity: float = 100.0
    texel_density_scale: float = 1.0
    seed: int = 0
    local_grid_spacing: float | None = None
    glg_min_spacing: float = 0.5
    glg_max_spacing: float = 4.0
    extra: dict = field(default_factory=dict)

    @property
    def n_rooms(self) -> int:
        return int(self.room_index.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = self.room_lo.min(axis=0) - np.array([self.wall_thickness, 0.0, self.wall_thickness])
        hi = self.room_hi.max(axis=0) + np.array([self.wall_thickness, 0.0, self.wall_thickness])
        return lo, hi


# --------------------------------------------------------------------------- geometry

def _quad(p0, du, dv):
    """Corners (4, 3) of the parallelogram p0, p0+du, p0+du+dv, p0+dv (normal du x dv)."""
    p0, du, dv = (np.asarray(a, dtype=np.float64) for a in (p0, du, dv))
    return np.stack([p0, p0 + du, p0 + du + dv, p0 + dv])


def _wall_quads(side: str, s: float, h: float, opening: tuple | None) -> list:
    """Inward-facing quads of one wall of a room with interior [0,s]^2 x [0,h].

    opening : (u0, u1, top) of a doorway along the wall's u axis, or None.
    """
    # origin, u axis and v (= up) axis chosen so that u x v points into the room
    frames = {
        "-x": (np.array([0.0, 0, s]), np.array([0.0, 0, -1])),   # at x=0, normal +x
        "+x": (np.array([s, 0.0, 0]), np.array([0.0, 0, 1])),    # at x=s, normal -x
        "-z": (np.array([0.0, 0, 0]), np.array([1.0, 0, 0])),    # at z=0, normal +z
        "+z": (np.array([s, 0.0, s]), np.array([-1.0, 0, 0])),   # at z=s, normal -z
    }
    origin, u = frames[side]
    up = np.array([0.0, 1.0, 0.0])
    if opening is None:
        spans = [(0.0, s, 0.0, h)]
    else:
        u0, u1, top = opening
        spans = [(0.0, u0, 0.0, h), (u1, s, 0.0, h), (u0, u1, top, h)]
    return [_quad(origin + a * u + y0 * up, (b - a) * u, (y1 - y0) * up)
            for a, b, y0, y1 in spans if b > a and y1 > y0]


def _jamb_quads(side: str, s: float, t: float, opening: tuple) -> list:
    """Faces lining a doorway through the wall on ``side`` (+x or +z) of a room:
    the two side jambs and the lintel, facing into the opening."""
    u0, u1, top = opening
    up = np.array([0.0, top, 0.0])
    if side == "+x":     # wall spans x in [s, s+t]; u is z
        thick = np.array([t, 0.0, 0.0])
        return [
            _quad((s, 0, u0), thick, up),                              # at z=u0, normal +z
            _quad((s, 0, u1), up, thick),                              # at z=u1, normal -z
            _quad((s, top, u0), thick, (0, 0, u1 - u0)),               # lintel, normal -y
        ]
    thick = np.array([0.0, 0.0, t])  # '+z': wall spans z in [s, s+t]; u is x
    return [
        _quad((u0, 0, s), up, thick),                                  # at x=u0, normal +x
        _quad((u1, 0, s), thick, up),                                  # at x=u1, normal -x
        _quad((u0, top, s), (u1 - u0, 0, 0), thick),                   # lintel, normal -y
    ]


def _pack(quads: list) -> tuple:
    if not quads:
        return (np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros(0, np.int32))
    pts = np.concatenate(quads).astype(np.float64)
    counts = np.full(len(quads), 4, dtype=np.int32)
    idx = np.arange(4 * len(quads), dtype=np.int32)
    return pts, counts, idx


def _quad_areas(points: np.ndarray) -> float:
    """Total area of consecutive 4-corner planar quads in ``points`` (4q, 3)."""
    if points.shape[0] == 0:
        return 0.0
    q = points.reshape(-1, 4, 3)
    a = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    b = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 0])
    return float(0.5 * (np.linalg.norm(a, axis=1) + np.linalg.norm(b, axis=1)).sum())


def box_area(lo, hi) -> float:
    d = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    return float(2.0 * (d[0] * d[1] + d[1] * d[2] + d[0] * d[2]))


# --------------------------------------------------------------------------- layout

def _parse_rooms(rooms) -> tuple[int, int]:
    if isinstance(rooms, str):
        parts = rooms.lower().split("x")
        if len(parts) != 2:
            raise ValueError(f"rooms must look like NXxNZ (e.g. 4x4), got {rooms!r}")
        rooms = tuple(int(p) for p in parts)
    if isinstance(rooms, (int, np.integer)):
        rooms = (int(rooms), int(rooms))
    nx, nz = (int(r) for r in rooms)
    if nx < 1 or nz < 1:
        raise ValueError(f"rooms must be >= 1 on each axis, got {rooms!r}")
    return nx, nz


def layout_level(rooms=(4, 4), *, props_per_room: int = 4, lights_per_room: int = 2,
                 light_sets: int | None = None, doors=None, archways: bool = False,
                 seed: int = 0, texel_density_scale: float = 1.0, room_size: float = 6.0,
                 height: float = 3.0, wall_thickness: float = 0.2, door_width: float = 1.0,
                 door_height: float = 2.1, local_grid_spacing: float | None = None,
                 glg_min_spacing: float = 0.5, glg_max_spacing: float = 4.0) -> LevelLayout:
    """Compute a level layout (no USD). See :func:`generate_level` for the arguments."""
    nx, nz = _parse_rooms(rooms)
    s, h, t = float(room_size), float(height), float(wall_thickness)
    if not (s > 2 * door_width and h > door_height > 0 and t > 0):
        raise ValueError("room_size must exceed 2*door_width, height door_height, thickness 0")
    if props_per_room < 0 or lights_per_room < 0:
        raise ValueError("props_per_room and lights_per_room must be >= 0")
    if not (texel_density_scale > 0 and math.isfinite(texel_density_scale)):
        raise ValueError(f"texel_density_scale must be > 0, got {texel_density_scale}")
    if local_grid_spacing is not None and not (math.isfinite(local_grid_spacing) and local_grid_spacing > 0):
        raise ValueError(f"local_grid_spacing must be > 0, got {local_grid_spacing}")
    if not (math.isfinite(glg_min_spacing) and glg_min_spacing > 0
            and math.isfinite(glg_max_spacing) and glg_max_spacing >= glg_min_spacing):
        raise ValueError(f"need 0 < glg_min_spacing <= glg_max_spacing, got {glg_min_spacing}, {glg_max_spacing}")
    rng = np.random.default_rng(seed)
    pitch = s + t
    ix, iz = np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij")
    room_index = np.stack([ix.ravel(), iz.ravel()], axis=1).astype(np.int32)   # room r = ix*nz+iz
    n_rooms = nx * nz
    room_lo = np.zeros((n_rooms, 3))
    room_lo[:, 0] = room_index[:, 0] * pitch
    room_lo[:, 2] = room_index[:, 1] * pitch
    room_hi = room_lo + np.array([s, h, s])

    # connections: +x neighbours then +z neighbours
    rid = np.arange(n_rooms).reshape(nx, nz)
    cx = np.stack([rid[:-1, :].ravel(), rid[1:, :].ravel()], axis=1)
    cz = np.stack([rid[:, :-1].ravel(), rid[:, 1:].ravel()], axis=1)
    connections = np.concatenate([cx, cz]).astype(np.int32).reshape(-1, 2)
    axis = np.array(["x"] * len(cx) + ["z"] * len(cz), dtype="<U1")
    n_conn = len(connections)
    if doors is None:
        is_door = np.ones(n_conn, dtype=bool)
    elif isinstance(doors, (int, np.integer)):
        if not 0 <= doors <= n_conn:
            raise ValueError(f"doors must be in [0, {n_conn}] for {nx}x{nz} rooms, got {doors}")
        is_door = np.zeros(n_conn, dtype=bool)
        is_door[np.sort(rng.permutation(n_conn)[:int(doors)])] = True
    else:
        lookup = {tuple(c): i for i, c in enumerate(connections.tolist())}
        is_door = np.zeros(n_conn, dtype=bool)
        for pair in doors:
            key = tuple(sorted(int(p) for p in pair))
            if key not in lookup:
                raise ValueError(f"doors: rooms {pair} are not neighbours")
            is_door[lookup[key]] = True
    kind = np.where(is_door, "door", "arch" if archways else "wall").astype("<U4")

    u0, u1 = 0.5 * (s - door_width), 0.5 * (s + door_width)
    opening = (u0, u1, door_height)
    open_sides = [set() for _ in range(n_rooms)]
    for (a, b), ax, k in zip(connections.tolist(), axis.tolist(), kind.tolist()):
        if k == "wall":
            continue
        open_sides[a].add("+" + ax)
        open_sides[b].add("-" + ax)

    # shell templates by set of open sides (16 kinds at most)
    floor = _pack([_quad((0, 0, s), (s, 0, 0), (0, 0, -s))])   # normal +y
    templates: dict = {}
    walls = []
    for r in range(n_rooms):
        key = frozenset(open_sides[r])
        if key not in templates:
            quads = [_quad((0, h, 0), (s, 0, 0), (0, 0, s))]   # ceiling, normal -y
            for side in ("-x", "+x", "-z", "+z"):
                quads += _wall_quads(side, s, h, opening if side in key else None)
            for side in ("+x", "+z"):
                if side in key:
                    quads += _jamb_quads(side, s, t, opening)
            templates[key] = _pack(quads)
        walls.append(templates[key])

    # doors: centred in the wall, door-local x across the wall, y up, z along it
    door_conn = np.flatnonzero(kind == "door").astype(np.int32)
    a_rooms = connections[door_conn, 0]
    centers = room_lo[a_rooms].copy()
    on_x = axis[door_conn] == "x"
    centers[on_x, 0] += s + 0.5 * t
    centers[on_x, 2] += 0.5 * s
    centers[~on_x, 0] += 0.5 * s
    centers[~on_x, 2] += s + 0.5 * t
    rot = np.where(on_x, 0.0, 90.0)
    opening_min = np.array([-0.5 * t, 0.0, -0.5 * door_width])
    opening_max = np.array([0.5 * t, door_height, 0.5 * door_width])
    leaf_min = np.array([-0.03, 0.0, -0.5 * door_width + 0.01])
    leaf_max = np.array([0.03, door_height - 0.01, 0.5 * door_width - 0.01])

    # props on a floor grid of ~1.2 m cells, keeping the doorway cells clear
    cells = max(int(s // 1.2), 1)
    cs = s / cells
    cu, cv = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    cu, cv = cu.ravel(), cv.ravel()
    mid = cells // 2
    edge = (cu == 0) | (cu == cells - 1) | (cv == 0) | (cv == cells - 1)
    door_cell = edge & ((cu == mid) | (cv == mid))
    free = np.flatnonzero(~door_cell)
    if props_per_room > len(free):
        raise ValueError(f"props_per_room must be <= {len(free)} for room_size {s}")
    picks = np.stack([rng.permutation(free)[:props_per_room] for _ in range(n_rooms)]) \
        if props_per_room else np.zeros((n_rooms, 0), dtype=np.int64)
    prop_room = np.repeat(np.arange(n_rooms, dtype=np.int32), props_per_room)
    flat = picks.ravel()
    prop_pos = room_lo[prop_room] + np.stack(
        [(cu[flat] + 0.5) * cs, np.zeros(flat.size), (cv[flat] + 0.5) * cs], axis=1)
    prop_rot = np.round(rng.uniform(0.0, 360.0, size=flat.size))

    # lights on a ring below the ceiling
    n_lights = n_rooms * lights_per_room
    light_room = np.repeat(np.arange(n_rooms, dtype=np.int32), lights_per_room)
    j = np.tile(np.arange(lights_per_room), n_rooms)
    ang = 2.0 * np.pi * (j + 0.5) / max(lights_per_room, 1)
    ring = 0.25 * s if lights_per_room > 1 else 0.0
    light_pos = room_lo[light_room] + np.stack(
        [0.5 * s + ring * np.cos(ang), np.full(n_lights, h - 0.3), 0.5 * s + ring * np.sin(ang)],
        axis=1)
    warm = rng.uniform(0.0, 1.0, size=n_lights)
    light_color = np.round(np.stack([np.ones(n_lights), 0.8 + 0.15 * warm, 0.6 + 0.35 * warm],
                                    axis=1), 4)
    n_sets = n_rooms if light_sets is None else int(light_sets)
    if n_lights == 0:
        n_sets = 0 if light_sets is None else n_sets
    if not 0 <= n_sets <= n_lights:
        raise ValueError(f"light_sets must be in [0, {n_lights}] (the number of lights), got {n_sets}")
    light_set = (np.arange(n_lights) * n_sets // max(n_lights, 1)).astype(np.int32) if n_sets \
        else np.full(n_lights, -1, dtype=np.int32)

    return LevelLayout(
        rooms=(nx, nz), room_size=s, height=h, wall_thickness=t, door_width=float(door_width),
        door_height=float(door_height), room_index=room_index, room_lo=room_lo, room_hi=room_hi,
        floor=floor, walls=tuple(walls), connections=connections, connection_axis=axis,
        connection_kind=kind, door_connection=door_conn, door_center=centers,
        door_rotate_y=rot, opening_min=opening_min, opening_max=opening_max,
        leaf_min=leaf_min, leaf_max=leaf_max, prop_room=prop_room, prop_position=prop_pos,
        prop_rotate_y=prop_rot, light_room=light_room, light_position=light_pos,
        light_color=light_color, light_set=light_set, n_light_sets=n_sets,
        texel_density_scale=float(texel_density_scale), seed=int(seed),
        local_grid_spacing=None if local_grid_spacing is None else float(local_grid_spacing),
        glg_min_spacing=float(glg_min_spacing), glg_max_spacing=float(glg_max_spacing))


def summarize(layout: LevelLayout) -> dict:
    """Counts and the estimated lightmap size of a layout (no USD needed)."""
    n_rooms = layout.n_rooms
    n_doors = int(layout.door_connection.size)
    n_props = int(layout.prop_room.size)
    wall_quads = sum(int(w[1].size) for w in layout.walls)
    prop_tris = 24
    triangles = 2 * (n_rooms + wall_quads) + 12 * n_doors + prop_tris * n_props
    prop_area = n_props * (box_area(*PROP_BOX) + box_area(*PROP_LID))
    local = layout.local_grid_spacing is not None
    area = (n_rooms * layout.room_size ** 2 + sum(_quad_areas(w[0]) for w in layout.walls)
            + n_doors * box_area(layout.leaf_min, layout.leaf_max)
            + (0.0 if local else prop_area))
    tds = layout.texel_density_scale
    grids = int(np.count_nonzero(np.bincount(layout.prop_room, minlength=n_rooms))) if local else 0
    return {
        "rooms": n_rooms,
        "meshes": 2 * n_rooms + n_doors + n_props,   # mesh placements (instances expanded)
        "mesh_prims": 2 * n_rooms + n_doors + 1,     # authored Mesh prims (1 in the prop asset)
        "prop_instances": n_props,
        "prototypes": 1 if n_props else 0,
        "triangles": int(triangles),
        "lights": int(layout.light_room.size),
        "light_sets": int(layout.n_light_sets),
        "doors": n_doors,
        "archways": int((layout.connection_kind == "arch").sum()),
        "lightmap_area": round(float(area), 4),
        "estimated_texels": int(round(area * (_DEFAULT_TEXELS_PER_METRE * tds) ** 2)),
        "local_grids": grids,
    }


def generate_level(path, *, rooms=(4, 4), props_per_room: int = 4, lights_per_room: int = 2,
                   light_sets: int | None = None, doors=None, archways: bool = False,
                   seed: int = 0, texel_density_scale: float = 1.0,
                   prop_asset: str | None = None, local_grid_spacing: float | None = None,
                   glg_min_spacing: float = 0.5, glg_max_spacing: float = 4.0) -> dict:
    """Write a synthetic level to ``path`` (.usda or .usdc) and return its summary.

    rooms : (nx, nz), an int (square) or "NXxNZ".
    props_per_room : props per room (instanceable references to one prop asset).
    lights_per_room : sphere lights per room.
    light_sets : number of dynamic light sets the lights are split into (contiguous
        in room order); None = one per room; 0 = all lights static.
    doors : None = a door on every interior connection; an int n = n connections
        chosen by ``seed``; or a sequence of (room_a, room_b) neighbour pairs (room
        index = ix * nz + iz). Other connections are solid walls, or open archways
        with ``archways=True``.
    seed : seeds prop placement, rotations, light colours and the door choice.
    texel_density_scale : authored as uberbake:texelDensityScale on every mesh (when != 1).
    prop_asset : file name of the prop asset written beside ``path``
        (default ``<stem>_prop<ext>``).
    local_grid_spacing : None (default) = props are lightmapped. A spacing (m) = the
        prop asset's mesh gets ``uberbake:receive = localGrid`` and every room with
        props gets a local ``UberProbeVolume`` (``Rooms/Room_i_k/LocalGrid``)
        targeting its ``Props`` at that spacing (a sparse grid near the props only).
    glg_min_spacing / glg_max_spacing : the global volume's ``minSpacing`` /
        ``maxSpacing`` (m).

    Returns a dict: rooms, meshes (placements), mesh_prims, prop_instances,
    prototypes, triangles, lights, light_sets, doors, archways, lightmap_area (m^2 of
    lightmapped surface, instances expanded), estimated_texels (lightmap_area x
    (8 texels/m x texel_density_scale)^2, the 'medium' preset), local_grids
    (local probe volumes; `uberbake inspect STAGE plan` estimates their probes), path,
    prop_asset, write_seconds.
    """
    layout = layout_level(rooms, props_per_room=props_per_room, lights_per_room=lights_per_room,
                          light_sets=light_sets, doors=doors, archways=archways, seed=seed,
                          texel_density_scale=texel_density_scale,
                          local_grid_spacing=local_grid_spacing, glg_min_spacing=glg_min_spacing,
                          glg_max_spacing=glg_max_spacing)
    from uberbake.usd_io.levelgen_write import write_level

    info = write_level(layout, path, prop_asset=prop_asset)
    summary = summarize(layout)
    summary.update(info)
    return summary


def main(argv=None) -> int:
    """``python -m uberbake.levelgen OUT [options]``: write a synthetic level, print its summary."""
    ap = argparse.ArgumentParser(
        prog="python -m uberbake.levelgen",
        description="Write a synthetic grid-of-rooms level (with doors, props and light sets) "
                    "and print a JSON summary on stdout.")
    ap.add_argument("out", help="output layer (.usda or .usdc); the prop asset is written beside it")
    ap.add_argument("-r", "--rooms", default="4x4", help="room grid NXxNZ (default 4x4)")
    ap.add_argument("-p", "--props-per-room", type=int, default=4, help="props per room (default 4)")
    ap.add_argument("-l", "--lights-per-room", type=int, default=2,
                    help="sphere lights per room (default 2)")
    ap.add_argument("-s", "--light-sets", type=int, default=None,
                    help="number of light sets (default: one per room; 0 = all static)")
    ap.add_argument("-d", "--doors", type=int, default=None,
                    help="number of doors (default: one on every interior connection)")
    ap.add_argument("--archways", action="store_true",
                    help="open archways on connections without a door (default: solid walls)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--texel-density-scale", type=float, default=1.0,
                    help="uberbake:texelDensityScale authored on every mesh (default 1)")
    ap.add_argument("--local-grids", type=float, default=None, metavar="SPACING",
                    help="props get uberbake:receive = localGrid and one local probe volume per room "
                         "at this spacing in metres (default: props are lightmapped)")
    ap.add_argument("--glg-min-spacing", type=float, default=0.5,
                    help="global probe volume minSpacing in metres (default 0.5)")
    ap.add_argument("--glg-max-spacing", type=float, default=4.0,
                    help="global probe volume maxSpacing in metres (default 4)")
    args = ap.parse_args(argv)
    try:
        summary = generate_level(
            args.out, rooms=args.rooms, props_per_room=args.props_per_room,
            lights_per_room=args.lights_per_room, light_sets=args.light_sets, doors=args.doors,
            archways=args.archways, seed=args.seed, texel_density_scale=args.texel_density_scale,
            local_grid_spacing=args.local_grids, glg_min_spacing=args.glg_min_spacing,
            glg_max_spacing=args.glg_max_spacing)
    except ValueError as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 1
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
