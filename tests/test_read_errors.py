"""Every bad input the reader rejects raises the right error naming the file and the prim."""
import os

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from uberbake import errors
from uberbake.usd_io import schema
from uberbake.usd_io.read import open_stage, read_stage


def quad(stage, path):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    return m


def saved(tmp_path, build, name="s.usda"):
    s = Usd.Stage.CreateNew(str(tmp_path / name))
    build(s)
    s.Save()
    return str(tmp_path / name)


def raises(exc, path, prim, file_name=None, **kw):
    with pytest.raises(exc) as info:
        read_stage(path, **kw)
    msg = str(info.value)
    assert (file_name or os.path.basename(path)) in msg and (prim is None or f"<{prim}>" in msg), msg
    return info.value


# --------------------------------------------------------------------- opening


def test_open_missing_malformed_directory_mask(tmp_path):
    with pytest.raises(errors.StageOpenError, match="nope.usda.*no such file"):
        open_stage(str(tmp_path / "nope.usda"))
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\ndef Xform \"A\" {\n  this is not usd\n")
    with pytest.raises(errors.StageOpenError, match="bad.usda"):
        open_stage(str(bad))
    garbage = tmp_path / "garbage.usdc"
    garbage.write_bytes(b"\x00\x01not a crate file")
    with pytest.raises(errors.StageOpenError, match="garbage.usdc"):
        read_stage(str(garbage))
    with pytest.raises(errors.StageOpenError, match="directory"):
        open_stage(str(tmp_path))
    good = saved(tmp_path, lambda s: quad(s, "/Q"))
    with pytest.raises(errors.StageOpenError, match="population mask"):
        open_stage(good, population_mask=["not a path"])


def test_unresolved_reference_warns_or_raises_when_strict(tmp_path):
    def build(s):
        quad(s, "/Q")
        s.DefinePrim("/Ref").GetReferences().AddReference("./missing_asset.usda")
        s.DefinePrim("/Pay").GetPayloads().AddPayload("./missing_payload.usda")
    path = saved(tmp_path, build)
    scene = read_stage(path)
    msgs = [(d.severity, d.prim, d.message) for d in scene.diagnostics]
    assert any(sev == "warning" and prim == "/Ref" and "missing_asset.usda" in m for sev, prim, m in msgs), msgs
    assert any(prim == "/Pay" and "missing_payload.usda" in m for _, prim, m in msgs), msgs
    assert len(scene.meshes) == 1
    err = raises(errors.CompositionError, path, None, strict=True)
    assert err.prim in ("/Ref", "/Pay")


# --------------------------------------------------------------------- geometry


@pytest.mark.parametrize("case,match", [
    ("nan_points", "non-finite"),
    ("inf_points", "non-finite"),
    ("count_mismatch", "faceVertexCounts sums to 5"),
    ("index_range", "out of range"),
    ("negative_index", "out of range"),
    ("negative_count", "negative"),
])
def test_geometry_errors_name_the_defining_layer(tmp_path, case, match):
    # the bad mesh lives in a referenced asset: the error must name that file
    def asset(s):
        root = UsdGeom.Xform.Define(s, "/Asset")
        s.SetDefaultPrim(root.GetPrim())
        m = quad(s, "/Asset/Geo")
        if case == "nan_points":
            m.GetPointsAttr().Set([(0, 0, 0), (1, float("nan"), 0), (1, 1, 0), (0, 1, 0)])
        elif case == "inf_points":
            m.GetPointsAttr().Set([(0, 0, 0), (1, 0, 0), (1, float("inf"), 0), (0, 1, 0)])
        elif case == "count_mismatch":
            m.GetFaceVertexCountsAttr().Set([5])
        elif case == "index_range":
            m.GetFaceVertexIndicesAttr().Set([0, 1, 2, 4])
        elif case == "negative_index":
            m.GetFaceVertexIndicesAttr().Set([0, 1, 2, -1])
        elif case == "negative_count":
            m.GetFaceVertexCountsAttr().Set([6, -2])
    saved(tmp_path, asset, "asset.usda")
    path = saved(tmp_path, lambda s: s.DefinePrim("/World/Thing").GetReferences().AddReference("./asset.usda"))
    err = raises(errors.GeometryError, path, "/World/Thing/Geo", file_name="asset.usda")
    assert err.file.endswith("asset.usda") and match in str(err), str(err)


# --------------------------------------------------------------------- lights


@pytest.mark.parametrize("attr,value,match", [
    ("inputs:intensity", -1.0, "intensity"),
    ("inputs:intensity", float("nan"), "intensity"),
    ("inputs:intensity", float("inf"), "intensity"),
    ("inputs:exposure", float("inf"), "exposure"),
    ("inputs:color", Gf.Vec3f(1, -0.5, 1), "color"),
    ("inputs:width", 0.0, "zero world-space size"),
    ("inputs:width", -2.0, "width"),
])
def test_light_errors(tmp_path, attr, value, match):
    def build(s):
        L = UsdLux.RectLight.Define(s, "/Lights/Key")
        UsdLux.LightAPI(L).CreateNormalizeAttr(True)
        L.GetPrim().GetAttribute(attr).Set(value)
    path = saved(tmp_path, build)
    err = raises(errors.LightError, path, "/Lights/Key")
    assert match in str(err)


def test_mesh_light_negative_intensity(tmp_path):
    def build(s):
        m = quad(s, "/Panel")
        UsdLux.MeshLightAPI.Apply(m.GetPrim())
        UsdLux.LightAPI(m.GetPrim()).CreateIntensityAttr(-3.0)
    raises(errors.LightError, saved(tmp_path, build), "/Panel")


# --------------------------------------------------------------------- schema values


def _attr(prim, name, type_name, value):
    prim.CreateAttribute(name, type_name).Set(value)


SCHEMA_CASES = {
    "receive_token": lambda s: _attr(quad(s, "/Bad").GetPrim(), schema.LM_RECEIVE, Sdf.ValueTypeNames.Token, "sometimes"),
    "density_zero": lambda s: _attr(quad(s, "/Bad").GetPrim(), schema.LM_TEXEL_DENSITY_SCALE,
                                    Sdf.ValueTypeNames.Float, 0.0),
    "density_negative": lambda s: _attr(quad(s, "/Bad").GetPrim(), schema.LM_TEXEL_DENSITY_SCALE,
                                        Sdf.ValueTypeNames.Float, -1.0),
    "probe_spacing": lambda s: _attr(s.DefinePrim("/Bad", schema.PROBE_VOLUME), schema.PROBE_SPACING,
                                     Sdf.ValueTypeNames.Float, -0.5),
    "probe_kind": lambda s: _attr(s.DefinePrim("/Bad", schema.PROBE_VOLUME), schema.PROBE_KIND,
                                  Sdf.ValueTypeNames.Token, "everywhere"),
    "probe_max_below_min": lambda s: (
        _attr(s.DefinePrim("/Bad", schema.PROBE_VOLUME), schema.PROBE_KIND, Sdf.ValueTypeNames.Token, "global"),
        _attr(s.GetPrimAtPath("/Bad"), schema.PROBE_MAX_SPACING, Sdf.ValueTypeNames.Float, 0.1)),
    "set_threshold": lambda s: _attr(s.DefinePrim("/Bad", schema.LIGHT_SET), schema.LIGHT_SET_THRESHOLD,
                                     Sdf.ValueTypeNames.Float, -1e-3),
    "set_dropped": lambda s: _attr(s.DefinePrim("/Bad", schema.LIGHT_SET), schema.LIGHT_SET_MAX_DROPPED,
                                   Sdf.ValueTypeNames.Float, 1.5),
    "door_threshold": lambda s: (
        _attr(s.DefinePrim("/Bad", schema.DOOR), schema.DOOR_THRESHOLD, Sdf.ValueTypeNames.Float, -1.0),
        _attr(s.GetPrimAtPath("/Bad"), schema.DOOR_OPENING_MIN, Sdf.ValueTypeNames.Point3f, Gf.Vec3f(0, 0, 0)),
        _attr(s.GetPrimAtPath("/Bad"), schema.DOOR_OPENING_MAX, Sdf.ValueTypeNames.Point3f, Gf.Vec3f(1, 1, 1))),
    "door_box_inverted": lambda s: (
        _attr(s.DefinePrim("/Bad", schema.DOOR), schema.DOOR_OPENING_MIN, Sdf.ValueTypeNames.Point3f, Gf.Vec3f(2, 0, 0)),
        _attr(s.GetPrimAtPath("/Bad"), schema.DOOR_OPENING_MAX, Sdf.ValueTypeNames.Point3f, Gf.Vec3f(1, 1, 1))),
    "door_no_opening": lambda s: s.DefinePrim("/Bad", schema.DOOR),
    "light_direct": lambda s: _attr(UsdLux.SphereLight.Define(s, "/Bad").GetPrim(), schema.LIGHT_DIRECT,
                                    Sdf.ValueTypeNames.Token, "sometimes"),
    "settings_quality": lambda s: _attr(s.DefinePrim("/Bad", schema.BAKE_SETTINGS), schema.SET_QUALITY,
                                        Sdf.ValueTypeNames.Token, "insane"),
    "settings_sh": lambda s: _attr(s.DefinePrim("/Bad", schema.BAKE_SETTINGS), schema.SET_SH_ORDER,
                                   Sdf.ValueTypeNames.Int, 3),
}


@pytest.mark.parametrize("case", sorted(SCHEMA_CASES))
def test_schema_values_out_of_range(tmp_path, case):
    path = saved(tmp_path, SCHEMA_CASES[case])
    err = raises(errors.SchemaValueError, path, "/Bad")
    assert "uberbake:" in str(err)


def test_degenerate_only_mesh_is_dropped_with_warning(tmp_path):
    def build(s):
        m = UsdGeom.Mesh.Define(s, "/Flat")
        m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (2, 0, 0)])
        m.CreateFaceVertexCountsAttr([3])
        m.CreateFaceVertexIndicesAttr([0, 1, 2])
        quad(s, "/Ok")
    scene = read_stage(saved(tmp_path, build))
    assert [m.path for m in scene.meshes] == ["/Ok"]
    flat = [d for d in scene.diagnostics if d.prim == "/Flat"]
    assert flat and all(d.severity == "warning" for d in flat)
    assert np.all(np.isfinite(scene.tri_vertices))
