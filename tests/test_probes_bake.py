"""Probe volumes lit in the bake: consistency with lightmaps, the furnace, storage, queries.

The texel part of the bake is run here exactly as ``pipeline.bake_scene`` runs it
(`_texel_bake`), then `bake_probes` lights the grids from it.

Tolerances. Probe noise: the stated figures are 4 sigma of a mean over M
receivers, sigma estimated from the spread of the per-receiver values (an
over-estimate: it includes real spatial variation). L1 truncation: a probe's
irradiance is the L1 cosine convolution of the radiance over the *whole sphere*,
``E_L1(n) = int L(w) (1/4 + (w.n)/2) dw``, while a lightmap texel integrates the
hemisphere, ``E(n) = int L max(0, w.n) dw``. The kernels agree on constants in
each hemisphere (both give pi L in front and 0 behind), so the difference is
``int L D`` with ``D = k_L1 - max(0, w.n)``; D integrates to 0 and ``int |D| = pi/2``,
so ``|E_L1 - E| <= pi/4 * (L_max - L_min)`` (asserted), and the actual value is
measured by a dense reference gather at the same points (`_l1_bias`: the same
rays for both kernels, so the difference has little noise) and allowed for.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from conftest import STAGES
from scene_builders import box, make_mesh, material, quad, scene_from_meshes
from uberbake.bake.probes_bake import ProbeRadiance, bake_probes, needs_probes
from uberbake.probes.query import sample_probes
from uberbake.scene import Light, ProbeVolume
from uberbake.settings import BakeSettings


def _texel_bake(scene, settings):
    """The texel half of pipeline.bake_scene: atlas, texels, tracer, transport, bounce solve."""
    from uberbake.bake.direct import direct_light, sky_radiance
    from uberbake.bake.texels import rasterize_texels
    from uberbake.bake.transport import build_transport, solve_bounces
    from uberbake.bake.unwrap import build_atlas
    from uberbake.raytrace import RayTracer

    gather_rng, light_rng = [np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(2)]
    atlas = build_atlas(scene, settings)
    casters = np.array([m.casts_shadows for m in scene.meshes], bool)
    tracer = RayTracer(scene.tri_vertices, include=casters[scene.tri_mesh], diagonal=scene.diagonal)
    texels = rasterize_texels(scene, atlas, tracer=tracer)
    domes = [scene.lights[i] for i, l in enumerate(scene.lights) if l.kind == "dome"]
    baked = [i for i, l in enumerate(scene.lights) if l.kind != "dome" and l.direct == "baked"]
    sky = (lambda d: sky_radiance(domes, d)) if domes else None
    transport = build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                                n_rays=settings.gather_samples, rng=gather_rng, sky=sky, sh_order=settings.sh_order)
    E_d = np.zeros((texels.n, 3))
    if baked:
        E_d += direct_light(scene.lights, baked, tracer, texels.position, texels.normal, scene.tri_mesh[texels.tri],
                            n_samples=settings.light_samples, rng=light_rng, geo_normals=texels.geo_normal,
                            include_dome=False).E
    res = solve_bounces(transport, texels.albedo, E_d, max_bounces=settings.max_bounces,
                        tolerance=settings.bounce_tolerance)
    return dict(atlas=atlas, texels=texels, tracer=tracer, transport=transport, res=res, E_direct=E_d,
                baked=baked, sky=sky)


def _probes(scene, settings, tb, seed=1, **kw):
    return bake_probes(scene, settings, tracer=tb["tracer"], atlas=tb["atlas"], texels=tb["texels"],
                       texel_L_out=tb["res"].L_out, lights_base=tb["baked"], sky=tb["sky"],
                       rng=np.random.default_rng(seed), transport=tb["transport"], texel_direct_E=tb["E_direct"],
                       **kw)


def _l1_bias(scene, tb, pb, points, normals, n_rays=4096, seed=9):
    """Dense reference at points: (E_L1 - E_hemisphere) per point from the same rays, (n,) float."""
    from uberbake.encode.sh import irradiance_at, project_samples
    from uberbake.sampling import stratified_2d, uniform_sphere

    rad = ProbeRadiance(scene, tb["atlas"], tb["texels"],
                        pb.texel_bounces.L_out if pb.texel_bounces is not None else tb["res"].L_out, tb["sky"])
    rng = np.random.default_rng(seed)
    d, _ = uniform_sphere(stratified_2d(len(points), n_rays, rng))
    o = np.repeat(tb["tracer"].offset(points, normals), n_rays, 0)
    flat = d.reshape(-1, 3)
    hits = tb["tracer"].intersect(o, flat)
    L, _, prop = rad.base(hits, flat)
    sel = np.flatnonzero(prop)
    if sel.size:
        pts, nrm, alb = rad.prop_points(hits, flat, o, sel)
        L[sel] += alb / np.pi * sample_probes(pb, pts, nrm)[0]
    L = L.reshape(len(points), n_rays, 3)
    e_l1 = irradiance_at(project_samples(d, L, 4 * np.pi / n_rays, 1), normals)[:, 0]
    cos = np.maximum(np.einsum("nkj,nj->nk", d, normals), 0.0)
    e_h = (4 * np.pi / n_rays * L[..., 0] * cos).sum(1)
    return e_l1 - e_h, L[..., 0].max(), L[..., 0].min()


# ------------------------------------------------------------------ model only what is asked
def test_no_volumes_nothing_built(tmp_path):
    from pxr import Sdf

    from uberbake.usd_io.probes_io import author_probes

    floor = make_mesh("/Floor", *quad(2, 2))
    sky = Light(path="/Sky", kind="dome", world_from_light=np.eye(4), radiance=np.ones(3))
    scene = scene_from_meshes([floor], lights=[sky])
    assert not needs_probes(scene)
    st = BakeSettings.from_preset("draft")
    tb = _texel_bake(scene, st)
    rays0 = tb["tracer"].rays_traced
    pb = _probes(scene, st, tb)
    assert pb.empty and pb.texel_bounces is None
    assert tb["tracer"].rays_traced == rays0                      # zero cost: not one ray
    assert pb.stats["rays_gather"] == pb.stats["rays_direct"] == pb.stats["n_local_grids"] == 0
    layer = Sdf.Layer.CreateAnonymous("bake.usda")
    assert author_probes(layer, pb, folder=str(tmp_path), stem="bake") == {}
    assert not layer.rootPrims and os.listdir(tmp_path) == []
    # a global volume alone: no local grid, no texel coupling
    vol = ProbeVolume(path="/V", kind="global", bounds_min=np.array([-1.0, -1, 0.1]),
                      bounds_max=np.array([1.0, 1, 1.0]), world_from_volume=np.eye(4), min_spacing=0.5, max_spacing=1)
    s2 = dataclasses.replace(scene, probe_volumes=(vol,))
    pb2 = _probes(s2, st, tb)
    assert not pb2.local and len(pb2.global_) == 1 and pb2.texel_bounces is None
    assert pb2.stats["rays_correction"] == 0 and pb2.stats["rounds"] == 0


# ------------------------------------------------------------------ furnace with a localGrid block
@pytest.fixture(scope="module")
def furnace():
    from uberbake.settings import resolve_settings
    from uberbake.usd_io.read import read_stage

    scene = read_stage(str(STAGES / "furnace.usda"))
    st = resolve_settings(scene.settings, None, gather_samples=128)
    tb = _texel_bake(scene, st)
    return scene, st, tb, _probes(scene, st, tb)


def test_furnace_with_local_grid_block(furnace):
    """stages/furnace.usda: rho 0.5, Le 1, a localGrid block with its LLG and a GLG: pi Le/(1-rho) everywhere."""
    from uberbake.encode.sh import irradiance_at

    scene, st, tb, pb = furnace
    expect = np.pi * 1.0 / (1 - 0.5) * (1 - 0.5 ** (st.max_bounces + 1))
    tx = tb["texels"]
    v = tx.valid
    near = v & (np.linalg.norm(tx.position - [0.0, 0.2, 0.0], axis=1) < 0.6)
    before = tb["res"].E_total[:, 0] / expect
    after = pb.texel_bounces.E_total[:, 0] / expect
    print(f"\nfurnace texels near the block: uncoupled {before[near].mean():.4f}, coupled {after[near].mean():.4f}; "
          f"all: {before[v].mean():.4f} -> {after[v].mean():.4f} (spread {after[v].std():.4f}); "
          f"stats {pb.stats}")
    assert before[near].mean() < 0.95                              # the dropped prop light is visible ...
    assert abs(after[near].mean() - 1) < 0.02                      # ... and the coupling restores it
    assert abs(after[v].mean() - 1) < 0.01
    assert np.abs(after[v] - 1).max() < 0.15
    rng = np.random.default_rng(0)
    for g, sh, _ in pb.local:
        n = rng.normal(size=(g.n_probes, 3))
        e = irradiance_at(sh, n / np.linalg.norm(n, axis=1, keepdims=True))[:, 0] / expect
        print(f"LLG {g.path}: {g.n_probes} probes, mean {e.mean():.4f}")
        assert abs(e.mean() - 1) < 0.02
    # the block's own surface, answered by its LLG
    pts = np.array([[0.0, 0.4, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.1], [0.0, 0.2, 0.2]])
    nrm = np.array([[0, 1.0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]])
    E, src = sample_probes(pb, pts, nrm)
    assert (src == "localGrid").all() and np.abs(E[:, 0] / expect - 1).max() < 0.05
    for g, sh in pb.global_:
        n = rng.normal(size=(g.n_probes, 3))
        e = irradiance_at(sh, n / np.linalg.norm(n, axis=1, keepdims=True))[:, 0] / expect
        assert abs(e.mean() - 1) < 0.02


# ------------------------------------------------------------------ lightmap vs LLG vs GLG
def _panel_scene(receive):
    floor = make_mesh("/Floor", *quad(3, 3, z=-1.0), material=1)
    panel = make_mesh("/Panel", *quad(1.0, 1.0, z=0.0), material=0, receive=receive)
    dome = Light(path="/Sky", kind="dome", world_from_light=np.eye(4), radiance=np.ones(3))
    s = scene_from_meshes([floor, panel], materials=[material("/M", (0.5,) * 3), material("/F", (0.3,) * 3)],
                          lights=[dome])
    vol = ProbeVolume(path="/PanelGrid", kind="local", bounds_min=np.array([-0.55, -0.55, -0.07]),
                      bounds_max=np.array([0.55, 0.55, 0.13]), world_from_volume=np.eye(4), target_meshes=(1,),
                      spacing=0.1, resolution=(12, 12, 3))
    return dataclasses.replace(s, probe_volumes=(vol,) if receive == "localGrid" else ())


def test_panel_lightmap_vs_local_grid():
    """The same panel under a uniform sky, baked as a lightmap and as an LLG: same irradiance within noise + L1 bias."""
    st = BakeSettings.from_preset("draft", gather_samples=256, texels_per_metre=12)
    s_lm = _panel_scene("lightmap")
    tb = _texel_bake(s_lm, st)
    tx = tb["texels"]
    sel = (tx.tri >= 2) & tx.valid & (np.abs(tx.position[:, :2]).max(1) < 0.4)
    E_lm = tb["res"].E_total[sel, 0]
    s_llg = _panel_scene("localGrid")
    tb2 = _texel_bake(s_llg, st)
    pb = _probes(s_llg, st, tb2)
    rng = np.random.default_rng(0)
    M = 400
    pts = np.c_[rng.uniform(-0.4, 0.4, (M, 2)), np.zeros(M)]
    nrm = np.tile([0.0, 0.0, 1.0], (M, 1))
    E_llg, src = sample_probes(pb, pts, nrm)
    assert (src == "localGrid").all()
    E_llg = E_llg[:, 0]
    g = pb.local[0][0]
    n_probe = int((g.positions[:, 2] > 0).sum())                  # probes above the panel carry the answer
    sigma = np.hypot(E_lm.std() / np.sqrt(E_lm.size), E_llg.std() / np.sqrt(n_probe))
    bias, Lmax, Lmin = _l1_bias(s_llg, tb2, pb, pts[:64] + [0, 0, 1e-3], nrm[:64])
    b = bias.mean()
    diff = E_llg.mean() - E_lm.mean()
    print(f"\npanel: lightmap {E_lm.mean():.4f} (+-{E_lm.std():.4f}, {E_lm.size} texels), "
          f"LLG {E_llg.mean():.4f} (+-{E_llg.std():.4f}, {n_probe} probes), diff {diff:+.4f}, "
          f"4 sigma {4 * sigma:.4f}, L1 bias {b:+.4f}")
    assert abs(b) <= np.pi / 4 * (Lmax - Lmin) + 1e-9               # the analytic bound of the L1 bias
    assert abs(diff - b) <= 4 * sigma + 0.002 * np.pi               # + 0.2%: spatial offset of the probes
    assert abs(E_lm.mean() / np.pi - 1) < 0.01                      # the sky alone: E = pi L


def _room_scene():
    rp, rt = box((0, 0, 0), (4, 3, 2.5))
    room = make_mesh("/Room", rp, rt[:, ::-1], material=0)           # inward-facing, lightmapped
    lp, lt = quad(1.0, 1.0, z=2.4)
    lamp = make_mesh("/Lamp", lp + [2.0, 1.5, 0.0], lt, material=1, receive="none")
    lamp = dataclasses.replace(lamp, triangles=lamp.triangles[:, ::-1].copy(),
                               normals=-lamp.normals[:, ::-1].copy())  # facing down
    s = scene_from_meshes([room, lamp], materials=[material("/W", (0.5,) * 3), material("/L", (0, 0, 0), (4.0,) * 3)])
    vol = ProbeVolume(path="/Probes/Room", kind="global", bounds_min=np.array([0.0, 0.0, 0.0]),
                      bounds_max=np.array([4.0, 3.0, 2.5]), world_from_volume=np.eye(4), min_spacing=0.5,
                      max_spacing=1.0)
    return dataclasses.replace(s, probe_volumes=(vol,))


@pytest.fixture(scope="module")
def room():
    st = BakeSettings.from_preset("draft", gather_samples=256, texels_per_metre=6)
    scene = _room_scene()
    tb = _texel_bake(scene, st)
    pb = _probes(scene, st, tb)
    return scene, st, tb, pb


def test_glg_next_to_wall_matches_lightmap(room):
    """GLG probes next to the x = 0 wall, normal +x (into the room), against the wall's texels there."""
    scene, st, tb, pb = room
    g, sh = pb.global_[0]
    near = np.flatnonzero((g.positions[:, 0] < 0.05) & (g.positions[:, 1] > 0.3) & (g.positions[:, 1] < 2.7)
                          & (g.positions[:, 2] > 0.3) & (g.positions[:, 2] < 2.2))
    assert near.size >= 4
    pts = g.positions[near]
    nrm = np.tile([1.0, 0, 0], (near.size, 1))
    E_glg, src = sample_probes(pb, pts, nrm)
    assert (src == "globalGrid").all()
    tx = tb["texels"]
    wall = tx.valid & (np.abs(tx.position[:, 0]) < 1e-6) & (tx.normal[:, 0] > 0.99)
    E_tex = tb["res"].E_total[:, 0]
    E_lm, spread = [], []
    for p in pts:
        m = wall & (np.linalg.norm(tx.position[:, 1:] - p[1:], axis=1) < 0.35)
        E_lm.append(E_tex[m].mean())
        spread.append(E_tex[m].std() / np.sqrt(m.sum()))
    E_lm = np.array(E_lm)
    bias, Lmax, Lmin = _l1_bias(scene, tb, pb, pts, nrm)
    # per-probe noise: the spread of (GLG - lightmap - bias) over the probes, which share no rays
    r = E_glg[:, 0] - E_lm - bias
    print(f"\nGLG at the wall: {near.size} probes, GLG {E_glg[:, 0].mean():.4f}, lightmap {E_lm.mean():.4f}, "
          f"L1 bias {bias.mean():+.4f}, residual {r.mean():+.4f} +- {r.std():.4f}")
    assert np.all(np.abs(bias) <= np.pi / 4 * (Lmax - Lmin) + 1e-9)
    assert abs(r.mean()) <= 4 * r.std(ddof=1) / np.sqrt(r.size) + 0.01 * E_lm.mean()
    # per probe: the lamp (solid angle Om) gets ~N Om / 4 pi of N uniform rays, so one probe's
    # E(n) has sigma <= Le k sqrt(4 pi Om / N) (k <= 3/4 the L1 kernel; unstratified bound)
    Om = 1.0 / 2.0 ** 2                                             # 1 m^2 lamp, >= 2 m away
    assert np.all(np.abs(r) <= 4 * 4.0 * 0.75 * np.sqrt(4 * np.pi * Om / st.gather_samples) + 0.05 * E_lm)


def test_glg_covers_only_its_volume(room):
    scene, st, tb, pb = room
    info = pb.global_info[0]
    g, _ = pb.global_[0]
    assert np.all(g.positions >= info.bounds_min - 1e-9) and np.all(g.positions <= info.bounds_max + 1e-9)
    inside = np.array([[2.0, 1.5, 1.2], [0.5, 0.5, 0.5]])
    outside = np.array([[5.0, 1.5, 1.2], [2.0, -1.0, 1.0], [np.nan, 0, 0]])
    E, src = sample_probes(pb, np.r_[inside, outside], np.tile([0, 0, 1.0], (5, 1)))
    assert list(src) == ["globalGrid"] * 2 + ["none"] * 3
    assert np.all(E[2:] == 0) and np.all(E[:2] > 0) and np.all(np.isfinite(E))
    # zero normal: finite, the direction average (L0 term) of the interpolated SH
    E0, _ = sample_probes(pb, inside, np.zeros((2, 3)))
    g, sh = pb.global_[0]
    L00 = g.interpolate(sh, inside, use_visibility=True)[:, 0]
    np.testing.assert_allclose(E0, np.maximum(np.pi * 0.5 / np.sqrt(np.pi) * L00, 0), rtol=1e-12)


def test_probes_inside_geometry_removed_or_moved():
    """A solid crate inside a GLG volume and a localGrid crate with its LLG: no probe inside either."""
    rp, rt = box((0, 0, 0), (3, 3, 2))
    room = make_mesh("/Room", rp, rt[:, ::-1], material=0)
    solid = make_mesh("/Solid", *box((0.6, 0.6, 0.0), (1.4, 1.4, 0.9)), material=0)
    prop = make_mesh("/Prop", *box((2.0, 2.0, 0.3), (2.5, 2.5, 0.8)), material=0, receive="localGrid")
    glow = material("/G", (0.5,) * 3, (1.0,) * 3)
    s = scene_from_meshes([room, solid, prop], materials=[glow])
    vol = ProbeVolume(path="/V", kind="global", bounds_min=np.zeros(3), bounds_max=np.array([3.0, 3, 2]),
                      world_from_volume=np.eye(4), min_spacing=0.3, max_spacing=1.2)
    s = dataclasses.replace(s, probe_volumes=(vol,))
    st = BakeSettings.from_preset("draft", texels_per_metre=3)
    tb = _texel_bake(s, st)
    pb = _probes(s, st, tb, couple_iterations=1)

    def strictly_inside(p, lo, hi, m=1e-3):
        return np.all((p > np.asarray(lo) + m) & (p < np.asarray(hi) - m), axis=1)

    g, _ = pb.global_[0]
    assert not strictly_inside(g.positions, (0.6, 0.6, 0.0), (1.4, 1.4, 0.9)).any()
    assert not strictly_inside(g.positions, (2.0, 2.0, 0.3), (2.5, 2.5, 0.8)).any()
    (lg, sh, _), = pb.local
    assert lg.path == "/Prop" and not strictly_inside(lg.positions, (2.0, 2.0, 0.3), (2.5, 2.5, 0.8)).any()
    moved = np.linalg.norm(lg.positions - lg.lattice_positions, axis=1) > 1e-9
    assert moved.any() or (lg.index < 0).any()                      # some sites were moved or dropped
    assert np.all(np.isfinite(sh))


def test_round_trip(tmp_path, room, furnace):
    from pxr import Sdf, Usd

    from uberbake.usd_io.probes_io import author_probes, read_probes, remove_stale_probe_files

    scene, st, tb, pb = room
    path = str(tmp_path / "bake.usda")
    layer = Sdf.Layer.CreateAnonymous("bake.usda")
    stats = author_probes(layer, pb, folder=str(tmp_path), stem="bake")
    assert layer.Export(path)
    assert stats["globalProbes"] == pb.n_global_probes and stats["localGrids"] == 0
    assert os.path.exists(stats["path"]) and stats["path"].endswith(".usdc")
    assert stats["bytes"] >= pb.n_global_probes * (24 + 48)       # positions (double3) + sh (12 float)
    for rb in (read_probes(path), read_probes(Usd.Stage.Open(path))):
        (g, sh), (g2, sh2) = pb.global_[0], rb.global_[0]
        for a, b in ((g.positions, g2.positions), (g.tets, g2.tets), (g.neighbors, g2.neighbors),
                     (g.face_visibility, g2.face_visibility), (g.sample_bary, g2.sample_bary)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(sh.astype(np.float32), sh2)
        assert rb.global_info[0].path == "/Probes/Room"
        np.testing.assert_array_equal(rb.global_info[0].bounds_max, pb.global_info[0].bounds_max)
    # local and global grids together: the furnace stage's bake
    pb2 = furnace[3]
    layer2 = Sdf.Layer.CreateAnonymous("b.usda")
    stats2 = author_probes(layer2, pb2, folder=str(tmp_path), stem="bake")
    assert layer2.Export(path)
    rb = read_probes(path)
    (g, sh, gr), (g2, sh2, gr2) = pb2.local[0], rb.local[0]
    for a, b in ((g.positions, g2.positions), (g.index, g2.index), (g.sites, g2.sites), (g.origin, g2.origin),
                 (g.spacing, g2.spacing), (g.dims, g2.dims)):
        np.testing.assert_array_equal(a, b)
    assert g2.path == "/World/Probes/BlockGrid" and g2.meshes == g.meshes
    assert len(rb.global_) == 1 and rb.global_info[0].path == "/World/Probes/Global"
    np.testing.assert_array_equal(gr.astype(np.float32), gr2)
    q = np.random.default_rng(0).uniform([-0.5, 0.0, -0.5], [0.5, 1.5, 0.5], (400, 3))
    n = np.tile([0, 1.0, 0], (400, 1))
    E1, s1 = sample_probes(pb2, q, n)
    E2, s2 = sample_probes(rb, q, n)
    assert list(s1) == list(s2) and {"localGrid", "globalGrid"} <= set(s1)
    np.testing.assert_allclose(E2, E1, rtol=1e-5, atol=1e-6)
    # the first bake's payload is stale now
    removed = remove_stale_probe_files(str(tmp_path), "bake", stats2["path"])
    assert removed == [stats["path"]] and os.path.exists(stats2["path"])
