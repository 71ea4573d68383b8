"""Reader benchmark: read_stage against the bare cost of pulling the same arrays through USD.

Generates a .usdc stage in a temp folder with many small meshes and a few big ones (>= 1M
triangles in all, quads, so every face is triangulated), then times

* baseline: traverse + ``points`` / ``faceVertexCounts`` / ``faceVertexIndices`` as numpy
  arrays + each mesh's world transform (``UsdGeom.XformCache``);
* ``read_stage``: the reader as called. It computes every ``MeshData`` (validation,
  triangulation, degenerate test, normals, UVs, materials, corner ids), the bounds, lights,
  schema prims and ``input_hash``; it does **not** compute the five flat ray-tracing arrays
  (``tri_vertices`` (T,3,3) float64 world corners, ``tri_mesh``, ``tri_local``,
  ``tri_instance``, ``tri_material``): they are a deferred value computed on first read;
* ``read_stage + flat arrays``: the same plus the first read of those five arrays, i.e. the
  full cost of the old eager output (what a bake pays: every baker reads them);
* the same with the reader's kernels on one thread (``UBERBAKE_THREADS=1``; by default they
  run in pieces on the worker threads, docs/reader.md "Pieces on threads");
* optionally ``--reference FILE``: another version of ``uberbake/usd_io/read.py`` (e.g. the
  previous commit's, ``git show HEAD~1:uberbake/usd_io/read.py > /tmp/read_ref.py``), timed the
  same way on the same stage, so before/after figures come from one run.

The steps are timed round-robin (one repetition of each, then the next) and the best of
``--repeat`` is kept, so load from other processes on a shared machine biases them alike.
"cpu" is the process CPU time of that best run (all threads).

Usage: python benchmarks/reader.py [--small N] [--big N] [--repeat R] [--reference FILE]
Prints a table; the target is read_stage / baseline <= 3 (docs/reader.md); the row with the flat
arrays read is the honest whole cost.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np


def grid(n: int, offset):
    """(points (v,3) float32, counts (q,), indices (4q,)) of an n x n quad grid with a bump."""
    u = np.linspace(0.0, 1.0, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    z = 0.05 * np.sin(6 * x) * np.cos(5 * y)
    pts = np.stack([x, y, z], -1).reshape(-1, 3) + np.asarray(offset)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v0 = (i * (n + 1) + j).ravel()
    quads = np.stack([v0, v0 + n + 1, v0 + n + 2, v0 + 1], -1)
    return pts.astype(np.float32), np.full(n * n, 4, np.int32), quads.ravel().astype(np.int32)


def build(path: str, n_small: int, small_n: int, n_big: int, big_n: int) -> int:
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(path)
    UsdGeom.Xform.Define(stage, "/World")
    tris = 0
    specs = [("Small", i, small_n) for i in range(n_small)] + [("Big", i, big_n) for i in range(n_big)]
    for kind, i, n in specs:
        pts, counts, idx = grid(n, (i % 50 * 1.5, i // 50 * 1.5, 0.0) if kind == "Small" else (0, 0, 2 + i))
        m = UsdGeom.Mesh.Define(stage, f"/World/{kind}{i}")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx))
        m.CreateSubdivisionSchemeAttr("none")
        st = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(pts[:, :2])))
        m.AddTranslateOp().Set(Gf.Vec3d(0, 0, 0.01 * i))
        tris += 2 * len(counts)
    stage.Save()
    return tris


def baseline(path: str) -> float:
    from pxr import Usd, UsdGeom

    t0 = time.perf_counter()
    stage = Usd.Stage.Open(path)
    xf = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    total = 0
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            m = UsdGeom.Mesh(prim)
            p = np.asarray(m.GetPointsAttr().Get(), dtype=np.float64)
            c = np.asarray(m.GetFaceVertexCountsAttr().Get())
            i = np.asarray(m.GetFaceVertexIndicesAttr().Get())
            w = np.array(xf.GetLocalToWorldTransform(prim))
            total += p.shape[0] + c.shape[0] + i.shape[0] + w.shape[0]
    assert total > 0
    del stage, xf, prim, m           # read_stage's own stage is closed inside the timed call too
    return time.perf_counter() - t0


def floor(path: str) -> float:
    """Baseline plus the least work the output needs: fan triangulation and the flat (T,3,3)
    float64 world-space corners (no validation, normals, UVs, materials or hash)."""
    from pxr import Usd, UsdGeom

    t0 = time.perf_counter()
    stage = Usd.Stage.Open(path)
    xf = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    out = []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            m = UsdGeom.Mesh(prim)
            p = np.asarray(m.GetPointsAttr().Get(), dtype=np.float64)
            c = np.asarray(m.GetFaceVertexCountsAttr().Get())
            i = np.asarray(m.GetFaceVertexIndicesAttr().Get())
            w = np.array(xf.GetLocalToWorldTransform(prim))
            start = np.cumsum(c) - c
            ntri = c - 2
            face = np.repeat(np.arange(len(c)), ntri)
            k = np.arange(len(face)) - np.repeat(np.cumsum(ntri) - ntri, ntri)
            c0 = start[face]
            tri = i[np.stack([c0, c0 + k + 1, c0 + k + 2], 1)]
            out.append((p @ w[:3, :3] + w[3, :3])[tri])
    flat = np.concatenate(out)
    assert flat.shape[1:] == (3, 3)
    del stage, xf, prim, m
    return time.perf_counter() - t0


def _threads() -> int:
    from uberbake.threads import work_threads

    return work_threads()


FLAT = ("tri_vertices", "tri_mesh", "tri_local", "tri_instance", "tri_material")


def reader(path: str, read_stage=None, flat: bool = False) -> tuple[float, int]:
    """Time ``read_stage(path)``; ``flat``: also read the five flat arrays (computing them if
    they were deferred) inside the timed region."""
    if read_stage is None:
        from uberbake.usd_io.read import read_stage

    t0 = time.perf_counter()
    scene = read_stage(path)
    if flat:
        arrays = [getattr(scene, n) for n in FLAT]
        assert arrays[0].shape == (scene.n_triangles, 3, 3)
    return time.perf_counter() - t0, scene.n_triangles


def one_thread(fn, *args, **kw):
    """``fn`` with ``UBERBAKE_THREADS=1``: the reader's kernels run as one piece."""
    old = os.environ.get("UBERBAKE_THREADS")
    os.environ["UBERBAKE_THREADS"] = "1"
    try:
        return fn(*args, **kw)
    finally:
        if old is None:
            del os.environ["UBERBAKE_THREADS"]
        else:
            os.environ["UBERBAKE_THREADS"] = old


def load_reference(file: str):
    """``read_stage`` of another copy of uberbake/usd_io/read.py."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("uberbake_read_reference", file)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.read_stage


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Time read_stage against bare USD array reads.")
    ap.add_argument("--small", type=int, default=2000, help="number of small meshes (default 2000, 200 tris each)")
    ap.add_argument("--big", type=int, default=3, help="number of big meshes (default 3, ~204k tris each)")
    ap.add_argument("--repeat", type=int, default=5, help="timed repetitions, best kept (default 5)")
    ap.add_argument("--reference", metavar="FILE", help="another read.py to time on the same stage (before/after)")
    a = ap.parse_args(argv)
    import uberbake  # noqa: F401

    ref = load_reference(a.reference) if a.reference else None
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "reader_bench.usdc")
        t0 = time.perf_counter()
        tris = build(path, a.small, 10, a.big, 320)
        t_build = time.perf_counter() - t0
        from pxr import Sdf

        steps = [("baseline (USD arrays + xform)", baseline), ("floor (+ fan + world (T,3,3))", floor),
                 ("read_stage (flat deferred)", reader),
                 ("read_stage + flat arrays", lambda p: reader(p, flat=True))]
        steps.append(("  same, kernels on 1 thread", lambda p: one_thread(reader, p, flat=True)))
        if ref is not None:
            steps.append(("reference read_stage + flat", lambda p: reader(p, ref, flat=True)))
        best = {name: (float("inf"), 0.0, None) for name, _ in steps}
        for _ in range(a.repeat):
            for name, fn in steps:
                # fresh processes would be fairer; here every run re-opens the layer from disk
                lyr = Sdf.Layer.Find(path)
                if lyr is not None:
                    lyr.Reload(force=True)
                c0 = time.process_time()
                r = fn(path)
                cpu = time.process_time() - c0
                t, n = (r, None) if isinstance(r, float) else r
                if t < best[name][0]:
                    best[name] = (t, cpu, n)
    print(f"stage: {a.small} small + {a.big} big meshes, {tris:,} triangles (built in {t_build:.1f} s), "
          f"best of {a.repeat}", file=sys.stderr)
    t_base = best[steps[0][0]][0]
    print(f"{'step':<32}{'seconds':>9}{'cpu':>8}{'M tris/s':>10}{'x baseline':>12}")
    for name, _ in steps:
        t, cpu, _n = best[name]
        print(f"{name:<32}{t:>9.3f}{cpu:>8.3f}{tris / t / 1e6:>10.2f}{t / t_base:>12.2f}")
    t_read = best[steps[2][0]][0]
    t_full = best[steps[3][0]][0]
    print(f"read_stage / baseline = {t_read / t_base:.2f} (target <= 3; flat arrays deferred); "
          f"read_stage + flat arrays / baseline = {t_full / t_base:.2f}; "
          f"read_stage + flat / floor = {t_full / best[steps[1][0]][0]:.2f}")
    print(f"read_stage + flat arrays, kernels on 1 thread / on {_threads()} = {best[steps[4][0]][0] / t_full:.2f}")
    if ref is not None:
        print(f"reference / (read_stage + flat) = {best[steps[5][0]][0] / t_full:.2f}x")
    print("read_stage computes every MeshData (triangles, normals, UVs, materials, corner ids), bounds, lights, "
          "schema prims and input_hash; the five flat arrays (tri_vertices (T,3,3) float64, tri_mesh, tri_local, "
          "tri_instance, tri_material) are computed on their first read (row 'read_stage + flat arrays').")
    ok = all(best[name][2] == tris for name, _ in steps[2:])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
