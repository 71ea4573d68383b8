"""Dynamic light sets: linearity against direct bakes, receiver thresholds, storage, queries."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

import bake_stages as bs
from conftest import STAGES
from uberbake.bake.lightsets import select_receivers
from uberbake.bake.pipeline import bake_stage
from uberbake.cli import main
from uberbake.query import open_bake


def _points(n=300, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-2.8, 2.8, n), np.zeros(n), rng.uniform(-2.8, 2.8, n)]
    keep = ~((np.abs(p[:, 0]) < 0.6) & (np.abs(p[:, 2]) < 0.6))       # not under the block
    return p[keep], np.tile([0.0, 1.0, 0.0], (keep.sum(), 1))


@pytest.fixture(scope="module")
def dyn(tmp_path_factory):
    d = tmp_path_factory.mktemp("sets")
    out = str(d / "bake.usda")
    rep = bake_stage(bs.room_with_sets(d), out, quality="draft", samples=128)
    return d, out, rep


def test_linearity_against_direct_bakes(dyn, tmp_path):
    """base + sum_j w_j S_j equals a bake with the lights scaled by w_j (within noise)."""
    _, out, _ = dyn
    weights = [np.array([0.3] * 3), np.array([1.0, 0.5, 0.2]), np.array([2.0] * 3)]
    ref_stage = bs.room_with_sets(tmp_path, name="ref.usda", weights=weights, dynamic=False)
    ref_out = str(tmp_path / "ref_bake.usda")
    bake_stage(ref_stage, ref_out, quality="draft", samples=128)
    p, n = _points()
    got = open_bake(out).sample(p, n, weights={f"/World/Sets/S{k}": w for k, w in enumerate(weights)}).irradiance
    want = open_bake(ref_out).sample(p, n).irradiance
    assert np.isfinite(got).all()
    rel = np.abs(got - want) / np.maximum(want, 1e-3 * want.max())
    # independent random streams: per-point noise of a draft bake, mean much tighter
    assert np.median(rel) < 0.03 and abs(got.sum() / want.sum() - 1) < 0.01, (np.median(rel), got.sum() / want.sum())


def test_weights_zero_is_base_and_one_is_default(dyn):
    _, out, _ = dyn
    b = open_bake(out)
    p, n = _points(100)
    base = b.sample(p, n, base_only=True).irradiance
    off = b.sample(p, n, weights={f"S{k}": np.zeros(3) for k in range(3)}).irradiance
    np.testing.assert_allclose(off, base, rtol=2e-3, atol=1e-6)
    on = b.sample(p, n).irradiance
    assert (on >= base - 1e-6).all() and on.sum() > 1.5 * base.sum()
    big = b.sample(p, n, weights={"S0": np.full(3, 1e4)}).irradiance
    assert np.isfinite(big).all() and big.sum() > 100 * on.sum()


def test_threshold_bound_and_storage(dyn):
    _, _, rep = dyn
    assert len(rep.contributions) == 3
    for c in rep.contributions:
        assert c.dropped_fraction <= 0.01 + 1e-9
        assert 0 < c.n_receivers <= rep.n_texels
        assert np.isfinite(c.sh).all()


def test_select_receivers_closed_form():
    lum = np.array([0.0, 1e-4, 1e-3, 0.5, 1.0])
    mask, thr, dropped = select_receivers(lum, 1e-3, 0.01)
    assert mask.tolist() == [False, False, False, True, True] and thr == pytest.approx(1e-3)
    assert dropped == pytest.approx(1.1e-3 / 1.5011)
    # a threshold that would drop too much is lowered to respect the bound
    lum = np.full(1000, 1.0)
    lum[0] = 2.0
    mask, thr, dropped = select_receivers(lum, 0.6, 0.01)
    assert dropped <= 0.01 and mask.sum() >= 990
    mask, thr, dropped = select_receivers(np.zeros(10), 1e-3, 0.01)
    assert not mask.any() and dropped == 0.0


def test_set_that_lights_nothing_is_stored_empty(tmp_path):
    from pxr import Usd

    from uberbake.usd_io import authoring, shapes

    path = bs.room_with_sets(tmp_path)
    st = Usd.Stage.Open(path)
    # a light outside the closed room
    shapes.add_light(st, "/World/Lights/Outside", "sphere", radius=0.1, intensity=50.0, translate=(0, 1.5, 10))
    authoring.define_light_set(st, "/World/Sets/Outside", ["/World/Lights/Outside"])
    st.Save()
    rep = bake_stage(path, str(tmp_path / "b.usda"), quality="draft")
    c = [c for c in rep.contributions if c.path == "/World/Sets/Outside"][0]
    assert c.n_receivers == 0
    # and a localised set costs in proportion to what it can light: its shadow rays
    # go to fewer receivers than the room has
    assert all(c.n_candidates <= rep.n_texels for c in rep.contributions)


def test_layer_has_combinations(dyn):
    from pxr import Sdf

    d, out, rep = dyn
    sets = Sdf.Layer.FindOrOpen(os.path.join(d, "bake_sets.usdc"))
    cs = sets.GetPrimAtPath("/LightSets/Combinations")
    recv = np.asarray(cs.attributes["uberbake:receivers"].default)
    offs = np.asarray(cs.attributes["uberbake:offsets"].default)
    vals = np.asarray(cs.attributes["uberbake:values"].default)
    assert offs[-1] == len(recv) and len(np.unique(recv)) == len(recv)
    # memory is linear in (sets x affected receivers)
    assert vals.size == sum(c.n_receivers for c in rep.contributions) * 12


def test_no_sets_no_set_data(tmp_path):
    out = tmp_path / "c.usda"
    rep = bake_stage(str(STAGES / "cornell_box.usda"), str(out), quality="draft")
    assert rep.contributions == []
    assert not (tmp_path / "c_sets.usdc").exists()
    assert "light sets" not in rep.summary()


def test_cli_sample_weights(dyn, tmp_path, capsys):
    _, out, _ = dyn
    pts = tmp_path / "p.npy"
    p, n = _points(5)
    np.save(pts, np.c_[p, n])
    assert main(["sample", out, "--points", str(pts), "--weights", "S0=0,S1=1:0.5:0,/World/Sets/S2=2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res) == len(p) and all(r["source"] == "lightmap" for r in res)
    assert main(["sample", out, "--points", str(pts), "--weights", "Nope=1"]) == 1
    assert "Nope" in capsys.readouterr().err
    assert main(["sample", out, "--points", str(pts), "--weights", "S0=abc"]) == 1
    assert main(["sample", out, "--points", str(pts), "--weights", "S0=1", "--base"]) == 2


def test_light_in_two_sets_first_wins(tmp_path):
    from pxr import Usd

    from uberbake.usd_io import authoring

    path = bs.room_with_sets(tmp_path)
    st = Usd.Stage.Open(path)
    authoring.add_lights_to_set(st.GetPrimAtPath("/World/Sets/S1"), ["/World/Lights/L0"])
    authoring.define_light_set(st, "/World/Sets/Empty", [])
    st.Save()
    rep = bake_stage(path, str(tmp_path / "b.usda"), quality="draft")
    msgs = [d.message for d in rep.diagnostics]
    assert any("two dynamic light sets" in m and "/World/Sets/S0" in m for m in msgs)
    assert any("no lights" in m for m in msgs)
    ref = bake_stage(bs.room_with_sets(tmp_path, name="ref.usda"), str(tmp_path / "r.usda"), quality="draft")
    p, n = _points(100)
    got = open_bake(str(tmp_path / "b.usda")).sample(p, n).irradiance       # every set on
    want = open_bake(str(tmp_path / "r.usda")).sample(p, n).irradiance
    assert abs(got.sum() / want.sum() - 1) < 0.02          # L0 counted once, not twice
    del ref


def test_set_and_door_bad_input(tmp_path, capsys, monkeypatch):
    from pxr import Usd

    import uberbake.bake.pipeline as P
    from uberbake.usd_io import authoring

    path = bs.room_with_sets(tmp_path)
    monkeypatch.setattr(P, "MAX_DYNAMIC_SETS", 2)
    assert main(["bake", path, "-o", str(tmp_path / "b.usda"), "--quality", "draft"]) == 1
    assert "limit of 2" in capsys.readouterr().err
    monkeypatch.undo()
    st = Usd.Stage.Open(path)
    authoring.define_door(st, "/World/Door", ["/World/Block"], (50, 50, 50), (51, 52, 50.2))
    st.Save()
    assert main(["bake", path, "-o", str(tmp_path / "b.usda"), "--quality", "draft"]) == 1
    err = capsys.readouterr().err
    assert "/World/Door" in err and "touch no geometry" in err
    assert not (tmp_path / "b.usda").exists()


def test_sample_rejects_negative_weights_and_missing_pages(dyn, tmp_path, capsys):
    import shutil

    d, out, _ = dyn
    pts = tmp_path / "p.npy"
    np.save(pts, np.c_[_points(3)])
    assert main(["sample", out, "--points", str(pts), "--weights", "S0=-1"]) == 1
    assert ">= 0" in capsys.readouterr().err
    copy = tmp_path / "copy"
    shutil.copytree(d, copy)
    for f in (copy / "lightmaps").iterdir():
        f.unlink()
    assert main(["sample", str(copy / "bake.usda"), "--points", str(pts)]) == 1
    err = capsys.readouterr().err
    assert "lightmap page" in err and "Traceback" not in err


def test_door_of_a_level_whose_every_light_is_in_a_set_is_empty_and_traces_nothing(tmp_path):
    """A door carries the base's light only (docs/doors.md). With every light in a dynamic set
    the base is dark, so the door is stored empty, with a warning naming it, and costs no ray;
    the same level with its lights static gives the door light."""
    from uberbake import levelgen

    reps = {}
    for sets in (None, 0):
        path = tmp_path / f"l{sets}.usda"
        levelgen.generate_level(path, rooms=(2, 1), props_per_room=1, lights_per_room=1, light_sets=sets)
        reps[sets] = bake_stage(str(path), str(tmp_path / f"b{sets}.usda"), quality="draft", samples=16)
    dark = [c for c in reps[None].contributions if c.kind == "door"]
    lit = [c for c in reps[0].contributions if c.kind == "door"]
    assert len(dark) == len(lit) == 1
    assert dark[0].n_receivers == 0 and dark[0].rays == 0 and dark[0].stats["no_base_light"]
    assert any(d.prim == dark[0].path and "carries none" in d.message for d in reps[None].diagnostics)
    assert lit[0].n_receivers > 100 and lit[0].rays > 0 and not lit[0].stats["no_base_light"]
    assert not any("carries none" in d.message for d in reps[0].diagnostics)
