"""read_stage: geometry, normals, UVs, transforms, instancing, composition, materials, schema prims."""
import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from uberbake import errors
from uberbake import scene as sc
from uberbake.describe import describe_scene, format_describe
from uberbake.settings import BakeSettings
from uberbake.usd_io import schema
from uberbake.usd_io.read import open_stage, read_stage


def add_mesh(stage, path, points, counts, indices, scheme="none", **extra):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    m.CreateFaceVertexCountsAttr(list(counts))
    m.CreateFaceVertexIndicesAttr(list(indices))
    m.CreateSubdivisionSchemeAttr(scheme)
    for k, v in extra.items():
        m.GetPrim().GetAttribute(k).Set(v)
    return m


def unit_quad(stage, path, z=0.0):
    return add_mesh(stage, path, [(0, 0, z), (1, 0, z), (1, 1, z), (0, 1, z)], [4], [0, 1, 2, 3])


def geometric_normals(v):
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.fixture
def new_stage(tmp_path):
    def make(name="s.usda"):
        return Usd.Stage.CreateNew(str(tmp_path / name))
    return make


def test_ngon_fan_triangulation_holes_and_degenerates(new_stage):
    s = new_stage()
    # pentagon, quad, triangle, a hole quad, a 2-vertex face, a zero-area triangle
    pts = [(0, 0, 0), (2, 0, 0), (3, 1, 0), (1, 2, 0), (-1, 1, 0),
           (5, 0, 0), (6, 0, 0), (6, 1, 0), (5, 1, 0), (8, 0, 0), (9, 0, 0), (10, 0, 0)]
    counts = [5, 4, 3, 4, 2, 3]
    idx = [0, 1, 2, 3, 4, 5, 6, 7, 8, 5, 6, 7, 5, 6, 7, 8, 0, 1, 9, 10, 11]
    m = add_mesh(s, "/M", pts, counts, idx)
    m.CreateHoleIndicesAttr([3])
    scene = read_stage(s)
    (md,) = scene.meshes
    assert md.n_triangles == 3 + 2 + 1
    np.testing.assert_array_equal(md.face_of_triangle, [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(md.triangles[:3], [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    assert md.dropped_faces == 2      # the 2-vertex face and the collinear triangle; holes not counted
    assert any("degenerate" in d.message and d.prim == "/M" for d in scene.diagnostics)
    # areas preserved: pentagon area by shoelace
    v = scene.tri_vertices
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    x, y = np.array([0, 2, 3, 1, -1.0]), np.array([0, 0, 1, 2, 1.0])
    shoelace = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area[:3].sum() == pytest.approx(shoelace)
    assert area[3:5].sum() == pytest.approx(1.0)


def test_winding_orientation_and_negative_scale(new_stage):
    s = new_stage()
    unit_quad(s, "/R")
    left = unit_quad(s, "/L")
    left.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    mir = unit_quad(s, "/Mirror")
    UsdGeom.Xformable(mir).AddScaleOp().Set(Gf.Vec3f(-1, 1, 1))
    scene = read_stage(s)
    by = {m.path: m for m in scene.meshes}
    for path, expect_z in (("/R", 1.0), ("/L", -1.0), ("/Mirror", 1.0)):
        i = [m.path for m in scene.meshes].index(path)
        v = scene.tri_vertices[scene.tri_mesh == i]
        ng = geometric_normals(v)
        np.testing.assert_allclose(ng[:, 2], expect_z, err_msg=path)
        # shading normals agree with the front face (world normal = n @ inv(A).T)
        A = by[path].instances[0][:3, :3]
        wn = by[path].normals.reshape(-1, 3) @ np.linalg.inv(A).T
        np.testing.assert_allclose(wn[:, 2], expect_z, atol=1e-6, err_msg=path)


def test_normals_authored_interpolations_and_computed(new_stage):
    s = new_stage()
    # two triangles folded along the x axis: a "roof"
    pts = [(0, 0, 0), (1, 0, 0), (1, 1, 1), (0, 1, 1), (1, -1, 1), (0, -1, 1)]
    fv = add_mesh(s, "/FaceVarying", pts, [4], [0, 1, 2, 3])
    fv.CreateNormalsAttr([(0, 0, 2)] * 4)
    fv.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    uni = add_mesh(s, "/Uniform", pts, [4], [0, 1, 2, 3])
    pv = UsdGeom.PrimvarsAPI(uni).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.uniform)
    pv.Set([(1, 0, 0), (0, 1, 0)])
    pv.SetIndices([1])  # indexed primvar: the single face takes element 1
    smooth = add_mesh(s, "/Smooth", pts, [4, 4], [0, 1, 2, 3, 5, 4, 1, 0], scheme="catmullClark")
    facet = add_mesh(s, "/Faceted", pts, [4, 4], [0, 1, 2, 3, 5, 4, 1, 0], scheme="none")
    del smooth, facet
    scene = read_stage(s)
    by = {m.path: m for m in scene.meshes}
    np.testing.assert_allclose(by["/FaceVarying"].normals, np.tile([0, 0, 1.0], (2, 3, 1)))
    np.testing.assert_allclose(by["/Uniform"].normals, np.tile([0, 1.0, 0], (2, 3, 1)))
    # faceted: per face normals, the two faces at +-45 degrees
    fn = by["/Faceted"].normals
    np.testing.assert_allclose(fn[by["/Faceted"].face_of_triangle == 0], np.tile([0, -1, 1] / np.sqrt(2), (2, 3, 1)),
                               atol=1e-6)
    # smooth: the shared edge vertices (0 and 1) average to +z
    sm = by["/Smooth"]
    on_edge = np.isin(sm.triangles, [0, 1])
    np.testing.assert_allclose(sm.normals[on_edge], np.tile([0, 0, 1.0], (on_edge.sum(), 1)), atol=1e-6)
    assert np.all(np.isfinite(sm.normals))


def test_uv_sets_indexed_and_vertex(new_stage):
    s = new_stage()
    m = unit_quad(s, "/Q")
    api = UsdGeom.PrimvarsAPI(m)
    st = api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    st.SetIndices([3, 2, 1, 0])
    uv2 = api.CreatePrimvar("uv2", Sdf.ValueTypeNames.Float2Array, UsdGeom.Tokens.vertex)
    uv2.Set([(0.1, 0.1), (0.2, 0.1), (0.2, 0.2), (0.1, 0.2)])
    api.CreatePrimvar("notuv", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set([1, 2, 3, 4])
    (md,) = read_stage(s).meshes
    assert set(md.uv_sets) == {"st", "uv2"}
    assert md.uv_sets["st"].shape == (2, 3, 2) and md.uv_sets["st"].dtype == np.float32
    flat_st = np.array([(0, 1), (1, 1), (1, 0), (0, 0)], np.float32)  # after indices
    np.testing.assert_allclose(md.uv_sets["st"][0], flat_st[[0, 1, 2]])
    np.testing.assert_allclose(md.uv_sets["st"][1], flat_st[[0, 2, 3]])
    pts_uv = np.array([(0.1, 0.1), (0.2, 0.1), (0.2, 0.2), (0.1, 0.2)], np.float32)
    np.testing.assert_allclose(md.uv_sets["uv2"], pts_uv[md.triangles])



def test_meshes_sharing_property_names_share_what_the_names_say(new_stage):
    """The walk derives flags once per distinct list of authored property names (_Props);
    meshes with other lists (an indexed st, a lightmap setting, a second UV set) get their own."""
    from uberbake.usd_io.read import _Props

    s = new_stage()
    uv = [(0, 0), (1, 0), (1, 1), (0, 1)]
    for i, (indexed, extra_uv, lm) in enumerate([(False, False, False), (False, False, False), (True, False, False),
                                                 (False, True, False), (False, False, True)]):
        m = unit_quad(s, f"/M{i}", z=float(i))
        api = UsdGeom.PrimvarsAPI(m)
        st = api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        st.Set(uv[::-1] if indexed else uv)
        if indexed:
            st.SetIndices([3, 2, 1, 0])
        if extra_uv:
            api.CreatePrimvar("uv2", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(uv)
        m.CreateDisplayColorAttr([(0.2, 0.4, 0.6)])
        if lm:
            from uberbake.usd_io.authoring import set_lightmap_settings
            set_lightmap_settings(m.GetPrim(), texel_density_scale=3.0)
    scene = read_stage(s)
    assert [sorted(m.uv_sets) for m in scene.meshes] == [["st"], ["st"], ["st"], ["st", "uv2"], ["st"]]
    for m in scene.meshes:            # the indexed st flattens to the same corners as the plain one
        np.testing.assert_array_equal(m.uv_sets["st"], scene.meshes[0].uv_sets["st"])
    assert [m.texel_density_scale for m in scene.meshes] == [1.0, 1.0, 1.0, 1.0, 3.0]
    p = _Props(("points", "primvars:displayColor", "primvars:st", "primvars:st:indices", "primvars:uv2",
                "material:binding:preview", schema.LM_RECEIVE))
    assert p.uv == (("primvars:st", "st", True), ("primvars:uv2", "uv2", False))
    assert p.points and p.display_color and p.binding and not p.lm_default and not p.counts
    assert _Props(("points", "primvars:st")).lm_default and not _Props(("points",)).binding

def test_transforms_row_vector_and_flat_arrays(new_stage):
    s = new_stage()
    parent = UsdGeom.Xform.Define(s, "/P")
    parent.AddTranslateOp().Set(Gf.Vec3d(10, 0, 0))
    q = unit_quad(s, "/P/Q")
    q.AddRotateZOp().Set(90.0)
    q.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))
    scene = read_stage(s)
    (md,) = scene.meshes
    M = md.instances[0]
    assert M.shape == (4, 4)
    np.testing.assert_allclose(M[3, :3], [10, 0, 0])
    # point (1,0,0) -> scale 2 -> rotate 90 about z -> (0,2,0) -> translate -> (10,2,0)
    p = np.array([1.0, 0, 0, 1]) @ M
    np.testing.assert_allclose(p[:3], [10, 2, 0], atol=1e-12)
    np.testing.assert_allclose(scene.tri_vertices, (md.points[md.triangles] @ M[:3, :3]) + M[3, :3])
    assert scene.tri_vertices.dtype == np.float64
    np.testing.assert_array_equal(scene.tri_local, [0, 1])
    np.testing.assert_allclose(scene.bounds_min, [8, 0, 0], atol=1e-12)
    np.testing.assert_allclose(scene.bounds_max, [10, 2, 0], atol=1e-12)


def _instanced_stage(s, n=4):
    proto = UsdGeom.Xform.Define(s, "/Protos/Chair")
    s.GetPrimAtPath("/Protos").SetSpecifier(Sdf.SpecifierClass)
    unit_quad(s, "/Protos/Chair/Seat")
    add_mesh(s, "/Protos/Chair/Back", [(0, 0, 0), (1, 0, 0), (0, 0, 1)], [3], [0, 1, 2])
    del proto
    for i in range(n):
        x = UsdGeom.Xform.Define(s, f"/World/Chair{i}")
        x.GetPrim().GetReferences().AddInternalReference("/Protos/Chair")
        x.GetPrim().SetInstanceable(True)
        x.AddTranslateOp().Set(Gf.Vec3d(3 * i, 0, 0))


def test_instances_read_once(new_stage):
    s = new_stage()
    _instanced_stage(s, n=4)
    scene = read_stage(s)
    assert len(scene.meshes) == 2
    for md in scene.meshes:
        assert md.prototype is not None and md.prototype.startswith("/__Prototype")
        assert md.instances.shape == (4, 4, 4)
        assert md.instance_paths == tuple(f"/World/Chair{i}" for i in range(4))
        assert md.path.startswith("/World/Chair0/")
        np.testing.assert_allclose(md.instances[:, 3, 0], [0, 3, 6, 9])
    assert scene.n_triangles == 4 * (2 + 1)
    seat = [i for i, m in enumerate(scene.meshes) if m.path.endswith("Seat")][0]
    sel = scene.tri_mesh == seat
    np.testing.assert_array_equal(np.unique(scene.tri_instance[sel]), [0, 1, 2, 3])
    np.testing.assert_allclose(scene.tri_vertices[sel & (scene.tri_instance == 2)][0, 0], [6, 0, 0])


def test_instanceable_mesh_prims_are_read(new_stage, tmp_path):
    """An instanceable Mesh (a referenced mesh asset marked instanceable): USD shares only its
    descendants through the prototype, so each instance's own geometry is read as its own mesh;
    an instanceable mesh inside an instanced prop is read once per placement of the prop."""
    a = Usd.Stage.CreateNew(str(tmp_path / "quad.usda"))
    a.SetDefaultPrim(unit_quad(a, "/Quad").GetPrim())
    a.Save()
    s = new_stage()
    for i in range(3):
        q = s.DefinePrim(f"/World/Q{i}")
        q.GetReferences().AddReference(str(tmp_path / "quad.usda"))
        q.SetInstanceable(True)
        UsdGeom.Xformable(q).AddTranslateOp().Set(Gf.Vec3d(2 * i, 0, 0))
    prop = UsdGeom.Xform.Define(s, "/Protos/Prop")
    s.GetPrimAtPath("/Protos").SetSpecifier(Sdf.SpecifierClass)
    inner = s.DefinePrim("/Protos/Prop/Tile")
    inner.GetReferences().AddReference(str(tmp_path / "quad.usda"))
    inner.SetInstanceable(True)
    del prop
    for k in range(2):
        x = UsdGeom.Xform.Define(s, f"/World/Prop{k}")
        x.GetPrim().GetReferences().AddInternalReference("/Protos/Prop")
        x.GetPrim().SetInstanceable(True)
        x.AddTranslateOp().Set(Gf.Vec3d(0, 10 * (k + 1), 0))
    scene = read_stage(s)
    plain = sorted(m.path for m in scene.meshes if m.prototype is None)
    assert plain == ["/World/Q0", "/World/Q1", "/World/Q2"]
    (tile,) = [m for m in scene.meshes if m.prototype is not None]
    assert tile.instance_paths == ("/World/Prop0", "/World/Prop1")
    np.testing.assert_allclose(sorted(tile.instances[:, 3, 1]), [10, 20])
    assert scene.n_triangles == 2 * (3 + 2)
    q1 = [i for i, m in enumerate(scene.meshes) if m.path == "/World/Q1"][0]
    np.testing.assert_allclose(scene.tri_vertices[scene.tri_mesh == q1].reshape(-1, 3).min(0), [2, 0, 0])
    assert not any("GeomSubset" in d.message for d in scene.diagnostics)
    # a GeomSubset under the referenced mesh ends up in the prototype: named in a warning
    a = Usd.Stage.Open(str(tmp_path / "quad.usda"))
    UsdGeom.Subset.Define(a, "/Quad/Half").CreateIndicesAttr([0])
    a.Save()
    scene = read_stage(s)
    warned = sorted(d.prim for d in scene.diagnostics if "GeomSubset(s) of an instanceable Mesh" in d.message)
    assert warned[:3] == ["/World/Q0", "/World/Q1", "/World/Q2"]
    assert len(warned) == 4 and warned[3].startswith("/__Prototype_") and warned[3].endswith("/Tile")


def _point_instancer_stage(s, tmp_path):
    """/World/Scatter: a PointInstancer with two prototypes beneath it (a quad Mesh moved up by 5,
    and an Xform holding a triangle) and a third, an instanceable reference to a quad asset; 6
    instances, one of them invisible."""
    a = Usd.Stage.CreateNew(str(tmp_path / "tile.usda"))
    root = UsdGeom.Xform.Define(a, "/Tile")
    unit_quad(a, "/Tile/Geo")
    a.SetDefaultPrim(root.GetPrim())
    a.Save()
    pi = UsdGeom.PointInstancer.Define(s, "/World/Scatter")
    pi.AddTranslateOp().Set(Gf.Vec3d(100, 0, 0))
    q = unit_quad(s, "/World/Scatter/Protos/Quad")
    q.AddTranslateOp().Set(Gf.Vec3d(0, 0, 5))
    UsdGeom.Xform.Define(s, "/World/Scatter/Protos/Tri")
    add_mesh(s, "/World/Scatter/Protos/Tri/Geo", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 2])
    tile = s.DefinePrim("/World/Scatter/Protos/Tile")
    tile.GetReferences().AddReference(str(tmp_path / "tile.usda"))
    tile.SetInstanceable(True)
    rel = pi.CreatePrototypesRel()
    for t in ("/World/Scatter/Protos/Quad", "/World/Scatter/Protos/Tri", "/World/Scatter/Protos/Tile"):
        rel.AddTarget(t)
    pi.CreateProtoIndicesAttr([0, 1, 0, 2, 1, 2])
    pi.CreatePositionsAttr([(0, 0, 0), (10, 0, 0), (20, 0, 0), (30, 0, 0), (40, 0, 0), (50, 0, 0)])
    pi.CreateScalesAttr([(1, 1, 1), (2, 2, 2), (1, 1, 1), (1, 1, 1), (1, 1, 1), (3, 3, 3)])
    pi.CreateInvisibleIdsAttr([4])
    return pi


def test_point_instancer_prototypes_are_read_once_per_instance(new_stage, tmp_path):
    s = new_stage()
    _point_instancer_stage(s, tmp_path)
    unit_quad(s, "/World/Floor", z=-1.0)
    scene = read_stage(s)
    by_path = {m.path: m for m in scene.meshes}
    # nothing beneath the instancer is read as a mesh of its own; the instance proxy of the tile
    assert sorted(by_path) == ["/World/Floor", "/World/Scatter/Protos/Quad", "/World/Scatter/Protos/Tile/Geo",
                               "/World/Scatter/Protos/Tri/Geo"]
    quad, tri, tile = (by_path[p] for p in ("/World/Scatter/Protos/Quad", "/World/Scatter/Protos/Tri/Geo",
                                             "/World/Scatter/Protos/Tile/Geo"))
    assert quad.prototype == "/World/Scatter/Protos/Quad" and tile.prototype == "/World/Scatter/Protos/Tile"
    assert quad.instance_paths == ("/World/Scatter",) * 2 and tri.instance_paths == ("/World/Scatter",)
    np.testing.assert_allclose(quad.instances[:, 3, :3], [[100, 0, 5], [120, 0, 5]])   # root's own xform kept
    np.testing.assert_allclose(tri.instances[0, 3, :3], [110, 0, 0])                   # id 4 is invisible
    np.testing.assert_allclose(np.diag(tri.instances[0])[:3], [2, 2, 2])
    np.testing.assert_allclose(tile.instances[:, 3, :3], [[130, 0, 0], [150, 0, 0]])
    assert scene.n_triangles == 2 + 2 * 2 + 1 + 2 * 2
    corners = scene.tri_vertices[scene.tri_mesh == list(by_path).index("/World/Scatter/Protos/Tile/Geo")]
    np.testing.assert_allclose(corners.reshape(-1, 3).max(0), [153, 3, 0])           # scaled by 3
    # point instances are lit by the global grid (no prim per instance for a lightmap placement)
    assert {quad.receive, tri.receive, tile.receive} == {"globalGrid"}
    assert by_path["/World/Floor"].receive == "lightmap"
    assert sum("point-instanced mesh:" in d.message for d in scene.diagnostics) == 3
    assert any("3 point-instanced mesh(es) are lit by the global light grid, but the stage has no global probe"
               in d.message for d in scene.diagnostics)
    from uberbake.usd_io.authoring import define_probe_volume
    define_probe_volume(s, "/World/GLG", "global", min_spacing=1.0, max_spacing=8.0)
    assert not any("no global probe" in d.message for d in read_stage(s).diagnostics)


def test_point_instancer_bad_data_warns(new_stage, tmp_path, capfd):
    s = new_stage()
    pi = _point_instancer_stage(s, tmp_path)
    pi.GetPrototypesRel().AddTarget("/World/Missing")
    pi.CreateProtoIndicesAttr([0, 1, 0, 3, 3, 2])
    scene = read_stage(s)
    assert any(d.prim == "/World/Scatter" and "/World/Missing does not exist; its 1 instance(s)" in d.message
               for d in scene.diagnostics)
    assert len([m for m in scene.meshes if m.path.startswith("/World/Scatter")]) == 3
    pi.CreateProtoIndicesAttr([0, 1, 0, 7, 3, 2])
    scene = read_stage(s)
    assert any("protoIndices has 1 value(s) outside [0, 4)" in d.message and "instance 3" in d.message
               for d in scene.diagnostics)
    pi.CreateProtoIndicesAttr([0, 1])
    pi.CreatePositionsAttr([(0, 0, 0), (1, 0, 0), (2, 0, 0)])
    scene = read_stage(s)
    assert any("2 protoIndices but 3 positions, 6 scales; not expanded" in d.message for d in scene.diagnostics)
    assert not any(m.path.startswith("/World/Scatter") for m in scene.meshes)
    pi.CreatePositionsAttr([(0, 0, 0), (np.inf, 0, 0)])
    pi.GetScalesAttr().Block()
    scene = read_stage(s)
    assert any("1 instance(s) with non-finite transforms left out" in d.message for d in scene.diagnostics)
    assert np.isfinite(scene.tri_vertices).all() and scene.n_triangles == 2
    assert "Warning" not in capfd.readouterr().err              # USD itself was not asked to fail
    pi.CreatePositionsAttr([(0, 0, 0), (1, 0, 0)])
    s.OverridePrim("/World/Scatter/Protos/Ghost")
    UsdGeom.Imageable(s.GetPrimAtPath("/World/Scatter/Protos/Tri")).MakeInvisible()
    pi.GetPrototypesRel().SetTargets(["/World/Scatter/Protos/Ghost", "/World/Scatter/Protos/Tri"])
    scene = read_stage(s)
    assert {d.prim for d in scene.diagnostics if "prototype has no render mesh" in d.message} == {
        "/World/Scatter/Protos/Ghost", "/World/Scatter/Protos/Tri"}
    pi.GetPrototypesRel().SetTargets(["/World", "/World/Scatter/Protos/Quad"])
    scene = read_stage(s)
    assert any("prototype /World contains the instancer itself" in d.message for d in scene.diagnostics)
    assert [m.path for m in scene.meshes if m.path.startswith("/World/Scatter")] == ["/World/Scatter/Protos/Quad"]


def test_path_index_matches_a_scan_of_every_path():
    """_PathIndex (sorted paths, binary searches) gives what testing every path gives, with
    siblings that share a prefix (/A/B, /A/B-2, /A/BC) and repeated paths (point instances)."""
    from uberbake.usd_io.read import _PathIndex

    rng = np.random.default_rng(5)
    names = ["A", "B", "B-2", "BC", "B_x", "C"]
    pool = ["/" + "/".join(rng.choice(names, size=rng.integers(1, 4))) for _ in range(60)]
    mesh_paths = [tuple(rng.choice(pool, size=rng.integers(1, 5))) for _ in range(40)]
    index = _PathIndex(mesh_paths)
    for _ in range(200):
        targets = list(rng.choice(pool + ["/", "/A/", "/Z"], size=rng.integers(1, 4)))
        roots = [tg.rstrip("/") + "/" for tg in targets]
        want_i, want_k = [], []
        for i, paths in enumerate(mesh_paths):
            hit = tuple(k for k, p in enumerate(paths)
                        if any(p == tg.rstrip("/") or p.startswith(r) for tg, r in zip(targets, roots)))
            if hit:
                want_i.append(i)
                want_k.append(hit)
        assert index.under(targets) == (tuple(want_i), tuple(want_k))


def test_light_set_members_match_usd_membership_of_every_light(new_stage):
    """read_light_sets asks USD only about the lights under a path with an include rule (or
    every light for an expression); the members are those USD's query includes, whatever the
    collection's shape: a scope with an exclude, explicitOnly, includeRoot, an expression, a
    collection that includes another set's collection."""
    from uberbake.usd_io.authoring import define_light_set

    s = new_stage()
    unit_quad(s, "/World/Floor")
    for room in ("A", "B", "B2"):
        for k in range(3):
            UsdLux.SphereLight.Define(s, f"/World/{room}/Lights/L{k}")
    UsdLux.SphereLight.Define(s, "/World/Lamp")
    define_light_set(s, "/Sets/RoomB", ["/World/B"])
    api = Usd.CollectionAPI(s.GetPrimAtPath("/Sets/RoomB"), schema.LIGHT_SET_COLLECTION)
    api.CreateExcludesRel().AddTarget("/World/B/Lights/L1")
    exp = define_light_set(s, "/Sets/Explicit", ["/World/A/Lights/L2"])
    Usd.CollectionAPI(exp, schema.LIGHT_SET_COLLECTION).CreateExpansionRuleAttr("explicitOnly")
    root = define_light_set(s, "/Sets/All")
    Usd.CollectionAPI(root, schema.LIGHT_SET_COLLECTION).CreateIncludeRootAttr(True)
    define_light_set(s, "/Sets/Expr", expression="/World/B2/Lights/L*")
    nest = define_light_set(s, "/Sets/Nest", ["/World/Lamp"])
    Usd.CollectionAPI(nest, schema.LIGHT_SET_COLLECTION).GetIncludesRel().AddTarget(
        f"/Sets/RoomB.collection:{schema.LIGHT_SET_COLLECTION}")
    scene = read_stage(s)
    paths = [L.path for L in scene.lights]
    for ls in scene.light_sets:
        q = Usd.CollectionAPI(s.GetPrimAtPath(ls.path), schema.LIGHT_SET_COLLECTION).ComputeMembershipQuery()
        want = tuple(i for i, p in enumerate(paths) if q.IsPathIncluded(Sdf.Path(p)))
        assert ls.lights == want, ls.path
    got = {ls.path: sorted(paths[i] for i in ls.lights) for ls in scene.light_sets}
    assert got["/Sets/RoomB"] == ["/World/B/Lights/L0", "/World/B/Lights/L2"]
    assert got["/Sets/Explicit"] == ["/World/A/Lights/L2"]
    assert len(got["/Sets/All"]) == 10
    assert got["/Sets/Expr"] == [f"/World/B2/Lights/L{k}" for k in range(3)]
    assert got["/Sets/Nest"] == ["/World/B/Lights/L0", "/World/B/Lights/L2", "/World/Lamp"]


def test_targets_inside_instances_select_those_instances(new_stage):
    """A local volume targeting one instance of an instanced prop gets that instance's bounds;
    a door leaf inside one instance warns (a leaf is a whole prototype mesh)."""
    from uberbake.probes.local_grid import target_pairs
    from uberbake.usd_io import authoring as ub

    s = new_stage()
    _instanced_stage(s, n=4)
    ub.define_probe_volume(s, "/World/LG", "local", targets=["/World/Chair2"], spacing=0.25)
    ub.define_door(s, "/World/Door", ["/World/Chair1/Seat"], (0, 0, 0), (1, 1, 1))
    scene = read_stage(s)
    (v,) = scene.probe_volumes
    seat = [i for i, m in enumerate(scene.meshes) if m.path.endswith("Seat")][0]
    assert seat in v.target_meshes and all(ii == (2,) for ii in v.target_instances)
    np.testing.assert_allclose(v.bounds_min, [6, 0, 0], atol=1e-12)
    np.testing.assert_allclose(v.bounds_max[0], 7, atol=1e-12)
    assert target_pairs(scene, v) == {(m, 2) for m in v.target_meshes}
    assert any("1 of the 4 instances" in d.message for d in scene.diagnostics)


def test_nested_instances(new_stage):
    s = new_stage()
    _instanced_stage(s, n=2)
    # a "table set" prototype that instances chairs, itself instanced twice
    ts = UsdGeom.Xform.Define(s, "/Protos/Set")
    for j in range(2):
        c = UsdGeom.Xform.Define(s, f"/Protos/Set/C{j}")
        c.GetPrim().GetReferences().AddInternalReference("/Protos/Chair")
        c.GetPrim().SetInstanceable(True)
        c.AddTranslateOp().Set(Gf.Vec3d(0, 5 * j, 0))
    del ts
    for k in range(2):
        x = UsdGeom.Xform.Define(s, f"/World/Set{k}")
        x.GetPrim().GetReferences().AddInternalReference("/Protos/Set")
        x.GetPrim().SetInstanceable(True)
        x.AddTranslateOp().Set(Gf.Vec3d(0, 0, 100 * k))
    scene = read_stage(s)
    seat = [m for m in scene.meshes if m.path.endswith("Seat")]
    assert len(seat) == 1
    t = {tuple(np.round(m[3, :3], 6)) for m in seat[0].instances}
    assert t == {(0, 0, 0), (3, 0, 0), (0, 0, 0 + 0), (0, 5, 0), (0, 0, 100), (0, 5, 100)}
    assert len(seat[0].instances) == 6
    assert "/World/Set1/C1" in seat[0].instance_paths


def test_variant_reference_override_and_payload(new_stage, tmp_path):
    asset = Usd.Stage.CreateNew(str(tmp_path / "asset.usda"))
    root = UsdGeom.Xform.Define(asset, "/Asset")
    asset.SetDefaultPrim(root.GetPrim())
    vset = root.GetPrim().GetVariantSets().AddVariantSet("shape")
    for name, n_faces in (("one", 1), ("two", 2)):
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            pts = [(i, 0, 0) for i in range(n_faces + 1)] + [(i, 1, 0) for i in range(n_faces + 1)]
            idx = sum(([i, i + 1, n_faces + 2 + i, n_faces + 1 + i] for i in range(n_faces)), [])
            add_mesh(asset, "/Asset/Geo", pts, [4] * n_faces, idx)
    vset.SetVariantSelection("one")
    asset.Save()
    heavy = Usd.Stage.CreateNew(str(tmp_path / "heavy.usda"))
    h = UsdGeom.Xform.Define(heavy, "/Heavy")
    heavy.SetDefaultPrim(h.GetPrim())
    unit_quad(heavy, "/Heavy/Geo")
    heavy.Save()

    s = new_stage("shot.usda")
    a = s.DefinePrim("/World/A")
    a.GetReferences().AddReference("./asset.usda")
    b = s.DefinePrim("/World/B")
    b.GetReferences().AddReference("./asset.usda")
    b.GetVariantSets().GetVariantSet("shape").SetVariantSelection("two")
    # a reference override: move A's mesh points up by 5
    over = UsdGeom.Mesh(s.OverridePrim("/World/A/Geo"))
    over.GetPointsAttr().Set([(0, 0, 5), (1, 0, 5), (0, 1, 5), (1, 1, 5)])
    p = s.DefinePrim("/World/P")
    p.GetPayloads().AddPayload("./heavy.usda")
    s.Save()
    path = str(tmp_path / "shot.usda")

    scene = read_stage(path)
    tris = {m.path: m.n_triangles for m in scene.meshes}
    assert tris == {"/World/A/Geo": 2, "/World/B/Geo": 4, "/World/P/Geo": 2}
    a_mesh = [m for m in scene.meshes if m.path == "/World/A/Geo"][0]
    assert np.all(a_mesh.points[:, 2] == 5)
    ids = scene.layer_identifiers
    assert ids[0] == path and any(i.endswith("asset.usda") for i in ids) and any(i.endswith("heavy.usda") for i in ids)

    unloaded = read_stage(path, load_payloads=False)
    assert "/World/P/Geo" not in {m.path for m in unloaded.meshes}
    assert not any(i.endswith("heavy.usda") for i in unloaded.layer_identifiers)
    masked = read_stage(path, population_mask=["/World/B"])
    assert {m.path for m in masked.meshes} == {"/World/B/Geo"}
    assert scene.input_hash != unloaded.input_hash
    assert read_stage(path).input_hash == scene.input_hash


def test_visibility_purpose_and_other_gprims(new_stage):
    s = new_stage()
    unit_quad(s, "/Vis")
    inv = UsdGeom.Xform.Define(s, "/Hidden")
    inv.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    unit_quad(s, "/Hidden/Q")
    g = UsdGeom.Xform.Define(s, "/Guides")
    g.CreatePurposeAttr(UsdGeom.Tokens.guide)
    unit_quad(s, "/Guides/Q")
    unit_quad(s, "/Proxy").CreatePurposeAttr(UsdGeom.Tokens.proxy)
    unit_quad(s, "/Render").CreatePurposeAttr(UsdGeom.Tokens.render)
    UsdGeom.Cube.Define(s, "/Cube")
    scene = read_stage(s)
    assert {m.path for m in scene.meshes} == {"/Vis", "/Render"}
    assert any("Cube" in d.message and d.prim == "/Cube" for d in scene.diagnostics)


def test_time_codes(new_stage):
    s = new_stage()
    m = unit_quad(s, "/Q")
    pa = m.GetPointsAttr()
    pa.Clear()
    for t, z in ((1.0, 1.0), (3.0, 3.0)):
        pa.Set([(0, 0, z), (1, 0, z), (1, 1, z), (0, 1, z)], t)
    # no authored range: earliest sample
    scene = read_stage(s)
    assert scene.meshes[0].points[0, 2] == pytest.approx(1.0)
    assert read_stage(s, time_code=2.0).meshes[0].points[0, 2] == pytest.approx(2.0)  # interpolated
    assert read_stage(s, time_code=2.0).time_code == 2.0
    s.SetStartTimeCode(3.0)
    s.SetEndTimeCode(3.0)
    sc3 = read_stage(s)
    assert sc3.time_code == 3.0 and sc3.meshes[0].points[0, 2] == pytest.approx(3.0)


def test_time_samples_in_a_referenced_or_clip_layer_are_read_at_the_earliest_time(new_stage, tmp_path):
    """The reader reads mesh attributes at the default time only when no used layer holds a
    time sample; samples in a referenced asset or a value clip keep the earliest-time read."""
    from uberbake.usd_io.read import _has_time_samples

    asset = new_stage("asset.usda")
    q = unit_quad(asset, "/Q", z=7.0)                          # default z = 7 ...
    q.GetPointsAttr().Set([(0, 0, 2), (1, 0, 2), (1, 1, 2), (0, 1, 2)], 4.0)   # ... and a sample z = 2
    asset.SetDefaultPrim(q.GetPrim())
    asset.Save()
    s = new_stage("shot.usda")
    s.DefinePrim("/World/Q").GetReferences().AddReference("./asset.usda")
    assert _has_time_samples(s)
    assert read_stage(s).meshes[0].points[0, 2] == pytest.approx(2.0)

    clip = new_stage("clip.usda")
    c = UsdGeom.Mesh.Define(clip, "/Q")
    c.GetPointsAttr().Set([(0, 0, 3), (1, 0, 3), (1, 1, 3), (0, 1, 3)], 0.0)
    clip.Save()
    root = new_stage("clips.usda")
    m = unit_quad(root, "/Q", z=9.0)
    api = Usd.ClipsAPI(m.GetPrim())
    api.SetClipAssetPaths([Sdf.AssetPath("./clip.usda")])
    api.SetClipPrimPath("/Q")
    api.SetClipActive([(0.0, 0)])
    api.SetClipTimes([(0.0, 0.0)])
    root.Save()
    assert _has_time_samples(Usd.Stage.Open(root.GetRootLayer().identifier))
    plain = new_stage("plain.usda")
    unit_quad(plain, "/Q", z=5.0)
    assert not _has_time_samples(plain)
    assert read_stage(plain).meshes[0].points[0, 2] == pytest.approx(5.0)


def _preview_material(s, path, diffuse=None, emissive=None, texture=None, varname="st"):
    mat = UsdShade.Material.Define(s, path)
    sh = UsdShade.Shader.Define(s, path + "/PBR")
    sh.CreateIdAttr("UsdPreviewSurface")
    mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
    if diffuse is not None:
        sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*diffuse))
    if emissive is not None:
        sh.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*emissive))
    if texture is not None:
        tex = UsdShade.Shader.Define(s, path + "/Tex")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
        tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
        rd = UsdShade.Shader.Define(s, path + "/Reader")
        rd.CreateIdAttr("UsdPrimvarReader_float2")
        rd.CreateInput("varname", Sdf.ValueTypeNames.Token).Set(varname)
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(rd.ConnectableAPI(), "result")
        sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
    return mat


def test_materials_constant_texture_displaycolor_subsets(new_stage, tmp_path):
    import OpenImageIO as oiio

    img = np.zeros((4, 4, 3), np.float32)
    img[:2] = (1.0, 0.5, 0.0)
    img[2:] = (0.0, 0.5, 1.0)
    tex_path = str(tmp_path / "albedo.exr")
    out = oiio.ImageOutput.create(tex_path)
    out.open(tex_path, oiio.ImageSpec(4, 4, 3, oiio.FLOAT))
    out.write_image(img)
    out.close()

    s = new_stage()
    red = _preview_material(s, "/Looks/Red", diffuse=(0.8, 0.1, 0.1), emissive=(0, 0, 0))
    glow = _preview_material(s, "/Looks/Glow", diffuse=(0.5, 0.5, 0.5), emissive=(2, 3, 4))
    texm = _preview_material(s, "/Looks/Tex", texture="./albedo.exr", varname="st1")
    UsdShade.Material.Define(s, "/Looks/Empty")

    q = unit_quad(s, "/A")
    UsdShade.MaterialBindingAPI.Apply(q.GetPrim()).Bind(red)
    q2 = unit_quad(s, "/B")
    UsdShade.MaterialBindingAPI.Apply(q2.GetPrim()).Bind(texm)
    q3 = unit_quad(s, "/C")
    q3.CreateDisplayColorAttr([(0.2, 0.4, 0.6)])
    unit_quad(s, "/D")
    two = add_mesh(s, "/E", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)], [4, 4],
                   [0, 1, 2, 3, 1, 4, 5, 2])
    UsdShade.MaterialBindingAPI.Apply(two.GetPrim()).Bind(red)
    sub = UsdShade.MaterialBindingAPI(two.GetPrim()).CreateMaterialBindSubset("glowPart", [1])
    UsdShade.MaterialBindingAPI.Apply(sub.GetPrim()).Bind(glow)
    scene = read_stage(s)
    mats = {m.path: m for m in scene.materials}
    by = {m.path: m for m in scene.meshes}
    np.testing.assert_allclose(mats["/Looks/Red"].diffuse, [0.8, 0.1, 0.1], rtol=1e-6)
    assert scene.materials[by["/A"].material[0]].path == "/Looks/Red"
    tm = scene.materials[by["/B"].material[0]]
    assert tm.diffuse_texture == tex_path and tm.diffuse_uv == "st1"
    np.testing.assert_allclose(tm.diffuse, [0.5, 0.5, 0.5], atol=1e-6)
    dc = scene.materials[by["/C"].material[0]]
    np.testing.assert_allclose(dc.diffuse, [0.2, 0.4, 0.6], rtol=1e-6)
    np.testing.assert_array_equal(by["/D"].material, [-1, -1])
    e = by["/E"]
    names = [scene.materials[i].path for i in e.material]
    assert names == ["/Looks/Red", "/Looks/Red", "/Looks/Glow", "/Looks/Glow"]
    np.testing.assert_allclose(mats["/Looks/Glow"].emissive, [2, 3, 4])
    # flat material array follows the meshes
    for i, m in enumerate(scene.meshes):
        np.testing.assert_array_equal(scene.tri_material[scene.tri_mesh == i], m.material)


def test_mesh_light_is_material_emission(new_stage):
    s = new_stage()
    q = unit_quad(s, "/Panel")
    q.AddScaleOp().Set(Gf.Vec3f(2, 3, 1))
    UsdLux.MeshLightAPI.Apply(q.GetPrim())
    api = UsdLux.LightAPI(q.GetPrim())
    api.CreateIntensityAttr(12.0)
    api.CreateNormalizeAttr(True)
    api.CreateColorAttr(Gf.Vec3f(1, 0.5, 0.25))
    scene = read_stage(s)
    assert scene.lights == ()
    (md,) = scene.meshes
    em = scene.materials[md.material[0]].emissive
    np.testing.assert_allclose(em, np.array([1, 0.5, 0.25]) * 12.0 / 6.0, rtol=1e-6)


def test_mesh_light_in_a_light_set_is_reported(new_stage):
    from uberbake.usd_io.authoring import define_light_set

    s = new_stage()
    q = unit_quad(s, "/World/Panel")
    UsdLux.MeshLightAPI.Apply(q.GetPrim())
    UsdLux.LightAPI(q.GetPrim()).CreateIntensityAttr(5.0)
    unit_quad(s, "/World/Floor", z=-1.0)
    lamp = UsdLux.SphereLight.Define(s, "/World/Lamp")
    define_light_set(s, "/World/Sets/A", [lamp.GetPrim(), q.GetPrim()])
    define_light_set(s, "/World/Sets/B", [lamp.GetPrim()])
    scene = read_stage(s)
    got = [d for d in scene.diagnostics if "cannot be switched by a light set" in d.message]
    assert [(d.prim, d.message.split()[2]) for d in got] == [("/World/Sets/A", "/World/Panel")]


def test_schema_prims_and_light_linking(new_stage):
    s = new_stage()
    unit_quad(s, "/World/Room/Floor")
    unit_quad(s, "/World/Room/Wall", z=1.0)
    d = unit_quad(s, "/World/Door/Leaf", z=2.0)
    lm = s.GetPrimAtPath("/World/Room/Wall")
    lm.AddAppliedSchema(schema.LIGHTMAP_API)
    lm.CreateAttribute(schema.LM_RECEIVE, Sdf.ValueTypeNames.Token).Set(schema.RECEIVE_LOCAL_GRID)
    lm.CreateAttribute(schema.LM_TEXEL_DENSITY_SCALE, Sdf.ValueTypeNames.Float).Set(2.0)
    lm.CreateAttribute(schema.LM_CASTS_SHADOWS, Sdf.ValueTypeNames.Bool).Set(False)
    a = UsdLux.SphereLight.Define(s, "/World/Lights/A")
    b = UsdLux.SphereLight.Define(s, "/World/Lights/B")
    UsdLux.DistantLight.Define(s, "/World/Lights/Sun")
    link = UsdLux.LightAPI(a).GetLightLinkCollectionAPI()
    link.CreateIncludeRootAttr(False)
    link.CreateIncludesRel().AddTarget("/World/Room")
    link.CreateExcludesRel().AddTarget("/World/Room/Wall")
    sh = UsdLux.LightAPI(b).GetShadowLinkCollectionAPI()
    sh.CreateExcludesRel().AddTarget("/World/Door")
    b.GetPrim().AddAppliedSchema(schema.LIGHT_API)
    b.GetPrim().CreateAttribute(schema.LIGHT_DIRECT, Sdf.ValueTypeNames.Token).Set(schema.DIRECT_RUNTIME)

    ls = s.DefinePrim("/World/Sets/Lamps", schema.LIGHT_SET)
    Usd.CollectionAPI.Apply(ls, schema.LIGHT_SET_COLLECTION).CreateIncludesRel().AddTarget("/World/Lights")
    Usd.CollectionAPI(ls, schema.LIGHT_SET_COLLECTION).CreateExcludesRel().AddTarget("/World/Lights/Sun")
    ls.CreateAttribute(schema.LIGHT_SET_DEFAULT_WEIGHT, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.5, 0.5, 0.5))
    door = s.DefinePrim("/World/Door", schema.DOOR)
    UsdGeom.Xformable(door).AddTranslateOp().Set(Gf.Vec3d(0, 0, 10))
    door.CreateRelationship(schema.DOOR_LEAF).AddTarget("/World/Door/Leaf")
    door.CreateAttribute(schema.DOOR_OPENING_MIN, Sdf.ValueTypeNames.Point3f).Set(Gf.Vec3f(0, 0, 0))
    door.CreateAttribute(schema.DOOR_OPENING_MAX, Sdf.ValueTypeNames.Point3f).Set(Gf.Vec3f(1, 2, 0.1))
    door.CreateAttribute(schema.DOOR_DEFAULT_OPENING, Sdf.ValueTypeNames.Float).Set(0.5)
    pv = s.DefinePrim("/World/Probes", schema.PROBE_VOLUME)
    pv.CreateRelationship(schema.PROBE_TARGETS).AddTarget("/World/Room/Wall")
    pv.CreateAttribute(schema.PROBE_SPACING, Sdf.ValueTypeNames.Float).Set(0.1)
    g = s.DefinePrim("/World/Global", schema.PROBE_VOLUME)
    g.CreateAttribute(schema.PROBE_KIND, Sdf.ValueTypeNames.Token).Set(schema.PROBE_GLOBAL)
    st = s.DefinePrim("/Settings", schema.BAKE_SETTINGS)
    st.CreateAttribute(schema.SET_QUALITY, Sdf.ValueTypeNames.Token).Set("high")
    st.CreateAttribute(schema.SET_SAMPLES, Sdf.ValueTypeNames.Int).Set(99)
    UsdGeom.SetStageMetersPerUnit(s, 0.01)
    UsdGeom.SetStageUpAxis(s, UsdGeom.Tokens.z)
    del d

    scene = read_stage(s)
    paths = [m.path for m in scene.meshes]
    iw, il = paths.index("/World/Room/Wall"), paths.index("/World/Door/Leaf")
    wall = scene.meshes[iw]
    assert (wall.receive, wall.texel_density_scale, wall.casts_shadows) == ("localGrid", 2.0, False)
    assert scene.meshes[paths.index("/World/Room/Floor")].receive == "lightmap"
    L = {x.path: x for x in scene.lights}
    np.testing.assert_array_equal(L["/World/Lights/A"].light_link,
                                  [p == "/World/Room/Floor" for p in paths])
    assert L["/World/Lights/A"].shadow_link.all()
    np.testing.assert_array_equal(L["/World/Lights/B"].shadow_link, [p != "/World/Door/Leaf" for p in paths])
    assert L["/World/Lights/B"].direct == "runtime" and L["/World/Lights/A"].direct == "baked"
    (lset,) = scene.light_sets
    assert {scene.lights[i].path for i in lset.lights} == {"/World/Lights/A", "/World/Lights/B"}
    np.testing.assert_allclose(lset.default_weight, [0.5, 0.5, 0.5])
    assert lset.dynamic is True and lset.receiver_threshold == pytest.approx(1e-3)
    (dr,) = scene.doors
    assert dr.leaf_meshes == (il,) and dr.default_opening == 0.5
    np.testing.assert_allclose(dr.opening_min, [0, 0, 10])
    np.testing.assert_allclose(dr.opening_max, [1, 2, 10.1], rtol=1e-6)
    pvs = {p.path: p for p in scene.probe_volumes}
    lp = pvs["/World/Probes"]
    assert lp.kind == "local" and lp.target_meshes == (iw,) and lp.spacing == pytest.approx(0.1)
    np.testing.assert_allclose(lp.bounds_min, [0, 0, 1])
    np.testing.assert_allclose(pvs["/World/Global"].bounds_max, scene.bounds_max)
    assert scene.settings.quality == "high" and scene.settings.samples == 99 and scene.settings.seed is None
    assert scene.meters_per_unit == 0.01 and scene.up_axis == "Z"

    d = describe_scene(scene, BakeSettings())
    assert d["meshes"]["count"] == 3 and d["meshes"]["by_receive"] == {"lightmap": 2, "localGrid": 1}
    assert d["triangles"] == 6 and d["lights"]["count"] == 3
    assert d["light_sets"][0]["members"] == ["/World/Lights/A", "/World/Lights/B"]
    # 2 lightmapped unit quads, 8 texels/m at 0.01 m/unit -> 0.08 texels/unit
    assert d["lightmap_texels"] == pytest.approx(2 * 0.08 ** 2)
    text = format_describe(d)
    assert "/World/Sets/Lamps" in text and "sphere" in text


def test_plain_stage_defaults_and_open_stage(new_stage, tmp_path):
    s = new_stage()
    unit_quad(s, "/Q")
    UsdLux.RectLight.Define(s, "/L")
    s.Save()
    stage = open_stage(str(tmp_path / "s.usda"))
    scene = read_stage(stage)
    (md,) = scene.meshes
    assert (md.receive, md.texel_density_scale, md.lightmap_uv, md.casts_shadows) == \
        ("lightmap", 1.0, schema.DEFAULT_LIGHTMAP_UV, True)
    assert scene.lights[0].direct == "baked" and scene.lights[0].light_link.all()
    assert scene.settings == sc.StageSettings()
    assert scene.light_sets == () and scene.doors == () and scene.probe_volumes == ()
    assert len(scene.input_hash) == 64
    calls = []
    read_stage(stage, progress=lambda *a: calls.append(a))
    assert calls and calls[-1][0] in ("meshes", "lights")


# ----------------------------------------------------------------------------- batched reading


def _mixed_stage(s):
    """Meshes that differ in everything a batch has to keep apart (docs/reader.md, Meshes)."""
    pts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 1.5, 0.2)]
    tri = add_mesh(s, "/A_tri", pts[:3], [3], [0, 1, 2])
    UsdGeom.PrimvarsAPI(tri).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                           UsdGeom.Tokens.vertex).Set([(0, 0), (1, 0), (1, 1)])
    ngon = add_mesh(s, "/B_ngon", pts, [5, 3], [0, 1, 2, 4, 3, 0, 1, 2], scheme="catmullClark")
    ngon.CreateHoleIndicesAttr([1])
    UsdGeom.PrimvarsAPI(ngon).CreatePrimvar("uv2", Sdf.ValueTypeNames.Float2Array, UsdGeom.Tokens.faceVarying).Set(
        [(i, -i) for i in range(8)])
    left = unit_quad(s, "/C_left", z=1.0)
    left.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    left.CreateNormalsAttr([(0, 0, -3)] * 4)
    left.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    pv = UsdGeom.PrimvarsAPI(left).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.uniform)
    pv.Set([(0.25, 0.75)])
    mirror = add_mesh(s, "/D_mirror", pts[:4] + [(2, 0, 0)], [4, 3, 2], [0, 1, 2, 3, 1, 4, 2, 0, 1])
    UsdGeom.Xformable(mirror).AddScaleOp().Set(Gf.Vec3f(-1, 2, 1))
    UsdGeom.PrimvarsAPI(mirror).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                              UsdGeom.Tokens.faceVarying).Set([(i, 2 * i) for i in range(9)])
    UsdGeom.PrimvarsAPI(mirror).CreatePrimvar("bad", Sdf.ValueTypeNames.TexCoord2fArray,
                                              UsdGeom.Tokens.vertex).Set([(0, 0)] * 2)     # size mismatch
    mat = _preview_material(s, "/Looks/Red", diffuse=(1, 0, 0))
    UsdShade.MaterialBindingAPI.Apply(mirror.GetPrim())
    sub = UsdShade.MaterialBindingAPI(mirror).CreateMaterialBindSubset("red", Vt.IntArray([1]))
    UsdShade.MaterialBindingAPI.Apply(sub.GetPrim()).Bind(mat)
    rot = unit_quad(s, "/E_rotated")
    UsdGeom.Xformable(rot).AddRotateXYZOp().Set(Gf.Vec3f(30, 40, 50))
    rot.CreateDisplayColorAttr([(0.2, 0.4, 0.6)])
    _instanced_stage(s, n=3)
    return s


def test_batched_reading_matches_one_mesh_at_a_time(new_stage, monkeypatch):
    from uberbake.usd_io import read as rd

    s = _mixed_stage(new_stage())
    together = read_stage(s)
    assert len(together.meshes) >= 6
    monkeypatch.setattr(rd, "BATCH_FACE_VERTICES", 1)        # every mesh is its own batch
    _assert_same_read(together, read_stage(s))


def test_batch_pieces_on_threads_match_one_piece(new_stage, monkeypatch):
    """The kernels of a batch run in pieces of meshes on the worker threads (read.PIECE_MIN):
    the result is the one-piece result to the bit, also when a piece drops triangles (its rows
    are packed after the run) and whatever the thread count."""
    from uberbake.usd_io import read as rd

    s = _mixed_stage(new_stage())
    # zero-area triangles in the middle of the batch: face 1 of /F_drop (collinear) and a fan
    # triangle of its pentagon, so pieces end with gaps that must be closed
    add_mesh(s, "/F_drop", [(0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1, 0), (0, 1, 0), (1, 1, 0)],
             [3, 3, 5], [0, 1, 2, 0, 1, 3, 0, 1, 3, 5, 4])
    for i in range(5):
        unit_quad(s, f"/G{i}", z=2.0 + i)
    monkeypatch.setenv("UBERBAKE_THREADS", "1")
    one = read_stage(s)
    assert sum(m.dropped_faces for m in one.meshes) >= 1
    monkeypatch.setattr(rd, "PIECE_MIN", 1)                  # every mesh may be a piece
    for threads in ("2", "3", "8"):
        monkeypatch.setenv("UBERBAKE_THREADS", threads)
        assert len(rd._pieces(np.ones(len(one.meshes), dtype=np.int64), int(threads))) > 1
        _assert_same_read(one, read_stage(s))


def test_pieces_cover_the_items_in_order():
    from uberbake.usd_io import read as rd

    w = np.array([5, 0, 0, 1 << 20, 3, 3, 1 << 17, 1, 0], dtype=np.int64)
    for threads in (1, 2, 3, 8):
        p = rd._pieces(w, threads)
        assert p[0][0] == 0 and p[-1][1] == len(w)
        assert all(a < b for a, b in p) and all(p[i][1] == p[i + 1][0] for i in range(len(p) - 1))
        assert len(p) <= max(1, 4 * threads)
    assert rd._pieces(w, 1) == [(0, len(w))]
    assert rd._pieces(np.full(10, 10, dtype=np.int64), 8) == [(0, 10)]         # too little work to split
    assert rd._pieces(np.zeros(0, dtype=np.int64), 4) == [(0, 0)]


def _assert_same_read(together, alone):
    """Two reads of one stage give the same scene, field by field (flat arrays included)."""
    assert together.input_hash == alone.input_hash
    assert [d.message for d in together.diagnostics] == [d.message for d in alone.diagnostics]
    assert [m.path for m in together.materials] == [m.path for m in alone.materials]
    for a, b in zip(together.meshes, alone.meshes):
        for f in ("points", "triangles", "face_of_triangle", "normals", "material", "instances", "corner_fv"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{a.path}.{f}")
        assert list(a.uv_sets) == list(b.uv_sets), a.path
        for n in a.uv_sets:
            np.testing.assert_array_equal(a.uv_sets[n], b.uv_sets[n], err_msg=f"{a.path}.{n}")
        assert (a.dropped_faces, a.n_face_vertices, a.path) == (b.dropped_faces, b.n_face_vertices, b.path)
    for f in ("tri_vertices", "tri_mesh", "tri_local", "tri_instance", "tri_material", "bounds_min", "bounds_max"):
        np.testing.assert_array_equal(getattr(together, f), getattr(alone, f), err_msg=f)


def test_batched_meshes_keep_their_own_primvars(new_stage):
    s = _mixed_stage(new_stage())
    scene = read_stage(s)
    by = {m.path: m for m in scene.meshes}
    a, b, c, d = by["/A_tri"], by["/B_ngon"], by["/C_left"], by["/D_mirror"]
    assert list(a.uv_sets) == ["st"] and list(b.uv_sets) == ["uv2"] and list(d.uv_sets) == ["st"]
    np.testing.assert_array_equal(a.uv_sets["st"], [[(0, 0), (1, 0), (1, 1)]])
    # hole face 1 removed; the pentagon's fan corners are face vertices 0..4 (faceVarying values)
    np.testing.assert_array_equal(b.corner_fv, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    np.testing.assert_array_equal(b.uv_sets["uv2"], [[(i, -i) for i in fv] for fv in b.corner_fv])
    # left-handed: corners 1, 2 swapped; vertex normals (0,0,-3) -> unit; uniform st broadcast
    np.testing.assert_array_equal(c.corner_fv, [[0, 2, 1], [0, 3, 2]])
    np.testing.assert_allclose(c.normals, np.tile([0, 0, -1.0], (2, 3, 1)))
    np.testing.assert_array_equal(c.uv_sets["st"], np.full((2, 3, 2), (0.25, 0.75), np.float32))
    # mirrored (det < 0): corners swapped, faceVarying st follows corner_fv, the 2-vertex face dropped
    assert np.linalg.det(d.instances[0][:3, :3]) < 0 and d.dropped_faces == 1
    np.testing.assert_array_equal(d.corner_fv, [[0, 2, 1], [0, 3, 2], [4, 6, 5]])
    np.testing.assert_array_equal(d.uv_sets["st"], [[(i, 2 * i) for i in fv] for fv in d.corner_fv])
    red = [m.path for m in scene.materials].index("/Looks/Red")
    np.testing.assert_array_equal(d.material, [-1, -1, red])
    assert any(x.prim == "/D_mirror" and "primvar bad" in x.message for x in scene.diagnostics)
    # world corners: every mesh's triangles, points @ M, in mesh order
    for i, m in enumerate(scene.meshes):
        for k, M in enumerate(m.instances):
            sel = (scene.tri_mesh == i) & (scene.tri_instance == k)
            want = m.points[m.triangles] @ M[:3, :3] + M[3, :3]
            np.testing.assert_allclose(scene.tri_vertices[sel], want, atol=1e-12, err_msg=m.path)
            np.testing.assert_array_equal(scene.tri_local[sel], np.arange(m.n_triangles))
            np.testing.assert_array_equal(scene.tri_material[sel], m.material)


def test_batched_first_error_in_mesh_order_wins(new_stage):
    s = new_stage()
    for i in range(4):
        unit_quad(s, f"/Q{i}")
    bad_schema = unit_quad(s, "/Q1")
    bad_schema.GetPrim().CreateAttribute(schema.LM_TEXEL_DENSITY_SCALE, Sdf.ValueTypeNames.Float).Set(-1.0)
    s.GetPrimAtPath("/Q3").GetAttribute("faceVertexIndices").Set([0, 1, 2, 9])
    with pytest.raises(errors.SchemaValueError, match="Q1"):
        read_stage(s)
    s.GetPrimAtPath("/Q0").GetAttribute("points").Set([(0, 0, 0), (1, 0, 0), (1, float("nan"), 0), (0, 1, 0)])
    with pytest.raises(errors.GeometryError, match="Q0.*non-finite"):
        read_stage(s)
    s.GetPrimAtPath("/Q0").GetAttribute("points").Set([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    bad_schema.GetPrim().GetAttribute(schema.LM_TEXEL_DENSITY_SCALE).Set(1.0)
    with pytest.raises(errors.GeometryError, match=r"Q3.*out of range \[0, 4\) \(min 0, max 9\)"):
        read_stage(s)


# ----------------------------------------------------------------------------- deferred flat arrays, input_hash


def test_flat_arrays_are_deferred_until_first_read(new_stage):
    import dataclasses
    import pickle

    s = _mixed_stage(new_stage())
    scene = read_stage(s)
    assert not scene.flat_arrays_computed
    T = sum(m.n_triangles * len(m.instances) for m in scene.meshes)
    assert scene.n_triangles == T and not scene.flat_arrays_computed       # no computation needed
    tv = scene.tri_vertices
    assert scene.flat_arrays_computed and tv.shape == (T, 3, 3) and tv.dtype == np.float64
    assert scene.tri_vertices is tv                                          # computed once, kept
    for f in ("tri_mesh", "tri_local", "tri_instance", "tri_material"):
        assert getattr(scene, f).shape == (T,) and getattr(scene, f).dtype == np.int32, f
    # the flat arrays are exactly what an eager reader wrote: points @ A + t per instance
    for i, m in enumerate(scene.meshes):
        for k, M in enumerate(m.instances):
            sel = (scene.tri_mesh == i) & (scene.tri_instance == k)
            np.testing.assert_allclose(scene.tri_vertices[sel], m.points[m.triangles] @ M[:3, :3] + M[3, :3],
                                       atol=1e-12)
    lo, hi = tv.reshape(-1, 3).min(0), tv.reshape(-1, 3).max(0)
    np.testing.assert_array_equal(scene.bounds_min, lo)
    np.testing.assert_array_equal(scene.bounds_max, hi)
    # a fresh (deferred) scene pickles, copies and replaces with its arrays computed
    fresh = read_stage(s)
    back = pickle.loads(pickle.dumps(fresh))
    np.testing.assert_array_equal(back.tri_vertices, tv)
    assert isinstance(back.__dict__["tri_mesh"], np.ndarray)
    other = dataclasses.replace(read_stage(s), up_axis="X")
    np.testing.assert_array_equal(other.tri_local, scene.tri_local)
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.tri_vertices = tv


def test_faceted_normals_are_a_broadcast_of_the_triangle_normal(new_stage):
    s = new_stage()
    pts = [(0, 0, 0), (1, 0, 0), (1, 1, 1), (0, 1, 1), (1, -1, 1), (0, -1, 1)]
    add_mesh(s, "/F", pts, [4, 4], [0, 1, 2, 3, 5, 4, 1, 0], scheme="none")
    add_mesh(s, "/G", pts, [3], [0, 1, 2], scheme="none")
    scene = read_stage(s)
    for m in scene.meshes:
        v = m.points[m.triangles]
        assert m.normals.shape == (m.n_triangles, 3, 3) and m.normals.dtype == np.float32
        np.testing.assert_allclose(m.normals, np.repeat(geometric_normals(v)[:, None], 3, axis=1), atol=1e-6)
        assert not m.normals.flags.writeable                                 # a view: read, never write
    with pytest.raises(ValueError):
        scene.meshes[0].normals[0, 0, 0] = 1.0


def _hash_stage(s, **change):
    """A small stage with every kind of mesh input; ``change`` picks one thing to alter."""
    c = dict(point=0.0, index_rot=False, st=0.5, scheme="none", left=False, normal=1.0, color=0.2, density=1.0,
             receive="lightmap", tx=3.0, hole=None, uv_interp="vertex", instanced_tx=0.0, subset=0)
    c.update(change)
    pts = [(0, 0, c["point"]), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)]
    idx = [1, 4, 5, 2] if not c["index_rot"] else [4, 5, 2, 1]
    m = add_mesh(s, "/M", pts, [4, 4], [0, 1, 2, 3] + idx, scheme=c["scheme"])
    if c["left"]:
        m.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    if c["hole"] is not None:
        m.CreateHoleIndicesAttr([c["hole"]])
    n = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, c["uv_interp"])
    n.Set([(c["st"], 0)] + [(0, 0)] * (5 if c["uv_interp"] == "vertex" else 7))
    m.CreateDisplayColorAttr([(c["color"], 0.4, 0.6)])
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim())
    sub = UsdShade.MaterialBindingAPI(m).CreateMaterialBindSubset("red", Vt.IntArray([c["subset"]]))
    UsdShade.MaterialBindingAPI.Apply(sub.GetPrim()).Bind(_preview_material(s, "/Looks/Red", diffuse=(1, 0, 0)))
    m.GetPrim().CreateAttribute(schema.LM_TEXEL_DENSITY_SCALE, Sdf.ValueTypeNames.Float).Set(c["density"])
    m.GetPrim().CreateAttribute(schema.LM_RECEIVE, Sdf.ValueTypeNames.Token).Set(c["receive"])
    UsdGeom.Xformable(m).AddTranslateOp().Set(Gf.Vec3d(c["tx"], 0, 0))
    q = unit_quad(s, "/N")
    q.CreateNormalsAttr([(0, 0, c["normal"])] * 4)
    q.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    _instanced_stage(s, n=2)
    UsdGeom.Xformable(s.GetPrimAtPath("/World/Chair1")).GetOrderedXformOps()[0].Set(Gf.Vec3d(3 + c["instanced_tx"], 0, 0))
    return s


def test_input_hash_follows_every_authored_mesh_input(new_stage):
    base = read_stage(_hash_stage(new_stage("a.usda"))).input_hash
    assert read_stage(_hash_stage(new_stage("b.usda"))).input_hash == base          # deterministic
    changes = dict(point=0.25, index_rot=True, st=0.75, scheme="catmullClark", left=True, normal=-1.0, color=0.3,
                   density=2.0, receive="localGrid", tx=4.0, hole=1, uv_interp="faceVarying", instanced_tx=1.0,
                   subset=1)
    seen = {base}
    for k, v in changes.items():
        h = read_stage(_hash_stage(new_stage(f"{k}.usda"), **{k: v})).input_hash
        assert h not in seen, k
        seen.add(h)


def test_binding_on_a_typeless_ancestor_or_instance_is_found(new_stage):
    # ComputeBoundMaterials is skipped only when no traversed prim authors a material:binding*
    s = new_stage()
    red = _preview_material(s, "/Looks/Red", diffuse=(1, 0, 0))
    s.DefinePrim("/G")                                    # typeless: not imageable
    unit_quad(s, "/G/Q")
    UsdShade.MaterialBindingAPI.Apply(s.GetPrimAtPath("/G")).Bind(red)
    _instanced_stage(s, n=2)
    scene = read_stage(s)
    by = {m.path: m for m in scene.meshes}
    r = [m.path for m in scene.materials].index("/Looks/Red")
    np.testing.assert_array_equal(by["/G/Q"].material, [r, r])
    assert (by["/World/Chair0/Seat"].material == -1).all()
    UsdShade.MaterialBindingAPI(s.GetPrimAtPath("/G")).UnbindAllBindings()
    UsdShade.MaterialBindingAPI.Apply(s.GetPrimAtPath("/World/Chair0")).Bind(red)   # the instance root
    by = {m.path: m for m in read_stage(s).meshes}
    assert (by["/World/Chair0/Seat"].material == 0).all() and (by["/G/Q"].material == -1).all()
    UsdShade.MaterialBindingAPI(s.GetPrimAtPath("/G")).UnbindAllBindings()
    UsdShade.MaterialBindingAPI(s.GetPrimAtPath("/World/Chair0")).UnbindAllBindings()
    assert all((m.material == -1).all() for m in read_stage(s).meshes)


# ----------------------------------------------------------------------------- compiled kernels (read_kernels)


def test_kernel_face_sums_match_numpy_reduceat():
    # the faceted normal of an n-gon is numpy's reduceat sum of its fan cross products, bit for bit
    from uberbake.usd_io import read_kernels as rk

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 8, 9, 31, 128, 129, 300, 1000):
        a = rng.standard_normal((n + 1, 3)) * np.exp(rng.standard_normal((n + 1, 3)) * 4)
        want = np.add.reduceat(a, np.array([0]), axis=0)[0]
        got = [a[0, j] + rk._pairwise(a, 1, n, j) for j in range(3)]
        np.testing.assert_array_equal(got, want, err_msg=str(n))


def test_big_ngons_degenerates_and_mixed_normals_match_numpy(new_stage):
    # a 140-gon (pairwise face sums), collinear fans, a leftHanded mirrored mesh with smooth
    # normals and a faceted one in one batch: the same as each mesh read alone, and as numpy
    from uberbake.usd_io import read as rd

    s = new_stage()
    ang = np.linspace(0, 2 * np.pi, 140, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), 0.1 * np.sin(3 * ang)], 1)
    add_mesh(s, "/Big", ring, [140], list(range(140)), scheme="none")
    pts = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1, 0.5), (0, 1, 0)]
    add_mesh(s, "/Line", pts, [3, 5], [0, 1, 2, 0, 1, 2, 3, 4], scheme="catmullClark")
    m = add_mesh(s, "/Mirror", pts, [4, 3], [0, 1, 3, 4, 1, 2, 3], scheme="catmullClark")
    m.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    UsdGeom.Xformable(m).AddScaleOp().Set(Gf.Vec3f(1, -1, 1))
    together = read_stage(s)
    by = {x.path: x for x in together.meshes}
    assert by["/Big"].n_triangles == 138 and by["/Line"].dropped_faces == 1
    v = by["/Big"].points[by["/Big"].triangles]
    cr = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    fn = np.add.reduceat(cr, [0], axis=0)[0]
    np.testing.assert_array_equal(by["/Big"].normals[0, 0], (fn / np.sqrt(np.einsum("i,i", fn, fn))).astype(np.float32))
    old = rd.BATCH_FACE_VERTICES
    try:
        rd.BATCH_FACE_VERTICES = 1
        alone = read_stage(s)
    finally:
        rd.BATCH_FACE_VERTICES = old
    for a, b in zip(together.meshes, alone.meshes):
        for f in ("triangles", "normals", "corner_fv", "face_of_triangle", "material"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{a.path}.{f}")
        assert np.isfinite(a.normals).all()
        np.testing.assert_allclose(np.linalg.norm(a.normals, axis=-1), 1.0, atol=1e-6)


def test_non_finite_authored_normals_fall_back_to_the_triangle_normal(new_stage):
    s = new_stage()
    q = unit_quad(s, "/Q")
    q.CreateNormalsAttr([(0, 0, 1), (np.inf, 0, 0), (0, 0, 1), (np.nan, 0, 1)])
    q.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    n = read_stage(s).meshes[0].normals
    assert np.isfinite(n).all()
    np.testing.assert_array_equal(n.reshape(-1, 3), np.tile([0, 0, 1], (6, 1)))


def test_read_stage_leaves_no_stage_open():
    # read_stage pauses the cyclic GC while it reads: nothing it leaves behind may hold the stage
    # it opened (a reference cycle would keep the layers in memory until the next collection)
    from conftest import STAGES

    path = str(STAGES / "level" / "level.usda")
    scene = read_stage(path)
    assert scene.n_triangles > 0
    assert Sdf.Layer.Find(path) is None


def test_mesh_data_from_fields_is_the_constructor():
    """``MeshData.from_fields`` (the reader's fast path) gives what the constructor gives, with
    the same defaults, equality, replace and pickling, and the same TypeError on bad fields."""
    import dataclasses
    import pickle

    a = np.arange(9, dtype=np.float64).reshape(3, 3)
    given = dict(path="/M", points=a, triangles=np.array([[0, 1, 2]], np.int32), face_of_triangle=np.zeros(1, np.int32),
                 normals=np.zeros((1, 3, 3), np.float32), uv_sets={}, material=np.zeros(1, np.int32),
                 instances=np.eye(4)[None], instance_paths=("",), dropped_faces=2)
    fast, slow = sc.MeshData.from_fields(given), sc.MeshData(**given)
    assert [f.name for f in dataclasses.fields(fast)] == [f.name for f in dataclasses.fields(slow)]
    for f in dataclasses.fields(slow):
        x, y = getattr(fast, f.name), getattr(slow, f.name)
        assert x is y or x == y, f.name
    assert fast.receive == "lightmap" and fast.asset_path is None and fast.n_triangles == 1
    assert repr(fast) == repr(slow)
    assert dataclasses.replace(fast, path="/N").path == "/N"
    back = pickle.loads(pickle.dumps(fast))
    np.testing.assert_array_equal(back.points, a)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.path = "/X"
    with pytest.raises(TypeError, match="unknown fields \\['colour'\\]"):
        sc.MeshData.from_fields({**given, "colour": 1})
    with pytest.raises(TypeError, match="missing \\['points'\\]"):
        sc.MeshData.from_fields({k: v for k, v in given.items() if k != "points"})


def test_hash_meta_bytes_depend_on_values_not_objects():
    """input_hash's per-mesh meta is pickled without a memo: a string shared by two tuples and two
    equal strings give the same bytes (the memo would write a back reference for the first)."""
    from uberbake.usd_io.read import _meta_bytes

    s = "".join(["light", "map"])
    shared = [("/A", s, 1.5, True, None, [("st", (3, 2))]), ("/B", s, 2, False, None, [])]
    separate = [("/A", "".join(["lig", "htmap"]), 1.5, True, None, [("st", (3, 2))]),
                ("/B", "".join(["lightm", "ap"]), 2, False, None, [])]
    assert shared[0][1] is shared[1][1] and separate[0][1] is not separate[1][1]
    assert _meta_bytes(shared) == _meta_bytes(separate)
    assert _meta_bytes(shared) != _meta_bytes([shared[1], shared[0]])
    assert _meta_bytes([("/A", 1)]) != _meta_bytes([("/A", 1.0)]) != _meta_bytes([("/A", True)])
