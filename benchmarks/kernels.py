"""Ray-kernel A/B: the bake's two ray kernels against raw Embree on the same rays, per ray.

    python benchmarks/kernels.py STAGE [STAGE ...] [--quality draft] [--threads 1] [--repeat 5]

For each stage a draft bake runs once with every ``transport.build_transport`` and
``direct.direct_light`` call captured (arguments and random state); then each captured
call is replayed ``--repeat`` times (best kept) with its Embree queries recorded, and
those queries are replayed alone, timed the same way, as the raw figure. Times are
process CPU seconds (``time.process_time``: less sensitive to other jobs on a shared box
than wall time; with ``--threads`` > 1 they add up the threads; ``--wall`` times wall seconds
instead, which is what shows how well a kernel spreads over the threads). Prints ns per ray for the
kernel and for raw embreex (``EmbreeScene.run`` on an embreex twin of each tracer: issue #3's
baseline) and their ratio (raw / kernel; the target is 0.8), and the same for the compiled
Embree path alone (``uberbake.embree``, what the kernels themselves call).
The first replay of each kernel loads (or compiles) it and is not timed.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _capture(stage, quality):
    from uberbake.bake import direct, pipeline, transport

    calls = {"gather": [], "shadow": []}
    real = {"gather": transport.build_transport, "shadow": direct.direct_light}
    depth = [0]

    def wrap(key):
        def fn(*a, **k):
            if depth[0] == 0:
                calls[key].append((a, {**k, "rng": copy.deepcopy(k["rng"])}))
            depth[0] += 1
            try:
                return real[key](*a, **k)
            finally:
                depth[0] -= 1
        return fn

    import uberbake.raytrace as rt

    init = rt.RayTracer.__init__

    def keep_args(self, *a, **k):           # what an embreex twin of this tracer needs
        init(self, *a, **k)
        self._bench_args = (a, k)

    transport.build_transport, direct.direct_light = wrap("gather"), wrap("shadow")
    rt.RayTracer.__init__ = keep_args
    try:
        pipeline.bake_stage(stage, os.path.join(tempfile.mkdtemp(prefix="ubkern_"), "b.usda"), quality=quality)
    finally:
        transport.build_transport, direct.direct_light = real["gather"], real["shadow"]
        rt.RayTracer.__init__ = init
    return calls, real


def _measure(calls, fn, threads, repeat, clock=time.process_time):
    import uberbake.raytrace as rt

    Base = rt.RayTracer
    log = []
    twins = {}

    def twin(tr):
        """An embreex twin of tracer ``tr`` (the raw embreex baseline), built once."""
        if tr.backend == "embreex":
            return tr
        if id(tr) not in twins:
            a, k = tr._bench_args                    # recorded by _capture
            tw = Base(*a, **{**k, "backend": "embreex"})
            tw._commit()
            twins[id(tr)] = (tr, tw)
        return twins[id(tr)][1]

    def record(name):
        orig = getattr(Base, name)

        def q(self, o, d, tfar=None):
            log.append((self, name, np.array(o, np.float32), np.array(d, np.float32),
                        None if tfar is None else np.array(np.broadcast_to(np.asarray(tfar, np.float32), (len(o),)))))
            return orig(self, o, d, tfar)
        return orig, q

    def rays(self, make, query="intersect"):  # the fused kernels' rays, regenerated
        o, d, tfar = make()
        log.append((self, query, o, d, tfar))

    def run():
        rngs = [copy.deepcopy(k["rng"]) for _, k in calls]      # (copied before the clock starts)
        t = clock()
        for (a, k), rng in zip(calls, rngs):
            fn(*a, **{**k, "rng": rng, "threads": threads})
        return clock() - t

    run()                                            # loads / compiles the kernels
    saved = [record("intersect"), record("occluded")]
    Base.intersect, Base.occluded = saved[0][1], saved[1][1]
    Base.record_rays = rays
    try:
        run()
    finally:
        Base.intersect, Base.occluded = saved[0][0], saved[1][0]
        del Base.record_rays
    n = sum(len(x[2]) for x in log)
    bake = min(run() for _ in range(repeat))
    raw = {}
    for key, pick in (("embreex", twin), ("embree", lambda tr: tr)):
        jobs = [(pick(tr), name, o, d, far) for tr, name, o, d, far in log]
        best = []
        for _ in range(repeat):
            t = clock()
            for _ in rt.ordered_map(lambda j: getattr(Base, j[1])(j[0], j[2], j[3], j[4]), jobs, threads):
                pass
            best.append(clock() - t)
        raw[key] = min(best)
    return n, bake, raw


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stages", nargs="+")
    ap.add_argument("--quality", default="draft")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--wall", action="store_true", help="time wall seconds, not process CPU time")
    a = ap.parse_args(argv)
    clock = time.perf_counter if a.wall else time.process_time
    print("| stage | kernel | rays | kernel ns/ray | raw embreex ns/ray | ratio | raw Embree (compiled) ns/ray "
          "| ratio to it |\n|---|---|---|---|---|---|---|---|")
    for stage in a.stages:
        calls, real = _capture(stage, a.quality)
        for key in ("gather", "shadow"):
            if not calls[key]:
                continue
            n, bake, raw = _measure(calls[key], real[key], a.threads, a.repeat, clock)
            print(f"| {os.path.basename(stage)} | {key} | {n:,} | {bake / n * 1e9:.0f} | {raw['embreex'] / n * 1e9:.0f} "
                  f"| **{raw['embreex'] / bake:.2f}** | {raw['embree'] / n * 1e9:.0f} | {raw['embree'] / bake:.2f} |",
                  flush=True)
    what = "wall time" if a.wall else "process CPU time"
    print(f"\n{a.quality}, {a.threads} thread(s), best of {a.repeat}, {what}; {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
