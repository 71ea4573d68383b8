"""runtime_glsl/probes.glsl against the Python probe evaluation on the same data.

A compute shader (probes_test.comp.glsl) evaluates random query points; the
references are ``uberbake.probes.query.evaluate_local`` (LLG, gradient mode,
on-surface side rule on and off) and ``GlobalGrid.evaluate`` (GLG, face
visibility, in the air and on surfaces), in float64 on the *same float32
data* (SH, gradients and positions cast to float32 first).

Tolerance: ``|E_glsl - E_py| <= RTOL * scale`` per channel, ``scale`` the sum of
the magnitudes of the terms added (LLG: sum_c w_c (|L_c| + |g_c| |d_c|) times
the band constants; GLG: sum_i w_i |L_i| times them), RTOL = 2e-5: float32
barycentrics / trilinear weights of points given as float32 err by ~1e-6
relative to the cell size (a few ulp of the coordinates), far below a wrong
constant or index (errors of order 1).

Discrete choices may flip on float32 rounding: the GLG tet of a point within
~1e-5 (barycentric) of a face, and the visibility sample of a point almost
equidistant from two samples. Such points are counted and excluded from the
value comparison (at most 2% may flip); every other point must agree.
"""
from __future__ import annotations

import numpy as np
import pytest

from scene_builders import box, make_mesh, quad, scene_from_meshes
from uberbake.encode.sh import BAND_CONV, Y00, Y1
from uberbake.probes import query as Q

RTOL = 2e-5




def run(ctx, define, buffers, records):
    from uberbake.runtime import glsl

    cs = glsl.compute_shader(ctx, "probes_test.comp.glsl", {define: None})
    rec = np.ascontiguousarray(records, np.float32)
    n = rec.shape[0]
    objs = [ctx.buffer(rec.tobytes()), ctx.buffer(reserve=n * 32)]
    objs += [ctx.buffer(np.ascontiguousarray(b).tobytes()) for b in buffers]
    for i, o in enumerate(objs):
        o.bind_to_storage_buffer(i)
    cs["n_records"] = n
    cs.run(group_x=(n + 63) // 64)
    out = np.frombuffer(objs[1].read(), np.float32).reshape(n, 8).astype(np.float64)
    for o in objs + [cs]:
        o.release()
    return out


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_struct_layouts():
    """numpy twins of the std430 structs: sizes and offsets as probes.glsl lays them out."""
    assert Q.LLG_HEADER_DTYPE.itemsize == 64
    assert [Q.LLG_HEADER_DTYPE.fields[k][1] for k in ("origin", "spacing", "dims", "info")] == [0, 16, 32, 48]
    assert Q.LLG_PROBE_DTYPE.itemsize == 208
    assert [Q.LLG_PROBE_DTYPE.fields[k][1] for k in ("position", "sh", "grad")] == [0, 16, 64]
    assert Q.GLG_TET_DTYPE.itemsize == 64
    assert [Q.GLG_TET_DTYPE.fields[k][1] for k in ("v", "nb", "vis_lo", "vis_hi")] == [0, 16, 32, 48]
    assert Q.GLG_PROBE_DTYPE.itemsize == 64
    assert Q.GLG_META_DTYPE.itemsize == 16 + 64 * 16 and Q.GLG_META_DTYPE.fields["bary"][1] == 16


def _f32(a):
    return np.asarray(a, np.float32).astype(np.float64)


@pytest.fixture(scope="module")
def llg_data():
    from uberbake.probes.local_grid import build_local_grid
    from uberbake.raytrace import RayTracer

    rng = np.random.default_rng(3)
    crate = make_mesh("/Crate", *box((0.1, 0.1, 0.1), (0.9, 0.7, 0.5)))
    panel = make_mesh("/Panel", *quad(1.0, 1.0, z=0.33))
    scene = scene_from_meshes([crate, panel])
    tr = RayTracer(scene.tri_vertices)
    grids = []
    for sel, lo, hi, sp in ((scene.tri_mesh == 0, (-0.1, -0.1, -0.1), (1.1, 0.9, 0.7), 0.13),
                            (scene.tri_mesh == 1, (-0.6, -0.6, 0.1), (0.6, 0.6, 0.55), 0.1)):
        g = build_local_grid(tr, scene.tri_vertices[sel], np.array(lo), np.array(hi), rng=rng, spacing=sp)
        # float32 data, as the GPU reads it
        g.origin, g.spacing, g.positions = _f32(g.origin), _f32(g.spacing), _f32(g.positions)
        sh = _f32(rng.normal(size=(g.n_probes, 4, 3)) + [[3.0], [0], [0], [0]])
        grad = _f32(rng.normal(size=(g.n_probes, 4, 3, 3)))
        grids.append((g, sh, grad))
    assert grids[0][0].n_probes > 50 and (grids[0][0].index < 0).any()
    return grids


def test_llg_matches_python(ctx, llg_data):
    rng = np.random.default_rng(5)
    heads, index, probes = Q.pack_local_grids(llg_data)
    n = 3000
    recs, refs, covs, scales = [], [], [], []
    for gi, (g, sh, grad) in enumerate(llg_data):
        lo = g.origin - 0.2 * g.spacing
        hi = g.origin + (g.dims - 1) * g.spacing + 0.2 * g.spacing
        p = _f32(rng.uniform(lo, hi, (n, 3)))
        nrm = _f32(unit(rng.normal(size=(n, 3))))
        surf = (np.arange(n) % 2).astype(np.float64)
        ref = np.zeros((n, 3))
        for on in (0.0, 1.0):
            m = surf == on
            ref[m] = Q.evaluate_local(g, sh, grad, p[m], nrm[m], on_surface=bool(on))
        cov = g.covers(p)
        refs.append(np.where(cov[:, None], ref, 0.0))
        covs.append(cov)
        # magnitude of the terms the reconstruction adds (a bound on float32 rounding)
        idx, w, sites, _ = Q.local_weights(g, p, None)
        safe = np.maximum(idx, 0)
        d = np.linalg.norm(p[:, None] - g.positions[safe], axis=2) + np.linalg.norm(g.spacing)
        mag = (np.abs(sh[safe]) + np.abs(grad[safe]).sum(-1) * d[..., None, None])      # (n, 8, 4, 3)
        mag = (mag * np.array([BAND_CONV[0] * Y00] + [BAND_CONV[1] * Y1] * 3)[None, None, :, None]).sum(2)
        scales.append(mag.max(1) * 8)
        recs.append(np.c_[p, np.full(n, gi), nrm, surf])
    rec = np.concatenate(recs)
    got = run(ctx, "UBER_TEST_LLG", [heads, index, probes], rec)
    ref = np.concatenate(refs)
    cov = np.concatenate(covs)
    scale = np.concatenate(scales)
    assert np.all(np.isfinite(got))
    np.testing.assert_array_equal(got[:, 3] > 0.5, cov)
    assert cov.mean() > 0.3 and (~cov).any()
    err = np.abs(got[:, :3] - ref)
    worst = int(np.argmax((err / scale).max(1)))
    assert np.all(err <= RTOL * scale + 1e-12), (
        f"record {worst}: {rec[worst]}, glsl {got[worst, :3]}, python {ref[worst]}")


@pytest.fixture(scope="module")
def glg_data():
    from uberbake.probes.global_grid import build_global_grid
    from uberbake.raytrace import RayTracer
    from uberbake.scene import ProbeVolume

    rp, rt = box((0, 0, 0), (4, 3, 2.5))
    room = make_mesh("/Room", rp, rt[:, ::-1])                       # inward-facing
    wall = make_mesh("/Wall", *box((1.9, 0, 0), (2.1, 3, 2.5)))
    crate = make_mesh("/Crate", *box((0.5, 0.5, 0), (1.2, 1.2, 0.8)))
    scene = scene_from_meshes([room, wall, crate])
    tr = RayTracer(scene.tri_vertices)
    vol = ProbeVolume(path="/V", kind="global", bounds_min=np.array([0.05, 0.05, 0.05]),
                      bounds_max=np.array([3.95, 2.95, 2.45]), world_from_volume=np.eye(4),
                      min_spacing=0.4, max_spacing=1.6)
    g = build_global_grid(scene, vol, tr, rng=np.random.default_rng(0))
    g.positions = _f32(g.positions)
    g._locator = None
    rng = np.random.default_rng(1)
    sh = _f32(rng.normal(size=(g.n_probes, 4, 3)) * 0.5 + [[2.0], [0], [0], [0]])
    assert (g.face_visibility != g.face_visibility[0, 0]).any()     # some visibility bits are clear
    return g, sh, vol


def test_glg_matches_python(ctx, glg_data):
    from uberbake.probes.tetra import barycentric

    g, sh, vol = glg_data
    rng = np.random.default_rng(8)
    n = 6000
    p = _f32(rng.uniform(vol.bounds_min, vol.bounds_max, (n, 3)))
    nrm = _f32(unit(rng.normal(size=(n, 3))))
    surf = (np.arange(n) % 2).astype(np.float64)
    tet_py, w_py = g.locator.locate(p, None, clamp=True)
    bary = barycentric(g.positions[g.tets[tet_py]], p)
    inside_py = bary.min(1) >= -1e-9
    meta, tets, probes = Q.pack_global_grid(g, sh)
    # start half the walks at tet 0 (long walks), half at the answer's neighbour
    start = np.where(np.arange(n) % 4 < 2, 0, np.maximum(g.neighbors[tet_py, 0], 0))
    got = run(ctx, "UBER_TEST_GLG", [meta, tets, probes], np.c_[p, start, nrm, surf])
    assert np.all(np.isfinite(got[:, :3]))
    tet_gl = got[:, 3].astype(np.int64)
    k_gl = got[:, 4].astype(np.int64)
    assert got[inside_py, 6].mean() == 1.0        # every walk inside the (convex) mesh ends inside
    assert got[:, 5].max() < 256
    # Python's choice of the visibility sample, in the GLSL's tet
    corners = g.positions[g.tets[tet_gl]]
    samples = np.einsum("kj,njc->nkc", g.sample_bary, corners)
    dv = samples - p[:, None]
    d2 = (dv ** 2).sum(-1)
    front = np.einsum("nkc,nc->nk", dv, nrm) >= 0
    use = (surf[:, None] > 0) & front.any(1, keepdims=True)
    d2f = np.where(use & ~front, np.inf, d2)
    k_py = np.argmin(d2f, 1)
    srt = np.sort(d2f, 1)
    tie = (srt[:, 1] - srt[:, 0]) <= 1e-5 * np.maximum(srt[:, 0], 1e-6)
    same_tet = tet_gl == tet_py
    near_face = bary.min(1) > -1e-5
    near_face &= np.sort(bary, 1)[:, 0] < 1e-5
    assert np.all(same_tet | near_face | ~inside_py)
    ok = inside_py & same_tet & (k_gl == k_py)
    flips = inside_py & ~ok
    assert np.all((k_gl == k_py) | tie | ~same_tet)
    print(f"GLG: {g.n_probes} probes, {g.tets.shape[0]} tets, {ok.sum()} compared, {flips.sum()} flipped, "
          f"mean steps {got[:, 5].mean():.1f}")
    assert flips.mean() <= 0.02, f"{flips.sum()} of {n} points flipped tet/sample"
    ref = np.zeros((n, 3))
    for on in (False, True):
        m = ok & ((surf > 0) == on)
        ref[m] = g.evaluate(sh, p[m], nrm[m], use_visibility=True, on_surface=on)
    _, w = g.weights(p[ok], None, use_visibility=False)
    scale = np.einsum("ni,nijc->nc", np.ones((ok.sum(), 4)),
                      np.abs(sh[g.tets[tet_py[ok]]]) * np.array([BAND_CONV[0] * Y00] + [BAND_CONV[1] * Y1] * 3)[:, None])
    err = np.abs(got[ok, :3] - ref[ok])
    worst = int(np.argmax((err / scale).max(1)))
    assert np.all(err <= RTOL * scale + 1e-12), (
        f"point {p[ok][worst]}: glsl {got[ok][worst, :3]}, python {ref[ok][worst]}")
    # visibility mattered for some of the compared points
    plain = np.zeros((ok.sum(), 3))
    plain[:] = g.evaluate(sh, p[ok], nrm[ok], use_visibility=False)
    assert (np.abs(plain - ref[ok]).max(1) > 1e-3).mean() > 0.05
