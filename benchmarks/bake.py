"""Lightmap bake benchmark: stage times, ray throughput against raw Embree, memory per texel.

For each stage (the sample stages, plus one generated level of ~100k+ texels at draft)
a fresh subprocess runs ``bake_stage`` and reports:

* texels, rays traced (gather + shadow; the rasteriser's placement rays are listed apart);
* the bake's own ray throughput against raw Embree on the same scene and the same rays:
  every ``RayTracer.intersect`` / ``occluded`` call of the bake is **replayed** through
  the same tracer with the same float32 rays (its BVH already built, so the raw figure is
  if anything flattering to Embree). The fused gather and shadow chunks hand over how to
  make their rays again (``record_rays``); other calls inside the ray kernels are recorded
  to a spill file; both are replayed after the kernel returns, on the same number of
  threads as the kernels (``raytrace.ordered_map``; an inline replay would overlap their
  work); calls
  outside them are only counted (they are not in the ratio; replaying them doubled the
  run of a level with doors).
  Definitions:

    bake ray time = wall time of the ray kernels ``transport.build_transport`` (gather
                    sampling, trace, hit -> texel mapping, emission/sky terms, operator
                    assembly) and ``direct.direct_light`` (light sampling, shadow rays,
                    accumulation), on ``raytrace.ray_threads()`` threads, less the
                    benchmark's own spill writes (their time / threads: they hold one
                    lock, so at least that much wall time went to them); the compiled
                    kernels are loaded first by untimed draft bakes of four sample
                    stages (a one-time cost per process, like the BVH build; its time
                    is in the JSON as ``warmup_s``);
    raw time      = wall time of the replayed intersect/occluded calls of those kernels,
                    on the same ``ray_threads()`` threads;
    ratio         = raw time / bake ray time = bake rays/s / raw rays/s (target >= 0.8).
  ``UBERBAKE_THREADS=1`` gives the single-thread ratio.
  A stage whose first bake takes under 10 s is baked again until about 8 s are spent (3 to 25
  bakes) in its subprocess (``--runs N`` sets it): each kernel's bake time and its replay
  time are the least
  over the runs, each side on its own, and the stage times those of the fastest run. (One
  run of a kernel of a few ms swung 0.7-1.3 against its replay from run to run.) A stage
  whose bake takes under 10 s is also measured in 3 subprocesses (``--processes P``): the
  ratio still moved by more from one process to the next (furnace 0.46-1.27 with the best of
  5 in each), so the row shown is the median process's and the column "ratio, each process"
  lists all of them.

  Bounces, encode, write, rasterise are not ray stages. Embree builds a BVH on its
  first query; the benchmark's tracer warms it in its constructor (counted under
  ``other`` with the gaps between stages), so neither side pays for it;
* time per bake stage from the ``progress(stage, done, total)`` callbacks (first call
  to last call of each stage; ``other`` = total minus the stages);
* peak memory per texel: the peak resident memory during the bake (``/proc/self/statm``
  sampled every 5 ms) minus the resident memory just before it (after imports and the
  warm-up), over the texel count. ``--tracemalloc`` adds
  a second subprocess per stage that reports tracemalloc's peak (numpy buffers are
  traced), without timings.

Usage:
  python benchmarks/bake.py [--quick] [--quality draft] [--level-rooms 6x6] [--write-docs]
                            [--tracemalloc] [--runs N] [--processes P] [--stages a.usda b.usda ...]
``--quick``: the four sample stages only (a few seconds). ``--write-docs`` writes the
table into docs/bake-benchmark.md between the BENCHMARK markers.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SAMPLE_STAGES = ["stages/cornell_box.usda", "stages/two_rooms.usda", "stages/level/level.usda",
                 "stages/furnace.usda"]
STAGE_ORDER = ["read", "unwrap", "rasterise", "transport", "direct", "bounces", "probes", "light sets",
               "doors", "encode", "write"]
RAY_STAGES = ("transport", "direct", "light sets")
DOC = os.path.join(ROOT, "docs", "bake-benchmark.md")
BEGIN, END = "<!-- BENCHMARK:BEGIN -->", "<!-- BENCHMARK:END -->"


def _rss_bytes() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


class _PeakRSS:
    """Peak resident memory while the block runs: /proc/self/statm sampled every 5 ms on a
    thread (``ru_maxrss`` is a process-lifetime maximum, which the warm-up bakes already set).
    Falls back to ``ru_maxrss`` where /proc is missing."""

    def __init__(self):
        import threading
        self.peak = 0
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
        self._thread = threading.Thread(target=self._run, daemon=True)

    def now(self) -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self._page
        except OSError:
            return _rss_bytes()

    def _run(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self.now())

    def __enter__(self):
        self.peak = self.now()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.now())


# -- child: one bake ------------------------------------------------------------------------
def runs_for(first_s: float, runs: int | None) -> int:
    """How many times a stage is baked: ``runs`` if given, else for a bake under 10 s enough
    to fill about 8 s (3 to 25 bakes), 1 above. A kernel of a few ms swung 0.7-1.3 against its
    replay from one run to the next: on these VMs the speed of the second vCPU changes from
    one half second to the next by up to 40% (docs/bake-benchmark.md, "Thirteenth session"),
    so a kernel and its replay need more than a handful of tries each to both meet a fast
    moment (two_rooms' gather: 26.8-34.4 ms as the least of 3 bakes, 25.5 ms of 80)."""
    if runs is not None:
        return max(1, runs)
    if first_s < 10.0:
        return int(min(25, max(3, math.ceil(8.0 / max(first_s, 1e-3)))))
    return 1


def run_one(stage_path: str, quality: str, use_tracemalloc: bool, runs: int | None = None) -> dict:
    import numpy as np  # noqa: F401  (imports before the memory baseline)

    import uberbake.raytrace as rt
    from uberbake.bake import direct, pipeline, transport, texels, unwrap  # noqa: F401
    from uberbake.usd_io import read, write  # noqa: F401

    # The compiled kernels load from numba's on-disk cache on their first call in a
    # process (and are compiled on the first run on a machine, seconds each): a one-time
    # cost like Embree's BVH build, paid here by untimed draft bakes of the sample stages
    # whose lights cover every kind (rect; dome, distant, sphere; disk, cylinder) and, with the
    # furnace, emissive surfaces, before the measured bake. (Without the furnace its own bake
    # loaded the emission kernel inside the timed gather: 0.18 s against 5 ms.)
    t_w = time.perf_counter()
    warm = tempfile.mkdtemp(prefix="ubbench_warm_")
    for i, name in enumerate(("cornell_box.usda", "two_rooms.usda", os.path.join("level", "level.usda"),
                              "furnace.usda")):
        pipeline.bake_stage(os.path.join(ROOT, "stages", name), os.path.join(warm, f"warm{i}.usda"),
                            quality="draft")
    warmup_s = time.perf_counter() - t_w

    # Time between two progress events is charged to one stage: the later event's stage
    # when it reports work done (done > 0), else the earlier event's stage while that one is
    # still open (so a stage nested in another, e.g. probes inside bounces, is split out),
    # else "other". Rays traced (and their replay time) in the interval go to the same stage.
    state = {"prev": None, "t": 0.0, "rays": 0, "raw": 0.0}
    rays: dict = {}
    raw: dict = {}
    wall: dict = {}

    def charge(stage, now):
        wall[stage] = wall.get(stage, 0.0) + now - state["t"]
        rays[stage] = rays.get(stage, 0) + state["rays"]
        raw[stage] = raw.get(stage, 0.0) + state["raw"]
        state.update(t=now, rays=0, raw=0.0)

    import threading

    # The raw baseline. A query made inside a ray kernel is recorded (its float32 rays, the
    # exact values Embree gets, appended to a spill file: page cache, not RSS) and replayed
    # once the kernel has returned, timed, outside the kernel's wall time. The kernels trace
    # on several threads, so a replay inside them would overlap the bake's own work and
    # could not be subtracted. Queries outside the kernels (placement rays, probes, doors...)
    # are counted only.
    spill = tempfile.TemporaryFile(prefix="ubbench_rays_")
    spill_lock = threading.Lock()
    records: list = []                     # (tracer, query, n, has_tfar)

    Base = rt.RayTracer

    twin_rss = [0]

    class ReplayTracer(Base):
        """A RayTracer whose queries inside the ray kernels are replayed once more, timed, as the
        raw baseline (queries outside them are counted). The raw baseline is embreex's own
        ``EmbreeScene.run`` (issue #3's "raw embreex"): when the bake's tracer uses the compiled
        Embree path, an embreex twin of the same scene is built here for the replay, and the
        queries are also replayed through the compiled path alone ("raw Embree")."""

        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.twin = self
            if self.backend != "embreex":
                r0 = rss.now()
                self.twin = Base(*a, **{**k, "backend": "embreex"})
                self.twin._commit()
                twin_rss[0] += max(rss.now() - r0, 0)       # the twin's BVH is not the bake's memory
            if self.n_triangles:          # embreex builds its BVH lazily: build it here
                o = np.zeros((1, 3), np.float32)
                d = np.array([[0.0, 0.0, 1.0]], np.float32)
                for t_ in {id(self): self, id(self.twin): self.twin}.values():
                    Base.intersect(t_, o, d)
                    Base.occluded(t_, o, d)
                    t_.rays_traced = 0

        def _spill(self, name, o, d, tfar, n):
            ts = time.perf_counter()
            arrs = [np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)]
            if tfar is not None:
                arrs.append(np.ascontiguousarray(np.broadcast_to(np.asarray(tfar, np.float32), (n,))))
            with spill_lock:
                for a_ in arrs:
                    a_.tofile(spill)
                records.append((self, name, n, tfar is not None, kern["name"]))
                kern["spill"] += time.perf_counter() - ts

        def _query(self, name, o, d, tfar):
            fn = getattr(Base, name)
            out = fn(self, o, d, tfar)
            n = int(len(o))
            if n == 0:
                return out
            if kern["depth"]:
                self._spill(name, o, d, tfar, n)
                return out
            state["rays"] += n          # counted, not replayed: outside the ratio
            return out

        def record_rays(self, make, query="intersect"):
            """The gather and shadow kernels trace inside their own compiled passes
            (``gather_kernels.gather_trace``, ``direct_kernels.occlude_accumulate``) and hand
            over, per chunk, how to make its rays again: kept (no per-ray cost to the bake) and replayed,
            the rays regenerated untimed, as the ``query`` ("intersect" / "occluded") they were."""
            if kern["depth"]:
                with spill_lock:
                    records.append((self, query, make, None, kern["name"]))
            else:
                state["rays"] += len(make()[0])

        def intersect(self, o, d, tfar=None):
            return self._query("intersect", o, d, tfar)

        def occluded(self, o, d, tfar=None):
            return self._query("occluded", o, d, tfar)

    def replay_recorded():
        """Replay (timed) the queries the kernel just made, then empty the spill file.

        The replay runs on as many threads as the kernels (``raytrace.ordered_map`` over the
        recorded calls, the same chunking as recorded), so bake and raw use the same cores."""
        spill.flush()
        spill.seek(0)
        jobs = []
        for tr, name, n, has_tfar, key in records:
            if callable(n):               # a fused chunk: regenerate its rays (untimed)
                o, d, far = n()
            else:
                o = np.fromfile(spill, np.float32, 3 * n).reshape(n, 3)
                d = np.fromfile(spill, np.float32, 3 * n).reshape(n, 3)
                far = np.fromfile(spill, np.float32, n) if has_tfar else None
            jobs.append((tr, getattr(Base, name), o, d, far, key))
        if jobs:
            def replay(twin):
                t = time.perf_counter()
                for _ in rt.ordered_map(lambda j: j[1](j[0].twin if twin else j[0], j[2], j[3], j[4]), jobs):
                    pass
                return time.perf_counter() - t
            dt = replay(True)                              # raw embreex
            dd = replay(False) if jobs[0][0].twin is not jobs[0][0] else dt   # raw compiled Embree
            for tr, _, o, _, _, key in jobs:
                tr._count(-2 * len(o) if tr.twin is not tr else -len(o))
                if tr.twin is not tr:
                    tr.twin._count(-len(o))
                state["rays"] += len(o)
                kern["rays"][key] = kern["rays"].get(key, 0) + len(o)
            state["raw"] += dt + (dd if jobs[0][0].twin is not jobs[0][0] else 0.0)
            kern["raw"][jobs[0][5]] = kern["raw"].get(jobs[0][5], 0.0) + dt
            kern["raw_direct"][jobs[0][5]] = kern["raw_direct"].get(jobs[0][5], 0.0) + dd
        records.clear()
        spill.seek(0)
        spill.truncate()

    rt.RayTracer = ReplayTracer

    # The ray kernels, timed wherever they run (transport, direct, light sets, probes):
    # the pipeline imports them at call time, so patching the module attributes is enough.
    kern = {"depth": 0, "name": None, "rays": {}, "raw": {}, "raw_direct": {}, "wall": {}, "spill": 0.0,
            "spilled": {}}

    def timed(mod, fname, key):
        fn = getattr(mod, fname)

        def wrapper(*a, **k):
            if kern["depth"]:
                return fn(*a, **k)
            kern["depth"], kern["name"], kern["spill"] = 1, key, 0.0
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                # the benchmark's own spill writes are not the bake's work: they are taken out
                # of the kernel's wall time, divided by the threads (they run under one lock, so
                # the kernel lost at least that much wall time to them; never more is removed)
                spill = kern["spill"] / max(rt.ray_threads(), 1)
                kern["wall"][key] = kern["wall"].get(key, 0.0) + time.perf_counter() - t - spill
                kern["spilled"][key] = kern["spilled"].get(key, 0.0) + spill
                kern["depth"] = 0
                replay_recorded()
        setattr(mod, fname, wrapper)

    timed(transport, "build_transport", "gather")
    timed(direct, "direct_light", "shadow")

    def progress(stage, done, total):
        now = time.perf_counter()
        prev = state["prev"]
        if done > 0:
            charge(stage, now)
        elif prev is not None and prev[1] < prev[2]:
            charge(prev[0], now)
        else:
            charge("other", now)
        state["prev"] = (stage, done, total)

    out = os.path.join(tempfile.mkdtemp(prefix="ubbench_"), "bake.usda")
    if use_tracemalloc:
        import tracemalloc
        tracemalloc.start()
    import gc
    gc.collect()
    rss = _PeakRSS()
    base_rss = rss.now()
    t0 = state["t"] = time.perf_counter()
    with rss:
        rep = pipeline.bake_stage(stage_path, out, quality=quality, progress=progress)
    charge("other", time.perf_counter())
    total = time.perf_counter() - t0
    peak_rss = rss.peak
    # Short bakes are measured again (see runs_for): each kernel's bake time and raw replay
    # time are the least over the runs, each on its own (the rays are the same every run: the
    # bake is deterministic), and the stage times are those of the fastest run. Memory is the
    # first run's: later runs reuse heap pages the first one touched.
    n_runs = 1 if use_tracemalloc else runs_for(total, runs)
    first = dict(rays=dict(rays), raw=dict(raw), wall=dict(wall), kern_wall=dict(kern["wall"]),
                 kern_raw=dict(kern["raw"]), kern_raw_direct=dict(kern["raw_direct"]))
    first_rays, first_spilled = dict(kern["rays"]), dict(kern["spilled"])
    best_k = {k: first[k] for k in ("kern_wall", "kern_raw", "kern_raw_direct")}
    best_run = (total, first["rays"], first["raw"], first["wall"])
    for _ in range(n_runs - 1):
        for d_ in (rays, raw, wall, kern["wall"], kern["raw"], kern["raw_direct"], kern["rays"], kern["spilled"]):
            d_.clear()
        state.update(prev=None, rays=0, raw=0.0)
        gc.collect()
        t1 = state["t"] = time.perf_counter()
        pipeline.bake_stage(stage_path, out, quality=quality, progress=progress)
        charge("other", time.perf_counter())
        t_run = time.perf_counter() - t1
        for key, cur in (("kern_wall", kern["wall"]), ("kern_raw", kern["raw"]),
                         ("kern_raw_direct", kern["raw_direct"])):
            best_k[key] = {k: min(v, cur.get(k, v)) for k, v in best_k[key].items()}
        if t_run < best_run[0]:
            best_run = (t_run, dict(rays), dict(raw), dict(wall))
    total = best_run[0]
    rays.clear(), rays.update(best_run[1]), raw.clear(), raw.update(best_run[2])
    wall.clear(), wall.update(best_run[3])
    kern["wall"], kern["raw"], kern["raw_direct"] = best_k["kern_wall"], best_k["kern_raw"], best_k["kern_raw_direct"]
    kern["rays"], kern["spilled"] = first_rays, first_spilled
    res = dict(stage=stage_path, texels=int(rep.n_texels), report_rays=int(rep.rays_traced), total_s=total,
               rays=rays, raw_s=raw, transport_bytes=int(rep.stats.get("transport_bytes", 0)),
               base_rss=base_rss, peak_rss=peak_rss,
               settings={k: rep.settings[k] for k in ("gather_samples", "light_samples", "max_bounces",
                                                      "texels_per_metre")})
    if use_tracemalloc:
        import tracemalloc
        res["tracemalloc_peak"] = int(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    res["kernel"] = {k: dict(rays=kern["rays"].get(k, 0), raw_s=kern["raw"].get(k, 0.0),
                             raw_direct_s=kern["raw_direct"].get(k, 0.0),
                             bake_s=kern["wall"][k], spill_s=kern["spilled"].get(k, 0.0)) for k in kern["wall"]}
    res["backend"] = rt.RayTracer(np.zeros((1, 3, 3))).backend
    res["twin_rss"] = twin_rss[0]
    res["threads"] = rt.ray_threads()
    res["warmup_s"] = warmup_s
    res["runs"] = n_runs
    res["stage_s"] = {k: v - raw.get(k, 0.0) for k, v in wall.items() if k != "other"}
    res["other_s"] = wall.get("other", 0.0) - raw.get("other", 0.0)
    return res


def _child(stage_path: str, quality: str, use_tracemalloc: bool, runs: int | None = None) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", stage_path, "--quality", quality]
    if runs is not None:
        cmd += ["--runs", str(runs)]
    if use_tracemalloc:
        cmd.append("--tracemalloc")
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"bake of {stage_path} failed:\n{p.stderr[-4000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# -- table ---------------------------------------------------------------------------------------
def _summary(r: dict) -> dict:
    kn = r["kernel"]
    z = dict(rays=0, raw_s=0.0, raw_direct_s=0.0, bake_s=0.0)
    g, sh = kn.get("gather", z), kn.get("shadow", z)
    rays_bake = g["rays"] + sh["rays"]
    t_bake = g["bake_s"] + sh["bake_s"]
    t_raw = g["raw_s"] + sh["raw_s"]
    t_dir = g.get("raw_direct_s", g["raw_s"]) + sh.get("raw_direct_s", sh["raw_s"])
    out = dict(rays=rays_bake, gather=g["rays"], shadow=sh["rays"],
               other_rays=sum(r["rays"].values()) - rays_bake,
               bake_mrays=rays_bake / t_bake / 1e6 if t_bake > 0 else 0.0,
               raw_mrays=rays_bake / t_raw / 1e6 if t_raw > 0 else 0.0,
               ratio=t_raw / t_bake if t_bake > 0 else 0.0,
               ratio_gather=g["raw_s"] / g["bake_s"] if g["bake_s"] > 0 else 0.0,
               ratio_shadow=sh["raw_s"] / sh["bake_s"] if sh["bake_s"] > 0 else 0.0,
               direct_mrays=rays_bake / t_dir / 1e6 if t_dir > 0 else 0.0,
               ratio_direct=t_dir / t_bake if t_bake > 0 else 0.0)
    out["mem_per_texel"] = (r["peak_rss"] - r.get("twin_rss", 0) - r["base_rss"]) / max(r["texels"], 1)
    out["op_per_texel"] = r["transport_bytes"] / max(r["texels"], 1)
    return out


def table(results: list) -> str:
    lines = ["| stage | texels | rays gather + shadow (+ not in kernels) | bake Mray/s | raw embreex Mray/s "
             "| ratio (gather / shadow) | ratio, each process | raw Embree Mray/s | ratio to Embree "
             "| " + " | ".join(STAGE_ORDER) + " | other | total (s) | peak RSS B/texel (operator) |",
             "|" + "---|" * (13 + len(STAGE_ORDER))]
    for r in results:
        s = _summary(r)
        st = " | ".join(f"{r['stage_s'][k]:.3f}" if k in r["stage_s"] else "-" for k in STAGE_ORDER)
        mem = f"{s['mem_per_texel']:,.0f} ({s['op_per_texel']:,.0f})"
        if "tracemalloc_peak" in r:
            mem += f"; tracemalloc {r['tracemalloc_peak'] / max(r['texels'], 1):,.0f}"
        name = r.get("label") or os.path.basename(r["stage"])
        if r.get("runs", 1) > 1:
            name += f" (best of {r['runs']})"
        probe = f" (+{s['other_rays'] / 1e6:.2f}M)" if s["other_rays"] else ""
        lines.append(f"| {name} | {r['texels']:,} | {s['gather'] / 1e6:.2f}M + {s['shadow'] / 1e6:.2f}M"
                     f"{probe} "
                     f"| {s['bake_mrays']:.2f} | {s['raw_mrays']:.2f} "
                     f"| **{s['ratio']:.2f}** ({s['ratio_gather']:.2f} / {s['ratio_shadow']:.2f}) "
                     f"| {', '.join(f'{x:.2f}' for x in r.get('ratio_processes', [s['ratio']]))} "
                     f"| {s['direct_mrays']:.2f} | {s['ratio_direct']:.2f} "
                     f"| {st} | {r['other_s']:.3f} | {r['total_s']:.2f} | {mem} |")
    return "\n".join(lines)


def write_docs(text: str) -> None:
    body = open(DOC).read() if os.path.exists(DOC) else f"# Bake benchmark\n\n{BEGIN}\n{END}\n"
    if BEGIN not in body or END not in body:
        body += f"\n{BEGIN}\n{END}\n"
    a, rest = body.split(BEGIN, 1)
    _, b = rest.split(END, 1)
    open(DOC, "w").write(f"{a}{BEGIN}\n{text}\n{END}{b}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="sample stages only")
    ap.add_argument("--quality", default="draft")
    ap.add_argument("--level-rooms", default="6x6", help="generated level's room grid (default 6x6)")
    ap.add_argument("--stages", nargs="*", default=None, help="stages to bake (default: the sample stages)")
    ap.add_argument("--tracemalloc", action="store_true", help="also report tracemalloc's peak per texel")
    ap.add_argument("--write-docs", action="store_true", help="write the table into docs/bake-benchmark.md")
    ap.add_argument("--json", default=None, help="also dump the raw per-stage results to this file")
    ap.add_argument("--runs", type=int, default=None,
                    help="bakes per stage, best kept (default: 5 under 1 s, 3 under 10 s, else 1)")
    ap.add_argument("--processes", type=int, default=None,
                    help="subprocesses per stage, the median ratio's shown (default: 3 under 10 s, else 1)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(run_one(a.child, a.quality, a.tracemalloc, a.runs)))
        return 0

    stages = [(os.path.join(ROOT, s), None) for s in (a.stages or SAMPLE_STAGES)]
    tmp = None
    if not a.quick and a.stages is None:
        from uberbake.levelgen import generate_level
        tmp = tempfile.mkdtemp(prefix="ubbench_level_")
        nx, nz = (int(v) for v in a.level_rooms.lower().split("x"))
        path = os.path.join(tmp, f"level_{nx}x{nz}.usdc")
        generate_level(path, rooms=(nx, nz))
        stages.append((path, f"levelgen -r {nx}x{nz}"))
    results = []
    for path, label in stages:
        r = _child(path, a.quality, False, a.runs)
        n_proc = a.processes if a.processes is not None else (3 if r["total_s"] < 10.0 else 1)
        if n_proc > 1:
            # the ratio moves from one process to the next by more than within one: the row
            # shown is the process with the median ratio, the others are listed beside it
            runs = [r] + [_child(path, a.quality, False, a.runs) for _ in range(n_proc - 1)]
            runs.sort(key=lambda x: _summary(x)["ratio"])
            r = runs[len(runs) // 2]
            r["ratio_processes"] = [_summary(x)["ratio"] for x in runs]
        if a.tracemalloc:
            r["tracemalloc_peak"] = _child(path, a.quality, True)["tracemalloc_peak"]
        r["label"] = label
        results.append(r)
        print(f"  {label or os.path.basename(path)}: {r['total_s']:.1f} s", file=sys.stderr)
    head = (f"quality `{a.quality}`; {platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} CPUs; python {platform.python_version()}; "
            f"{time.strftime('%Y-%m-%d')}; command `python benchmarks/bake.py"
            f"{' --quick' if a.quick else ''}{' --tracemalloc' if a.tracemalloc else ''}`")
    text = head + "\n\n" + table(results)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)
    print(text)
    if a.write_docs:
        write_docs(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
