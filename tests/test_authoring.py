"""The authoring API writes the schema's attributes, relationships and collection, and
rejects bad arguments; the geometry helpers orient faces and lights as documented."""
import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from uberbake.usd_io import authoring as ub
from uberbake.usd_io import schema, shapes


@pytest.fixture
def stage():
    s = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(s, 1.0)
    return s


def _lights(stage, n=2):
    return [shapes.add_light(stage, f"/L/Light_{i}", "sphere", intensity=1.0, radius=0.1)
            for i in range(n)]


def _uber_attrs(prim):
    return {a.GetName(): a.Get() for a in prim.GetAttributes()
            if a.GetName().startswith(schema.NS) and a.HasAuthoredValue()}


def _includes(prim):
    return list(Usd.CollectionAPI(prim, schema.LIGHT_SET_COLLECTION).GetIncludesRel().GetTargets())


# --------------------------------------------------------------------------- light sets

def test_light_set_members_and_values(stage):
    lights = _lights(stage)
    prim = ub.define_light_set(stage, "/Sets/A", lights, default_weight=(1.0, 0.5, 0.0),
                               receiver_threshold=0.01, max_dropped_energy=0.05)
    assert prim.GetTypeName() == schema.LIGHT_SET
    assert "CollectionAPI:lights" in prim.GetAppliedSchemas()
    assert _includes(prim) == [Sdf.Path("/L/Light_0"), Sdf.Path("/L/Light_1")]
    vals = _uber_attrs(prim)
    assert vals[schema.LIGHT_SET_DYNAMIC] is True
    assert vals[schema.LIGHT_SET_DEFAULT_WEIGHT] == Gf.Vec3f(1.0, 0.5, 0.0)
    assert vals[schema.LIGHT_SET_THRESHOLD] == pytest.approx(0.01)
    assert vals[schema.LIGHT_SET_MAX_DROPPED] == pytest.approx(0.05)
    coll = Usd.CollectionAPI(prim, "lights")
    members = Usd.CollectionAPI.ComputeIncludedPaths(coll.ComputeMembershipQuery(), stage)
    assert set(members) == {Sdf.Path("/L/Light_0"), Sdf.Path("/L/Light_1")}


def test_light_set_only_authors_what_is_passed(stage):
    prim = ub.define_light_set(stage, "/Sets/A", dynamic=False)
    assert _uber_attrs(prim) == {schema.LIGHT_SET_DYNAMIC: False}
    assert _includes(prim) == []


def test_light_set_grey_weight_and_add(stage):
    a, b = _lights(stage)
    prim = ub.define_light_set(stage, "/Sets/A", [a], default_weight=0.25)
    assert _uber_attrs(prim)[schema.LIGHT_SET_DEFAULT_WEIGHT] == Gf.Vec3f(0.25, 0.25, 0.25)
    ub.add_lights_to_set(prim, ["/L/Light_1"])
    assert _includes(prim) == [Sdf.Path("/L/Light_0"), Sdf.Path("/L/Light_1")]


def test_light_set_expression(stage):
    _lights(stage, 3)
    prim = ub.define_light_set(stage, "/Sets/E", expression="/L/Light_[01]")
    coll = Usd.CollectionAPI(prim, "lights")
    members = Usd.CollectionAPI.ComputeIncludedPaths(coll.ComputeMembershipQuery(), stage)
    assert sorted(map(str, members)) == ["/L/Light_0", "/L/Light_1"]
    with pytest.raises(ValueError, match="membershipExpression"):
        ub.add_lights_to_set(prim, ["/L/Light_2"])


@pytest.mark.parametrize("kw, match", [
    (dict(default_weight=-1.0), "default_weight"),
    (dict(default_weight=(1, 2)), "default_weight"),
    (dict(default_weight=(1, float("nan"), 1)), "finite"),
    (dict(receiver_threshold=-0.1), "receiver_threshold"),
    (dict(max_dropped_energy=1.5), "max_dropped_energy"),
    (dict(dynamic="yes"), "dynamic"),
    (dict(lights=["relative/path"]), "absolute prim path"),
    (dict(lights=["/L/Light_0"], expression="/L/*"), "not both"),
])
def test_light_set_rejects(stage, kw, match):
    _lights(stage)
    with pytest.raises(ValueError, match=match):
        ub.define_light_set(stage, "/Sets/Bad", **kw)
    assert not stage.GetPrimAtPath("/Sets/Bad")          # nothing half-authored


def test_set_light_direct(stage):
    light = _lights(stage, 1)[0]
    ub.set_light_direct(light, "runtime")
    assert schema.LIGHT_API in light.GetAppliedSchemas()
    assert light.GetAttribute(schema.LIGHT_DIRECT).Get() == "runtime"
    ub.set_light_direct(light, "baked")
    assert light.GetAttribute(schema.LIGHT_DIRECT).Get() == "baked"
    assert light.GetAppliedSchemas().count(schema.LIGHT_API) == 1
    mesh = shapes.add_quad(stage, "/Emitter", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    ub.set_light_direct(mesh.GetPrim(), "baked")          # emissive gprims qualify
    with pytest.raises(ValueError, match="mode"):
        ub.set_light_direct(light, "static")
    with pytest.raises(ValueError, match="neither"):
        ub.set_light_direct(UsdGeom.Xform.Define(stage, "/X").GetPrim(), "baked")


# --------------------------------------------------------------------------- doors

def test_door(stage):
    leaf = shapes.add_box_mesh(stage, "/Door/Leaf", (-0.02, 0, -0.5), (0.02, 2, 0.5))
    door = ub.define_door(stage, "/Door", [leaf], (-0.1, 0, -0.5), (0.1, 2.1, 0.5),
                          default_opening=0.25, receiver_threshold=0.002)
    assert door.GetTypeName() == schema.DOOR
    assert door.GetRelationship(schema.DOOR_LEAF).GetTargets() == [Sdf.Path("/Door/Leaf")]
    vals = _uber_attrs(door)
    assert vals[schema.DOOR_OPENING_MIN] == Gf.Vec3f(-0.1, 0, -0.5)
    assert vals[schema.DOOR_OPENING_MAX] == Gf.Vec3f(0.1, 2.1, 0.5)
    assert vals[schema.DOOR_DEFAULT_OPENING] == pytest.approx(0.25)
    assert vals[schema.DOOR_THRESHOLD] == pytest.approx(0.002)
    door2 = ub.define_door(stage, "/Door2", "/Door/Leaf", (0, 0, 0), (1, 1, 1))
    assert set(_uber_attrs(door2)) == {schema.DOOR_OPENING_MIN, schema.DOOR_OPENING_MAX}


@pytest.mark.parametrize("args, kw, match", [
    (((), (0, 0, 0), (1, 1, 1)), {}, "at least one"),
    ((["/Leaf"], (0, 0, 0), (1, 0, 1)), {}, "min corner"),
    ((["/Leaf"], (0, 0), (1, 1, 1)), {}, "3 numbers"),
    ((["/Leaf"], (0, 0, 0), (1, 1, 1)), dict(default_opening=1.5), "default_opening"),
    ((["/Leaf"], (0, 0, 0), (1, 1, 1)), dict(receiver_threshold=-1), "receiver_threshold"),
])
def test_door_rejects(stage, args, kw, match):
    with pytest.raises(ValueError, match=match):
        ub.define_door(stage, "/BadDoor", *args, **kw)


# --------------------------------------------------------------------------- probes

def test_probe_volumes(stage):
    prop = shapes.add_box_mesh(stage, "/Prop", (0, 0, 0), (1, 1, 1))
    local = ub.define_probe_volume(stage, "/Probes/Local", "local", targets=[prop],
                                   spacing=0.2, resolution=(4, 0, 3))
    assert local.GetTypeName() == schema.PROBE_VOLUME
    vals = _uber_attrs(local)
    assert vals[schema.PROBE_KIND] == "local"
    assert vals[schema.PROBE_SPACING] == pytest.approx(0.2)
    assert vals[schema.PROBE_RESOLUTION] == Gf.Vec3i(4, 0, 3)
    assert local.GetRelationship(schema.PROBE_TARGETS).GetTargets() == [Sdf.Path("/Prop")]
    glob = ub.define_probe_volume(stage, "/Probes/Global", "global", bounds_min=(0, 0, 0),
                                  bounds_max=(10, 3, 10), min_spacing=0.25, max_spacing=2.0)
    vals = _uber_attrs(glob)
    assert vals == {schema.PROBE_KIND: "global",
                    schema.PROBE_BOUNDS_MIN: Gf.Vec3f(0, 0, 0),
                    schema.PROBE_BOUNDS_MAX: Gf.Vec3f(10, 3, 10),
                    schema.PROBE_MIN_SPACING: 0.25, schema.PROBE_MAX_SPACING: 2.0}
    bare = ub.define_probe_volume(stage, "/Probes/Whole", "global")
    assert _uber_attrs(bare) == {schema.PROBE_KIND: "global"}


@pytest.mark.parametrize("kw, match", [
    (dict(kind="medium", targets=["/P"]), "kind"),
    (dict(kind="local"), "targets or bounds"),
    (dict(kind="local", bounds_min=(0, 0, 0)), "both"),
    (dict(kind="local", targets=["/P"], spacing=0.0), "spacing"),
    (dict(kind="local", targets=["/P"], resolution=(1, 4, 4)), ">= 2"),
    (dict(kind="local", targets=["/P"], resolution=(2, 2)), "3 ints"),
    (dict(kind="local", targets=["/P"], min_spacing=1.0), "global"),
    (dict(kind="global", targets=["/P"]), "local"),
    (dict(kind="global", spacing=0.5), "local"),
    (dict(kind="global", min_spacing=2.0, max_spacing=1.0), "max_spacing"),
    (dict(kind="global", max_spacing=0.1), "max_spacing"),       # below the 0.5 fallback
    (dict(kind="global", bounds_min=(0, 0, 0), bounds_max=(1, 1, -1)), "min corner"),
])
def test_probe_volume_rejects(stage, kw, match):
    with pytest.raises(ValueError, match=match):
        ub.define_probe_volume(stage, "/Probes/Bad", **kw)


# --------------------------------------------------------------------------- lightmaps

def test_lightmap_settings(stage):
    mesh = shapes.add_box_mesh(stage, "/M", (0, 0, 0), (1, 1, 1)).GetPrim()
    ub.set_lightmap_settings(mesh, receive="localGrid", texel_density_scale=2.0,
                             lightmap_uv="st1", casts_shadows=False)
    assert schema.LIGHTMAP_API in mesh.GetAppliedSchemas()
    assert _uber_attrs(mesh) == {schema.LM_RECEIVE: "localGrid",
                                 schema.LM_TEXEL_DENSITY_SCALE: 2.0,
                                 schema.LM_UV_PRIMVAR: "st1",
                                 schema.LM_CASTS_SHADOWS: False}
    other = shapes.add_box_mesh(stage, "/N", (0, 0, 0), (1, 1, 1)).GetPrim()
    ub.set_lightmap_settings(other, receive="none")
    assert _uber_attrs(other) == {schema.LM_RECEIVE: "none"}


@pytest.mark.parametrize("kw, match", [
    (dict(receive="texture"), "receive"),
    (dict(texel_density_scale=0.0), "texel_density_scale"),
    (dict(texel_density_scale=float("inf")), "finite"),
    (dict(lightmap_uv="st 1"), "lightmap_uv"),
    (dict(casts_shadows=1), "casts_shadows"),
])
def test_lightmap_settings_rejects(stage, kw, match):
    mesh = shapes.add_box_mesh(stage, "/M", (0, 0, 0), (1, 1, 1)).GetPrim()
    with pytest.raises(ValueError, match=match):
        ub.set_lightmap_settings(mesh, **kw)
    assert schema.LIGHTMAP_API not in mesh.GetAppliedSchemas()


def test_lightmap_settings_rejects_non_gprims_and_instance_proxies(stage, tmp_path):
    with pytest.raises(ValueError, match="not a gprim"):
        ub.set_lightmap_settings(UsdGeom.Xform.Define(stage, "/X").GetPrim(), receive="none")
    asset = Usd.Stage.CreateNew(str(tmp_path / "asset.usda"))
    shapes.add_box_mesh(asset, "/A/Geom", (0, 0, 0), (1, 1, 1))
    asset.SetDefaultPrim(asset.GetPrimAtPath("/A"))
    asset.GetRootLayer().Save()
    level = Usd.Stage.CreateInMemory()
    for i in range(2):
        p = level.DefinePrim(f"/I{i}")
        p.GetReferences().AddReference(str(tmp_path / "asset.usda"))
        p.SetInstanceable(True)
    proxy = level.GetPrimAtPath("/I0/Geom")
    assert proxy.IsInstanceProxy()
    with pytest.raises(ValueError, match="instance proxy"):
        ub.set_lightmap_settings(proxy, receive="none")


# --------------------------------------------------------------------------- settings

def test_bake_settings(stage):
    prim = ub.define_bake_settings(stage, quality="high", samples=128, max_bounces=3, seed=-7,
                                   sh_order=2, texels_per_unit=12.5, encoding="sh",
                                   output_layer="./bake/level_bake.usda", image_dir="maps")
    assert prim.GetPath() == Sdf.Path("/UberBakeSettings")
    assert prim.GetTypeName() == schema.BAKE_SETTINGS
    vals = _uber_attrs(prim)
    assert vals[schema.SET_QUALITY] == "high"
    assert vals[schema.SET_SAMPLES] == 128
    assert vals[schema.SET_MAX_BOUNCES] == 3
    assert vals[schema.SET_SEED] == -7
    assert vals[schema.SET_SH_ORDER] == 2
    assert vals[schema.SET_TEXELS_PER_UNIT] == pytest.approx(12.5)
    assert vals[schema.SET_ENCODING] == "sh"
    assert vals[schema.SET_OUTPUT_LAYER].path == "./bake/level_bake.usda"
    assert vals[schema.SET_IMAGE_DIR] == "maps"
    bare = ub.define_bake_settings(stage, "/Other")
    assert _uber_attrs(bare) == {}


@pytest.mark.parametrize("kw, match", [
    (dict(quality="best"), "quality"),
    (dict(samples=-1), "samples"),
    (dict(samples=1.5), "samples"),
    (dict(samples=True), "samples"),
    (dict(max_bounces=-2), "max_bounces"),
    (dict(seed=2**40), "seed"),
    (dict(sh_order=3), "sh_order"),
    (dict(texels_per_unit=-1.0), "texels_per_unit"),
    (dict(encoding="rgbm"), "encoding"),
    (dict(image_dir=""), "image_dir"),
    (dict(image_dir="/abs/maps"), "relative"),
    (dict(output_layer=3), "output_layer"),
])
def test_bake_settings_rejects(stage, kw, match):
    with pytest.raises(ValueError, match=match):
        ub.define_bake_settings(stage, **kw)


def test_bad_paths(stage):
    with pytest.raises(ValueError, match="absolute prim path"):
        ub.define_bake_settings(stage, "Settings")
    with pytest.raises(ValueError, match="absolute prim path"):
        ub.define_light_set(stage, "/Sets/A.attr")
    with pytest.raises(ValueError, match="Usd.Stage"):
        ub.define_light_set(None, "/Sets/A")


# --------------------------------------------------------------------------- schema agreement

def _schema_property(type_name, prop):
    reg = Usd.SchemaRegistry()
    d = reg.FindConcretePrimDefinition(type_name) or reg.FindAppliedAPIPrimDefinition(type_name)
    return None if d is None else d.GetAttributeDefinition(prop)


def test_authored_types_match_registered_schema(stage):
    """Every attribute the API writes has the value type and variability schema.usda declares."""
    if Usd.SchemaRegistry().FindConcretePrimDefinition(schema.LIGHT_SET) is None:
        pytest.skip("UberBake schema plugin not registered")
    light = _lights(stage, 1)[0]
    ub.set_light_direct(light, "runtime")
    mesh = shapes.add_box_mesh(stage, "/M", (0, 0, 0), (1, 1, 1)).GetPrim()
    ub.set_lightmap_settings(mesh, receive="none", texel_density_scale=2.0, lightmap_uv="st1",
                             casts_shadows=False)
    prims = {
        schema.LIGHT_SET: ub.define_light_set(stage, "/S", [light], default_weight=0.5,
                                              receiver_threshold=0.1, max_dropped_energy=0.1),
        schema.DOOR: ub.define_door(stage, "/D", [mesh], (0, 0, 0), (1, 1, 1),
                                    default_opening=0.5, receiver_threshold=0.1),
        schema.PROBE_VOLUME: ub.define_probe_volume(stage, "/P", "local", targets=[mesh],
                                                    bounds_min=(0, 0, 0), bounds_max=(1, 1, 1),
                                                    spacing=0.5, resolution=(2, 2, 2)),
        schema.BAKE_SETTINGS: ub.define_bake_settings(
            stage, quality="draft", samples=1, max_bounces=1, seed=1, sh_order=1,
            texels_per_unit=1.0, encoding="ahd", output_layer="x.usda", image_dir="m"),
        schema.LIGHT_API: light,
        schema.LIGHTMAP_API: mesh,
    }
    checked = 0
    for type_name, prim in prims.items():
        for name in _uber_attrs(prim):
            d = _schema_property(type_name, name)
            if d is None:
                continue   # an attribute of the other API on the same prim
            a = prim.GetAttribute(name)
            assert a.GetTypeName() == d.GetTypeName(), name
            assert a.GetVariability() == d.GetVariability(), name
            checked += 1
    assert checked >= 25


# --------------------------------------------------------------------------- shapes

def _face_normals(mesh):
    pts = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64)
    idx = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 4)
    q = pts[idx]
    n = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    return q.mean(axis=1), n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("inward", [False, True])
def test_box_faces_orientation(stage, inward):
    mesh = shapes.add_box_mesh(stage, "/B", (0, 0, 0), (2, 1, 3), inward=inward)
    centers, normals = _face_normals(mesh)
    outward = np.einsum("ij,ij->i", centers - np.array([1, 0.5, 1.5]), normals)
    assert np.all(outward < 0) if inward else np.all(outward > 0)
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert list(mesh.GetExtentAttr().Get()) == [Gf.Vec3f(0, 0, 0), Gf.Vec3f(2, 1, 3)]
    assert len(_face_normals(shapes.add_box_mesh(stage, "/C", (0, 0, 0), (1, 1, 1),
                                                 omit=("-y",)))[0]) == 5


@pytest.mark.parametrize("d", [(0.2, -0.5, 1.0), (0, -1, 0), (1, 0, 0), (-0.3, 0.4, -0.8)])
def test_aim_rotation_points_minus_z_along_direction(stage, d):
    prim = shapes.add_light(stage, "/Sun", "distant", rotate_xyz=shapes.aim_rotation(d))
    m = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    got = np.array(m.TransformDir(Gf.Vec3d(0, 0, -1)))
    assert np.allclose(got, np.array(d) / np.linalg.norm(d), atol=1e-6)


def test_preview_material(stage):
    mat = shapes.add_preview_material(stage, "/Looks/M", (0.5, 0.25, 0.1), emissive=(1, 2, 3))
    mesh = shapes.add_quad(stage, "/Q", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], material=mat)
    from pxr import UsdShade
    bound, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert bound.GetPath() == Sdf.Path("/Looks/M")
    shader = bound.ComputeSurfaceSource()[0]
    assert shader.GetIdAttr().Get() == "UsdPreviewSurface"
    assert shader.GetInput("diffuseColor").Get() == Gf.Vec3f(0.5, 0.25, 0.1)
    assert shader.GetInput("emissiveColor").Get() == Gf.Vec3f(1, 2, 3)
    assert math.isclose(_face_normals(mesh)[1][0][2], 1.0)
    with pytest.raises(ValueError, match="no radius"):
        shapes.add_light(stage, "/R", "rect", radius=1.0)
    assert UsdLux.RectLight(shapes.add_light(stage, "/R2", "rect", width=2.0)).GetWidthAttr().Get() == 2.0
