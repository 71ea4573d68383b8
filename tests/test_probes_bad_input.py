"""Bad probe volumes through the CLI: a clear message naming the prim, exit 1, nothing written.

Each stage is a small emissive furnace room (lightmapped, no lights needed) with one
UberProbeVolume; ``uberbake bake --quality draft`` must refuse it.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from uberbake.cli import main
from uberbake.errors import BakeInputError
from uberbake.usd_io import authoring, schema, shapes

VOL = "/World/Probes/Vol"


def _stage(tmp_path, *, solid=None, **vol):
    path = str(tmp_path / "bad.usda")
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    mat = shapes.add_preview_material(stage, "/World/Looks/F", (0.5,) * 3, (1.0,) * 3)
    shapes.add_box_mesh(stage, "/World/Room", (-1, -1, -1), (1, 1, 1), inward=True, material=mat)
    if solid is not None:
        shapes.add_box_mesh(stage, "/World/Solid", solid[0], solid[1], material=mat)
    UsdGeom.Scope.Define(stage, "/World/Probes")
    fix = vol.pop("fix", None)
    prim = authoring.define_probe_volume(stage, VOL, **vol)
    if fix is not None:                       # author what define_probe_volume refuses
        for name, value in fix.items():
            prim.GetAttribute(name).Set(Gf.Vec3f(*value))
    stage.Save()
    return path


def _bake_fails(tmp_path, stage, capsys, *words):
    out = str(tmp_path / "out" / "bake.usda")
    os.makedirs(os.path.dirname(out))
    rc = main(["bake", stage, "-o", out, "--quality", "draft", "-q"])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert VOL in err, err
    for w in words:
        assert w in err, err
    assert len(err.strip().splitlines()) == 1, err     # one line, no traceback
    assert os.listdir(os.path.dirname(out)) == []       # no layer, no images, no probe payload
    return err


def test_zero_size_global(tmp_path, capsys):
    st = _stage(tmp_path, kind="global", bounds_min=(-0.5, -0.5, -0.5), bounds_max=(0.5, 0.5, 0.5),
                fix={schema.PROBE_BOUNDS_MAX: (0.5, -0.5, 0.5)})
    _bake_fails(tmp_path, st, capsys, "zero or negative size along y")


def test_zero_size_local(tmp_path, capsys):
    st = _stage(tmp_path, kind="local", bounds_min=(-0.5, -0.5, -0.5), bounds_max=(0.5, 0.5, 0.5), spacing=0.25,
                fix={schema.PROBE_BOUNDS_MIN: (0.5, -0.5, 0.5)})
    _bake_fails(tmp_path, st, capsys, "zero or negative size along xz")


def test_negative_size_rejected_by_reader(tmp_path, capsys):
    st = _stage(tmp_path, kind="global", bounds_min=(-0.5, -0.5, -0.5), bounds_max=(0.5, 0.5, 0.5),
                fix={schema.PROBE_BOUNDS_MAX: (0.5, -0.7, 0.5)})
    _bake_fails(tmp_path, st, capsys, schema.PROBE_BOUNDS_MIN)


def test_global_over_budget(tmp_path, capsys):
    st = _stage(tmp_path, kind="global", bounds_min=(-0.9, -0.9, -0.9), bounds_max=(0.9, 0.9, 0.9),
                min_spacing=0.002, max_spacing=0.004)
    err = _bake_fails(tmp_path, st, capsys, "over the budget of 2,000,000", "minSpacing (now 0.002")
    est = int(err.split("about ")[1].split(" probes")[0].replace(",", ""))
    # full lattice at the finest size is 901^3 = 7.3e8; the shell estimate (6 walls of 3.24 m2) is lower
    assert 2_000_000 < est <= 901 ** 3


def test_local_over_budget(tmp_path, capsys):
    st = _stage(tmp_path, kind="local", bounds_min=(-0.9, -0.9, -0.9), bounds_max=(0.9, 0.9, 0.9), spacing=0.0005)
    _bake_fails(tmp_path, st, capsys, "lattice sites", "spacing (now 0.0005")


def test_global_no_free_space(tmp_path, capsys):
    """The volume lies inside a solid block: probes pushed out of it leave the volume."""
    st = _stage(tmp_path, solid=((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6)), kind="global",
                bounds_min=(-0.3, -0.3, -0.3), bounds_max=(0.3, 0.3, 0.3), min_spacing=0.1, max_spacing=0.2)
    _bake_fails(tmp_path, st, capsys, "contains no free space")


def test_tetrahedralisation_failure(tmp_path, capsys, monkeypatch):
    """Qhull failing (injected: real probe sets are jittered and never fully coplanar)."""
    import scipy.spatial

    def fail(*_a, **_k):
        raise scipy.spatial.QhullError("QH6154 Qhull precision error: initial simplex is flat")

    monkeypatch.setattr(scipy.spatial, "Delaunay", fail)
    st = _stage(tmp_path, kind="global", bounds_min=(-0.9, -0.9, -0.9), bounds_max=(0.9, 0.9, 0.9),
                min_spacing=0.3, max_spacing=0.6)
    _bake_fails(tmp_path, st, capsys, "tetrahedralisation of", "QH6154", "failed")


def test_estimate_tracks_built_count():
    """The up-front estimate is neither far below nor far above what the octree places."""
    from uberbake.probes.global_grid import build_global_grid, estimate_global_probes
    from uberbake.raytrace import RayTracer
    from uberbake.scene import ProbeVolume
    from scene_builders import box, make_mesh, scene_from_meshes

    pts, tris = box((-1, -1, -1), (1, 1, 1))
    scene = scene_from_meshes([make_mesh("/Room", pts, np.asarray(tris)[:, ::-1])])   # inward
    tracer = RayTracer(scene.tri_vertices, diagonal=scene.diagonal)
    for mn in (0.4, 0.2):
        v = ProbeVolume(path="/V", kind="global", bounds_min=np.full(3, -0.9), bounds_max=np.full(3, 0.9),
                        world_from_volume=np.eye(4), min_spacing=mn, max_spacing=4 * mn)
        built = build_global_grid(scene, v, tracer, rng=np.random.default_rng(0), visibility=False).n_probes
        est = estimate_global_probes(scene, v)
        assert 0.7 * built <= est <= 2.0 * built, (mn, est, built)
    with pytest.raises(BakeInputError, match="over the budget"):
        build_global_grid(scene, v, tracer, rng=np.random.default_rng(0), max_probes=10)
