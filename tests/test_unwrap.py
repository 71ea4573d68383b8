"""Lightmap UVs and atlas packing (uberbake.bake.unwrap)."""
import numpy as np
import pytest

from conftest import STAGES
from scene_builders import box, grid, make_mesh, quad, scale, scene_from_meshes, translate
from uberbake.bake import unwrap
from uberbake.bake.texels import footprint_candidates
from uberbake.errors import BakeInputError
from uberbake.settings import BakeSettings


def px_areas(atlas):
    """(T,) pixel-space area of every flat triangle's atlas footprint."""
    q = atlas.tri_uv_px.astype(np.float64)
    e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def placement_of_tri(scene, atlas):
    counts = [m.instances.shape[0] if m.receive == "lightmap" else 0 for m in scene.meshes]
    off = np.concatenate([[0], np.cumsum(counts)])
    return off[scene.tri_mesh] + scene.tri_instance


@pytest.fixture
def counter(monkeypatch):
    calls = []
    real = unwrap._xatlas_unwrap

    def counting(points, triangles, tpu, padding):
        calls.append(points.shape[0])
        return real(points, triangles, tpu, padding)

    monkeypatch.setattr(unwrap, "_xatlas_unwrap", counting)
    return calls


def test_quad_area_gives_area_times_density_squared():
    s = BakeSettings(texels_per_metre=10.0)
    scene = scene_from_meshes([make_mesh("/Q", *quad(2.0, 3.0))])
    a = unwrap.build_atlas(scene, s)
    # 6 m^2 at 10 texels/m -> 600 texels of chart area (xatlas rounds charts to whole texels)
    assert px_areas(a).sum() == pytest.approx(600.0, rel=0.02)
    assert unwrap.estimate_texels(scene, s) == pytest.approx(600 + 10 * 10, rel=0.01)
    assert a.texels_per_unit == 10.0
    assert (a.tri_page == 0).all() and a.page_sizes.shape == (1, 2)
    assert 0 < a.utilisation[0] <= 1


def test_meters_per_unit_scales_density():
    s = BakeSettings(texels_per_metre=10.0)
    scene = scene_from_meshes([make_mesh("/Q", *quad(200.0, 300.0))], meters_per_unit=0.01)
    a = unwrap.build_atlas(scene, s)
    assert a.texels_per_unit == pytest.approx(0.1)
    assert px_areas(a).sum() == pytest.approx(600.0, rel=0.02)


@pytest.mark.parametrize("how", ["density", "instance"])
def test_double_scale_gives_four_times_texels(how):
    s = BakeSettings(texels_per_metre=8.0)
    p, t = box((0, 0, 0), (1, 1, 1))
    if how == "density":
        meshes = [make_mesh("/A", p, t), make_mesh("/B", p, t, instances=[translate(3, 0, 0)],
                                                   texel_density_scale=2.0)]
    else:
        meshes = [make_mesh("/A", p, t, instances=[np.eye(4), scale(2.0) @ translate(3, 0, 0)])]
    scene = scene_from_meshes(meshes)
    a = unwrap.build_atlas(scene, s)
    pl = placement_of_tri(scene, a)
    area = np.bincount(pl, weights=px_areas(a))
    assert area[1] / area[0] == pytest.approx(4.0, rel=0.02)
    # density: 6 m^2 * 64 (xatlas charts rounded up to whole texels: allow 15 %)
    assert area[0] == pytest.approx(6 * 64, rel=0.15)


def test_authored_uvs_are_used_not_unwrapped(counter):
    p, t = quad(2.0, 2.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], np.float32)
    m = make_mesh("/Q", p, t, uv_sets={"uberLightmapST": uv})
    scene = scene_from_meshes([m])
    a = unwrap.build_atlas(scene, BakeSettings(texels_per_metre=10.0))
    assert counter == []
    assert a.mesh_uv_authored == (True,)
    np.testing.assert_array_equal(a.mesh_uv[0], uv)
    assert px_areas(a).sum() == pytest.approx(400.0, rel=1e-5)
    # atlas UV = chart UV * s + o, and pixel = (u W, (1 - v) H)
    sx, sy, ox, oy = a.placement_scale_offset[0]
    W, H = a.page_sizes[0]
    au = uv * [sx, sy] + [ox, oy]
    np.testing.assert_allclose(a.tri_uv_px, np.stack([au[..., 0] * W, (1 - au[..., 1]) * H], -1), atol=1e-3)


def test_authored_uvs_outside_unit_square_are_normalised():
    p, t = quad(1.0, 1.0)
    uv = np.array([[[2, 3], [4, 3], [4, 4]], [[2, 3], [4, 4], [2, 4]]], np.float32)
    a = unwrap.build_atlas(scene_from_meshes([make_mesh("/Q", p, t, uv_sets={"uberLightmapST": uv})]),
                           BakeSettings(texels_per_metre=10.0))
    u = a.mesh_uv[0]
    assert u.min() >= 0 and u.max() <= 1
    np.testing.assert_allclose(u[0, 1], [1.0, 0.0])      # uniform scale by the larger extent
    np.testing.assert_allclose(u[0, 2], [1.0, 0.5])


def test_bad_authored_uvs_raise():
    p, t = quad()
    uv = np.full((2, 3, 2), np.nan, np.float32)
    with pytest.raises(BakeInputError, match="/Bad"):
        unwrap.build_atlas(scene_from_meshes([make_mesh("/Bad", p, t, uv_sets={"uberLightmapST": uv})]),
                           BakeSettings())


def test_instanced_mesh_unwrapped_once_with_distinct_regions(counter):
    p, t = box((0, 0, 0), (1, 1, 1))
    inst = [translate(2 * i, 0, 0) for i in range(4)]
    scene = scene_from_meshes([make_mesh("/Proto", p, t, instances=inst)])
    a = unwrap.build_atlas(scene, BakeSettings(texels_per_metre=8.0))
    assert len(counter) == 1
    assert a.placement_page.shape == (4,)
    assert len({tuple(r) for r in a.placement_scale_offset[:, 2:].tolist()}) == 4
    assert_placements_disjoint(scene, a)


def assert_placements_disjoint(scene, a, gap=1):
    """Footprints of different placements are at least ``gap`` empty texels apart
    (so bilinear filtering and dilation never mix two placements)."""
    c = footprint_candidates(a.tri_page, a.tri_uv_px, a.page_sizes)
    pl = placement_of_tri(scene, a)[c["tri"]]
    off = np.concatenate([[0], np.cumsum(a.page_sizes[:, 0].astype(np.int64) * a.page_sizes[:, 1])])
    W = a.page_sizes[c["page"], 0].astype(np.int64)
    H = a.page_sizes[c["page"], 1].astype(np.int64)
    keys, pls = [], []
    for dy in range(-gap, gap + 1):
        for dx in range(-gap, gap + 1):
            x, y = c["x"] + dx, c["y"] + dy
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            keys.append((off[c["page"]] + y * W + x)[inside])
            pls.append(pl[inside])
    key, pl = np.concatenate(keys), np.concatenate(pls)
    order = np.argsort(key, kind="stable")
    key, pl = key[order], pl[order]
    same_pixel = key[1:] == key[:-1]
    assert (pl[1:][same_pixel] == pl[:-1][same_pixel]).all(), "two placements closer than the padding"


def test_placements_disjoint_and_pages_bounded():
    rng = np.random.default_rng(3)
    pb, tb = box((0, 0, 0), (1, 1, 1))
    inst = [translate(*rng.uniform(-5, 5, 3)) @ scale(rng.uniform(0.5, 2)) for _ in range(30)]
    meshes = [make_mesh("/Crate", pb, tb, instances=inst), make_mesh("/Floor", *grid(4, 6.0)),
              make_mesh("/Probe", *quad(), receive="localGrid")]
    scene = scene_from_meshes(meshes)
    s = BakeSettings(texels_per_metre=8.0, max_page_size=128)
    a = unwrap.build_atlas(scene, s)
    assert a.page_sizes.shape[0] >= 2, "should need several pages"
    assert (a.page_sizes <= 128).all()
    on = a.tri_page >= 0
    assert (a.tri_page[scene.tri_mesh == 2] == -1).all() and on[scene.tri_mesh != 2].all()
    wh = a.page_sizes[a.tri_page[on]][:, None, :]
    assert (a.tri_uv_px[on] >= 0).all() and (a.tri_uv_px[on] <= wh).all()
    assert_placements_disjoint(scene, a)
    assert ((a.utilisation > 0) & (a.utilisation <= 1)).all()


def test_pack_rectangles_no_overlap():
    rng = np.random.default_rng(0)
    sizes = rng.integers(1, 40, (200, 2))
    page, xy, ps = unwrap.pack_rectangles(sizes, 100)
    assert (xy >= 0).all() and (xy + sizes <= ps[page]).all() and (ps <= 100).all()
    lo, hi = xy[:, None], (xy + sizes)[:, None]
    overlap = ((lo < hi.transpose(1, 0, 2)) & (lo.transpose(1, 0, 2) < hi)).all(-1)
    overlap &= page[:, None] == page[None, :]
    np.fill_diagonal(overlap, False)
    assert not overlap.any()


def test_oversized_mesh_is_shrunk_to_a_page_with_diagnostic():
    diags = []
    s = BakeSettings(texels_per_metre=10.0, max_page_size=64)
    a = unwrap.build_atlas(scene_from_meshes([make_mesh("/Big", *quad(20.0, 20.0))]), s, diagnostics=diags)
    assert (a.page_sizes <= 64).all()
    assert diags and diags[0].prim == "/Big" and "reduced" in diags[0].message


def test_degenerate_mesh_raises_naming_mesh():
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    t = np.array([[0, 1, 2]], np.int32)
    with pytest.raises(BakeInputError, match="/World/Sliver"):
        unwrap.build_atlas(scene_from_meshes([make_mesh("/World/Sliver", p, t)]), BakeSettings())


def test_cache_and_determinism(tmp_path, counter):
    p, t = box((0, 0, 0), (1, 2, 1))
    scene = scene_from_meshes([make_mesh("/B", p, t, instances=[np.eye(4), translate(3, 0, 0)])])
    s = BakeSettings(texels_per_metre=8.0)
    a1 = unwrap.build_atlas(scene, s, cache_dir=str(tmp_path))
    a2 = unwrap.build_atlas(scene, s, cache_dir=str(tmp_path))
    assert len(counter) == 1 and len(list(tmp_path.glob("xatlas-*.npz"))) == 1
    a3 = unwrap.build_atlas(scene, s)
    assert len(counter) == 2
    for a in (a2, a3):
        np.testing.assert_array_equal(a1.tri_uv_px, a.tri_uv_px)
        np.testing.assert_array_equal(a1.placement_scale_offset, a.placement_scale_offset)
        np.testing.assert_array_equal(a1.page_sizes, a.page_sizes)


def test_estimate_close_to_actual():
    from uberbake.bake.texels import rasterize_texels
    p, t = box((0, 0, 0), (1, 1, 1))
    scene = scene_from_meshes([make_mesh("/F", *grid(8, 10.0)),
                               make_mesh("/B", p, t, instances=[translate(i * 2.0, 0, 0) for i in range(3)])])
    s = BakeSettings(texels_per_metre=8.0)
    n = rasterize_texels(scene, unwrap.build_atlas(scene, s)).n
    assert unwrap.estimate_texels(scene, s) == pytest.approx(n, rel=0.3)


def test_reversed_corners_of_mirrored_instances_get_matching_uvs():
    import dataclasses
    p, t = box((0, 0, 0), (1, 1, 1))
    scene = scene_from_meshes([make_mesh("/B", p, t, instances=[np.eye(4), scale(-1, 1, 1) @ translate(3, 0, 0)])])
    mirrored = scene.tri_instance == 1
    tv = scene.tri_vertices.copy()
    tv[mirrored] = tv[mirrored][:, [0, 2, 1]]          # a reader that re-winds mirrored instances
    flipped = dataclasses.replace(scene, tri_vertices=tv)
    s = BakeSettings(texels_per_metre=8.0)
    a, b = unwrap.build_atlas(scene, s), unwrap.build_atlas(flipped, s)
    np.testing.assert_array_equal(b.tri_uv_px[~mirrored], a.tri_uv_px[~mirrored])
    np.testing.assert_array_equal(b.tri_uv_px[mirrored], a.tri_uv_px[mirrored][:, [0, 2, 1]])


def test_xatlas_worker_recovers_when_killed():
    """Unwraps run in a worker process (xatlas can deadlock); a dead worker is replaced."""
    import os
    import signal

    import uberbake.bake.unwrap as U

    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    first = U._xatlas_unwrap(p, t, 10.0, 2)
    pid = U._WORKER.proc.pid
    os.kill(pid, signal.SIGKILL)
    U._WORKER.proc.wait()
    again = U._xatlas_unwrap(p, t, 10.0, 2)
    assert np.array_equal(first[0], again[0]) and first[1:] == again[1:] and U._WORKER.proc.pid != pid


def test_xatlas_worker_not_shared_with_a_forked_child():
    """A process forked after the worker started gets a worker of its own (sharing the
    parent's pipes would mix the two processes' messages)."""
    import os
    import warnings

    import uberbake.bake.unwrap as U

    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    t = np.array([[0, 1, 2]], np.uint32)
    first = U._xatlas_unwrap(p, t, 10.0, 2)
    parent_worker = U._WORKER.proc.pid
    r, w = os.pipe()
    with warnings.catch_warnings():                   # Python 3.12+ warns about fork with threads
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:                                      # the child: unwrap, report, leave at once
        try:
            ok = U._xatlas_unwrap(p, t, 10.0, 2)[1:] == first[1:] and U._WORKER.proc.pid != parent_worker
            os.write(w, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(w)
    assert os.read(r, 1) == b"1"
    os.waitpid(pid, 0)
    os.close(r)
    assert U._WORKER.proc.pid == parent_worker and U._xatlas_unwrap(p, t, 10.0, 2)[1:] == first[1:]


def test_xatlas_worker_hang_and_failure_are_reported(monkeypatch):
    """A worker that never answers is killed after the time limit and retried; one that cannot
    start fails with its own error, not as a timeout."""
    import uberbake.bake.unwrap as U

    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    t = np.array([[0, 1, 2]], np.uint32)
    U._kill_worker()
    monkeypatch.setattr(U, "_WORKER_CODE", "import time; time.sleep(60)")
    monkeypatch.setattr(U, "XATLAS_TIMEOUT_S", 0.5)
    monkeypatch.setattr(U, "XATLAS_TRIES", 2)
    with pytest.raises(RuntimeError, match="did not finish within 1 s, 2 tries"):
        U._xatlas_unwrap(p, t, 10.0, 2)
    monkeypatch.setattr(U, "_WORKER_CODE", "raise SystemExit('no xatlas here')")
    with pytest.raises(RuntimeError, match="worker process failed 2 times: no xatlas here"):
        U._xatlas_unwrap(p, t, 10.0, 2)
    monkeypatch.undo()
    U._kill_worker()
    assert U._xatlas_unwrap(p, t, 10.0, 2)[0].shape == (1, 3, 2)


def test_bake_from_a_script_without_main_guard(tmp_path):
    """A pipeline script that bakes at module level (no ``if __name__ == "__main__":``) runs once:
    the xatlas worker does not import the caller's script (a multiprocessing spawn worker did,
    and every unwrap then failed)."""
    import subprocess
    import sys

    script = tmp_path / "bake_it.py"
    out = tmp_path / "out"
    out.mkdir()
    script.write_text("from uberbake.bake.pipeline import bake_stage\n"
                      "print('body', flush=True)\n"
                      f"bake_stage({str(STAGES / 'cornell_box.usda')!r}, {str(out / 'b.usda')!r}, quality='draft')\n"
                      "print('baked', flush=True)\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["body", "baked"]
    assert (out / "b.usda").exists()
