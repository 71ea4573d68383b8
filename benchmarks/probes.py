"""Probe benchmark: probes baked per second, point queries per second (numpy, GLSL), bytes per probe.

    python benchmarks/probes.py            # sample level, generated 6x6 level, dense GLG (~minutes)
    python benchmarks/probes.py --quick    # sample level + generated 3x3 level, no dense GLG

Generated levels: ``levelgen -r NxN -s 0 -d 0 --local-grids 0.5`` (lights static, props in
local grids, one global volume).

Levels are baked with ``bake_scene(read_stage(path), BakeSettings.from_preset('draft'))``;
figures come from its ProbeBake (``stats['probes']``: t_build = placement + tets +
visibility, t_light = direct + gather + coupling). The dense case re-runs `bake_probes`
on the generated level's bake context with its global volume's minSpacing lowered
(``--dense-min``, default 0.25) to reach hundreds of thousands of GLG probes.
Queries: ``sample_probes`` (numpy) and probes.glsl through moderngl (llvmpipe without a
GPU) on random points in the GLG bounds. Numpy: a first call on a tenth of the points
builds the locators (timed apart: ``first call s``), then every point is located from
scratch (k-d tree start, no cached tet). GLSL walks start at a neighbour of the answer
(a per-object cached tet). Bytes: the crate payload `author_probes` writes, per probe.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _bytes_per_probe(pb, folder):
    from pxr import Sdf

    from uberbake.usd_io.probes_io import author_probes

    layer = Sdf.Layer.CreateNew(os.path.join(folder, "bake.usda"))
    info = author_probes(layer, pb, folder=folder, stem="bake")
    n = pb.n_local_probes + pb.n_global_probes
    size = os.path.getsize(os.path.join(folder, os.path.basename(info["file"]))) if info else 0
    return size, size / max(n, 1)


def _numpy_queries(pb, lo, hi, n, rng):
    from uberbake.probes.query import sample_probes

    def batch(m):
        p = rng.uniform(lo, hi, (m, 3))
        nrm = rng.normal(size=(m, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        for g, _ in pb.global_:
            g.locator.last = None            # no cached walk starts: each point from scratch
        t = time.perf_counter()
        E, _ = sample_probes(pb, p, nrm, on_surface=False)
        dt = time.perf_counter() - t
        assert np.all(np.isfinite(E))
        return dt

    # the first call builds the locators (inverse matrices, centroid k-d trees): timed apart
    cold = batch(max(1, n // 10))
    return n / batch(n), cold


def _glsl_queries(ctx, grid, sh, lo, hi, n, rng):
    from uberbake.probes import query as Q
    from uberbake.runtime import glsl

    p = rng.uniform(lo, hi, (n, 3)).astype(np.float32).astype(np.float64)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tet, _ = grid.locator.locate(p, None, clamp=True)
    start = np.maximum(grid.neighbors[tet, 0], 0)
    rec = np.ascontiguousarray(np.c_[p, start, nrm, np.zeros(n)], np.float32)
    cs = glsl.compute_shader(ctx, "probes_test.comp.glsl", {"UBER_TEST_GLG": None})
    meta, tets, probes = Q.pack_global_grid(grid, sh)
    objs = [ctx.buffer(rec.tobytes()), ctx.buffer(reserve=n * 32)]
    objs += [ctx.buffer(np.ascontiguousarray(b).tobytes()) for b in (meta, tets, probes)]
    for i, o in enumerate(objs):
        o.bind_to_storage_buffer(i)
    cs["n_records"] = n
    best = np.inf
    for _ in range(2):                            # first run warms the JIT
        t = time.perf_counter()
        cs.run(group_x=(n + 63) // 64)
        ctx.finish()
        best = min(best, time.perf_counter() - t)
    out = np.frombuffer(objs[1].read(), np.float32).reshape(n, 8)
    assert np.all(np.isfinite(out[:, :3]))
    for o in objs + [cs]:
        o.release()
    return n / best, float(out[:, 5].mean())


def _row(name, pb, t_build, t_light, folder, ctx, n_query, rng):
    n_glg, n_llg = pb.n_global_probes, pb.n_local_probes
    n = n_glg + n_llg
    size, bpp = _bytes_per_probe(pb, folder)
    row = dict(level=name, llg=n_llg, glg=n_glg, tets=int(sum(g.tets.shape[0] for g, _ in pb.global_)),
               build_s=t_build, light_s=t_light, per_s=n / max(t_build + t_light, 1e-9),
               lit_per_s=n / max(t_light, 1e-9), bytes=size, bytes_per_probe=bpp)
    if pb.global_info:
        gi = pb.global_info[0]
        row["np_qps"], row["np_first_s"] = _numpy_queries(pb, gi.bounds_min, gi.bounds_max, n_query, rng)
        if ctx is not None:
            g, sh = pb.global_[0]
            row["glsl_qps"], row["glsl_steps"] = _glsl_queries(ctx, g, sh, gi.bounds_min, gi.bounds_max,
                                                               n_query, rng)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sample level + 3x3 generated level only")
    ap.add_argument("--dense-min", type=float, default=0.25, help="minSpacing of the dense GLG case")
    ap.add_argument("--queries", type=int, default=100_000)
    ap.add_argument("--llg-spacing", type=float, default=0.5, help="levelgen --local-grids spacing (m); 0 = props lightmapped, no LLG")
    args = ap.parse_args(argv)

    from uberbake.bake.pipeline import bake_scene
    from uberbake.bake.probes_bake import bake_probes
    from uberbake.settings import BakeSettings
    from uberbake.usd_io.read import read_stage

    ctx = None
    try:
        from uberbake.runtime.glsl import create_context
        ctx = create_context()
    except Exception as e:                                   # no GL 4.3: numpy figures only
        print(f"# no GLSL context: {e}", file=sys.stderr)
    settings = BakeSettings.from_preset("draft")
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        gen = os.path.join(tmp, "gen.usda")
        size = "3x3" if args.quick else "6x6"
        # every light static (-s 0): this benchmark times the probes, not the light sets;
        # props in local grids (--local-grids) so the generated level has LLG probes too
        lg = ["--local-grids", str(args.llg_spacing)] if args.llg_spacing > 0 else []
        # no doors (-d 0): a 6x6 level has 60, each a door bake of its own (not what this measures)
        subprocess.run([sys.executable, "-m", "uberbake.levelgen", gen, "-r", size, "-s", "0", "-d", "0", *lg],
                       check=True, stdout=subprocess.DEVNULL)
        levels = [("sample level.usda", os.path.join(ROOT, "stages", "level", "level.usda")),
                  (f"generated {size}", gen)]
        for name, path in levels:
            scene = read_stage(path)
            res = bake_scene(scene, settings)
            pb, st = res["probes"], res["stats"]["probes"]
            d = tempfile.mkdtemp(dir=tmp)
            rows.append(_row(name, pb, st["t_build"], st["t_light"], d, ctx, args.queries, rng))
            print(rows[-1], file=sys.stderr, flush=True)
        if not args.quick:
            c = res["context"]
            vols = tuple(dataclasses.replace(v, min_spacing=args.dense_min) if v.kind == "global" else v
                         for v in scene.probe_volumes)
            dense = dataclasses.replace(scene, probe_volumes=vols)
            baked = [i for i in c.base_lights if scene.lights[i].kind != "dome" and scene.lights[i].direct == "baked"]
            pb = bake_probes(dense, settings, tracer=c.tracer, atlas=c.atlas, texels=c.texels,
                             texel_L_out=c.base_L_out, lights_base=baked, sky=c.sky,
                             rng=np.random.default_rng(1), shadow_tracers=c.shadow_tracers)
            st = pb.stats
            d = tempfile.mkdtemp(dir=tmp)
            rows.append(_row(f"generated {size}, GLG minSpacing {args.dense_min:g}", pb, st["t_build"],
                             st["t_light"], d, ctx, args.queries, rng))

    print(f"# draft preset ({settings.gather_samples} gather rays/probe), {os.cpu_count()} CPUs, "
          f"{args.queries:,} queries")
    print("| level | LLG probes | GLG probes | tets | build s | light s | probes/s (build+light) | "
          "probes/s (light) | numpy queries/s (first call s) | GLSL queries/s | bytes | bytes/probe |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        gl = f"{r['glsl_qps']:,.0f} ({r['glsl_steps']:.1f} steps)" if "glsl_qps" in r else "-"
        npq = f"{r['np_qps']:,.0f} ({r['np_first_s']:.1f})" if "np_qps" in r else "-"
        print(f"| {r['level']} | {r['llg']:,} | {r['glg']:,} | {r['tets']:,} | {r['build_s']:.1f} | "
              f"{r['light_s']:.1f} | {r['per_s']:,.0f} | {r['lit_per_s']:,.0f} | {npq} | {gl} | "
              f"{r['bytes']:,} | {r['bytes_per_probe']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
