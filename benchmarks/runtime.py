"""Run-time combiner benchmark: partial updates against a full recombination and a static copy.

Builds a synthetic level of N receivers x C = 12 channels (L1 SH RGB) with S light sets:
``S - 4`` overlapping "background" sets (runs of receivers, like rooms and corridors) over
most of the level, and 4 "isolated" sets whose exclusive regions have known sizes (each is one
combination), then times on the GL device (median of R runs, each ended with glFinish):

* static: the copy pass that only reads the base and writes the output (every receiver);
* full: a recombination of every combination;
* one background set changed (the combinations containing it);
* each isolated set changed: cost against the receivers written.

On llvmpipe (CPU) only ratios mean something. Usage:
    python benchmarks/runtime.py [--receivers N] [--sets S] [--repeat R] [--seed K]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def level(n: int, n_sets: int, rng: np.random.Generator, isolated: list[int]):
    """(set receiver lists, n_isolated) of a synthetic level; isolated sets come first."""
    recs, start = [], 0
    for size in isolated:
        recs.append(np.arange(start, start + size))
        start += size
    span = n - start
    for _ in range(n_sets - len(isolated)):
        length = int(rng.integers(span // 400, span // 40))
        a = int(rng.integers(start, n - length))
        run = np.arange(a, a + length)
        scatter = rng.integers(start, n, size=length // 20)
        recs.append(np.unique(np.concatenate([run, scatter])))
    return recs


def timed(fn, repeat: int, finish) -> float:
    """Median seconds of ``fn(); finish()`` over ``repeat`` runs (one warm-up)."""
    fn()
    finish()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        finish()
        out.append(time.perf_counter() - t0)
    return float(np.median(out))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--receivers", type=int, default=1_000_000, help="receivers in the level (1000000)")
    ap.add_argument("--sets", type=int, default=132, help="light sets (132)")
    ap.add_argument("--repeat", type=int, default=15, help="timed runs per case, median reported (15)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (0)")
    args = ap.parse_args(argv)

    from uberbake.bake.combinations import cluster_receivers, masks_from_receivers, pack_values
    from uberbake.runtime import Combiner, create_context

    rng = np.random.default_rng(args.seed)
    n, n_ch = args.receivers, 12
    isolated = [s for s in (1_000, 10_000, 50_000, 200_000) if s * 4 < n]
    recs = level(n, args.sets, rng, isolated)
    t0 = time.perf_counter()
    combos = cluster_receivers(masks_from_receivers(recs, n))
    vals = [rng.uniform(0, 1, (len(r), n_ch)).astype(np.float32) for r in recs]
    packed = pack_values(combos, vals, recs)
    t_cluster = time.perf_counter() - t0
    del vals
    base = rng.uniform(0, 1, (n, n_ch)).astype(np.float32)
    ctx = create_context()
    t0 = time.perf_counter()
    cb = Combiner(base, combos, packed, args.sets, np.tile([0, 1, 2], 4), ctx=ctx)
    t_upload = time.perf_counter() - t0
    for j in range(args.sets):
        cb.set_weight(j, 1.0)
    cb.update()
    finish = ctx.finish

    print(f"# device: {ctx.info['GL_RENDERER']}; {n} receivers x {n_ch} float channels, {args.sets} sets, "
          f"{combos.n_combinations} combinations, {combos.receivers.size} affected receivers, "
          f"set data {packed.nbytes / 2**20:.1f} MiB in {cb.plan.n_value_pages} value page(s), "
          f"{cb.plan.n_tiles} tiles", file=sys.stderr)
    print(f"# clustering + packing {t_cluster:.2f} s, upload {t_upload:.2f} s", file=sys.stderr)

    toggle = {"v": 0}

    def change(j):
        def fn():
            toggle["v"] ^= 1
            cb.set_weight(j, 0.5 + 0.25 * toggle["v"])
            return cb.update()
        return fn

    def full():
        cb.invalidate()
        cb.update()

    t_static = timed(cb.static_pass, args.repeat, finish)
    t_full = timed(full, args.repeat, finish)
    rows = [("static copy (base only)", n, t_static), ("full recombination", combos.receivers.size, t_full)]
    sizes = np.array([len(r) for r in recs[len(isolated):]])
    bg = len(isolated) + int(np.argsort(sizes)[sizes.size // 2])  # a median-size background set
    for label, j in [(f"one background set changed (set {bg})", bg)] + \
            [(f"isolated set of {s} receivers changed", k) for k, s in enumerate(isolated)]:
        rep = change(j)()
        finish()
        rows.append((label, rep.receivers_written, timed(change(j), args.repeat, finish)))
    rep = cb.update()
    rows.append(("no change (empty update)", rep.receivers_written, timed(cb.update, args.repeat, finish)))

    print(f"{'case':44s} {'receivers written':>18s} {'median ms':>10s} {'/ static':>9s} {'ns / receiver':>14s}")
    for label, written, t in rows:
        per = f"{t / written * 1e9:14.2f}" if written else f"{'-':>14s}"
        print(f"{label:44s} {written:18d} {t * 1e3:10.3f} {t / t_static:9.3f} {per}")
    cb.release()
    ctx.release()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
