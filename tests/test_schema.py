"""The UberBake codeless schemas: generated files current, registration, names and fallbacks.

uberbake/usd_io/schema.py spells every name; schemas/schema.usda is the source of
the schema; usd_plugins/ is generated from it. These tests tie the three together.
"""
import importlib.util
import json
import math
import pathlib
import shutil
import subprocess
import sys
import textwrap

import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

import uberbake
from uberbake.usd_io import schema as S

from conftest import REPO

SCHEMA_SRC = REPO / "schemas" / "schema.usda"
PLUGIN_DIR = REPO / "usd_plugins"
GENERATOR = REPO / "scripts" / "generate_schema.py"

TYPED = (S.LIGHT_SET, S.DOOR, S.PROBE_VOLUME, S.BAKE_SETTINGS)
APIS = (S.LIGHT_API, S.LIGHTMAP_API)

# Every uberbake: property in schema.py -> (schema(s) defining it, fallback).
# REL marks a relationship; NONE an attribute with no fallback.
REL, NONE = object(), object()
EXPECTED = {
    S.LIGHT_SET_DYNAMIC: ((S.LIGHT_SET,), True),
    S.LIGHT_SET_DEFAULT_WEIGHT: ((S.LIGHT_SET,), Gf.Vec3f(1, 1, 1)),
    S.LIGHT_SET_THRESHOLD: ((S.LIGHT_SET, S.DOOR), 0.001),
    S.LIGHT_SET_MAX_DROPPED: ((S.LIGHT_SET,), 0.01),
    S.LIGHT_DIRECT: ((S.LIGHT_API,), S.DIRECT_BAKED),
    S.DOOR_LEAF: ((S.DOOR,), REL),
    S.DOOR_OPENING_MIN: ((S.DOOR,), NONE),
    S.DOOR_OPENING_MAX: ((S.DOOR,), NONE),
    S.DOOR_DEFAULT_OPENING: ((S.DOOR,), 0.0),
    S.PROBE_KIND: ((S.PROBE_VOLUME,), S.PROBE_LOCAL),
    S.PROBE_BOUNDS_MIN: ((S.PROBE_VOLUME,), NONE),
    S.PROBE_BOUNDS_MAX: ((S.PROBE_VOLUME,), NONE),
    S.PROBE_TARGETS: ((S.PROBE_VOLUME,), REL),
    S.PROBE_SPACING: ((S.PROBE_VOLUME,), 0.25),
    S.PROBE_RESOLUTION: ((S.PROBE_VOLUME,), Gf.Vec3i(0, 0, 0)),
    S.PROBE_MIN_SPACING: ((S.PROBE_VOLUME,), 0.5),
    S.PROBE_MAX_SPACING: ((S.PROBE_VOLUME,), 4.0),
    S.LM_RECEIVE: ((S.LIGHTMAP_API,), S.RECEIVE_LIGHTMAP),
    S.LM_TEXEL_DENSITY_SCALE: ((S.LIGHTMAP_API,), 1.0),
    S.LM_UV_PRIMVAR: ((S.LIGHTMAP_API,), S.DEFAULT_LIGHTMAP_UV),
    S.LM_CASTS_SHADOWS: ((S.LIGHTMAP_API,), True),
    S.SET_QUALITY: ((S.BAKE_SETTINGS,), "medium"),
    S.SET_SAMPLES: ((S.BAKE_SETTINGS,), 0),
    S.SET_MAX_BOUNCES: ((S.BAKE_SETTINGS,), -1),
    S.SET_SEED: ((S.BAKE_SETTINGS,), 0),
    S.SET_SH_ORDER: ((S.BAKE_SETTINGS,), 1),
    S.SET_TEXELS_PER_UNIT: ((S.BAKE_SETTINGS,), 0.0),
    S.SET_ENCODING: ((S.BAKE_SETTINGS,), "ahd"),
    S.SET_OUTPUT_LAYER: ((S.BAKE_SETTINGS,), Sdf.AssetPath("")),
    S.SET_IMAGE_DIR: ((S.BAKE_SETTINGS,), "lightmaps"),
}
# Door threshold has the same name as the light set's; schema.py spells it twice.
assert S.DOOR_THRESHOLD == S.LIGHT_SET_THRESHOLD

ALLOWED_TOKENS = {
    S.LIGHT_DIRECT: {S.DIRECT_BAKED, S.DIRECT_RUNTIME},
    S.PROBE_KIND: {S.PROBE_LOCAL, S.PROBE_GLOBAL},
    S.LM_RECEIVE: set(S.RECEIVE_MODES),
    S.SET_QUALITY: {"draft", "medium", "high", "ultra"},
    S.SET_ENCODING: {"ahd", "sh"},
}


def _definition(name):
    reg = Usd.SchemaRegistry()
    if name in APIS:
        return reg.FindAppliedAPIPrimDefinition(name)
    return reg.FindConcretePrimDefinition(name)


def _load_generator():
    spec = importlib.util.spec_from_file_location("generate_schema", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_fresh(code):
    """Run code in a fresh interpreter; return its last stdout line parsed as JSON."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- generation


def test_generated_files_are_current():
    proc = subprocess.run([sys.executable, str(GENERATOR), "--check"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_check_detects_stale_files(tmp_path):
    for name in ("plugInfo.json", "generatedSchema.usda"):
        shutil.copy(PLUGIN_DIR / name, tmp_path / name)
    gen = _load_generator()
    assert gen.main(["--check", "--out", str(tmp_path)]) == 0
    stale = tmp_path / "generatedSchema.usda"
    stale.write_text(stale.read_text().replace('"lightmaps"', '"images"'))
    assert gen.main(["--check", "--out", str(tmp_path)]) == 1
    (tmp_path / "plugInfo.json").unlink()
    assert gen.main(["--check", "--out", str(tmp_path)]) == 1
    gen.main(["--out", str(tmp_path)])           # regenerate: current again
    assert gen.main(["--check", "--out", str(tmp_path)]) == 0


def test_plug_info_has_no_placeholders_and_is_the_registered_one():
    text = (PLUGIN_DIR / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text
    from pxr import Plug

    plugin = Plug.Registry().GetPluginWithName("uberbake")
    assert plugin is not None
    # Editable install: the repo folder itself; regular install: a copy in site-packages,
    # which must hold the same files.
    registered = pathlib.Path(plugin.resourcePath).resolve()
    assert registered == pathlib.Path(uberbake.plugin_dir()).resolve()
    for name in ("plugInfo.json", "generatedSchema.usda"):
        assert (registered / name).read_text() == (PLUGIN_DIR / name).read_text(), name


def test_every_class_and_property_in_the_source_has_a_doc():
    layer = Sdf.Layer.OpenAsAnonymous(str(SCHEMA_SRC))
    classes = [p for p in layer.rootPrims if p.name != "GLOBAL"]
    assert {p.name for p in classes} == set(TYPED + APIS)
    for prim in classes:
        assert len(prim.documentation.split()) >= 5, prim.name
        assert prim.properties, prim.name
        for prop in prim.properties:
            assert len(prop.documentation.split()) >= 5, f"{prim.name}.{prop.name}"
    glob = layer.GetPrimAtPath("/GLOBAL").customData
    assert glob["libraryName"] == "uberbake" and glob["skipCodeGeneration"] is True


# --------------------------------------------------------------------------- registration


def test_fresh_interpreter_knows_the_schemas_after_import():
    found = _run_fresh(f"""
        import json, uberbake
        from pxr import Usd
        reg = Usd.SchemaRegistry()
        out = {{}}
        for name in {list(TYPED)!r}:
            out[name] = [reg.FindConcretePrimDefinition(name) is not None,
                         reg.IsConcrete(Usd.SchemaRegistry.GetTypeFromSchemaTypeName(name))]
        for name in {list(APIS)!r}:
            t = Usd.SchemaRegistry.GetTypeFromSchemaTypeName(name)
            out[name] = [reg.FindAppliedAPIPrimDefinition(name) is not None,
                         Usd.SchemaRegistry.GetSchemaKind(t) == Usd.SchemaKind.SingleApplyAPI]
        stage = Usd.Stage.CreateInMemory()
        out["prim"] = stage.DefinePrim("/D", "UberDoor").IsA(Usd.SchemaRegistry.GetTypeFromSchemaTypeName("UberDoor"))
        print(json.dumps(out))
    """)
    assert found == {**{n: [True, True] for n in TYPED + APIS}, "prim": True}


def test_registering_after_the_schema_registry_is_built_does_not_work():
    # The reason uberbake registers in its __init__: a late RegisterPlugins
    # "succeeds" but the definitions stay missing for the life of the process.
    found = _run_fresh(f"""
        import json
        from pxr import Plug, Usd
        reg = Usd.SchemaRegistry()
        Plug.Registry().RegisterPlugins({str(PLUGIN_DIR)!r})
        late = reg.FindConcretePrimDefinition("UberLightSet") is not None
        print(json.dumps({{"plugin": Plug.Registry().GetPluginWithName("uberbake") is not None,
                           "late": late}}))
    """)
    assert found == {"plugin": True, "late": False}


# --------------------------------------------------------------------------- names and fallbacks


def test_every_schema_py_property_is_covered_here():
    names = {v for k, v in vars(S).items() if isinstance(v, str) and v.startswith(S.NS) and k != "NS"}
    assert names == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_property_is_registered_with_its_fallback(name):
    schemas, fallback = EXPECTED[name]
    for schema_name in schemas:
        definition = _definition(schema_name)
        assert definition is not None, schema_name
        if fallback is REL:
            assert definition.GetRelationshipDefinition(name), (schema_name, name)
            continue
        attr = definition.GetAttributeDefinition(name)
        assert attr, (schema_name, name)
        value = definition.GetAttributeFallbackValue(name)
        if fallback is NONE:
            assert value is None, (schema_name, name, value)
        elif isinstance(fallback, float):
            assert math.isclose(value, fallback, rel_tol=1e-6), (schema_name, name, value)
        else:
            assert value == fallback, (schema_name, name, value)
        if name in ALLOWED_TOKENS:
            assert set(attr.GetMetadata("allowedTokens")) == ALLOWED_TOKENS[name]


def test_typed_schemas_inherit_what_they_should():
    for name in (S.DOOR, S.PROBE_VOLUME):
        props = _definition(name).GetPropertyNames()
        assert "xformOpOrder" in props and "visibility" in props  # flattened Xformable
    ls = _definition(S.LIGHT_SET)
    assert "CollectionAPI:lights" in ls.GetAppliedAPISchemas()
    for suffix in ("includes", "excludes", "expansionRule", "membershipExpression"):
        assert f"collection:{S.LIGHT_SET_COLLECTION}:{suffix}" in ls.GetPropertyNames()


def test_prims_of_each_type_get_their_fallbacks():
    stage = Usd.Stage.CreateInMemory()
    prims = {name: stage.DefinePrim(f"/{name}", name) for name in TYPED}
    mesh = UsdGeom.Mesh.Define(stage, "/Mesh").GetPrim()
    light = UsdLux.SphereLight.Define(stage, "/Light").GetPrim()
    mesh.ApplyAPI(S.LIGHTMAP_API)
    light.ApplyAPI(S.LIGHT_API)
    assert mesh.HasAPI(S.LIGHTMAP_API) and light.HasAPI(S.LIGHT_API)
    prims[S.LIGHTMAP_API], prims[S.LIGHT_API] = mesh, light
    for name, (schemas, fallback) in EXPECTED.items():
        for schema_name in schemas:
            prim = prims[schema_name]
            if fallback is REL:
                assert prim.GetRelationship(name), name
                continue
            attr = prim.GetAttribute(name)
            assert attr and not attr.HasAuthoredValue(), name
            value = attr.Get()
            if fallback is NONE:
                assert value is None
            elif isinstance(fallback, float):
                assert math.isclose(value, fallback, rel_tol=1e-6), name
            else:
                assert value == fallback, name
    assert prims[S.DOOR].IsA(UsdGeom.Xformable) and prims[S.PROBE_VOLUME].IsA(UsdGeom.Xformable)
    collection = Usd.CollectionAPI(prims[S.LIGHT_SET], S.LIGHT_SET_COLLECTION)
    assert collection and collection.GetExpansionRuleAttr().Get() == "expandPrims"


def test_api_schemas_say_where_they_apply():
    stage = Usd.Stage.CreateInMemory()
    mesh = UsdGeom.Mesh.Define(stage, "/Mesh").GetPrim()
    cube = UsdGeom.Cube.Define(stage, "/Cube").GetPrim()
    xform = UsdGeom.Xform.Define(stage, "/Xform").GetPrim()
    mesh_light = UsdGeom.Xform.Define(stage, "/XformLight").GetPrim()
    UsdLux.LightAPI.Apply(mesh_light)
    lights = [UsdLux.SphereLight.Define(stage, "/Sphere").GetPrim(),
              UsdLux.DistantLight.Define(stage, "/Distant").GetPrim(),
              UsdLux.DomeLight.Define(stage, "/Dome").GetPrim(),
              UsdLux.RectLight.Define(stage, "/Rect").GetPrim()]

    def can(prim, api):
        result = prim.CanApplyAPI(api)
        return result if isinstance(result, bool) else bool(result[0])

    assert can(mesh, S.LIGHTMAP_API) and can(cube, S.LIGHTMAP_API)
    assert not can(xform, S.LIGHTMAP_API) and not any(can(p, S.LIGHTMAP_API) for p in lights)
    assert all(can(p, S.LIGHT_API) for p in lights + [mesh, mesh_light])
    assert not can(xform, S.LIGHT_API)
