"""Light culling: a light's reach box keeps every receiver it lights and drops the rooms it cannot see."""
from __future__ import annotations

import numpy as np

from uberbake import levelgen
from uberbake.bake.culling import direct_culled, light_reach
from uberbake.raytrace import RayTracer
from uberbake.usd_io.read import read_stage


def _level(tmp_path, **kw):
    path = tmp_path / "l.usdc"
    levelgen.generate_level(path, rooms=(3, 1), props_per_room=2, lights_per_room=1, light_sets=0, **kw)
    return read_stage(str(path))


def _floor_points(scene, room_x, n, rng, y=0.0):
    """(n, 3) points just above the floor of room ``room_x`` (rooms are 6 m, pitch 6.2 m), normals +y."""
    p = np.c_[rng.uniform(0.05, 5.95, n) + 6.2 * room_x, np.full(n, y), rng.uniform(0.05, 5.95, n)]
    return p, np.tile([0.0, 1.0, 0.0], (n, 1))


def _direct(scene, tracer, p, nrm, reach_rays, light=0):
    return direct_culled(scene.lights, [light], tracer, p, nrm, np.zeros(len(p), np.int64), n_samples=16,
                         rng=np.random.default_rng(5), reach_rays=reach_rays)


def test_closed_rooms_reach_only_their_room(tmp_path):
    scene = _level(tmp_path, doors=0)
    tracer = RayTracer(scene.tri_vertices)
    rng = np.random.default_rng(0)
    c = scene.lights[0].world_from_light[3, :3]
    assert c[0] < 6.0                                         # light 0 is in room 0
    lo, hi, _ = light_reach(scene.lights[0], tracer)
    assert hi[0] < 6.2 + 2.0 and lo[0] > -2.0                 # the room (+ the growth), not the level
    # inside its room: the box changes nothing (same candidates, same random stream, same bits)
    p, n = _floor_points(scene, 0, 400, rng)
    a, b = _direct(scene, tracer, p, n, None), _direct(scene, tracer, p, n, 0)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[0].sum() > 0 and a[3] == b[3] > 300          # (points under props are shadowed)
    # the far room: nothing is lit either way; with the box no receiver gets a visibility ray
    p, n = _floor_points(scene, 2, 400, rng)
    assert not np.any(np.all((p >= lo) & (p <= hi), axis=1))
    a, b = _direct(scene, tracer, p, n, None), _direct(scene, tracer, p, n, 0)
    assert a[0].sum() == b[0].sum() == 0
    assert a[2] == 16384 and b[2] == 16384 * 0 + 400 * 7     # box rays only vs 7 per receiver


def test_reach_follows_light_through_an_archway(tmp_path):
    """Every receiver the unculled estimate lights lies in the reach box, across the opening too."""
    scene = _level(tmp_path, doors=0, archways=True)
    tracer = RayTracer(scene.tri_vertices)
    rng = np.random.default_rng(1)
    p, n = _floor_points(scene, 1, 3000, rng)
    E = _direct(scene, tracer, p, n, 0)[0]
    lit = E.sum(axis=1) > 0
    assert lit.sum() > 50                                     # light 0 reaches room 1's floor
    lo, hi, _ = light_reach(scene.lights[0], tracer)
    assert np.all((p[lit] >= lo) & (p[lit] <= hi))
    # and the culled estimate agrees: energy within noise (16 samples each, independent streams)
    Ec = _direct(scene, tracer, p, n, None)[0]
    assert abs(Ec.sum() - E.sum()) < 0.05 * E.sum()


def test_distant_and_dome_lights_are_unbounded(tmp_path):
    from dataclasses import replace

    scene = _level(tmp_path, doors=0)
    tracer = RayTracer(scene.tri_vertices)
    assert light_reach(replace(scene.lights[0], kind="distant"), tracer) is None
    assert light_reach(scene.lights[0], tracer, n_rays=0) is None


def test_buried_origins_do_not_blow_up_the_reach_box():
    """An origin nudged under the floor it stands on (a prop's bottom face) sees only back
    faces; its rays are left out, so they cannot stretch the box along the level's underside."""
    from scene_builders import box, quad

    from uberbake.bake.culling import reach_box

    rp, rt = box((-5.0, -5.0, 0.0), (5.0, 5.0, 3.0))          # a closed room, faces inward:
    bp, bt = quad(400.0, 400.0, -0.5)                         # flip the outward box; a wide
    tv = np.concatenate([rp[rt][:, ::-1], bp[bt][:, ::-1]])   # underside below it, facing -z
    tracer = RayTracer(tv)
    above = np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 0.5]])
    below = np.array([[0.0, 0.0, -1e-4], [-1.0, 1.0, -1e-4]])
    lo, hi, _ = reach_box(tracer, np.concatenate([above, below]), (0.0, 0.0, 0.5), 0.5, 8192)
    assert np.all(hi[:2] < 8.0) and np.all(lo[:2] > -8.0)    # the floor (+ growth) only
    # the scenario bites: the buried origins alone (all buried, so kept) reach far under the floor
    lo3, hi3, _ = reach_box(tracer, below, (0.0, 0.0, 0.0), 0.5, 8192)
    assert np.max(hi3[:2]) > 50.0
