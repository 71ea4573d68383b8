"""``uberbake blend`` and ``uberbake preview``: golden runs, bad inputs, the Cornell reference.

* blend: exit 0; the EXR pages are readable by oiiotool and equal the numpy path
  ``query.Bake.pages_for`` for the same weights within half-float rounding (2^-11
  relative, the bake's half policy; float32 rounding with --float).
* preview of the Cornell box (draft bake, fixed seed, fixed camera) against the stored
  tests/data/cornell_preview.exr (scripts/make_reference_images.py), both tone-mapped with
  the reference's exposure: mean |diff| < 1 and 99th percentile < 4 (8-bit levels).
* ``--camera PRIM``: the UsdGeom.Camera read from the lit composition (closed-form
  eye/target/up/fov) gives the same picture as the equivalent look-at dict.
* bad inputs: exit 1 (input problems) or 2 (usage), a one-line message, no traceback.
"""
from __future__ import annotations

import importlib.util
import math
import os
import shutil
import subprocess

import numpy as np
import pytest

import bake_stages as bs
from conftest import REPO
from uberbake.cli import main
from uberbake.errors import RuntimeContextError

OIIOTOOL = "/tmp/venv/bin/oiiotool"
HALF_REL = 2.0 ** -11


def _script():
    spec = importlib.util.spec_from_file_location("make_reference_images",
                                                  REPO / "scripts" / "make_reference_images.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module", autouse=True)
def gl():
    from uberbake.runtime import create_context

    try:
        create_context().release()
    except RuntimeContextError as exc:
        pytest.skip(f"no OpenGL 4.3 context: {exc}")


@pytest.fixture(scope="module")
def dyn(tmp_path_factory):
    """room_with_sets with two cameras authored in the level, baked at draft."""
    from pxr import Usd, UsdGeom

    from uberbake.bake.pipeline import bake_stage
    from uberbake.query import open_bake

    d = tmp_path_factory.mktemp("cli_runtime")
    path = bs.room_with_sets(d)
    stage = Usd.Stage.Open(path)
    cam = UsdGeom.Camera.Define(stage, "/World/Cam")
    cam.AddTranslateOp().Set((2.5, 1.5, 2.5))
    cam.AddRotateYOp().Set(45.0)                    # -Z turns to (-1, 0, -1)/sqrt 2: into the room
    cam.GetFocalLengthAttr().Set(20.0)
    cam.GetVerticalApertureAttr().Set(20.0)         # fov = 2 atan(1/2)
    cam.GetHorizontalApertureAttr().Set(26.67)
    UsdGeom.Xform.Define(stage, "/World/NotACam")
    stage.GetRootLayer().Save()
    out = str(d / "bake.usda")
    bake_stage(path, out, quality="draft", samples=64)
    return d, out, open_bake(out)


@pytest.fixture(scope="module")
def cornell(tmp_path_factory):
    from uberbake.bake.pipeline import bake_stage

    d = tmp_path_factory.mktemp("cli_cornell")
    ref = _script().REFERENCE
    out = str(d / "cornell_bake.usda")
    bake_stage(ref["stage"], out, quality=ref["quality"])
    return out, ref


def run(argv) -> int:
    """main(argv), with argparse's SystemExit (usage errors) turned into its code."""
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)


def read_pages(folder, stem):
    from uberbake.images import read_exr

    files = sorted(f for f in os.listdir(folder) if f.startswith(stem + ".page") and f.endswith(".exr"))
    return [read_exr(os.path.join(folder, f))[0] for f in files], files


def check_close(got, want_stacks, names, rel):
    assert len(got) == len(want_stacks)
    for g, w in zip(got, want_stacks):
        assert sorted(g) == sorted(names)
        for i, n in enumerate(names):
            scale = float(np.abs(w[..., i]).max())
            err = np.abs(g[n].astype(np.float64) - w[..., i])
            # half: relative rounding per value (values that flush to 0 are tiny vs the scale)
            assert np.all(err <= rel * np.abs(w[..., i]) + 1e-4 * scale + 64 * 2.0 ** -23 * scale), n


def test_blend_golden(dyn, tmp_path, capsys):
    _, out, bake = dyn
    dest = tmp_path / "new" / "maps"                  # created, parents too
    w = "S0=0,S1=1.5:0.5:0.25,/World/Sets/S2=2"
    assert main(["blend", out, "--weights", w, "-o", str(dest)]) == 0
    cap = capsys.readouterr()
    assert "3 set(s)" in cap.err and "--weights:" in cap.err and "Traceback" not in cap.err
    pages, files = read_pages(dest, "bake")
    assert files == ["bake.page0.exr"] and cap.out.strip().endswith("bake.page0.exr")
    info = subprocess.run([OIIOTOOL, "--info", "-v", str(dest / files[0])], capture_output=True, text=True)
    assert info.returncode == 0 and "uberbakeWeights" in info.stdout
    for n in bake.channel_names:
        assert n in info.stdout
    want = bake.pages_for({"S0": np.zeros(3), "S1": np.array([1.5, 0.5, 0.25]), "/World/Sets/S2": np.full(3, 2.0)})
    check_close(pages, want, bake.channel_names, HALF_REL)
    # --float: float32 rounding only
    assert main(["blend", out, "--weights", w, "--float", "-o", str(tmp_path / "f")]) == 0
    check_close(read_pages(tmp_path / "f", "bake")[0], want, bake.channel_names, 64 * 2.0 ** -23)


def test_blend_default_and_base(dyn, tmp_path):
    _, out, bake = dyn
    assert main(["blend", out, "--float", "-o", str(tmp_path / "d")]) == 0
    check_close(read_pages(tmp_path / "d", "bake")[0], bake.pages_for(None), bake.channel_names, 64 * 2.0 ** -23)
    assert main(["blend", out, "--base", "--float", "-o", str(tmp_path / "b")]) == 0
    base = read_pages(tmp_path / "b", "bake")[0]
    for g, w in zip(base, bake.page_stack):
        for i, n in enumerate(bake.channel_names):
            assert np.array_equal(g[n], w[..., i])        # the stored pages, unchanged


def test_blend_bad_inputs(dyn, cornell, tmp_path, capsys):
    _, out, _ = dyn
    cb, _ = cornell
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        (["blend", out, "--weights", "Nope=1", "-o", str(tmp_path / "x")], 1, "known: /World/Sets/S0"),
        (["blend", out, "--weights", "S0=abc", "-o", str(tmp_path / "x")], 1, "bad weight"),
        (["blend", out, "--weights", "S0=-1", "-o", str(tmp_path / "x")], 1, ">= 0"),
        (["blend", out, "-o", str(afile)], 1, "not a folder"),
        (["blend", out, "--base", "--weights", "S0=1", "-o", str(tmp_path / "x")], 2, "exclude"),
        (["blend", str(tmp_path / "missing.usda"), "-o", str(tmp_path / "x")], 1, "does not exist"),
        (["blend", cb, "--weights", "S0=1", "-o", str(tmp_path / "x")], 1, "no dynamic light sets"),
        (["blend", out], 2, "required"),
    ]
    for argv, code, msg in cases:
        rc = run(argv)
        err = capsys.readouterr().err
        assert rc == code, (argv, err)
        assert msg in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "x").exists()             # nothing created for a failed input
    # a bake without sets and no weights: its base pages, with a warning
    assert main(["blend", cb, "-o", str(tmp_path / "cb")]) == 0
    assert "writing the base pages" in capsys.readouterr().err
    assert len(read_pages(tmp_path / "cb", "cornell_bake")[0]) == 1


def test_preview_cornell_matches_reference(cornell, tmp_path):
    from uberbake.images import read_exr
    from uberbake.runtime.preview import auto_exposure, render_preview, tone_map
    from uberbake.usd_io.read_bake import load_bake

    out, ref = cornell
    data, _ = read_exr(REPO / "tests" / "data" / "cornell_preview.exr")
    want = np.stack([data[c] for c in "RGB"], -1).astype(np.float32)
    got = render_preview(load_bake(out), camera=ref["camera"], width=ref["width"], height=ref["height"])
    assert got.shape == want.shape == (120, 160, 3)
    k = auto_exposure(want)
    diff = np.abs(tone_map(got, k).astype(np.float64) - tone_map(want, k))
    assert diff.mean() < 1.0 and np.percentile(diff, 99) < 4.0, (diff.mean(), np.percentile(diff, 99))
    assert (want.sum(-1) > 0).mean() > 0.3              # the reference is not empty
    # the CLI writes the same frame
    png = tmp_path / "frame.png"
    assert main(["preview", out, "-o", str(png), "--width", "160", "--height", "120", "--exposure", str(k)]) == 0
    assert png.stat().st_size > 1000


def test_camera_prim_closed_form(dyn):
    from uberbake.usd_io.camera import read_bake_camera

    _, _, bake = dyn
    cam = read_bake_camera(bake.data, "/World/Cam")
    assert np.allclose(cam["eye"], (2.5, 1.5, 2.5))
    assert np.allclose(cam["target"] - cam["eye"], np.array([-1.0, 0.0, -1.0]) / math.sqrt(2))
    assert np.allclose(cam["up"], (0.0, 1.0, 0.0))
    assert cam["fov_deg"] == pytest.approx(math.degrees(2 * math.atan(0.5)))


def test_preview_camera_weights_and_sheet(dyn, tmp_path, capsys):
    import OpenImageIO as oiio

    from uberbake.runtime.preview import render_preview, tone_map
    from uberbake.usd_io.camera import read_bake_camera

    _, out, bake = dyn
    png = tmp_path / "f.png"
    argv = ["preview", out, "--camera", "/World/Cam", "--weights", "S0=0,S1=2", "--width", "80", "--height", "60",
            "--exposure", "2", "--sets-sheet", "-o", str(png)]
    assert main(argv) == 0
    capsys.readouterr()
    img = oiio.ImageBuf(str(png)).get_pixels(oiio.UINT8)
    want = tone_map(render_preview(bake.data, camera=read_bake_camera(bake.data, "/World/Cam"), width=80,
                                   height=60, weights={"S0": 0.0, "S1": 2.0}), 2.0)
    assert np.array_equal(img, want)
    assert want.mean() > 5                                # lit from inside the room
    sheet = oiio.ImageBuf(str(tmp_path / "f_sets.png"))
    # base + 3 sets -> 2 x 2 tiles of 80 x (60 + 20 label) with 4 px gaps
    assert (sheet.spec().width, sheet.spec().height) == (2 * 84 - 4, 2 * 84 - 4)


def test_preview_bad_inputs(dyn, cornell, tmp_path, capsys):
    _, out, _ = dyn
    cb, _ = cornell
    o = str(tmp_path / "x.png")
    cases = [
        (["preview", out, "--camera", "/World/Nope", "-o", o], 1, "no prim /World/Nope"),
        (["preview", out, "--camera", "/World/NotACam", "-o", o], 1, "not a UsdGeom.Camera"),
        (["preview", out, "--weights", "Nope=1", "-o", o], 1, "Nope"),
        (["preview", out, "-o", str(tmp_path / "no" / "x.png")], 1, "folder does not exist"),
        (["preview", cb, "--sets-sheet", "-o", o], 1, "no dynamic light sets"),
        (["preview", out, "--base", "--weights", "S0=1", "-o", o], 2, "exclude"),
        (["preview", out, "--width", "0", "-o", o], 2, "--width"),
        (["preview", out, "--exposure", "bright", "-o", o], 2, "--exposure"),
    ]
    for argv, code, msg in cases:
        rc = run(argv)
        err = capsys.readouterr().err
        assert rc == code and msg in err and "Traceback" not in err, (argv, rc, err)
    assert run(["preview", out, "--camera", "/World/Cam", "--view", "auto", "-o", o]) == 2
    assert "not allowed" in capsys.readouterr().err
    assert not os.path.exists(o)


def test_oiiotool_available():
    assert shutil.which(OIIOTOOL) or os.path.exists(OIIOTOOL)
