"""The sample stages in stages/ compose cleanly and hold what stages/README.md says;
scripts/make_stages.py --check passes; generate_level writes what its summary claims."""
import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from uberbake import levelgen
from uberbake.usd_io import schema

from conftest import REPO, STAGES

STAGE_FILES = ["cornell_box.usda", "two_rooms.usda", "furnace.usda", "level/level.usda", "scatter.usda"]


def _open(rel, load=Usd.Stage.LoadAll):
    stage = Usd.Stage.Open(str(STAGES / rel), load)
    assert stage is not None
    return stage


def _survey(stage):
    """Counts over the composed stage, instance proxies included."""
    meshes, tris, lights, types = [], 0, Counter(), Counter()
    for p in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if p.IsA(UsdGeom.Mesh):
            meshes.append(p)
            m = UsdGeom.Mesh(p)
            counts = np.array(m.GetFaceVertexCountsAttr().Get())
            tris += int((counts - 2).sum())
        if p.HasAPI(UsdLux.LightAPI):
            lights[p.GetTypeName()] += 1
        if p.GetTypeName().startswith("Uber"):
            types[p.GetTypeName()] += 1
    return meshes, tris, lights, types


def _world_polys(prim):
    m = UsdGeom.Mesh(prim)
    xf = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    pts = np.array(m.GetPointsAttr().Get(), dtype=np.float64)
    pts = np.c_[pts, np.ones(len(pts))] @ xf
    idx = np.array(m.GetFaceVertexIndicesAttr().Get())
    counts = np.array(m.GetFaceVertexCountsAttr().Get())
    return np.split(pts[idx, :3], np.cumsum(counts)[:-1])


def _poly_area_normal(poly):
    n = np.zeros(3)
    for i in range(1, len(poly) - 1):
        n += np.cross(poly[i] - poly[0], poly[i + 1] - poly[0])
    a = np.linalg.norm(n)
    return 0.5 * a, n / a


def _members(stage, set_prim):
    coll = Usd.CollectionAPI(set_prim, schema.LIGHT_SET_COLLECTION)
    paths = Usd.CollectionAPI.ComputeIncludedPaths(coll.ComputeMembershipQuery(), stage)
    return sorted(str(p) for p in paths if stage.GetPrimAtPath(p).HasAPI(UsdLux.LightAPI))


def _diffuse(prim):
    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    shader = mat.ComputeSurfaceSource()[0]
    e = shader.GetInput("emissiveColor")
    return (tuple(shader.GetInput("diffuseColor").Get()),
            tuple(e.Get()) if e and e.Get() is not None else (0.0, 0.0, 0.0))


@pytest.mark.parametrize("rel", STAGE_FILES)
def test_stage_composes_cleanly(rel):
    stage = _open(rel)
    assert stage.GetCompositionErrors() == []
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    meshes, tris, _, _ = _survey(stage)
    assert 0 < tris < 10_000
    for m in meshes:
        assert UsdGeom.Mesh(m).GetSubdivisionSchemeAttr().Get() == "none"
        assert UsdShade.MaterialBindingAPI(m).ComputeBoundMaterial()[0], m.GetPath()
    settings = [p for p in stage.Traverse() if p.GetTypeName() == schema.BAKE_SETTINGS]
    assert len(settings) == 1


def test_cornell_box():
    stage = _open("cornell_box.usda")
    meshes, tris, lights, types = _survey(stage)
    assert len(meshes) == 7 and tris == 30
    assert lights == {"RectLight": 1}
    assert _diffuse(stage.GetPrimAtPath("/World/Geom/LeftWall"))[0] == pytest.approx((0.63, 0.065, 0.05))
    assert _diffuse(stage.GetPrimAtPath("/World/Geom/RightWall"))[0] == pytest.approx((0.14, 0.45, 0.091))
    # walls face into the box; blocks face outward
    centre = np.array([2.78, 2.744, 2.796])
    for name in ("Floor", "Ceiling", "BackWall", "LeftWall", "RightWall"):
        (poly,) = _world_polys(stage.GetPrimAtPath(f"/World/Geom/{name}"))
        assert np.dot(_poly_area_normal(poly)[1], centre - poly.mean(axis=0)) > 0, name
    for name in ("ShortBlock", "TallBlock"):
        polys = _world_polys(stage.GetPrimAtPath(f"/World/Geom/{name}"))
        c = np.concatenate(polys).mean(axis=0)
        for poly in polys:
            assert np.dot(_poly_area_normal(poly)[1], poly.mean(axis=0) - c) > 0, name
    # the light hangs under the ceiling and emits down (-Y): 1.30 x 1.05 m, radiance (17, 12, 4)
    light = stage.GetPrimAtPath("/World/Lights/CeilingLight")
    xf = UsdGeom.Xformable(light).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    assert np.allclose(xf.TransformDir(Gf.Vec3d(0, 0, -1)), (0, -1, 0), atol=1e-9)
    pos = np.array(xf.ExtractTranslation())
    assert 5.4 < pos[1] < 5.488 and 0 < pos[0] < 5.56 and 0 < pos[2] < 5.592
    rect = UsdLux.RectLight(light)
    assert (rect.GetWidthAttr().Get(), rect.GetHeightAttr().Get()) == pytest.approx((1.3, 1.05))
    L = rect.GetIntensityAttr().Get() * np.array(rect.GetColorAttr().Get())
    assert L == pytest.approx((17, 12, 4), rel=1e-6)
    assert light.GetAttribute(schema.LIGHT_DIRECT).Get() == "baked"


def test_scatter_reads_its_point_instances():
    """scatter.usda: the PointInstancer's 32 instances (24 rocks, 8 crates through an instanceable
    reference) are read as two meshes with a placement each, lit by the global grid."""
    from uberbake.usd_io.read import read_stage

    stage = _open("scatter.usda")
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Scatter"))
    ind = np.array(pi.GetProtoIndicesAttr().Get())
    assert len(ind) == 32 and (ind == 1).sum() == 8
    scene = read_stage(str(STAGES / "scatter.usda"))
    by_path = {m.path: m for m in scene.meshes}
    assert sorted(by_path) == ["/World/Ground", "/World/Pillar", "/World/Scatter/Protos/Crate/Geom",
                               "/World/Scatter/Protos/Rock"]
    rock, crate = by_path["/World/Scatter/Protos/Rock"], by_path["/World/Scatter/Protos/Crate/Geom"]
    assert (len(rock.instances), len(crate.instances)) == (24, 8)
    assert rock.receive == crate.receive == "globalGrid"
    assert by_path["/World/Ground"].receive == by_path["/World/Pillar"].receive == "lightmap"
    assert scene.n_triangles == 2 + 10 + 24 * 10 + 8 * crate.n_triangles
    # every instance stands on the ground, inside the yard, and none on the pillar's cell
    for m in (rock, crate):
        v = scene.tri_vertices[scene.tri_mesh == list(by_path).index(m.path)].reshape(-1, 3)
        assert v[:, 1].min() == pytest.approx(0.0, abs=1e-6) and np.abs(v[:, [0, 2]]).max() < 6.0
    pos = np.array(pi.GetPositionsAttr().Get())
    assert np.abs(pos[:, [0, 2]]).max(axis=1).min() > 0.4
    assert [v.kind for v in scene.probe_volumes] == ["global"]
    assert sorted(d.prim for d in scene.diagnostics) == ["/World/Scatter/Protos/Crate/Geom",
                                                         "/World/Scatter/Protos/Rock"]


def test_two_rooms():
    stage = _open("two_rooms.usda")
    meshes, tris, lights, types = _survey(stage)
    assert len(meshes) == 15 and tris == 180
    assert lights == {"SphereLight": 3, "RectLight": 1, "DistantLight": 1, "DomeLight": 1}
    assert types == {schema.DOOR: 1, schema.LIGHT_SET: 2, schema.PROBE_VOLUME: 1,
                     schema.BAKE_SETTINGS: 1}
    door = stage.GetPrimAtPath("/World/Door")
    assert door.GetRelationship(schema.DOOR_LEAF).GetTargets() == [Sdf.Path("/World/Door/Leaf")]
    xf = UsdGeom.Xformable(door).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    lo = np.array(xf.Transform(Gf.Vec3d(door.GetAttribute(schema.DOOR_OPENING_MIN).Get())))
    hi = np.array(xf.Transform(Gf.Vec3d(door.GetAttribute(schema.DOOR_OPENING_MAX).Get())))
    assert lo == pytest.approx((5.0, 0.0, 2.0)) and hi == pytest.approx((5.2, 2.1, 3.0))
    a = stage.GetPrimAtPath("/World/LightSets/RoomA")
    b = stage.GetPrimAtPath("/World/LightSets/RoomB")
    assert _members(stage, a) == ["/World/RoomA/Lights/Bulb_0", "/World/RoomA/Lights/Bulb_1"]
    assert _members(stage, b) == ["/World/RoomB/Lights/FloorLamp", "/World/RoomB/Lights/Panel"]
    assert all(stage.GetPrimAtPath(p).GetAttribute(schema.LIGHT_DIRECT).Get() == "runtime"
               for p in _members(stage, a))
    # the sun's central ray through the window centre lands on room A's floor
    sun = stage.GetPrimAtPath("/World/Sky/Sun")
    d = np.array(UsdGeom.Xformable(sun).ComputeLocalToWorldTransform(0).TransformDir(
        Gf.Vec3d(0, 0, -1)))
    window = np.array([2.5, 1.6, 0.0])
    t = -window[1] / d[1]
    spot = window + t * d
    assert d[2] > 0 and d[1] < 0 and 0 < spot[0] < 5 and 0 < spot[2] < 5
    assert UsdLux.DistantLight(sun).GetNormalizeAttr().Get() is True
    g = stage.GetPrimAtPath("/World/Probes/Global")
    assert g.GetAttribute(schema.PROBE_KIND).Get() == "global"


def test_furnace_is_closed_and_uniform():
    stage = _open("furnace.usda")
    meshes, tris, lights, _ = _survey(stage)
    assert len(meshes) == 2 and tris == 22 and not lights
    for m in meshes:
        assert _diffuse(m) == ((0.5, 0.5, 0.5), (1.0, 1.0, 1.0))
    room = stage.GetPrimAtPath("/World/Room")
    polys = _world_polys(room)
    # closed: every edge (as a pair of corner positions) is shared by exactly two faces
    edges = Counter()
    for poly in polys:
        for i in range(len(poly)):
            e = tuple(sorted((tuple(poly[i]), tuple(poly[(i + 1) % len(poly)]))))
            edges[e] += 1
    assert set(edges.values()) == {2}
    area = 0.0
    for poly in polys:
        a, n = _poly_area_normal(poly)
        area += a
        assert np.dot(n, np.array([0, 1, 0]) - poly.mean(axis=0)) > 0    # faces inward
    assert area == pytest.approx(24.0)
    block = stage.GetPrimAtPath("/World/Block")
    assert block.GetAttribute(schema.LM_RECEIVE).Get() == "localGrid"
    local = stage.GetPrimAtPath("/World/Probes/BlockGrid")
    assert local.GetRelationship(schema.PROBE_TARGETS).GetTargets() == [Sdf.Path("/World/Block")]
    s = stage.GetPrimAtPath("/UberBakeSettings")
    assert s.GetAttribute(schema.SET_MAX_BOUNCES).Get() == 16


LEVEL_SETS = {
    "Hall_Ceiling": ["/World/Rooms/Hall/Lights/Ceiling_0", "/World/Rooms/Hall/Lights/Ceiling_1"],
    "Hall_Lamp": ["/World/Rooms/Hall/Lamp/Bulb"],
    "Storage_Ceiling": ["/World/Rooms/Storage/Lights/Ceiling_0",
                        "/World/Rooms/Storage/Lights/Ceiling_1"],
    "Storage_Alarm": ["/World/Rooms/Storage/Lights/Alarm"],
    "Lounge_Ceiling": ["/World/Rooms/Lounge/Lights/Ceiling_0"],
    "Lounge_Lamp": ["/World/Rooms/Lounge/Lamp/Bulb"],
    "Workshop_Ceiling": ["/World/Rooms/Workshop/Lights/Ceiling_0",
                         "/World/Rooms/Workshop/Lights/Ceiling_1"],
    "Workshop_Tube": ["/World/Rooms/Workshop/Lights/Tube"],
}


def test_level_counts_and_sets():
    stage = _open("level/level.usda")
    meshes, tris, lights, types = _survey(stage)
    assert len(meshes) == 30 and tris == 470
    assert lights == {"RectLight": 2, "SphereLight": 8, "DiskLight": 1, "CylinderLight": 1}
    assert types == {schema.LIGHT_SET: 8, schema.DOOR: 2, schema.PROBE_VOLUME: 2,
                     schema.BAKE_SETTINGS: 1}
    sets = {p.GetName(): p for p in stage.Traverse() if p.GetTypeName() == schema.LIGHT_SET}
    assert {k: _members(stage, p) for k, p in sets.items()} == LEVEL_SETS
    members = [m for v in LEVEL_SETS.values() for m in v]
    assert len(members) == len(set(members))               # a light is in at most one set
    assert sets["Workshop_Tube"].GetAttribute(schema.LIGHT_SET_DYNAMIC).Get() is False
    assert sets["Storage_Alarm"].GetAttribute(schema.LIGHT_SET_DEFAULT_WEIGHT).Get() == Gf.Vec3f(0)
    assert sets["Workshop_Ceiling"].GetAttribute(
        "collection:lights:membershipExpression").HasAuthoredValue()
    # one static light in no set
    all_lights = [str(p.GetPath()) for p in stage.Traverse() if p.HasAPI(UsdLux.LightAPI)]
    assert sorted(set(all_lights) - set(members)) == ["/World/Rooms/Hall/Lights/NightLight"]
    for door in (p for p in stage.Traverse() if p.GetTypeName() == schema.DOOR):
        (leaf,) = door.GetRelationship(schema.DOOR_LEAF).GetTargets()
        assert stage.GetPrimAtPath(leaf).IsA(UsdGeom.Mesh)


def test_level_composition_features():
    stage = _open("level/level.usda")
    crates = [p for p in stage.Traverse() if p.IsInstance()]
    assert len(crates) == 6
    assert len({p.GetPrototype().GetPath() for p in crates}) == 1
    assert len(stage.GetPrototypes()) == 1
    # variants: selection authored in the level, and the composed geometry follows it
    hall_lamp = stage.GetPrimAtPath("/World/Rooms/Hall/Lamp")
    lounge_lamp = stage.GetPrimAtPath("/World/Rooms/Lounge/Lamp")
    assert hall_lamp.GetVariantSets().GetVariantSelection("style") == "fancy"
    assert lounge_lamp.GetVariantSets().GetVariantSelection("style") == "plain"
    layer = stage.GetRootLayer()
    assert layer.GetPrimAtPath("/World/Rooms/Hall/Lamp").variantSelections["style"] == "fancy"
    assert stage.GetPrimAtPath("/World/Rooms/Hall/Lamp/Base").IsValid()
    assert not stage.GetPrimAtPath("/World/Rooms/Lounge/Lamp/Base").IsValid()
    # payload: present, loaded by default, and skippable
    furn = stage.GetPrimAtPath("/World/Rooms/Lounge/Furniture")
    assert furn.HasAuthoredPayloads() and furn.IsLoaded()
    assert len([c for c in furn.GetChildren() if c.IsA(UsdGeom.Mesh)]) == 4
    unloaded = _open("level/level.usda", Usd.Stage.LoadNone)
    assert not unloaded.GetPrimAtPath("/World/Rooms/Lounge/Furniture/Table").IsValid()
    # receive modes and shadow flags across references
    ws = "/World/Rooms/Workshop"
    barrels = [stage.GetPrimAtPath(f"{ws}/Barrels/Barrel_{i}") for i in range(3)]
    for b in barrels:
        assert b.HasAuthoredReferences() and not b.IsInstance()
        assert b.GetChild("Geom").GetAttribute(schema.LM_RECEIVE).Get() == "localGrid"
    local = stage.GetPrimAtPath(f"{ws}/Probes/BarrelGrid")
    assert local.GetAttribute(schema.PROBE_KIND).Get() == "local"
    assert local.GetRelationship(schema.PROBE_TARGETS).GetTargets() == [b.GetPath() for b in barrels]
    glob = stage.GetPrimAtPath("/World/Probes/Global")
    assert glob.GetAttribute(schema.PROBE_KIND).Get() == "global"
    assert stage.GetPrimAtPath(f"{ws}/Pipes").GetAttribute(schema.LM_RECEIVE).Get() == "none"
    banner = stage.GetPrimAtPath("/World/Rooms/Hall/Banner")
    assert banner.GetAttribute(schema.LM_CASTS_SHADOWS).Get() is False
    floor = stage.GetPrimAtPath("/World/Rooms/Hall/Floor")
    assert floor.GetAttribute(schema.LM_TEXEL_DENSITY_SCALE).Get() == 2.0


def test_make_stages_check_passes():
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "make_stages.py"), "--check"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_make_stages_check_detects_stale(tmp_path):
    out = tmp_path / "stages"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "make_stages.py"), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    f = out / "furnace.usda"
    f.write_text(f.read_text().replace("maxBounces = 16", "maxBounces = 15"))
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "make_stages.py"), "--check",
                        "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "furnace.usda" in r.stderr


# --------------------------------------------------------------------------- levelgen

def _level_survey(path):
    stage = Usd.Stage.Open(str(path))
    assert stage.GetCompositionErrors() == []
    meshes, tris, lights, types = _survey(stage)
    area = 0.0
    for m in meshes:
        tds_attr = m.GetAttribute(schema.LM_TEXEL_DENSITY_SCALE)
        tds = tds_attr.Get() if tds_attr and tds_attr.HasAuthoredValue() else 1.0
        area += tds ** 2 * sum(_poly_area_normal(p)[0] for p in _world_polys(m))
    return stage, meshes, tris, lights, types, area


@pytest.mark.parametrize("ext", [".usda", ".usdc"])
def test_generate_level_counts(tmp_path, ext):
    out = tmp_path / f"lvl{ext}"
    summary = levelgen.generate_level(out, rooms=(3, 2), props_per_room=3, lights_per_room=2,
                                      light_sets=4, doors=4, seed=3, texel_density_scale=1.5)
    stage, meshes, tris, lights, types, area = _level_survey(out)
    assert summary["rooms"] == 6
    assert summary["meshes"] == len(meshes) == 2 * 6 + 4 + 18
    assert summary["triangles"] == tris
    assert summary["lights"] == sum(lights.values()) == lights["SphereLight"] == 12
    assert summary["light_sets"] == types[schema.LIGHT_SET] == 4
    assert summary["doors"] == types[schema.DOOR] == 4
    assert types[schema.PROBE_VOLUME] == 1
    instances = [p for p in stage.Traverse() if p.IsInstance()]
    assert summary["prop_instances"] == len(instances) == 18
    assert summary["prototypes"] == len(stage.GetPrototypes()) == 1
    # area: geometric m^2 (survey weights by tds^2); texels at 8 texels/m times the scale
    assert summary["lightmap_area"] == pytest.approx(area / 1.5 ** 2, rel=1e-5)
    assert summary["estimated_texels"] == pytest.approx(area * 8 ** 2, rel=1e-5)
    sets = [p for p in stage.Traverse() if p.GetTypeName() == schema.LIGHT_SET]
    members = [m for s in sets for m in _members(stage, s)]
    assert len(members) == len(set(members)) == 12          # every light in exactly one set


def test_generate_level_matches_authoring_api_types(tmp_path):
    """The Sdf fast path writes the same names, types and variability as authoring.py."""
    from uberbake.usd_io import authoring as ub

    levelgen.generate_level(tmp_path / "l.usda", rooms=(2, 1), props_per_room=1)
    stage = Usd.Stage.Open(str(tmp_path / "l.usda"))
    ref = Usd.Stage.CreateInMemory()
    leaf = ref.DefinePrim("/Leaf", "Mesh")
    made = {
        schema.DOOR: ub.define_door(ref, "/D", [leaf], (0, 0, 0), (1, 1, 1)),
        schema.LIGHT_SET: ub.define_light_set(ref, "/S", ["/L"]),
        schema.PROBE_VOLUME: ub.define_probe_volume(ref, "/P", "global", bounds_min=(0, 0, 0),
                                                    bounds_max=(1, 1, 1), min_spacing=0.5,
                                                    max_spacing=4.0),
    }
    for type_name, want in made.items():
        got = next(p for p in stage.Traverse() if p.GetTypeName() == type_name)
        for a in want.GetAuthoredAttributes():
            b = got.GetAttribute(a.GetName())
            assert b and b.HasAuthoredValue(), (type_name, a.GetName())
            assert (b.GetTypeName(), b.GetVariability()) == (a.GetTypeName(), a.GetVariability())
        assert sorted(r.GetName() for r in want.GetAuthoredRelationships()) == \
            sorted(r.GetName() for r in got.GetAuthoredRelationships())


def test_levelgen_geometry_is_closed_per_room(tmp_path):
    """Inside a room, floor + walls face inward; with no doors each room is watertight."""
    lay = levelgen.layout_level((2, 2), props_per_room=0, lights_per_room=0, doors=0)
    s, h = lay.room_size, lay.height
    centre = np.array([s / 2, h / 2, s / 2])
    pts = np.concatenate([lay.floor[0], lay.walls[0][0]]).reshape(-1, 4, 3)
    n = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, centre - pts.mean(axis=1)) > 0)
    edges = Counter()
    for q in pts:
        for i in range(4):
            edges[tuple(sorted((tuple(q[i]), tuple(q[(i + 1) % 4]))))] += 1
    assert set(edges.values()) == {2}


def test_levelgen_rejects_and_cli(tmp_path, capsys):
    with pytest.raises(ValueError, match="light_sets"):
        levelgen.layout_level((2, 2), lights_per_room=1, light_sets=5)
    with pytest.raises(ValueError, match="doors"):
        levelgen.layout_level((2, 2), doors=[(0, 3)])
    with pytest.raises(ValueError, match="rooms"):
        levelgen.layout_level("2by2")
    assert levelgen.main([str(tmp_path / "c.usdc"), "--rooms", "2x2", "--doors", "1",
                          "--archways"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["doors"] == 1 and summary["archways"] == 3 and summary["light_sets"] == 4
    assert levelgen.main([str(tmp_path / "d.usda"), "--rooms", "x"]) == 2


@pytest.mark.slow
def test_generate_level_paper_scale(tmp_path):
    summary = levelgen.generate_level(tmp_path / "big.usdc", rooms=(40, 40), light_sets=200)
    assert summary["estimated_texels"] > 2_600_000
    assert summary["light_sets"] == 200 and summary["doors"] == 2 * 40 * 39
    assert summary["write_seconds"] < 20


def test_levelgen_local_grids_and_glg_spacing(tmp_path):
    """--local-grids: props receive localGrid, one targeted local volume per room; the
    built local grids hold about the estimated probe count; GLG spacings are authored."""
    from uberbake.probes.local_grid import build_local_grids, estimate_local_probes, local_grid_jobs
    from uberbake.raytrace import RayTracer
    from uberbake.usd_io.read import read_stage

    out = tmp_path / "lg.usdc"
    summary = levelgen.generate_level(out, rooms=(2, 1), props_per_room=2, lights_per_room=1,
                                      local_grid_spacing=0.5, glg_min_spacing=0.75,
                                      glg_max_spacing=3.0)
    plain = levelgen.summarize(levelgen.layout_level((2, 1), props_per_room=2, lights_per_room=1))
    assert summary["local_grids"] == 2 and plain["local_grids"] == 0
    assert summary["lightmap_area"] < plain["lightmap_area"]      # props left the lightmap
    scene = read_stage(str(out))
    props = [m for m in scene.meshes if m.receive == "localGrid"]
    assert len(props) == 1 and props[0].instances.shape[0] == 4   # one prototype, 4 instances
    assert all(m.receive == "lightmap" for m in scene.meshes if m is not props[0])
    local = [v for v in scene.probe_volumes if v.kind == "local"]
    glob = [v for v in scene.probe_volumes if v.kind == "global"]
    assert len(local) == 2 and len(glob) == 1
    assert (glob[0].min_spacing, glob[0].max_spacing) == (0.75, 3.0)
    assert all(v.spacing == 0.5 for v in local)
    # a volume targeting one room's Props selects that room's two instances of the prop prototype,
    # and its bounds are theirs (not every instance's: the prototype is shared by both rooms)
    for v in local:
        assert v.target_meshes == (scene.meshes.index(props[0]),) and len(v.target_instances[0]) == 2
        assert v.bounds_max[0] - v.bounds_min[0] < 6.5
    assert local[0].bounds_max[0] < local[1].bounds_min[0] or local[1].bounds_max[0] < local[0].bounds_min[0]
    tracer = RayTracer(scene.tri_vertices)
    grids = build_local_grids(scene, scene.probe_volumes, tracer, rng=np.random.default_rng(0))
    n = sum(len(g.positions) for g in grids)
    est = sum(estimate_local_probes(j)[0] for j in local_grid_jobs(scene, scene.probe_volumes))
    assert len(grids) == 2 and n > 0
    assert 0.5 * est < n < 2.0 * est, (n, est)
    with pytest.raises(ValueError, match="local_grid_spacing"):
        levelgen.layout_level((1, 1), local_grid_spacing=0.0)
    with pytest.raises(ValueError, match="glg_min_spacing"):
        levelgen.layout_level((1, 1), glg_min_spacing=2.0, glg_max_spacing=1.0)
