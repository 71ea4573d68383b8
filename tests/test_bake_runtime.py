"""GPU runtime of a bake layer (uberbake.runtime.bake_runtime) against the numpy path.

On a real small bake (tests/bake_stages.room_with_sets at draft: 3 overlapping light
sets over a closed room):

* the combinations read back from the layer are exactly what ``cluster_receivers`` /
  ``pack_values`` give for the stored sets (no re-clustering at load);
* for random RGB weights, ``BakeRuntime.pages()`` equals ``query.Bake.pages_for`` (the
  float64 numpy combination, same encoder, same scatter and dilation) to float32
  rounding: the combiner sums in float32, so per channel |gpu - numpy| <= 64 eps32 x the
  page's largest |value| (measured: <= 2 eps32);
* an update after changing one set dispatches exactly the combinations whose set list
  holds it; no change dispatches nothing;
* names: unknown or bad weights raise UberBakeError naming the known sets.
"""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

import bake_stages as bs
from uberbake.errors import RuntimeContextError, StageOpenError, UberBakeError

EPS32 = 2.0 ** -23




@pytest.fixture(scope="module")
def dyn(tmp_path_factory):
    from uberbake.bake.pipeline import bake_stage
    from uberbake.query import open_bake

    d = tmp_path_factory.mktemp("bake_runtime")
    out = str(d / "bake.usda")
    bake_stage(bs.room_with_sets(d), out, quality="draft", samples=64)
    return out, open_bake(out)


@pytest.fixture()
def rt(dyn, ctx):
    from uberbake.runtime.bake_runtime import BakeRuntime

    out, bake = dyn
    with BakeRuntime(out, ctx=ctx, data=bake.data) as r:
        yield r


def assert_pages_close(got, want_stacks, names, tol=64 * EPS32):
    assert len(got) == len(want_stacks)
    for p, (g, w) in enumerate(zip(got, want_stacks)):
        assert list(g) == list(names), "channel layout differs from the bake's pages"
        for i, n in enumerate(names):
            scale = max(float(np.abs(w[..., i]).max()), 1e-30)
            err = float(np.abs(g[n].astype(np.float64) - w[..., i]).max())
            assert g[n].shape == w.shape[:2] and g[n].dtype == np.float32
            assert err <= tol * scale, f"page {p} channel {n}: max |gpu - numpy| = {err:.3g} (scale {scale:.3g})"


def test_stored_combinations_equal_clustering(rt, dyn):
    from uberbake.bake.combinations import cluster_receivers, masks_from_receivers, pack_values

    _, bake = dyn
    n = rt.n_texels
    want = cluster_receivers(masks_from_receivers([s.receivers for s in rt.sets], n), n_receivers=n)
    got = rt.combos
    assert got.sets == want.sets and got.n_sets == want.n_sets == 3 and got.n_receivers == want.n_receivers
    assert np.array_equal(got.receivers, want.receivers) and np.array_equal(got.offsets, want.offsets)
    assert np.array_equal(got.combination_of, want.combination_of)
    # overlapping sets: some receivers are in more than one set
    assert max(len(s) for s in got.sets) >= 2
    by_path = {c.path: c for c in bake.data.sets.contributions}
    packed = pack_values(want, [by_path[s.path].sh.reshape(len(s.receivers), -1) for s in rt.sets],
                         [by_path[s.path].receivers for s in rt.sets])
    assert np.array_equal(rt.stored.packed, packed)
    assert np.array_equal(rt.stored.base, bake.data.sets.base_sh.reshape(n, -1))


def test_initial_state_is_default_weights(rt, dyn):
    _, bake = dyn
    assert rt.initial_report.dispatched_combinations == list(range(rt.combos.n_combinations))
    for s in rt.sets:
        assert np.array_equal(rt.weights[s.path], s.default_weight.astype(np.float32))
    assert_pages_close(rt.pages(), bake.pages_for(None), bake.channel_names)
    rep = rt.update()
    assert rep.dispatched_combinations == [] and rep.dispatches == 0 and rep.receivers_written == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pages_equal_numpy_for_random_weights(rt, dyn, seed):
    from uberbake.bake.lightsets import combine

    _, bake = dyn
    rng = np.random.default_rng(seed)
    weights = {}
    for k, s in enumerate(rt.sets):
        key = s.path if k % 2 else s.name                     # both ways of naming a set
        weights[key] = rng.uniform(0.0, 3.0, 3) if rng.random() < 0.8 else 0.0
    rt.set_weights(weights)
    rep = rt.update()
    assert rep.dispatches >= 1
    sh = rt.texel_sh()
    want_sh = combine(bake.data.sets.base_sh, bake.data.sets.contributions,
                      {k: np.broadcast_to(v, (3,)) for k, v in weights.items()})
    assert sh.shape == want_sh.shape and sh.dtype == np.float32
    assert np.allclose(sh, want_sh, rtol=8 * EPS32, atol=8 * EPS32 * np.abs(want_sh).max())
    assert_pages_close(rt.pages(), bake.pages_for({k: np.broadcast_to(v, (3,)) for k, v in weights.items()}),
                       bake.channel_names)


def test_update_dispatches_only_changed_combinations(rt):
    rng = np.random.default_rng(5)
    combos = rt.combos
    for s in rt.sets:
        rt.set_weight(s.path, rng.uniform(0.1, 2.0, 3))
        rep = rt.update()
        want = [c for c, sets in enumerate(combos.sets) if s.index in sets]
        assert rep.dispatched_combinations == want, (s.path, rep, want)
        assert rep.receivers_written == int(combos.counts[want].sum())
        assert rt.update().dispatched_combinations == []      # no change, no dispatch
        rt.set_weight(s.name, rt.weights[s.path])             # same weight again: no change
        assert rt.update().dispatches == 0
    # two sets at once: the union
    a, b = rt.sets[0], rt.sets[2]
    rt.set_weight(a.path, 0.25)
    rt.set_weight(b.path, (0.0, 1.0, 0.5))
    want = [c for c, sets in enumerate(combos.sets) if a.index in sets or b.index in sets]
    assert rt.update().dispatched_combinations == want


def test_pending_changes_are_applied_on_read(rt, dyn):
    _, bake = dyn
    rt.set_weights({"S1": 2.0}, reset=True)          # no update() called
    assert_pages_close(rt.pages(), bake.pages_for({"S1": np.full(3, 2.0)}), bake.channel_names)


def test_bad_names_and_weights(rt):
    with pytest.raises(UberBakeError, match=r"no light set or door named 'Nope'.*known: /World/Sets/S0"):
        rt.set_weight("Nope", 1.0)
    with pytest.raises(UberBakeError, match="Nope"):
        rt.set_weights({"S0": 1.0, "Nope": 1.0})
    for bad in (float("nan"), -1.0, (1.0, 2.0), (1.0, float("inf"), 0.0)):
        with pytest.raises(UberBakeError, match="bad weight"):
            rt.set_weight("S0", bad)
    assert rt.names == [("/World/Sets/S0", "S0"), ("/World/Sets/S1", "S1"), ("/World/Sets/S2", "S2")]


def test_preview_weights_use_runtime_pages(rt, dyn, ctx):
    from uberbake.runtime.preview import render_preview

    _, bake = dyn
    w = {"S0": 0.0, "S1": (2.0, 0.5, 0.0)}
    rt.set_weights(w, reset=True)
    # a closed room: the cutaway (back faces culled) sees into it from outside
    got = render_preview(bake.data, weights=w, width=64, height=48, back_faces="cull", ctx=ctx)
    want = render_preview(bake.data, pages=rt.pages(), width=64, height=48, back_faces="cull", ctx=ctx)
    assert np.array_equal(got, want) and got.max() > 0
    with pytest.raises(UberBakeError, match="exclude"):
        render_preview(bake.data, weights=w, pages=rt.pages(), ctx=ctx)


def test_inconsistent_tables_are_rejected(dyn, tmp_path):
    from pxr import Sdf, Vt

    from uberbake.usd_io.read_bake import read_combinations

    out, bake = dyn
    src = os.path.join(os.path.dirname(out), bake.data.info["sets"])
    bad = str(tmp_path / "bad_sets.usdc")
    shutil.copy(src, bad)
    layer = Sdf.Layer.FindOrOpen(bad)
    a = layer.GetPrimAtPath("/LightSets/Combinations").attributes["uberbake:receivers"]
    r = np.array(a.default)
    r[0] = r[-1]                                              # a receiver in two combinations
    a.default = Vt.IntArray.FromNumpy(r)
    layer.Save()
    with pytest.raises(StageOpenError, match="inconsistent combination tables"):
        read_combinations(bad)
    with pytest.raises(StageOpenError, match="cannot open"):
        read_combinations(str(tmp_path / "missing_sets.usdc"))


def test_no_context_is_a_clear_error(dyn, monkeypatch):
    from uberbake.runtime import glsl
    from uberbake.runtime.bake_runtime import BakeRuntime

    def fail(*a, **k):
        raise RuntimeContextError("no EGL display")

    monkeypatch.setattr(glsl, "create_context", fail)
    out, bake = dyn
    with pytest.raises(RuntimeContextError, match="OpenGL 4.3"):
        BakeRuntime(out, data=bake.data)
