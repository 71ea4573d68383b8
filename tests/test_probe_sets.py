"""Probes (LLG and GLG) as receivers of dynamic light sets and doors (uberbake/bake/probe_sets.py).

Stage: tests/bake_stages.room_with_sets (a closed grey 6 x 3 x 6 room, a base light and
three overlapping one-light sets) plus a global probe volume over the room and a local
grid around the block (made a ``localGrid`` prop). The reference for linearity is a
bake of the same room with the sets static and their lights scaled by the weights:
same seed, so the same probes, texels and gather rays; the two differ by the direct
light's shadow-ray streams and by the sets' regional bounce solve.

Tolerances. Each probe's value is an average over N = 64 gather rays of radiance
that varies over the sphere (bright walls near a light, dark ones far away), so the
per-point relative noise of either bake is ~ cv / sqrt(N) with cv ~ 1: ~13%. The
points are compared in aggregate: the mean over M points has sigma ~ 0.13 / sqrt(M)
per bake; we assert the sum ratio within 4 sigma of the difference of two
independent estimates (plus 1% for the sets' bounce-tolerance cut and the L1 fit of
gradients), and the median per-point error below the per-point noise (13%).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import bake_stages as bs
from pxr import Usd
from uberbake.bake.pipeline import bake_stage
from uberbake.query import open_bake
from uberbake.usd_io import authoring

SAMPLES = 64
WEIGHTS = [np.array([0.3] * 3), np.array([1.0, 0.5, 0.2]), np.array([2.0] * 3)]
PROP_BIAS = 0.03


def _stage(folder, name, weights=None, dynamic=True, prop=False):
    """The room with a GLG over it and an LLG around the block: an untargeted local volume
    (the block stays lightmapped), or with ``prop`` the block made a ``localGrid`` prop."""
    path = bs.room_with_sets(folder, name=name, weights=weights, dynamic=dynamic)
    st = Usd.Stage.Open(path)
    authoring.define_probe_volume(st, "/World/GLG", "global", bounds_min=(-3, 0, -3), bounds_max=(3, 3, 3),
                                  min_spacing=0.75, max_spacing=1.5)
    if prop:
        authoring.set_lightmap_settings(st.GetPrimAtPath("/World/Block"), receive="localGrid")
        authoring.define_probe_volume(st, "/World/LLG", "local", targets=["/World/Block"], spacing=0.35)
    else:
        authoring.define_probe_volume(st, "/World/LLG", "local", bounds_min=(-1.0, 0.0, -1.0),
                                      bounds_max=(1.0, 1.5, 1.0), spacing=0.35)
    st.Save()
    return path


def _air_points(n=400, seed=0):
    """Points in the room's air (probe answers), a third of them in the block's local grid."""
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-2.6, 2.6, n), rng.uniform(0.3, 2.7, n), rng.uniform(-2.6, 2.6, n)]
    q = np.c_[rng.uniform(-0.8, 0.8, n // 2), rng.uniform(0.1, 1.3, n // 2), rng.uniform(-0.8, 0.8, n // 2)]
    p = np.vstack([p, q])
    p = p[~np.all(np.abs(p - [0.0, 0.5, 0.0]) < [0.6, 0.6, 0.6], axis=1)]        # not in the block
    nrm = rng.normal(size=p.shape)
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def dyn(tmp_path_factory):
    d = tmp_path_factory.mktemp("probe_sets")
    out = str(d / "bake.usda")
    rep = bake_stage(_stage(d, "sets.usda"), out, quality="draft", samples=SAMPLES)
    return d, out, rep


def test_sets_store_probe_receivers(dyn):
    _, out, rep = dyn
    per = rep.stats["probe_set_receivers"]
    assert set(per) == {f"/World/Sets/S{k}" for k in range(3)}
    n_llg, n_glg = rep.stats["llg_probes"], rep.stats["glg_probes"]
    assert n_llg > 50 and n_glg > 100
    for c in rep.contributions:
        pv = c.probes
        assert 0 < pv.n_llg <= n_llg and 0 < pv.n_glg <= n_glg
        assert pv.dropped_fraction <= 0.01 + 1e-12          # the sets' maxDroppedEnergy
        assert np.all(np.diff(pv.llg_receivers) > 0) and np.all(np.diff(pv.glg_receivers) > 0)
        for a in (pv.llg_sh, pv.llg_grad, pv.glg_sh):
            assert np.isfinite(a).all()
        # the set's light at the probes is positive on average (L0 of radiance)
        assert pv.glg_sh[:, 0].mean() > 0 and pv.llg_sh[:, 0].mean() > 0
    assert "probes" in rep.summary()


@pytest.mark.parametrize("prop", [False, True])
def test_linearity_at_probe_points_against_scaled_bake(dyn, tmp_path, prop):
    """base + sum_j w_j S_j at probe points equals a bake with the lights scaled by w_j.

    With ``prop`` the set's texel solve lacks the light the prop reflects (the texel sets'
    documented approximation, measured ~3% low on this stage's floor), which the probes
    inherit through the texels they see: allowed as PROP_BIAS.
    """
    if prop:
        out = str(tmp_path / "prop_bake.usda")
        bake_stage(_stage(tmp_path, "prop.usda", prop=True), out, quality="draft", samples=SAMPLES)
    else:
        _, out, _ = dyn
    ref_out = str(tmp_path / "ref_bake.usda")
    bake_stage(_stage(tmp_path, "ref.usda", weights=WEIGHTS, dynamic=False, prop=prop), ref_out, quality="draft",
               samples=SAMPLES)
    bias = PROP_BIAS if prop else 0.0
    p, n = _air_points()
    b = open_bake(out)
    r = b.sample(p, n, weights={f"/World/Sets/S{k}": w for k, w in enumerate(WEIGHTS)})
    ref = open_bake(ref_out).sample(p, n)
    assert set(r.source) <= {"localGrid", "globalGrid"} and (r.source == "localGrid").sum() > 30
    np.testing.assert_array_equal(r.source, ref.source)
    got, want = r.irradiance, ref.irradiance
    assert np.isfinite(got).all()
    lum = np.array([0.2126, 0.7152, 0.0722])
    g, w = got @ lum, want @ lum
    M = g.size
    sigma_sum = np.sqrt(2.0) * 0.13 / np.sqrt(M)
    assert abs(g.sum() / w.sum() - 1) < 4 * sigma_sum + 0.01 + bias, (g.sum() / w.sum(), sigma_sum)
    rel = np.abs(g - w) / np.maximum(w, 1e-3 * w.max())
    # the two bakes share the gather rays (same seed): without a prop only the direct light's
    # shadow-ray streams differ (16 stratified samples per light, noisy only in penumbrae)
    assert np.median(rel) < (0.13 if prop else 0.02), np.median(rel)
    # per family: LLG and GLG each linear
    for src in ("localGrid", "globalGrid"):
        m = r.source == src
        s = np.sqrt(2.0) * 0.13 / np.sqrt(m.sum())
        assert abs(g[m].sum() / w[m].sum() - 1) < 4 * s + 0.01 + bias, (src, g[m].sum() / w[m].sum(), s)


def test_weights_zero_is_base_and_probe_answers_change(dyn):
    _, out, _ = dyn
    b = open_bake(out)
    p, n = _air_points(120, seed=3)
    base = b.sample(p, n, base_only=True).irradiance
    off = b.sample(p, n, weights={f"S{k}": np.zeros(3) for k in range(3)}).irradiance
    np.testing.assert_allclose(off, base, rtol=1e-6, atol=1e-9)
    on = b.sample(p, n).irradiance                          # default weights: every set on
    assert (on.sum(1) >= base.sum(1) - 1e-6).all() and on.sum() > 1.5 * base.sum()
    # the combined probe SH is exactly linear in each weight (irradiance is clamped at 0, SH is not)
    off3 = {"S0": np.zeros(3), "S2": np.zeros(3)}
    pb0 = b.probes_for(base_only=True)
    pb1 = b.probes_for({"S1": np.ones(3), **off3})
    pb2 = b.probes_for({"S1": np.array([2.0, 2.0, 0.0]), **off3})
    for (_, s0, g0), (_, s1, g1), (_, s2, g2) in zip(pb0.local, pb1.local, pb2.local):
        np.testing.assert_allclose(s2 - s0, 2 * (s1 - s0) * [1, 1, 0], atol=1e-6 * np.abs(s1).max())
        np.testing.assert_allclose(g2 - g0, 2 * (g1 - g0) * np.array([1, 1, 0])[:, None],
                                   atol=1e-6 * np.abs(g1).max())
        assert np.abs(s1 - s0).max() > 0
    for (_, s0), (_, s1), (_, s2) in zip(pb0.global_, pb1.global_, pb2.global_):
        np.testing.assert_allclose(s2 - s0, 2 * (s1 - s0) * [1, 1, 0], atol=1e-6 * np.abs(s1).max())
        assert np.abs(s1 - s0).max() > 0


def test_round_trip_through_the_sets_layer(dyn):
    from uberbake.bake.probe_sets import family_base_values
    from uberbake.usd_io.read_bake import read_probe_combinations, sets_layer_path

    _, out, rep = dyn
    b = open_bake(out)
    stored = {c.path: c.probes for c in b.data.sets.contributions}
    for c in rep.contributions:
        s = stored[c.path]
        np.testing.assert_array_equal(s.llg_receivers, c.probes.llg_receivers)
        np.testing.assert_array_equal(s.glg_receivers, c.probes.glg_receivers)
        np.testing.assert_array_equal(s.llg_sh, c.probes.llg_sh)
        np.testing.assert_array_equal(s.llg_grad, c.probes.llg_grad)
        np.testing.assert_array_equal(s.glg_sh, c.probes.glg_sh)
        assert s.threshold_used == pytest.approx(c.probes.threshold_used, rel=1e-6)
    path = sets_layer_path(b.data)
    llg_base, glg_base = family_base_values(b.data.probes)
    for fam, base, nch in (("llg", llg_base, 48), ("glg", glg_base, 12)):
        t = read_probe_combinations(path, fam)
        assert t.channels == nch and t.base.shape == base.shape
        np.testing.assert_allclose(t.base, base, rtol=1e-6)
        # combining the stored tables reproduces base + sum w S from the per-set values
        w = np.array([c.default_weight for c in rep.contributions])
        want = t.base.astype(np.float64).copy()
        for s in t.sets:
            pv = stored[s.path]
            vals = pv.llg_values() if fam == "llg" else pv.glg_values()
            want[s.receivers] += vals * np.tile(w[s.index], nch // 3)
        got = t.base.astype(np.float64).copy()
        counts = t.combos.counts
        for ci, sets in enumerate(t.combos.sets):
            r0 = t.combos.offsets[ci]
            rec = t.combos.receivers[r0:r0 + counts[ci]]
            v0 = t.combos.value_offsets[ci]
            for slot, j in enumerate(sets):
                rows = t.packed[v0 + slot * counts[ci]: v0 + (slot + 1) * counts[ci]]
                got[rec] += rows * np.tile(w[j], nch // 3)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)


def test_sample_cli_weights_change_probe_points(dyn, tmp_path, capsys):
    from uberbake.cli import main

    _, out, _ = dyn
    p, n = _air_points(20, seed=5)
    pts = str(tmp_path / "p.npy")
    np.save(pts, np.c_[p, n])
    res = {}
    for key, extra in (("off", ["--weights", "S0=0,S1=0,S2=0"]), ("on", ["--weights", "S0=3,S1=3,S2=3"])):
        o = str(tmp_path / f"{key}.npy")
        assert main(["sample", out, "--points", pts, "-o", o] + extra) == 0
        res[key] = np.load(o)
    assert np.isfinite(res["on"]).all()
    assert res["on"].shape == (len(p), 3) and res["on"].sum() > 2 * res["off"].sum()


# ---------------------------------------------------------------------------- doors
@pytest.fixture(scope="module")
def door_bakes():
    from scene_builders import two_door_rooms as two_rooms

    from uberbake.bake.pipeline import bake_scene
    from uberbake.scene import ProbeVolume
    from uberbake.settings import BakeSettings

    vol = ProbeVolume(path="/GLG", kind="global", bounds_min=np.array([0.0, 0.0, 0.0]),
                      bounds_max=np.array([4.1, 2.0, 2.0]), world_from_volume=np.eye(4), min_spacing=0.35,
                      max_spacing=0.7)
    st = BakeSettings.from_preset("draft", texels_per_metre=6.0, gather_samples=256, light_samples=16,
                                  max_bounces=3)
    closed = dataclasses.replace(two_rooms(), probe_volumes=(vol,))
    opened = dataclasses.replace(two_rooms(open_door=True), probe_volumes=(vol,))
    return bake_scene(closed, st), bake_scene(opened, st)


def test_door_lights_far_side_probes(door_bakes):
    """S_door at the GLG probes of room A matches open-minus-closed probe bakes."""
    rc, ro = door_bakes
    pc, po = rc["probes"], ro["probes"]
    (gc, shc), (go, sho) = pc.global_[0], po.global_[0]
    c = rc["contributions"][0]
    assert c.kind == "door" and c.probes is not None and c.probes.n_glg > 10
    S = np.zeros_like(shc)
    S[c.probes.glg_receivers] = c.probes.glg_sh
    # the same probes in both bakes where the leaf does not move them
    same = np.all(np.abs(gc.positions - go.positions) < 1e-9, axis=1) if gc.n_probes == go.n_probes else None
    assert same is not None and same.mean() > 0.9
    room_a = same & (gc.positions[:, 0] < 1.9)
    room_b = same & (gc.positions[:, 0] > 2.2)
    assert room_a.sum() > 20
    lum = np.array([0.2126, 0.7152, 0.0722])
    s_a = S[room_a, 0] @ lum
    brute = (sho - shc)[room_a, 0] @ lum
    assert s_a.sum() > 0 and (S[room_a, 0] @ lum).max() > 0
    # room B (the source side) gets nothing through the door in either estimate
    assert abs(S[room_b, 0] @ lum).sum() < 1e-3 * s_a.sum() + 1e-12
    assert brute.sum() > 0
    ratio = s_a.sum() / brute.sum()
    # brute force: 256 gather rays per probe, ~half of them reaching room A's door-lit walls
    # or the doorway, and the door's own 256 box rays: a few % per probe, far less summed
    assert abs(ratio - 1) < 0.05, ratio


def test_runtime_combines_probe_receivers(dyn, ctx):
    """BakeRuntime's GPU probe combiners agree with the numpy combination (float32 rounding)."""
    from uberbake.bake.probe_sets import family_base_values
    from uberbake.runtime.bake_runtime import BakeRuntime

    _, out, _ = dyn
    b = open_bake(out)
    weights = {"S0": np.array([0.5, 1.0, 2.0]), "S1": np.zeros(3), "S2": np.full(3, 3.0)}
    want_llg, want_glg = family_base_values(b.probes_for(weights))
    with BakeRuntime(out, ctx=ctx, data=b.data) as rt:
        assert set(rt.probe_combiners) == {"llg", "glg"}
        rt.set_weights(weights)
        got_llg, got_glg = rt.probe_values("llg"), rt.probe_values("glg")
    for got, want in ((got_llg, want_llg), (got_glg, want_glg)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_describe_bake_lists_probe_receivers(dyn):
    from uberbake.describe_bake import describe_bake, format_bake

    _, out, rep = dyn
    d = describe_bake(out)
    per = {x["path"]: x for x in d["sets"]}
    for c in rep.contributions:
        assert per[c.path]["llgReceivers"] == c.probes.n_llg and per[c.path]["glgReceivers"] == c.probes.n_glg
    assert "GLG" in format_bake(d)
    assert d["stats"]["setProbeReceivers"]["/World/Sets/S0"]["glg"] == rep.contributions[0].probes.n_glg


def test_probe_operator_apply_matches_scipy_and_ignores_chunks_and_threads(monkeypatch):
    # the compiled apply (operator_kernels.apply_csr_rows) against scipy's B[rows] @ L and the
    # einsum it replaced, on rays with 0-4 taps (duplicates merged, empty rows), any probes
    from uberbake.bake.probe_sets import ProbeOperator

    rng = np.random.default_rng(17)
    P, N, T = 37, 24, 500
    chunks = []
    for r0 in range(0, P * N, 100):
        m = min(100, P * N - r0)
        c = rng.integers(-1, T, size=(m, 4)).astype(np.int32)
        c[rng.random(m) < 0.2] = -1                     # rays that tap nothing
        c[:, 1] = np.where(rng.random(m) < 0.3, c[:, 0], c[:, 1])   # repeated texels
        w = rng.random((m, 4)).astype(np.float32)
        chunks.append((r0, c, w, rng.normal(size=(m, 4)).astype(np.float32)))
    op = ProbeOperator.from_chunks(chunks, n_probes=P, n_rays=N, n_texels=T)
    L_out = rng.random((T, 3)) * 10.0 ** rng.uniform(-3, 3, size=(T, 1))
    L_out[rng.random(T) < 0.5] = 0.0
    probes = np.sort(rng.choice(P, 20, replace=False))
    rr = (probes[:, None] * N + np.arange(N)[None, :]).ravel()
    Lr = np.asarray(op.B[rr] @ L_out.astype(np.float32), np.float64).reshape(probes.size, N, 3)
    ref = np.einsum("knj,knc->kjc", op.Y[rr].reshape(probes.size, N, 4).astype(np.float64), Lr)
    got = op.apply(probes, L_out)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9 * np.abs(ref).max())
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("UBERBAKE_THREADS", threads)
        np.testing.assert_array_equal(op.apply(probes, L_out), got)
        np.testing.assert_array_equal(op.apply(probes[::-1], L_out), got[::-1])
    one = np.concatenate([op.apply(probes[i:i + 1], L_out) for i in range(probes.size)])
    np.testing.assert_array_equal(one, got)


def _scipy_operator_B(chunks, R, T):
    """The probe operator's B as ProbeOperator.from_chunks built it before its kernels: a COO
    of the kept taps through scipy, duplicates summed."""
    import scipy.sparse as sp
    rows, cols, vals = [], [], []
    for r0, c, w, _ in chunks:
        ok = (c >= 0) & (w > 0)
        rr = np.broadcast_to((r0 + np.arange(c.shape[0], dtype=np.int64))[:, None], c.shape)
        rows.append(rr[ok])
        cols.append(c[ok].astype(np.int64))
        vals.append(w[ok].astype(np.float32))
    B = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(R, T),
                      dtype=np.float32)
    B.sum_duplicates()
    return B


def test_probe_operator_csr_is_scipys_to_the_bit():
    """from_chunks builds B's CSR arrays in a compiled pass: the same indptr, indices and data
    (float32 sums of two, three and four equal taps in scipy's order) as the COO route."""
    from uberbake.bake.probe_sets import ProbeOperator

    rng = np.random.default_rng(23)
    P, N, T = 41, 16, 60
    chunks = []
    for r0 in range(0, P * N - 37, 113):               # the last 37 rays: in no chunk (empty rows)
        m = min(113, P * N - 37 - r0)
        c = rng.integers(-1, T, size=(m, 4)).astype(np.int32)
        for k in (1, 2, 3):                            # runs of 2-4 equal columns, in any tap
            c[:, k] = np.where(rng.random(m) < 0.4, c[:, rng.integers(0, k)], c[:, k])
        w = (rng.random((m, 4)) * 10.0 ** rng.uniform(-8, 1, (m, 4))).astype(np.float32)
        w[rng.random((m, 4)) < 0.1] = 0.0              # dropped: no weight
        w[rng.random((m, 4)) < 0.02] = np.nan          # dropped as by numpy's mask
        chunks.append((r0, c, w, rng.normal(size=(m, 4)).astype(np.float32)))
    op = ProbeOperator.from_chunks(chunks, n_probes=P, n_rays=N, n_texels=T)
    ref = _scipy_operator_B(chunks, P * N, T)
    B = op.B
    assert B.shape == ref.shape and B.has_canonical_format
    assert B.indptr.dtype == ref.indptr.dtype and B.indices.dtype == ref.indices.dtype
    np.testing.assert_array_equal(B.indptr, ref.indptr)
    np.testing.assert_array_equal(B.indices, ref.indices)
    np.testing.assert_array_equal(B.data.view(np.uint32), ref.data.view(np.uint32))
    assert (np.diff(ref.indptr) < 4).any() and (ref.indptr[-1] > 0)
