"""uberbake.usd_io.validate: each misuse of the UberBake schemas is reported; clean stages pass."""
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdValidation

from uberbake.errors import StageOpenError
from uberbake.usd_io import schema as S
from uberbake.usd_io import validate as V
from uberbake.usd_io.validate import ValidationIssue, has_errors, validate_stage


def clean_stage():
    """A small level using every schema correctly (metadata set so USD's checks pass too)."""
    stage = Usd.Stage.CreateInMemory("clean.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)
    floor = UsdGeom.Mesh.Define(stage, "/World/Floor")
    floor.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)])
    floor.CreateFaceVertexCountsAttr([4])
    floor.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    floor.GetPrim().ApplyAPI(S.LIGHTMAP_API)
    leaf = UsdGeom.Cube.Define(stage, "/World/Door/Leaf")
    leaf.GetPrim().ApplyAPI(S.LIGHTMAP_API)
    lamp = UsdLux.SphereLight.Define(stage, "/World/Lights/Lamp").GetPrim()
    lamp.ApplyAPI(S.LIGHT_API)
    UsdLux.RectLight.Define(stage, "/World/Lights/Panel")
    UsdLux.DistantLight.Define(stage, "/World/Sun")

    light_set = stage.DefinePrim("/World/Sets/Lamps", S.LIGHT_SET)
    Usd.CollectionAPI(light_set, S.LIGHT_SET_COLLECTION).GetIncludesRel().AddTarget("/World/Lights")
    sun_set = stage.DefinePrim("/World/Sets/Sun", S.LIGHT_SET)
    Usd.CollectionAPI(sun_set, S.LIGHT_SET_COLLECTION).GetMembershipExpressionAttr().Set(
        Sdf.PathExpression("/World/Sun"))

    door = stage.DefinePrim("/World/Door", S.DOOR)
    door.GetRelationship(S.DOOR_LEAF).AddTarget("/World/Door/Leaf")
    door.GetAttribute(S.DOOR_OPENING_MIN).Set(Gf.Vec3f(-0.5, 0, -0.1))
    door.GetAttribute(S.DOOR_OPENING_MAX).Set(Gf.Vec3f(0.5, 2, 0.1))
    door.GetAttribute(S.DOOR_DEFAULT_OPENING).Set(0.5)

    local = stage.DefinePrim("/World/Probes/Local", S.PROBE_VOLUME)
    local.GetRelationship(S.PROBE_TARGETS).AddTarget("/World/Floor")
    glob = stage.DefinePrim("/World/Probes/Global", S.PROBE_VOLUME)
    glob.GetAttribute(S.PROBE_KIND).Set(S.PROBE_GLOBAL)
    glob.GetAttribute(S.PROBE_BOUNDS_MIN).Set(Gf.Vec3f(-5, -1, -5))
    glob.GetAttribute(S.PROBE_BOUNDS_MAX).Set(Gf.Vec3f(5, 4, 5))

    settings = stage.DefinePrim("/World/BakeSettings", S.BAKE_SETTINGS)
    settings.GetAttribute(S.SET_QUALITY).Set("draft")
    return stage


def ours(issues):
    return [i for i in issues if i.validator.startswith("uberbake:")]


def ids(issues, prim=None):
    return {i.validator for i in issues if prim is None or i.prim == prim}


def test_clean_stage_passes():
    issues = validate_stage(clean_stage())
    assert issues == [], issues
    assert not has_errors(issues)


def test_plain_stage_without_uberbake_schemas_has_no_project_issues():
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Mesh.Define(stage, "/Mesh")
    UsdLux.SphereLight.Define(stage, "/Light")
    assert ours(validate_stage(stage)) == []


def _set(path, name, value):
    def edit(stage):
        stage.GetPrimAtPath(path).GetAttribute(name).Set(value)
    return edit


def _clear_rel(path, name):
    def edit(stage):
        stage.GetPrimAtPath(path).GetRelationship(name).ClearTargets(True)
    return edit


def _empty_light_set(stage):
    Usd.CollectionAPI(stage.GetPrimAtPath("/World/Sets/Lamps"), "lights").GetIncludesRel().ClearTargets(True)


def _set_of_non_lights(stage):
    rel = Usd.CollectionAPI(stage.GetPrimAtPath("/World/Sets/Lamps"), "lights").GetIncludesRel()
    rel.SetTargets(["/World/Floor", "/World/Door"])


def _apply(path, api):
    def edit(stage):
        stage.GetPrimAtPath(path).ApplyAPI(api)
    return edit


DOOR, LOCAL, GLOBAL, LAMPS, SETTINGS = ("/World/Door", "/World/Probes/Local", "/World/Probes/Global",
                                        "/World/Sets/Lamps", "/World/BakeSettings")

MISUSES = {
    "light set with no members": (_empty_light_set, LAMPS, "uberbake:LightSetChecker.NoLights"),
    "light set of non-lights": (_set_of_non_lights, LAMPS, "uberbake:LightSetChecker.NoLights"),
    "negative set threshold": (_set(LAMPS, S.LIGHT_SET_THRESHOLD, -0.1), LAMPS,
                               "uberbake:LightSetChecker.OutOfRange"),
    "dropped energy > 1": (_set(LAMPS, S.LIGHT_SET_MAX_DROPPED, 1.5), LAMPS,
                           "uberbake:LightSetChecker.OutOfRange"),
    "negative weight": (_set(LAMPS, S.LIGHT_SET_DEFAULT_WEIGHT, Gf.Vec3f(1, -1, 1)), LAMPS,
                        "uberbake:LightSetChecker.OutOfRange"),
    "non-finite weight": (_set(LAMPS, S.LIGHT_SET_DEFAULT_WEIGHT, Gf.Vec3f(1, float("nan"), 1)), LAMPS,
                          "uberbake:LightSetChecker.NonFinite"),
    "door without leaf": (_clear_rel(DOOR, S.DOOR_LEAF), DOOR, "uberbake:DoorChecker.NoLeaf"),
    "door leaf missing prim": (lambda s: s.GetPrimAtPath(DOOR).GetRelationship(S.DOOR_LEAF).SetTargets(
        ["/World/Nowhere"]), DOOR, "uberbake:DoorChecker.MissingTarget"),
    "door min not < max": (_set(DOOR, S.DOOR_OPENING_MIN, Gf.Vec3f(-0.5, 2, -0.1)), DOOR,
                           "uberbake:DoorChecker.EmptyBounds"),
    "door bounds unauthored": (lambda s: s.GetPrimAtPath(DOOR).GetAttribute(S.DOOR_OPENING_MAX).Clear(),
                               DOOR, "uberbake:DoorChecker.MissingBounds"),
    "door opening > 1": (_set(DOOR, S.DOOR_DEFAULT_OPENING, 1.2), DOOR, "uberbake:DoorChecker.OutOfRange"),
    "door opening < 0": (_set(DOOR, S.DOOR_DEFAULT_OPENING, -0.2), DOOR, "uberbake:DoorChecker.OutOfRange"),
    "door threshold < 0": (_set(DOOR, S.DOOR_THRESHOLD, -1.0), DOOR, "uberbake:DoorChecker.OutOfRange"),
    "zero spacing": (_set(LOCAL, S.PROBE_SPACING, 0.0), LOCAL, "uberbake:ProbeVolumeChecker.BadSpacing"),
    "negative spacing": (_set(LOCAL, S.PROBE_SPACING, -0.25), LOCAL,
                         "uberbake:ProbeVolumeChecker.BadSpacing"),
    "zero min spacing": (_set(GLOBAL, S.PROBE_MIN_SPACING, 0.0), GLOBAL,
                         "uberbake:ProbeVolumeChecker.BadSpacing"),
    "min spacing > max": (_set(GLOBAL, S.PROBE_MIN_SPACING, 8.0), GLOBAL,
                          "uberbake:ProbeVolumeChecker.BadSpacing"),
    "resolution of 1": (_set(LOCAL, S.PROBE_RESOLUTION, Gf.Vec3i(4, 1, 4)), LOCAL,
                        "uberbake:ProbeVolumeChecker.BadResolution"),
    "local volume without extent": (_clear_rel(LOCAL, S.PROBE_TARGETS), LOCAL,
                                    "uberbake:ProbeVolumeChecker.NoExtent"),
    "probe bounds inverted": (_set(GLOBAL, S.PROBE_BOUNDS_MIN, Gf.Vec3f(6, -1, -5)), GLOBAL,
                              "uberbake:ProbeVolumeChecker.EmptyBounds"),
    "unknown probe kind": (_set(GLOBAL, S.PROBE_KIND, "regional"), GLOBAL,
                           "uberbake:ProbeVolumeChecker.UnknownToken"),
    "unknown receive token": (_set("/World/Floor", S.LM_RECEIVE, "lightmaps"), "/World/Floor",
                              "uberbake:LightmapAPIChecker.UnknownToken"),
    "zero texel density": (_set("/World/Floor", S.LM_TEXEL_DENSITY_SCALE, 0.0), "/World/Floor",
                           "uberbake:LightmapAPIChecker.OutOfRange"),
    "negative texel density": (_set("/World/Floor", S.LM_TEXEL_DENSITY_SCALE, -2.0), "/World/Floor",
                               "uberbake:LightmapAPIChecker.OutOfRange"),
    "empty lightmap uv name": (_set("/World/Floor", S.LM_UV_PRIMVAR, ""), "/World/Floor",
                               "uberbake:LightmapAPIChecker.EmptyName"),
    "lightmap api on an xform": (_apply("/World", S.LIGHTMAP_API), "/World",
                                 "uberbake:LightmapAPIChecker.CannotApply"),
    "lightmap api on a light": (_apply("/World/Sun", S.LIGHTMAP_API), "/World/Sun",
                                "uberbake:LightmapAPIChecker.CannotApply"),
    "light api on a scope": (lambda s: s.DefinePrim("/World/Scope", "Scope").ApplyAPI(S.LIGHT_API),
                             "/World/Scope", "uberbake:LightAPIChecker.CannotApply"),
    "unknown direct token": (_set("/World/Lights/Lamp", S.LIGHT_DIRECT, "dynamic"), "/World/Lights/Lamp",
                             "uberbake:LightAPIChecker.UnknownToken"),
    "unknown quality": (_set(SETTINGS, S.SET_QUALITY, "best"), SETTINGS,
                        "uberbake:BakeSettingsChecker.UnknownToken"),
    "unknown encoding": (_set(SETTINGS, S.SET_ENCODING, "hl2"), SETTINGS,
                         "uberbake:BakeSettingsChecker.UnknownToken"),
    "sh order 3": (_set(SETTINGS, S.SET_SH_ORDER, 3), SETTINGS, "uberbake:BakeSettingsChecker.OutOfRange"),
    "negative samples": (_set(SETTINGS, S.SET_SAMPLES, -4), SETTINGS,
                         "uberbake:BakeSettingsChecker.OutOfRange"),
    "max bounces -2": (_set(SETTINGS, S.SET_MAX_BOUNCES, -2), SETTINGS,
                       "uberbake:BakeSettingsChecker.OutOfRange"),
    "negative texels per unit": (_set(SETTINGS, S.SET_TEXELS_PER_UNIT, -1.0), SETTINGS,
                                 "uberbake:BakeSettingsChecker.OutOfRange"),
    "animated opening out of range": (
        lambda s: s.GetPrimAtPath(DOOR).GetAttribute(S.DOOR_DEFAULT_OPENING).Set(3.0, Usd.TimeCode(10)),
        DOOR, "uberbake:DoorChecker.OutOfRange"),
}


@pytest.mark.parametrize("case", sorted(MISUSES))
def test_misuse_is_an_error(case):
    edit, prim, expected = MISUSES[case]
    stage = clean_stage()
    edit(stage)
    issues = validate_stage(stage, usd_validators=False)
    errors = [i for i in issues if i.severity == "error"]
    assert expected in ids(errors, prim), issues
    assert has_errors(issues)
    # Nothing else on the stage is blamed.
    assert {i.prim for i in errors} == {prim}, errors


WARNINGS = {
    "typo in a property name": (
        lambda s: s.GetPrimAtPath("/World/Floor").CreateAttribute("uberbake:recieve",
                                                                  Sdf.ValueTypeNames.Token).Set("none"),
        "/World/Floor", "uberbake:NamespaceChecker.UndefinedProperty"),
    "property without its api schema": (
        lambda s: s.GetPrimAtPath("/World/Lights/Panel").CreateAttribute(
            S.LIGHT_DIRECT, Sdf.ValueTypeNames.Token).Set("runtime"),
        "/World/Lights/Panel", "uberbake:NamespaceChecker.UndefinedProperty"),
    "light in two sets": (
        lambda s: Usd.CollectionAPI(s.GetPrimAtPath("/World/Sets/Sun"), "lights").GetIncludesRel()
        .AddTarget("/World/Lights/Lamp"),
        "/World/Lights/Lamp", "uberbake:StageChecker.LightInSeveralSets"),
    "two settings prims": (lambda s: s.DefinePrim("/World/MoreSettings", S.BAKE_SETTINGS),
                           "/World/MoreSettings", "uberbake:StageChecker.SeveralSettings"),
    "global volume with targets": (
        lambda s: s.GetPrimAtPath(GLOBAL).GetRelationship(S.PROBE_TARGETS).AddTarget("/World/Floor"),
        GLOBAL, "uberbake:ProbeVolumeChecker.IgnoredTargets"),
}


@pytest.mark.parametrize("case", sorted(WARNINGS))
def test_doubtful_use_is_a_warning(case):
    edit, prim, expected = WARNINGS[case]
    stage = clean_stage()
    edit(stage)
    issues = validate_stage(stage, usd_validators=False)
    assert [(i.severity, i.prim, i.validator) for i in issues] == [("warning", prim, expected)], issues
    assert not has_errors(issues)


def test_light_set_membership_follows_the_collection():
    stage = clean_stage()
    # Excluding both lights under /World/Lights empties the set even though includes remain.
    rel = Usd.CollectionAPI(stage.GetPrimAtPath(LAMPS), "lights").GetExcludesRel()
    rel.SetTargets(["/World/Lights/Lamp", "/World/Lights/Panel"])
    assert "uberbake:LightSetChecker.NoLights" in ids(validate_stage(stage, usd_validators=False))
    rel.SetTargets(["/World/Lights/Lamp"])
    assert validate_stage(stage, usd_validators=False) == []


def test_usd_validators_run_too():
    stage = Usd.Stage.CreateInMemory()     # no upAxis / metersPerUnit / defaultPrim
    UsdGeom.Xform.Define(stage, "/World")
    found = ids(validate_stage(stage))
    assert "usdGeomValidators:StageMetadataChecker.MissingUpAxisMetadata" in found
    assert "usdGeomValidators:StageMetadataChecker.MissingMetersPerUnitMetadata" in found
    assert not ids(validate_stage(stage, usd_validators=False))


def test_issues_are_plain_sorted_records():
    stage = clean_stage()
    MISUSES["door without leaf"][0](stage)
    MISUSES["zero spacing"][0](stage)
    issues = validate_stage(stage)
    assert all(isinstance(i, ValidationIssue) and i.severity in V.SEVERITIES for i in issues)
    assert issues == sorted(issues, key=lambda i: (i.prim, i.validator, i.message, i.severity))
    with pytest.raises(AttributeError):
        issues[0].severity = "warning"  # frozen
    assert "uberbake:leaf" in next(i.message for i in issues if i.prim == DOOR)


def test_project_validators_are_registered_with_usd_validation():
    names = V.register_validators()
    registry = UsdValidation.ValidationRegistry()
    assert names and all(registry.HasValidator(n) for n in names)
    by_keyword = {m.name for m in registry.GetValidatorMetadataForKeyword(V.KEYWORD)}
    assert set(names) <= by_keyword
    assert V.register_validators() == names  # idempotent


def test_validate_file_and_open_errors(tmp_path):
    path = tmp_path / "level.usda"
    stage = clean_stage()  # keep the stage alive: it owns its in-memory root layer
    assert stage.GetRootLayer().Export(str(path))
    assert validate_stage(path) == []
    assert validate_stage(str(path)) == []
    with pytest.raises(StageOpenError, match="missing.usda"):
        validate_stage(tmp_path / "missing.usda")
    bad = tmp_path / "broken.usda"
    bad.write_text('#usda 1.0\ndef Xform "A" {\n    float x =\n}\n')
    with pytest.raises(StageOpenError, match="broken.usda"):
        validate_stage(bad)


def test_has_errors():
    warn = ValidationIssue("warning", "/A", "m", "v")
    err = ValidationIssue("error", "/A", "m", "v")
    assert not has_errors([]) and not has_errors([warn]) and has_errors([warn, err])
