"""End-to-end bakes: closed forms through the whole pipeline, the bake layer, and the CLI.

Every value is read back the way a user would: the bake layer composed over the
stage, the EXR pages, and ``uberbake sample`` (surface lookup, bilinear filter,
decode).
"""
from __future__ import annotations

import glob
import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

import bake_stages as bs
from conftest import STAGES
from uberbake.bake.pipeline import bake_stage
from uberbake.cli import main
from uberbake.images import read_exr
from uberbake.query import open_bake


def _floor_points(n, half=0.9, y=0.0, rng=None):
    rng = rng or np.random.default_rng(0)
    p = np.c_[rng.uniform(-half, half, n), np.full(n, y), rng.uniform(-half, half, n)]
    return p, np.tile([0.0, 1.0, 0.0], (n, 1))


def _sample(out, p, n):
    r = open_bake(out).sample(p, n)
    return r.irradiance, r.source


# ---------------------------------------------------------------- closed forms
@pytest.mark.parametrize("bounces", [0, 2, None])
def test_furnace(tmp_path, bounces):
    """Closed room, albedo rho, emission Le: E = pi Le (1 - rho^(K+1)) / (1 - rho); converged pi Le/(1-rho)."""
    rho, Le = 0.5, 1.0
    stage = bs.furnace(tmp_path, rho=rho, Le=Le)
    out = str(tmp_path / "bake.usda")
    rep = bake_stage(stage, out, quality="medium", bounces=bounces if bounces is not None else 30)
    K = rep.bounces_done
    if bounces is not None:
        assert K == bounces
    expect = np.pi * Le * (1 - rho ** (K + 1)) / (1 - rho)
    p, n = _floor_points(400, y=-1.0)
    E, src = _sample(out, p, n)
    assert (src == "lightmap").all()
    # E0 is exact up to the estimator's spread; the mean over 400 points is tight
    assert abs(E.mean() / expect - 1) < 0.005
    assert np.abs(E / expect - 1).max() < 0.03
    if bounces is None:
        assert abs(E.mean() / (np.pi * Le / (1 - rho)) - 1) < 0.01


def _seed_spread(stage, out, p, n, seeds=(0, 1, 2, 3), **kw):
    vals = []
    for s in seeds:
        bake_stage(stage, out, seed=s, **kw)
        vals.append(_sample(out, p, n)[0][:, 0])
    vals = np.array(vals)
    return vals.mean(0), vals.std(0, ddof=1) / np.sqrt(len(seeds))


def test_disk_light_on_axis(tmp_path):
    """E = pi L r^2 / (r^2 + h^2) under a disk light (black floor: no bounces)."""
    r, h = 0.5, 1.0
    stage = bs.floor_with_light(tmp_path, "disk", radius=r, height=h, intensity=1.0)
    p = np.array([[0.0, 0.0, 0.0]])
    mean, se = _seed_spread(stage, str(tmp_path / "b.usda"), p, np.array([[0.0, 1.0, 0.0]]), quality="draft")
    exact = np.pi * r * r / (r * r + h * h)
    # 5 standard errors of the seed mean, plus half-float storage (1e-3 relative)
    assert abs(mean[0] - exact) < 5 * se[0] + 2e-3 * exact, (mean, se, exact)


def test_sphere_light_point_like(tmp_path):
    """A small sphere light: E = pi L (R/d)^2 cos(theta), exact for a sphere above the horizon."""
    R, L = 0.05, 10.0
    stage = bs.floor_with_light(tmp_path, "sphere", radius=R, intensity=L, height=1.0)
    p = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, -0.3]])
    n = np.tile([0.0, 1.0, 0.0], (2, 1))
    mean, se = _seed_spread(stage, str(tmp_path / "b.usda"), p, n, quality="draft")
    d = np.linalg.norm(p - [0, 1, 0], axis=1)
    exact = np.pi * L * (R / d) ** 2 * (1.0 / d)
    assert np.all(np.abs(mean - exact) < 5 * se + 5e-3 * exact), (mean, se, exact)


def _polygon_irradiance(p, n, verts, L=1.0):
    """Lambert's formula E = L/2 sum theta_i (n . g_i) for a polygon seen from p."""
    v = verts - p
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    E = 0.0
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        c = np.cross(a, b)
        theta = np.arctan2(np.linalg.norm(c), np.dot(a, b))
        E += theta * np.dot(n, c / np.linalg.norm(c))
    return abs(L / 2 * E)


def test_emitting_plane(tmp_path):
    """A large emissive plane above the floor (gather rays only): Lambert's polygon formula."""
    stage = bs.emitting_plane(tmp_path, size=40.0, height=1.0, Le=1.0)
    p = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.5]])
    n = np.tile([0.0, 1.0, 0.0], (2, 1))
    mean, se = _seed_spread(stage, str(tmp_path / "b.usda"), p, n, quality="draft")
    sky = np.array([[-20, 1, -20], [20, 1, -20], [20, 1, 20], [-20, 1, 20]], float)
    exact = np.array([_polygon_irradiance(q, np.array([0, 1.0, 0]), sky) for q in p])
    assert np.all(np.abs(mean - exact) < 5 * se + 2e-3 * exact), (mean, se, exact)


def test_linear_in_intensity_and_extreme_values(tmp_path):
    """1e-6 .. 1e6 times a unit light: results scale exactly, stay finite; huge values leave half floats."""
    base = None
    for scale in (1e-6, 1.0, 1e6):
        stage = bs.floor_with_light(tmp_path, "sphere", name=f"s{scale:g}.usda", radius=0.1,
                                    intensity=scale, albedo=0.5)
        out = str(tmp_path / f"b{scale:g}.usda")
        bake_stage(stage, out, quality="draft")
        p, n = _floor_points(50, half=1.5)
        E, _ = _sample(out, p, n)
        assert np.isfinite(E).all()
        if base is None:
            base = E / scale
        else:
            np.testing.assert_allclose(E / scale, base, rtol=3e-3, atol=1e-12)
        ch, _ = read_exr(glob.glob(str(tmp_path / "lightmaps" / f"b{scale:g}.*.exr"))[0])
        assert all(np.isfinite(v).all() for v in ch.values())


@pytest.mark.parametrize("mpu", [0.001, 1000.0])
def test_meters_per_unit(tmp_path, mpu):
    """A furnace authored in mm or km: same irradiance, texel count follows metres, not units."""
    size = 2.0 / mpu
    stage = bs.furnace(tmp_path, size=size, meters_per_unit=mpu, name=f"f{mpu:g}.usda")
    out = str(tmp_path / f"b{mpu:g}.usda")
    rep = bake_stage(stage, out, quality="draft", bounces=3)
    ref = bake_stage(bs.furnace(tmp_path, name="ref_stage.usda"), str(tmp_path / "ref.usda"), quality="draft",
                     bounces=3)
    # same texel density per metre (xatlas's own epsilons move chart borders by a texel at 1e-3 units)
    assert abs(rep.n_texels / ref.n_texels - 1) < 0.05
    p, n = _floor_points(200, half=0.9 * size / 2, y=-size / 2)
    E, src = _sample(out, p, n)
    assert (src == "lightmap").all()
    expect = np.pi * (1 - 0.5 ** 4) / 0.5
    assert abs(E.mean() / expect - 1) < 0.01


# ---------------------------------------------------------------- encodings and layer
def test_ahd_and_sh_agree_along_the_normal(tmp_path):
    out_a, out_s = str(tmp_path / "a.usda"), str(tmp_path / "s.usda")
    bake_stage(str(STAGES / "cornell_box.usda"), out_a, quality="draft", encoding="ahd")
    bake_stage(str(STAGES / "cornell_box.usda"), out_s, quality="draft", encoding="sh")
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(0.5, 5.0, 100), np.zeros(100), rng.uniform(0.5, 5.0, 100)]
    n = np.tile([0.0, 1.0, 0.0], (100, 1))
    Ea, sa = _sample(out_a, p, n)
    Es, ss = _sample(out_s, p, n)
    ok = (sa == "lightmap") & (ss == "lightmap")
    assert ok.sum() > 80
    # both store E_n exactly (SH DC shifted to match it); only half-float rounding differs
    np.testing.assert_allclose(Ea[ok], Es[ok], rtol=5e-3, atol=1e-3)
    names, _ = read_exr(glob.glob(str(tmp_path / "lightmaps" / "s.*.exr"))[0])
    assert set(names) == {f"SH{c}.{ch}" for c in range(4) for ch in "RGB"}


def test_bake_layer_composes_and_sources_untouched(tmp_path):
    from pxr import Usd, UsdGeom

    src = STAGES / "level" / "level.usda"
    before = {f: hashlib.sha256(open(f, "rb").read()).hexdigest()
              for f in glob.glob(str(STAGES / "level" / "**" / "*.usda"), recursive=True)}
    out = str(tmp_path / "level_bake.usda")
    rep = bake_stage(str(src), out, quality="draft", lit=True)
    after = {f: hashlib.sha256(open(f, "rb").read()).hexdigest() for f in before}
    assert before == after, "the bake modified a source layer"
    lit = Usd.Stage.Open(rep.lit_path)
    n_uv = 0
    for prim in lit.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("uberLightmapST")
            if pv and pv.HasValue():
                n_uv += 1
                assert len(pv.ComputeFlattened()) == len(UsdGeom.Mesh(prim).GetFaceVertexIndicesAttr().Get())
                tex = prim.GetAttribute("uberbake:lightmap:texture").Get()
                assert os.path.exists(tex.resolvedPath)
    assert n_uv >= 15
    # instances: each instance root carries its own placement; the prototype's charts
    # go to the asset layer on the asset's own paths
    offsets = set()
    for prim in lit.Traverse():
        if prim.IsInstance():
            a = prim.GetAttribute("primvars:uberbake:lightmapScaleOffset")
            if a and a.Get() is not None:
                offsets.add(tuple(a.Get()))
    assert len(offsets) >= 6
    from pxr import Sdf

    assets = Sdf.Layer.FindOrOpen(str(tmp_path / "level_bake_assets.usda"))
    assert assets.GetPrimAtPath("/Crate/Geom").attributes.get("primvars:uberLightmapST") is not None
    info = Sdf.Layer.FindOrOpen(out).customLayerData["uberbake"]
    assert info["inputHash"] and info["texels"] == rep.n_texels


def test_determinism(tmp_path):
    stage = str(STAGES / "cornell_box.usda")
    chans = []
    for i, seed in enumerate((7, 7, 8)):
        d = tmp_path / f"r{i}"
        d.mkdir()
        bake_stage(stage, str(d / "b.usda"), quality="draft", seed=seed)
        chans.append(read_exr(glob.glob(str(d / "lightmaps" / "*.exr"))[0])[0])
    assert all(np.array_equal(chans[0][k], chans[1][k]) for k in chans[0])
    assert not all(np.array_equal(chans[0][k], chans[2][k]) for k in chans[0])


def test_interrupted_write_leaves_nothing_broken(tmp_path, monkeypatch):
    import uberbake.usd_io.write as W

    stage = str(STAGES / "cornell_box.usda")
    out = tmp_path / "b.usda"
    bake_stage(stage, str(out), quality="draft")
    good = out.read_bytes()
    good_images = sorted(os.listdir(tmp_path / "lightmaps"))

    real = W._atomic_export

    def boom(layer, path):
        if path.endswith("b.usda"):
            raise KeyboardInterrupt
        return real(layer, path)

    monkeypatch.setattr(W, "_atomic_export", boom)
    with pytest.raises(KeyboardInterrupt):
        bake_stage(stage, str(out), quality="draft", seed=99)
    assert out.read_bytes() == good
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".uberbake-")]
    # the old layer's images are still there (new ones carry other names)
    assert set(good_images) <= set(os.listdir(tmp_path / "lightmaps"))
    monkeypatch.undo()
    assert open_bake(str(out)).sample(np.array([[2.78, 0.0, 2.8]]), np.array([[0.0, 1.0, 0.0]])).source[0] == "lightmap"


# ---------------------------------------------------------------- CLI
def test_cli_bake_golden(tmp_path, capsys):
    out = tmp_path / "c.usda"
    rc = main(["bake", str(STAGES / "cornell_box.usda"), "-o", str(out), "--quality", "draft", "--lit"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "texels" in err and "rays" in err and "total" in err
    assert (tmp_path / "c_lit.usda").exists()
    exr = glob.glob(str(tmp_path / "lightmaps" / "*.exr"))
    oiiotool = os.path.join(os.path.dirname(sys.executable), "oiiotool")
    info = subprocess.run([oiiotool, "--info", "-v", exr[0]], capture_output=True, text=True)
    assert info.returncode == 0 and "En.R" in info.stdout and "D.X" in info.stdout
    # sample through the CLI
    pts = tmp_path / "p.npy"
    np.save(pts, np.array([[2.78, 0.0, 2.8, 0, 1, 0], [100.0, 100.0, 100.0, 0, 1, 0]]))
    rc = main(["sample", str(out), "--points", str(pts), "--json"])
    assert rc == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res[0]["source"] == "lightmap" and res[0]["irradiance"][0] > 0
    assert res[1]["source"] == "none" and res[1]["irradiance"] == [0.0, 0.0, 0.0]


def test_cli_console_script_exit_codes(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "uberbake")
    r = subprocess.run([exe, "bake", str(tmp_path / "missing.usda"), "-o", str(tmp_path / "o.usda")],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "missing.usda" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([exe, "bake", "x.usda"], capture_output=True, text=True)
    assert r.returncode == 2          # usage: -o is required
    r = subprocess.run([exe, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "bake" in r.stdout


def _bad(tmp_path, capsys, argv, *needles):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".uberbake-")]


def test_bad_inputs(tmp_path, capsys):
    from pxr import Usd

    from uberbake.usd_io import authoring, shapes

    cornell = str(STAGES / "cornell_box.usda")
    # malformed layer
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\ndef Mesh \"M\" {\n")
    _bad(tmp_path, capsys, ["bake", str(bad), "-o", str(tmp_path / "o.usda")], "bad.usda")
    # output equals an input layer
    _bad(tmp_path, capsys, ["bake", cornell, "-o", cornell], "input layers")
    # output folder missing / not a folder
    _bad(tmp_path, capsys, ["bake", cornell, "-o", str(tmp_path / "nope" / "o.usda")], "does not exist")
    # no lights, no emission
    st = Usd.Stage.CreateNew(str(tmp_path / "dark.usda"))
    shapes.add_quad(st, "/Floor", [(0, 0, 0), (1, 0, 0), (1, 0, -1), (0, 0, -1)])
    st.Save()
    _bad(tmp_path, capsys, ["bake", str(tmp_path / "dark.usda"), "-o", str(tmp_path / "o.usda")], "no lights")
    # nothing lightmapped
    st = Usd.Stage.CreateNew(str(tmp_path / "nolm.usda"))
    q = shapes.add_quad(st, "/Floor", [(0, 0, 0), (1, 0, 0), (1, 0, -1), (0, 0, -1)])
    authoring.set_lightmap_settings(q.GetPrim(), receive="none")
    shapes.add_light(st, "/L", "sphere", translate=(0, 1, 0))
    st.Save()
    _bad(tmp_path, capsys, ["bake", str(tmp_path / "nolm.usda"), "-o", str(tmp_path / "o.usda")], "no lightmapped")
    # a texel budget beyond memory: refused up front with the estimate and the way out
    _bad(tmp_path, capsys, ["bake", cornell, "-o", str(tmp_path / "o.usda"), "--texelsPerUnit", "2000",
                            "--memory-budget", "1"], "GiB", "--texelsPerUnit")
    # bad numbers
    _bad(tmp_path, capsys, ["bake", cornell, "-o", str(tmp_path / "o.usda"), "--samples", "0"], "--samples")
    assert not (tmp_path / "o.usda").exists()


def test_cli_inspect_and_validate(tmp_path, capsys):
    import json

    assert main(["inspect", str(STAGES / "level" / "level.usda"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert isinstance(info, dict) and info
    assert main(["validate", str(STAGES / "cornell_box.usda")]) == 0
    capsys.readouterr()
    bad = tmp_path / "bad.usda"
    bad.write_text('#usda 1.0\ndef UberDoor "D" {\n}\n')
    assert main(["validate", str(bad)]) == 1
