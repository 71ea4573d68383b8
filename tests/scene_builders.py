"""Hand-built BakeScenes for tests (no USD involved).

Usage::

    from scene_builders import quad, box, make_mesh, scene_from_meshes, translate, scale
    floor = make_mesh("/World/Floor", *quad(4.0, 4.0))
    crate = make_mesh("/World/Crate", *box((0, 0, 0), (1, 1, 1)),
                      instances=[translate(0, 0, 0), translate(2, 0, 0) @ scale(2)])
    scene = scene_from_meshes([floor, crate], materials=[grey])

Conventions follow ``uberbake.scene``: row-vector transforms (p_world = [p, 1] @ M),
counter-clockwise triangles are front faces, the flat arrays list every triangle once
per instance with corners in the same order as ``MeshData.triangles``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from uberbake.scene import BakeScene, Door, Material, MeshData, StageSettings


# -- transforms (row-vector, 4x4 float64) ------------------------------------------------
def translate(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[3, :3] = (x, y, z)
    return m


def scale(sx: float, sy: float | None = None, sz: float | None = None) -> np.ndarray:
    sy = sx if sy is None else sy
    sz = sx if sz is None else sz
    return np.diag([sx, sy, sz, 1.0])


def rotate_z(degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    m = np.eye(4)
    m[0, :2] = (c, s)      # row-vector: x axis maps to (c, s)
    m[1, :2] = (-s, c)
    return m


# -- shapes: (points (v,3) float64, triangles (t,3) int32) -------------------------------
def quad(width: float = 1.0, height: float = 1.0, z: float = 0.0, *, centred: bool = True):
    """A quad in the XY plane at ``z``, facing +Z (two triangles)."""
    x0, y0 = (-width / 2, -height / 2) if centred else (0.0, 0.0)
    p = np.array([[x0, y0, z], [x0 + width, y0, z], [x0 + width, y0 + height, z],
                  [x0, y0 + height, z]], np.float64)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return p, t


def grid(n: int = 10, width: float = 1.0, height: float | None = None, z: float = 0.0):
    """An n x n quad grid (2 n^2 triangles) in the XY plane centred at the origin, facing +Z."""
    height = width if height is None else height
    xs = np.linspace(-width / 2, width / 2, n + 1)
    ys = np.linspace(-height / 2, height / 2, n + 1)
    gx, gy = np.meshgrid(xs, ys)
    p = np.stack([gx, gy, np.full_like(gx, z)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    a = (j * (n + 1) + i).ravel()
    t = np.concatenate([np.stack([a, a + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + n + 1], 1)])
    return p, t.astype(np.int32)


def box(lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0), *, bottom: bool = True):
    """An axis-aligned box with outward-facing triangles (24 vertices, 12 or 10 triangles)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    faces = []   # (corner0, u axis, v axis) per face; u x v = outward normal
    for axis in range(3):
        for side in (0, 1):
            if axis == 2 and side == 0 and not bottom:
                continue
            u, v = (axis + 1) % 3, (axis + 2) % 3
            if side == 0:
                u, v = v, u
            c = lo.copy()
            c[axis] = hi[axis] if side else lo[axis]
            faces.append((c, u, v))
    pts, tris = [], []
    for c, u, v in faces:
        du = np.zeros(3); du[u] = hi[u] - lo[u]
        dv = np.zeros(3); dv[v] = hi[v] - lo[v]
        b = len(pts)
        pts += [c, c + du, c + du + dv, c + dv]
        tris += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
    return np.array(pts, np.float64), np.array(tris, np.int32)


def flat_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t, 3, 3) float32 per-corner face normals."""
    c = points[triangles]
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return np.repeat(n[:, None, :], 3, axis=1).astype(np.float32)


def make_mesh(path: str, points, triangles, *, instances=None, uv_sets=None, normals=None,
              material: int | np.ndarray = -1, receive: str = "lightmap",
              texel_density_scale: float = 1.0, lightmap_uv: str = "uberLightmapST",
              prototype: str | None = None, casts_shadows: bool = True) -> MeshData:
    """A MeshData; ``instances`` is a list of (4,4) row-vector world_from_object (default identity)."""
    points = np.asarray(points, np.float64)
    triangles = np.asarray(triangles, np.int32)
    t = triangles.shape[0]
    inst = np.eye(4)[None] if instances is None else np.asarray(instances, np.float64).reshape(-1, 4, 4)
    mat = np.broadcast_to(np.asarray(material, np.int32), (t,)).copy()
    return MeshData(
        path=path, points=points, triangles=triangles,
        face_of_triangle=np.arange(t, dtype=np.int32),
        normals=flat_normals(points, triangles) if normals is None else np.asarray(normals, np.float32),
        uv_sets=dict(uv_sets or {}), material=mat, instances=inst,
        instance_paths=tuple(f"{path}_inst{i}" if inst.shape[0] > 1 else "" for i in range(inst.shape[0])),
        prototype=prototype, receive=receive, texel_density_scale=float(texel_density_scale),
        lightmap_uv=lightmap_uv, casts_shadows=casts_shadows)


def material(path: str = "/Looks/M", diffuse=(0.5, 0.5, 0.5), emissive=(0.0, 0.0, 0.0)) -> Material:
    return Material(path=path, diffuse=np.asarray(diffuse, np.float32),
                    emissive=np.asarray(emissive, np.float32))


def scene_from_meshes(meshes, *, materials=(), lights=(), meters_per_unit: float = 1.0,
                      up_axis: str = "Z", stage_path: str = "<test>") -> BakeScene:
    """A BakeScene whose flat arrays expand every mesh instance (mesh order, then instance order)."""
    verts, tmesh, tlocal, tinst, tmat = [], [], [], [], []
    for mi, m in enumerate(meshes):
        corners = m.points[m.triangles]                       # (t,3,3)
        for ii, M in enumerate(m.instances):
            w = corners @ M[:3, :3] + M[3, :3]
            verts.append(w)
            t = m.triangles.shape[0]
            tmesh.append(np.full(t, mi, np.int32))
            tlocal.append(np.arange(t, dtype=np.int32))
            tinst.append(np.full(t, ii, np.int32))
            tmat.append(m.material.astype(np.int32))
    if verts:
        tv = np.concatenate(verts)
        flat = tv.reshape(-1, 3)
        bmin, bmax = flat.min(0), flat.max(0)
    else:
        tv = np.zeros((0, 3, 3))
        bmin = bmax = np.zeros(3)
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int32)  # noqa: E731
    return BakeScene(
        stage_path=stage_path, layer_identifiers=(), meters_per_unit=meters_per_unit,
        up_axis=up_axis, time_code=0.0, meshes=tuple(meshes), materials=tuple(materials),
        lights=tuple(lights), light_sets=(), doors=(), probe_volumes=(), settings=StageSettings(),
        tri_vertices=tv, tri_mesh=cat(tmesh), tri_local=cat(tlocal), tri_instance=cat(tinst),
        tri_material=cat(tmat), bounds_min=bmin, bounds_max=bmax)


# -- two rooms joined by a door (tests/test_doors.py, tests/test_probe_sets.py) ------------------
DOOR_LO = np.array([2.0, 0.6, 0.4])
DOOR_HI = np.array([2.1, 1.4, 1.6])


def _quads(corners_list):
    """Quads (4 corners each, counter-clockwise seen from the front) -> points, triangles."""
    pts, tris = [], []
    for c in corners_list:
        b = len(pts)
        pts += list(c)
        tris += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
    return np.array(pts, np.float64), np.array(tris, np.int32)


def door_room(x0, x1, skip_wall):
    """Inward-facing box room x in [x0, x1], y, z in [0, 2], minus the wall at x = skip_wall."""
    y0, y1, z0, z1 = 0.0, 2.0, 0.0, 2.0
    q = [
        [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)],       # floor, +z
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],       # ceiling, -z
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],       # y = 0, +y
        [(x0, y1, z0), (x0, y1, z1), (x1, y1, z1), (x1, y1, z0)],       # y = 2, -y
    ]
    if skip_wall != x0:
        q.append([(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)])   # x = x0, +x
    if skip_wall != x1:
        q.append([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)])   # x = x1, -x
    return _quads([c[::-1] for c in q])     # the corners above wind outward: reverse them


def _wall_with_hole(x, facing):
    """The plane x with the doorway cut out, facing +x or -x (4 quads)."""
    (y0, z0), (y1, z1) = (0.0, 0.0), (2.0, 2.0)
    a, b = DOOR_LO[1:], DOOR_HI[1:]
    rects = [(y0, z0, y1, a[1]), (y0, b[1], y1, z1), (y0, a[1], a[0], b[1]), (b[0], a[1], y1, b[1])]
    q = []
    for ya, za, yb, zb in rects:
        c = [(x, ya, za), (x, yb, za), (x, yb, zb), (x, ya, zb)]     # faces +x
        q.append(c if facing > 0 else c[::-1])
    return _quads(q)


def _jambs():
    x0, x1 = DOOR_LO[0], DOOR_HI[0]
    (ya, za), (yb, zb) = DOOR_LO[1:], DOOR_HI[1:]
    q = [
        [(x0, ya, za), (x1, ya, za), (x1, yb, za), (x0, yb, za)],       # bottom, +z
        [(x0, ya, zb), (x0, yb, zb), (x1, yb, zb), (x1, ya, zb)],       # top, -z
        [(x0, ya, za), (x0, ya, zb), (x1, ya, zb), (x1, ya, za)],       # side y = ya, +y
        [(x0, yb, za), (x1, yb, za), (x1, yb, zb), (x0, yb, zb)],       # side y = yb, -y
    ]
    return _quads(q)


def _leaf_box():
    lo, hi = DOOR_LO, DOOR_HI
    q = []
    for axis in range(3):
        for side in (0, 1):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            if side == 0:
                u, v = v, u
            c = lo.copy()
            c[axis] = hi[axis] if side else lo[axis]
            du = np.zeros(3); du[u] = hi[u] - lo[u]
            dv = np.zeros(3); dv[v] = hi[v] - lo[v]
            q.append([c, c + du, c + du + dv, c + dv])
    return _quads(q)


def two_door_rooms(*, open_door=False, pillar=False, emission=1.0, light_in_a=False, extra_meshes=(), extra_lights=()):
    """Two closed box rooms joined by a plugged doorway (tests/test_doors.py's docstring has
    the closed form). ``open_door``: the leaf casts no shadow.
    ``extra_meshes`` / ``extra_lights`` are appended (after the leaf and the bulb)."""
    grey = material("/Looks/Grey", diffuse=(0.5, 0.5, 0.5))
    glow = material("/Looks/Glow", diffuse=(0.0, 0.0, 0.0), emissive=(emission, 0.8 * emission, 0.6 * emission))
    black = material("/Looks/Black", diffuse=(0.0, 0.0, 0.0))
    meshes = [
        make_mesh("/A/Room", *door_room(0.0, 2.0, 2.0), material=0),
        make_mesh("/A/Wall", *_wall_with_hole(2.0, -1), material=0),
        make_mesh("/B/Room", *door_room(2.1, 4.1, 2.1), material=1),
        make_mesh("/B/Wall", *_wall_with_hole(2.1, +1), material=1),
        make_mesh("/Door/Jambs", *_jambs(), material=2),
    ]
    if pillar:
        meshes.append(make_mesh("/A/Pillar", *box((0.9, 0.5, 0.0), (1.1, 1.5, 2.0)), material=0))
    leaf_index = len(meshes)
    meshes.append(make_mesh("/Door/Leaf", *_leaf_box(), material=2, receive="none",
                            casts_shadows=not open_door))
    lights = ()
    if light_in_a:
        from uberbake.scene import Light
        m = np.eye(4)
        m[3, :3] = (0.6, 1.0, 1.2)
        lights = (Light(path="/A/Bulb", kind="sphere", world_from_light=m, radiance=np.array([40.0, 40.0, 40.0]),
                        radius=0.05, direct="baked"),)
    meshes += list(extra_meshes)
    lights = tuple(lights) + tuple(extra_lights)
    scene = scene_from_meshes(meshes, materials=[grey, glow, black], lights=lights)
    door = Door(path="/Door", name="Door", leaf_meshes=(leaf_index,), opening_min=DOOR_LO.copy(),
                opening_max=DOOR_HI.copy(), world_from_door=np.eye(4), opening_local_min=DOOR_LO.copy(),
                opening_local_max=DOOR_HI.copy(), default_opening=0.0, receiver_threshold=1e-3)
    return dataclasses.replace(scene, doors=(door,))
