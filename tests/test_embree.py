"""The compiled Embree path (uberbake.embree) against embreex's own ``run``: same scene, same
hits, ray for ray; and a whole bake that does not depend on which of the two traced it."""
from __future__ import annotations

import glob
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import STAGES
from uberbake import embree
from uberbake.raytrace import RayTracer

LINUX = sys.platform.startswith("linux")


def test_available_on_linux_wheels():
    """CI runs on Linux, where embreex's wheel ships the libembree4 this module binds to: the
    fast path must be there (and pass its self-test), or the bake silently loses it."""
    if not LINUX:
        pytest.skip("the embreex wheel layout is checked on Linux")
    assert embree.available()
    assert RayTracer(np.zeros((1, 3, 3))).backend == "embree"


def _rays(lo, hi, n, rng):
    o = lo + (hi - lo) * rng.random((n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


@pytest.mark.parametrize("stage", ["cornell_box.usda", "two_rooms.usda", "level/level.usda"])
def test_same_hits_as_embreex(stage):
    if not embree.available():
        pytest.skip("compiled Embree path unavailable")
    from uberbake.usd_io.read import read_stage

    s = read_stage(str(STAGES / stage))
    rng = np.random.default_rng(5)
    T = s.n_triangles
    for include in (None, rng.random(T) < 0.5):
        a = RayTracer(s.tri_vertices, include=include, backend="embree")
        b = RayTracer(s.tri_vertices, include=include, backend="embreex")
        o, d = _rays(s.bounds_min - 0.1, s.bounds_max + 0.1, 50_000, rng)
        for tfar in (None, 0.3, rng.random(len(o)) * 2.0):
            ha, hb = a.intersect(o, d, tfar), b.intersect(o, d, tfar)
            hit = hb.tri >= 0
            assert 0.05 < hit.mean()
            np.testing.assert_array_equal(ha.tri, hb.tri)
            np.testing.assert_array_equal(ha.t, hb.t)
            for f in ("u", "v", "ng"):
                np.testing.assert_array_equal(getattr(ha, f)[hit], getattr(hb, f)[hit])
                assert not getattr(ha, f)[~hit].any()          # misses: zeros, documented
            assert np.isinf(ha.t[~hit]).all()
            np.testing.assert_array_equal(a.occluded(o, d, tfar), b.occluded(o, d, tfar))
        assert a.rays_traced == b.rays_traced == 6 * len(o)


def test_edges_and_empty_inputs():
    if not embree.available():
        pytest.skip("compiled Embree path unavailable")
    tri = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]])
    tr = RayTracer(tri, backend="embree")
    # float64 and non-contiguous inputs are converted; a ray stopping short of the plane misses
    o = np.array([[0.25, 0.25, 0.0], [0.25, 0.25, 0.0]])[:, :]
    d = np.asfortranarray([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    h = tr.intersect(o, d, np.array([2.0, 0.5]))
    assert h.tri.tolist() == [0, -1] and h.t[0] == pytest.approx(1.0) and np.isinf(h.t[1])
    assert h.u[0] == pytest.approx(0.25) and h.v[0] == pytest.approx(0.25)
    assert tr.occluded(o, d, np.array([2.0, 0.5])).tolist() == [True, False]
    # no rays; no triangles
    assert tr.intersect(np.zeros((0, 3)), np.zeros((0, 3))).tri.shape == (0,)
    empty = RayTracer(np.zeros((0, 3, 3)), backend="embree")
    assert empty.intersect(o, d).tri.tolist() == [-1, -1] and not empty.occluded(o, d).any()
    with pytest.raises(ValueError, match="backend"):
        RayTracer(tri, backend="optix")


def test_env_selects_embreex():
    code = ("import numpy as np; from uberbake.raytrace import RayTracer; "
            "print(RayTracer(np.zeros((1, 3, 3))).backend)")
    env = {**os.environ, "UBERBAKE_EMBREE": "embreex"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "embreex"


@pytest.mark.parametrize("stage", ["cornell_box.usda", "furnace.usda"])
def test_bake_identical_with_either_backend(tmp_path, monkeypatch, stage):
    """The whole bake (gather, shadows, probes, placement rays; the furnace's emissive walls)
    gives the same lightmap bits whichever backend traced it."""
    if not embree.available():
        pytest.skip("compiled Embree path unavailable")
    from uberbake.bake.pipeline import bake_stage
    from uberbake.images import read_exr

    chans = []
    for backend in ("embree", "embreex"):
        if backend == "embreex":
            monkeypatch.setattr(embree, "available", lambda: False)
        d = tmp_path / backend
        d.mkdir()
        bake_stage(str(STAGES / stage), str(d / "b.usda"), quality="draft", seed=3)
        chans.append(read_exr(glob.glob(str(d / "lightmaps" / "*.exr"))[0])[0])
    assert chans[0].keys() == chans[1].keys()
    for k in chans[0]:
        np.testing.assert_array_equal(chans[0][k], chans[1][k])


def test_kernel_cache_stamp_covers_every_kernel_module(tmp_path):
    """uberbake.jit drops every kernel module's numba cache together when any of their
    sources changes (numba alone checks a kernel's own file, not its callees'): the list must
    name every module that defines kernels, and a changed source must drop the caches."""
    import pathlib
    import shutil

    from uberbake import jit

    pkg = pathlib.Path(jit.__file__).parent
    defining = sorted(str(p.relative_to(pkg)) for p in pkg.rglob("*.py")
                      if "@kernel" in p.read_text() or p.name == "jit.py")
    assert sorted(jit.KERNEL_MODULES) == defining
    # a copy of the package: stamp written, then a source edit drops the caches
    copy = tmp_path / "uberbake"
    shutil.copytree(pkg, copy, ignore=shutil.ignore_patterns("__pycache__"))
    fake = copy / "bake" / "__pycache__" / "gather_kernels.gather_trace-1.py311.nbi"
    fake.parent.mkdir()
    code = ("import importlib.util, sys; spec = importlib.util.spec_from_file_location('j', sys.argv[1]); "
            "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m); print(m._DROPPED)")
    run = lambda: subprocess.run([sys.executable, "-c", code, str(copy / "jit.py")], capture_output=True,
                                 text=True, check=True).stdout.split()
    fake.write_text("x")
    assert run() == ["True"] and not fake.exists()         # first import: no stamp yet, caches dropped
    fake.write_text("x")
    assert run() == ["False"] and fake.exists()            # same sources: kept
    (copy / "embree.py").write_text((copy / "embree.py").read_text() + "\n# changed\n")
    assert run() == ["True"] and not fake.exists()         # a callee's module changed: dropped


@pytest.mark.parametrize("stage", ["cornell_box.usda", "two_rooms.usda"])
def test_fused_shadow_chunks_match_separate_calls(stage):
    """direct_light's chunks with the trace and the sums in one compiled call (embree backend:
    ``direct_kernels.occlude_accumulate``) give E, SH and the variance to the bit of the separate
    ``RayTracer.occluded`` / accumulate calls (embreex backend), and the rays a tracer's
    ``record_rays`` makes again are the ones traced."""
    if not embree.available():
        pytest.skip("compiled Embree path unavailable")
    from uberbake.bake.direct import direct_light
    from uberbake.usd_io.read import read_stage

    s = read_stage(str(STAGES / stage))
    tv = np.asarray(s.tri_vertices, np.float64)
    rng = np.random.default_rng(2)
    pick = rng.integers(0, len(tv), 2000)
    w = rng.dirichlet([1.0, 1.0, 1.0], len(pick))
    p = np.einsum("nk,nkj->nj", w, tv[pick])
    nrm = np.cross(tv[pick, 1] - tv[pick, 0], tv[pick, 2] - tv[pick, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ids = [i for i, L in enumerate(s.lights) if L.kind != "dome"]
    assert ids
    a = RayTracer(s.tri_vertices, backend="embree")
    b = RayTracer(s.tri_vertices, backend="embreex")
    made, traced = [], []
    a.record_rays = lambda make, query="intersect": made.append((query, make))
    plain = b.occluded

    def occluded(o, d, tfar=None):
        traced.append((np.array(o), np.array(d), None if tfar is None else np.array(tfar)))
        return plain(o, d, tfar)
    b.occluded = occluded
    kw = dict(n_samples=16, sh_order=1, threads=1)
    ra = direct_light(s.lights, ids, a, p, nrm, np.full(len(p), -1), rng=np.random.default_rng(3), **kw)
    rb = direct_light(s.lights, ids, b, p, nrm, np.full(len(p), -1), rng=np.random.default_rng(3), **kw)
    assert ra.rays == rb.rays > 0 and a.rays_traced == b.rays_traced == ra.rays
    np.testing.assert_array_equal(ra.E, rb.E)
    np.testing.assert_array_equal(ra.sh, rb.sh)
    np.testing.assert_array_equal(ra.E_var, rb.E_var)
    assert ra.E.sum() > 0
    assert [q for q, _ in made] == ["occluded"] * len(traced)
    for (_, make), (o, d, far) in zip(made, traced):
        o2, d2, far2 = make()
        np.testing.assert_array_equal(o2, o)
        np.testing.assert_array_equal(d2, d)
        assert (far2 is None) == (far is None)
        if far is not None:
            np.testing.assert_array_equal(far2, far)
    # and on two threads the sums are the same (chunks summed in chunk order)
    rc = direct_light(s.lights, ids, a, p, nrm, np.full(len(p), -1), rng=np.random.default_rng(3),
                      **{**kw, "threads": 2})
    np.testing.assert_array_equal(rc.E, ra.E)
