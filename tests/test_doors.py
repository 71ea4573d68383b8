"""Door sets (uberbake.bake.doors): S_door = L(open) - L(closed), with path guiding.

The scene: two closed box rooms side by side, z up. Room A (x in [0, 2]) has grey
walls (albedo 0.5) and no light; room B (x in [2.1, 4.1]) has black emissive walls
(Le = 1, albedo 0). The 0.1 m shared wall has a doorway y in [0.6, 1.4],
z in [0.4, 1.6] lined with black jambs and plugged by a black leaf (receive none,
so it reflects nothing in the closed state, as the door assumptions say). The
light through the door is then exactly the emission seen through the doorway
tunnel: E = Le * (Lambert polygon factor of the visible aperture), and
``bake_scene`` of the open scene (leaf not casting) minus the closed one gives
an independent brute-force estimate with the same texels and gather rays.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scene_builders import DOOR_HI, DOOR_LO, door_room as _room, make_mesh, two_door_rooms as two_rooms
from uberbake.bake.doors import DoorBase, bake_door, prepare_base, swung_leaf
from uberbake.settings import BakeSettings


def visible_aperture(p):
    """The doorway as seen through the 0.1 m tunnel from p in room A: the aperture at
    x = 2 intersected with the one at x = 2.1 projected onto x = 2 from p (the black
    jambs hide the rest). Returns (4, 3) corners."""
    sc = (DOOR_LO[0] - p[0]) / (DOOR_HI[0] - p[0])
    lo = np.maximum(DOOR_LO[1:], p[1:] + (DOOR_LO[1:] - p[1:]) * sc)
    hi = np.minimum(DOOR_HI[1:], p[1:] + (DOOR_HI[1:] - p[1:]) * sc)
    x = DOOR_LO[0]
    return np.array([[x, lo[0], lo[1]], [x, hi[0], lo[1]], [x, hi[0], hi[1]], [x, lo[0], hi[1]]])


def lambert_polygon(p, n, verts):
    """E/L of a polygon fully above the horizon of (p, n) (Lambert's formula)."""
    v = verts - p
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    w = np.roll(v, -1, axis=0)
    theta = np.arccos(np.clip((v * w).sum(1), -1, 1))
    g = np.cross(v, w)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return abs(0.5 * (theta * (g @ n)).sum())


SETTINGS = BakeSettings.from_preset("draft", texels_per_metre=6.0, gather_samples=64, light_samples=16,
                                    max_bounces=0)
GLOW = np.array([1.0, 0.8, 0.6])


@pytest.fixture(scope="module")
def closed():
    scene = two_rooms()
    base = prepare_base(scene, SETTINGS, rng=np.random.default_rng(5))
    return scene, base


def _in_room_a_facing_door(tex):
    p, n = tex.position, tex.normal
    return (p[:, 0] < 1.99) & (np.einsum("ij,j->i", n, [1.0, 0, 0]) > 0.5)


def test_direct_matches_closed_form_and_brute_force(closed):
    scene, base = closed
    k = 256
    c = bake_door(scene, 0, base=base, settings=SETTINGS, rng=np.random.default_rng(1), n_direct=k)
    tex = base.texels
    E = np.zeros((tex.n, 3))
    E[c.receivers] = c.E
    # closed form: Le x Lambert factor of the aperture, for room-A back-wall texels
    sel = np.flatnonzero(_in_room_a_facing_door(tex) & tex.valid)
    assert sel.size > 20
    want = np.array([lambert_polygon(tex.position[i], tex.normal[i].astype(np.float64),
                                     visible_aperture(tex.position[i])) for i in sel])
    got = E[sel] / GLOW
    # per-sample X = Le cos/pdf <= Le * Omega (uniform solid-angle sampling): sigma <= Omega/sqrt(k)
    from uberbake.bake.doors import _box_faces, _box_solid_angles, door_sampling_box
    lo, hi = door_sampling_box(scene, scene.doors[0])
    omega = _box_solid_angles(tex.position[sel], _box_faces(lo, hi), lo, hi).sum(1)
    sigma = omega / np.sqrt(k)
    z = (got[:, 0] - want) / sigma
    assert np.abs(z).max() < 5.0, np.abs(z).max()
    np.testing.assert_allclose(got[:, 0].sum(), want.sum(), rtol=6 * np.sqrt((sigma ** 2).sum()) / want.sum())
    # independent brute force: bake_scene(open) - bake_scene(closed), same seed and texels
    from uberbake.bake.pipeline import bake_scene
    st = dataclasses.replace(SETTINGS, gather_samples=1024)
    r_c = bake_scene(scene, st)
    r_o = bake_scene(two_rooms(open_door=True), st)
    assert r_c["texels"].n == r_o["texels"].n == tex.n
    np.testing.assert_allclose(r_c["texels"].position, tex.position)
    brute = (r_o["E"] - r_c["E"])[sel] / GLOW
    # gather rays: X = Le cos/pdf with pdf >= 0.75 cos/pi: |X| <= 4/3 pi Le -> sigma <= sqrt(4/3 pi E / N)
    sig_b = np.sqrt(4.0 / 3.0 * np.pi * np.maximum(want, 1e-3) / st.gather_samples)
    zb = (brute[:, 0] - got[:, 0]) / np.sqrt(sig_b ** 2 + sigma ** 2)
    assert np.abs(zb).max() < 5.0, np.abs(zb).max()
    assert abs(brute[:, 0].sum() - got[:, 0].sum()) < 5 * np.sqrt((sig_b ** 2 + sigma ** 2).sum())


def test_receivers_that_cannot_see_the_opening_get_nothing():
    scene = two_rooms(pillar=True)
    base = prepare_base(scene, SETTINGS, rng=np.random.default_rng(2))
    c = bake_door(scene, 0, base=base, settings=SETTINGS, rng=np.random.default_rng(3), n_direct=64)
    tex = base.texels
    E = np.zeros((tex.n, 3))
    E[c.receivers] = c.E
    p = tex.position
    back = (p[:, 0] < 1e-3) & (tex.normal[:, 0] > 0.5)
    hidden = back & (np.abs(p[:, 1] - 1.0) < 0.15) & (p[:, 2] > 0.5) & (p[:, 2] < 1.5)
    seen = back & ((p[:, 1] < 0.3) | (p[:, 1] > 1.7)) & (p[:, 2] > 0.6) & (p[:, 2] < 1.4)
    assert hidden.sum() >= 2 and seen.sum() >= 2
    assert np.all(E[hidden] == 0.0)
    assert np.all(E[seen][:, 0] > 0.0)
    # the shared wall's own texels (opening in their plane) and room B (sees only dark room A)
    shared = (np.abs(p[:, 0] - 2.0) < 1e-3) & (tex.normal[:, 0] < -0.5)
    assert np.all(E[shared] == 0.0)
    assert np.all(E[p[:, 0] > 2.11] == 0.0)


def test_positive_finite_and_linear_in_the_sources():
    st = dataclasses.replace(SETTINGS, max_bounces=2)
    out = []
    for scale in (1.0, 3.0):
        scene = two_rooms(emission=scale, light_in_a=True)
        base = prepare_base(scene, st, rng=np.random.default_rng(7))
        c = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(8), n_direct=32, n_gather=32)
        assert np.all(np.isfinite(c.E)) and np.all(np.isfinite(c.sh))
        assert np.all(c.E >= 0.0) and c.E.shape == (c.receivers.size, 3)
        assert c.sh.shape == (c.receivers.size, 4, 3)
        assert np.all(np.diff(c.receivers) > 0)
        out.append(c)
    a, b = out
    # the light in room A reaches room B through the door: those receivers carry light
    assert a.stats["energy_direct"] > 0 and a.stats["energy_bounce"] > 0
    # only the emission scales; the light does not: S(3) - S(1) = 2 x (emission part of S(1)),
    # checked through a third bake with the light alone
    scene = two_rooms(emission=0.0, light_in_a=True)
    base = prepare_base(scene, st, rng=np.random.default_rng(7))
    c0 = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(8), n_direct=32, n_gather=32)
    n = base.texels.n
    full = []
    for c in (a, b, c0):
        E = np.zeros((n, 3))
        E[c.receivers] = c.E
        full.append(E)
    Ea, Eb, E0 = full
    np.testing.assert_allclose(Eb - E0, 3.0 * (Ea - E0), rtol=1e-6, atol=1e-9)


def test_guided_and_unguided_agree():
    st = dataclasses.replace(SETTINGS, max_bounces=1)
    scene = two_rooms()
    base = prepare_base(scene, st, rng=np.random.default_rng(11))
    n = base.texels.n
    res = {True: [], False: [], "cones": []}
    full = {True: [], False: [], "cones": []}
    for mode in (True, False, "cones"):
        for seed in range(4):
            c = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(100 + seed),
                          guided=mode is not False, cluster_share=0.5 if mode == "cones" else 0.0,
                          n_direct=16, n_gather=32)
            res[mode].append(c.stats["energy_bounce"])
            E = np.zeros((n, 3))
            E[c.receivers] = c.E
            full[mode].append(E[:, 0])
    u = np.array(res[False])
    for mode in (True, "cones"):       # the opening lobe alone, and with the cluster cones
        g = np.array(res[mode])
        se = np.sqrt(g.var(ddof=1) / g.size + u.var(ddof=1) / u.size)
        assert abs(g.mean() - u.mean()) < 5 * se + 1e-3 * u.mean(), (mode, g, u)
    # room B (black) sees room A's door-lit walls only through the opening: there the guide
    # aims most rays at the opening and the per-texel variance over seeds drops (measured ~10x)
    far = base.texels.position[:, 0] > 2.11
    vg = np.var(np.array(full[True])[:, far], axis=0, ddof=1).mean()
    vu = np.var(np.array(full[False])[:, far], axis=0, ddof=1).mean()
    assert vu > 0 and vg < 0.3 * vu, (vg, vu)
    # the lit side (room A) has no photon score beyond the opening: the guide leaves it alone
    lit = base.texels.position[:, 0] < 1.99
    np.testing.assert_allclose(np.mean(full[True], 0)[lit].sum(), np.mean(full[False], 0)[lit].sum(), rtol=0.05)


@pytest.mark.parametrize("plane", ["mid", "lo"])
@pytest.mark.parametrize("p", [(1.0, 1.0, 1.0), (0.3, 0.2, 1.9), (1.98, 1.0, 1.0), (-100.0, 1.0, 1.0)])
def test_opening_lobe_pdf_matches_its_sampler(p, plane):
    """The opening lobe's pdf integrates to 1 over the sphere and is > 0 on its samples,
    with E[1/pdf] = the rectangle's solid angle (spherical and far-away area sampling)."""
    from uberbake.bake.doors import _opening_rect, _rect_pdf, _rect_solid_angle, _sample_rect
    from uberbake import sampling

    rect = _opening_rect(DOOR_LO, DOOR_HI, plane)
    p = np.array([p], np.float64)
    omega = _rect_solid_angle(p, rect)
    assert omega[0] > 0
    rng = np.random.default_rng(0)
    m = 40000
    u = sampling.stratified_2d(1, m, rng)
    _, _, d = _sample_rect(p, u, np.ones((1, m), bool), rect, omega)
    pdf = _rect_pdf(p, d[None], rect, omega)[0]
    assert np.all(pdf > 0)
    inv = 1.0 / pdf
    if omega[0] < 1e-4:     # area sampling; compare with the small-angle solid angle
        s, ex, ey, nn, _ = rect
        dc = s + 0.5 * (ex + ey) - p[0]
        want = np.linalg.norm(np.cross(ex, ey)) * abs(dc @ nn) / np.linalg.norm(dc) ** 3
        np.testing.assert_allclose(inv.mean(), want, rtol=1e-3)
        return
    assert abs(inv.mean() - omega[0]) < 5 * inv.std() / np.sqrt(m) + 1e-9 * omega[0]
    # normalisation: E_uniform-sphere[4 pi pdf] = 1
    du, _ = sampling.uniform_sphere(rng.random((200000, 2)))
    x = 4 * np.pi * _rect_pdf(p, du[None], rect, omega)[0]
    assert abs(x.mean() - 1.0) < 5 * x.std() / np.sqrt(x.size), (x.mean(), x.std() / np.sqrt(x.size))


def test_opening_lobe_covers_the_near_half_of_the_tunnel():
    """The lobe aims at the entrance on the receiver's side: a ray from that side to the
    tunnel's near-half jamb crosses it (the mid-plane missed it), and so does every ray
    that crosses the mid-plane inside the opening."""
    from uberbake.bake.doors import _opening_rect, _rect_pdf, _rect_solid_angle

    lo, hi = DOOR_LO, DOOR_HI
    p = np.array([[1.0, 1.0, 1.0]])
    jamb = np.array([2.03, 1.0, lo[2]])                       # near-half jamb, x < the mid-plane
    d = (jamb - p[0]) / np.linalg.norm(jamb - p[0])
    near, mid = _opening_rect(lo, hi, "lo"), _opening_rect(lo, hi)
    assert near[0][0] == lo[0] and mid[0][0] == 0.5 * (lo[0] + hi[0])
    assert _rect_pdf(p, d[None, None], near, _rect_solid_angle(p, near))[0, 0] > 0
    assert _rect_pdf(p, d[None, None], mid, _rect_solid_angle(p, mid))[0, 0] == 0
    rng = np.random.default_rng(1)
    x = np.column_stack([np.full(2000, mid[0][0]), rng.uniform(lo[1], hi[1], 2000), rng.uniform(lo[2], hi[2], 2000)])
    dd = (x - p) / np.linalg.norm(x - p, axis=1, keepdims=True)
    assert np.all(_rect_pdf(p, dd[None], near, _rect_solid_angle(p, near)) > 0)


def test_leak_blockers_only_remove_light(closed):
    scene, base = closed
    st = dataclasses.replace(SETTINGS, max_bounces=1)
    kw = dict(base=base, settings=st, n_direct=32, n_gather=16)
    a = bake_door(scene, 0, rng=np.random.default_rng(4), **kw)
    leaf = swung_leaf(scene, scene.doors[0], 90.0)
    assert leaf.shape == (12, 3, 3)
    b = bake_door(scene, 0, rng=np.random.default_rng(4), extra_blockers=leaf, **kw)
    assert b.stats["energy_direct"] <= a.stats["energy_direct"] + 1e-12
    assert isinstance(base, DoorBase)


def test_unguided_direct_agrees_with_box_sampling(closed):
    """Component 1 without the box (plain hemisphere gather, as a baker without the
    door's geometry would do) estimates the same S_door: energies agree within 5
    standard errors over seeds, per room-A region too; no photons are shot."""
    scene, base = closed
    res = {True: [], False: []}
    part = {True: [], False: []}
    n = base.texels.n
    back = _in_room_a_facing_door(base.texels)
    for guided in (True, False):
        for seed in range(6):
            c = bake_door(scene, 0, base=base, settings=SETTINGS, rng=np.random.default_rng(40 + seed),
                          guided=guided, n_direct=32)
            res[guided].append(c.stats["energy_direct"])
            E = np.zeros((n, 3))
            E[c.receivers] = c.E
            part[guided].append(E[back, 0].sum())
            assert np.all(np.isfinite(c.E)) and np.all(c.E >= 0)
    for d in (res, part):
        g, u = np.array(d[True]), np.array(d[False])
        se = np.sqrt(g.var(ddof=1) / g.size + u.var(ddof=1) / u.size)
        assert se > 0 and abs(g.mean() - u.mean()) < 5 * se, (g, u)
    # the box sampler is the better estimator (measured ~20x less variance of the energy)
    assert np.var(res[True], ddof=1) < 0.5 * np.var(res[False], ddof=1)
    st = dataclasses.replace(SETTINGS, max_bounces=1)
    c = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(1), guided=False, n_direct=16,
                  n_gather=16)
    assert c.stats["rays_photons"] == 0 and c.stats["energy_bounce"] > 0


def test_texel_areas_sum_to_the_lightmapped_surface(closed):
    from uberbake.bake.doors import _texel_area
    scene, base = closed
    a = _texel_area(scene, base.atlas, base.texels)
    v = scene.tri_vertices
    wa = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    assert np.all(a > 0)
    np.testing.assert_allclose(a.sum(), wa[base.atlas.tri_page >= 0].sum(), rtol=1e-3)


def test_door_bakes_only_the_lights_that_reach_its_opening():
    # a light sealed in a far room cannot send light through the door: lights_reaching drops it
    # (its reach box misses the opening), keeps the light of room A and every distant light
    from uberbake.raytrace import RayTracer
    from uberbake.scene import Light

    far = make_mesh("/Far/Room", *_room(10.0, 12.0, None), material=0)
    m = np.eye(4)
    m[3, :3] = (11.0, 1.0, 1.0)
    far_light = Light(path="/Far/Bulb", kind="sphere", world_from_light=m, radiance=np.array([9.0, 9.0, 9.0]),
                      radius=0.05, direct="baked")
    sun = Light(path="/Sun", kind="distant", world_from_light=np.eye(4), radiance=np.array([1.0, 1.0, 1.0]),
                angle=0.5, direct="baked")
    s2 = two_rooms(light_in_a=True, extra_meshes=[far], extra_lights=[far_light, sun])
    tracer = RayTracer(s2.tri_vertices, diagonal=s2.diagonal)
    base = DoorBase(tracer_closed=tracer, atlas=None, texels=None, transport=None, base_L_out=np.zeros((0, 3)))
    assert base.lights_reaching(s2, (0, 1, 2), DOOR_LO, DOOR_HI) == [0, 2]
    assert set(base.reach) == {0, 1, 2} and base.reach[2] is None
    # the far light's box holds its own room only
    lo, hi = base.reach[1][:2]
    assert lo[0] > 9.0 and hi[0] < 13.0


def test_a_door_with_no_base_light_traces_nothing_and_is_exactly_empty(monkeypatch):
    """No emission, no sky and no base light (a level whose every light is in a dynamic set):
    nothing can flow through the opening, so the door is skipped without a ray. Forcing the
    full bake on the same stage traces rays and finds exactly zero everywhere."""
    st = dataclasses.replace(SETTINGS, max_bounces=2)
    scene = two_rooms(emission=0.0)
    base = prepare_base(scene, st, rng=np.random.default_rng(7))
    assert not base.has_surface_light(scene) and base.passes_no_light(scene, DOOR_LO, DOOR_HI)
    c = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(8), n_direct=32, n_gather=32)
    assert c.stats["no_base_light"] and c.stats["rays"] == 0 and c.receivers.size == 0
    assert c.E.shape == (0, 3) and c.sh.shape == (0, 4, 3)
    monkeypatch.setattr(DoorBase, "passes_no_light", lambda self, *a: False)
    full = bake_door(scene, 0, base=base, settings=st, rng=np.random.default_rng(8), n_direct=32, n_gather=32)
    assert full.stats["rays"] > 10_000 and full.stats["n_direct_receivers"] > 100
    assert full.receivers.size == 0 and full.stats["energy_direct"] == 0.0
    # any source of the base keeps the door: a light in room A, or emission in room B
    for s2 in (two_rooms(emission=0.0, light_in_a=True), two_rooms(emission=1e-3)):
        b2 = prepare_base(s2, st, rng=np.random.default_rng(7))
        assert not b2.passes_no_light(s2, DOOR_LO, DOOR_HI)
