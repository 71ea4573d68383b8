"""Scale benchmark: bake time and memory of generated levels against texels and light sets.

Every configuration is baked in a fresh subprocess (as in ``benchmarks/bake.py``): the child
reads the stage, bakes it with ``BakeSettings.from_preset(quality, texels_per_metre=...,
gather_samples=...)``, writes the bake layer and reports

* seconds per stage (from the ``progress(stage, done, total)`` callback: first event of a
  stage to the first event of the next one, as ``uberbake.cli.Progress`` does);
* peak RSS per stage: ``ru_maxrss`` at the end of each stage minus ``ru_maxrss`` just before
  the bake (after imports). ``ru_maxrss`` is a high-water mark, so the figure of a stage is the
  peak of the bake *up to the end of* that stage;
* the bake layer's table (``uberbake inspect``): texels, LLG / GLG probes, light sets,
  memory without / with sets (``bytesWithoutSets`` = encoded lightmap pages at half floats;
  ``bytesWithSets`` adds the sets' receivers + SH and the per-texel base SH), bake seconds
  without sets (``seconds_base``) and with sets (``seconds_base + seconds_sets``), stored set
  receivers.

The child appends one JSON line per progress event to a log file, so a bake killed by the
timeout still says how far each stage got (``--timeout``).

Tables:

1. texel sweep: one level (``--texel-rooms``, default 4x4 rooms, 4 light sets, no doors) at
   texel densities a factor sqrt(2) apart (texels a factor 2 apart); log-log slope of each
   stage's time and of the peak RSS against texels;
2. set sweep: the sample level ``stages/level/level.usda`` and one generated level
   (``--set-rooms``, default 6x6 rooms, 4 lights per room, no doors) with 0 (all lights static),
   8, 32 and 132 sets: time with sets / time without (both from the one bake: ``seconds_base``
   bakes the base *without* the sets' lights) and / the all-static bake's time, memory with /
   without, bytes per stored set receiver, and the log-log slope of the ``light sets`` stage
   against the number of sets;
3. ESTATE-size: a level of about 2.6M texels (``--estate-rooms``, ``--estate-tpm``,
   ``--estate-samples``) with 132 sets, under ``--timeout`` seconds.

Usage:
  python benchmarks/scale.py [--quick] [--json OUT.json] [--skip-estate] [--only texels,sets,estate] [--timeout 2400]
``--quick``: a small version (texel sweep on 2x2 rooms at 3 densities, sets 0/8/32 on 3x3 rooms,
no ESTATE run); a couple of minutes on 2 cores.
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
SAMPLE_LEVEL = os.path.join(ROOT, "stages", "level", "level.usda")
STAGES = ["read", "unwrap", "rasterise", "transport", "direct", "bounces", "probes", "light sets",
          "doors", "encode", "write"]
PAPER_ESTATE = dict(texels=2.6e6, llg=51e3, glg=230e3, sets=132, mb_without=28, mb_with=77,
                    bake_without="10-20 min", bake_with="33-133 min", runtime="1.47 ms")


def _rss() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


# -- child ------------------------------------------------------------------------------------
def run_child(stage_path: str, quality: str, tpm: float | None, samples: int | None, log: str) -> dict:
    import numpy as np  # noqa: F401
    import uberbake  # noqa: F401
    from uberbake.bake import pipeline
    from uberbake.bake import lightsets, probes_bake, transport, unwrap  # noqa: F401
    from uberbake.describe_bake import describe_bake
    from uberbake.settings import BakeSettings
    from uberbake.usd_io import read, write  # noqa: F401

    base = _rss()
    t0 = time.perf_counter()
    cur = {"stage": None, "t": t0}
    times: dict = {}
    peak: dict = {}
    logf = open(log, "a", buffering=1)

    def progress(stage, done, total):
        now = time.perf_counter()
        if stage != cur["stage"]:
            if cur["stage"] is not None:
                times[cur["stage"]] = times.get(cur["stage"], 0.0) + now - cur["t"]
                peak[cur["stage"]] = _rss() - base
            cur.update(stage=stage, t=now)
        logf.write(json.dumps(dict(stage=stage, done=done, total=total, t=now - t0, rss=_rss() - base)) + "\n")

    settings = BakeSettings.from_preset(quality, texels_per_metre=tpm, gather_samples=samples,
                                        memory_budget_bytes=22 * 2**30)
    out = os.path.join(tempfile.mkdtemp(prefix="ubscale_"), "bake.usdc")
    rep = pipeline.bake_stage(stage_path, out, settings=settings, progress=progress)
    progress("end", 1, 1)
    total = time.perf_counter() - t0
    info = describe_bake(out)
    st = info["stats"]
    cons = rep.contributions or []
    set_bytes = sum(int(c.nbytes) for c in cons if c.kind == "lightSet")
    set_recv = sum(int(c.n_receivers) for c in cons if c.kind == "lightSet")
    return dict(stage=stage_path, texels=int(rep.n_texels), total_s=total, stage_s=times, peak_rss=peak,
                base_rss=base, max_rss=_rss() - base, table=st, set_bytes=set_bytes, set_receivers=set_recv,
                probes=rep.stats.get("probes", {}), transport_bytes=int(rep.stats.get("transport_bytes", 0)),
                settings=dict(quality=quality, texels_per_metre=settings.texels_per_metre,
                              gather_samples=settings.gather_samples, light_samples=settings.light_samples))


def child(stage_path, label, quality="draft", tpm=None, samples=None, timeout=None, logdir=None) -> dict:
    """Bake in a fresh subprocess; on timeout/failure return what the progress log recorded."""
    logdir = logdir or tempfile.mkdtemp(prefix="ubscale_log_")
    log = os.path.join(logdir, f"{label.replace(' ', '_').replace('/', '_')}.jsonl")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", stage_path, "--quality", quality, "--log", log]
    if tpm:
        cmd += ["--tpm", str(tpm)]
    if samples:
        cmd += ["--samples", str(samples)]
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
        ok, err = p.returncode == 0, p.stderr[-3000:]
    except subprocess.TimeoutExpired:
        ok, err = False, f"timed out after {timeout} s"
    if ok:
        r = json.loads(p.stdout.strip().splitlines()[-1])
    else:
        r = dict(stage=stage_path, failed=err, wall_s=time.perf_counter() - t, events=_events(log))
    r["label"] = label
    print(f"  {label}: {r.get('total_s', r.get('wall_s', 0)):.1f} s{'' if ok else ' (FAILED/TIMEOUT)'}",
          file=sys.stderr, flush=True)
    return r


def _events(log):
    """Per stage of a partial bake: seconds so far (each interval between two progress events
    charged to the earlier event's stage), last (done, total), peak RSS so far."""
    out: dict = {}
    try:
        lines = [json.loads(x) for x in open(log)]
    except OSError:
        return out
    for i, e in enumerate(lines):
        s = out.setdefault(e["stage"], dict(seconds=0.0, done=e["done"], total=e["total"], rss=e["rss"]))
        if i + 1 < len(lines):
            s["seconds"] += lines[i + 1]["t"] - e["t"]
        s.update(done=e["done"], total=e["total"], rss=max(s["rss"], e["rss"]), t_last=e["t"])
    return out


# -- analysis ------------------------------------------------------------------------------------
def slope(xs, ys):
    """Least-squares slope of log(y) against log(x) (None with < 2 positive points)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx > 0 else None


def _f(v, fmt="{:.2f}"):
    return "-" if v is None else fmt.format(v)


def texel_table(rs):
    rs = [r for r in rs if "failed" not in r]
    cols = [s for s in STAGES if any(s in r["stage_s"] for r in rs)]
    lines = ["| texels/m | texels | GLG | " + " | ".join(cols) + " | total (s) | peak RSS (MB) | RSS B/texel "
             "| no-sets MB | sets MB |", "|" + "---|" * (len(cols) + 8)]
    for r in rs:
        t = r["table"]
        lines.append(f"| {r['settings']['texels_per_metre']:.2f} | {r['texels']:,} | {t['glgProbes']:,} | "
                     + " | ".join(_f(r["stage_s"].get(s)) for s in cols)
                     + f" | {r['total_s']:.1f} | {r['max_rss'] / 1e6:,.0f} | {r['max_rss'] / r['texels']:,.0f} "
                     f"| {t['bytesWithoutSets'] / 1e6:.2f} | {t['bytesWithSets'] / 1e6:.2f} |")
    x = [r["texels"] for r in rs]
    sl = ["| log-log slope vs texels | | | " + " | ".join(_f(slope(x, [r["stage_s"].get(s) for r in rs]))
                                                       for s in cols)
          + f" | **{_f(slope(x, [r['total_s'] for r in rs]))}** | **{_f(slope(x, [r['max_rss'] for r in rs]))}** |"
          f" | {_f(slope(x, [r['table']['bytesWithoutSets'] for r in rs]))} "
          f"| {_f(slope(x, [r['table']['bytesWithSets'] for r in rs]))} |"]
    return "\n".join(lines + sl)


def set_table(rs):
    static = [r for r in rs if "failed" not in r and r.get("generated") and r["table"]["lightSets"] == 0]
    ref = static[0]["table"]["secondsWithoutSets"] if static else None
    lines = ["| level | texels | sets | base (s) | sets (s) | with / without time | with / all-static time "
             "| MB without | MB with | with / without memory | set receivers | B / receiver | peak RSS (MB) "
             "| total (s) |", "|" + "---|" * 14]
    for r in rs:
        if "failed" in r:
            lines.append(f"| {r['label']} | failed: {r['failed'][:80]} |")
            continue
        t = r["table"]
        b, s = t["secondsWithoutSets"], t["secondsWithSets"] - t["secondsWithoutSets"]
        mw, mo = t["bytesWithSets"], t["bytesWithoutSets"]
        bpr = r["set_bytes"] / r["set_receivers"] if r["set_receivers"] else None
        lines.append(f"| {r['label']} | {r['texels']:,} | {t['lightSets']} | {b:.1f} | {s:.1f} | "
                     f"**{(b + s) / b:.2f}** | {_f((b + s) / ref if ref and r.get('generated') else None)} | {mo / 1e6:.2f} | {mw / 1e6:.2f} | {mw / max(mo, 1):.2f} | "
                     f"{r['set_receivers']:,} | {_f(bpr, '{:.1f}')} | {r['max_rss'] / 1e6:,.0f} | {r['total_s']:.1f} |")
    gen = [r for r in rs if "failed" not in r and r.get("generated") and r["table"]["lightSets"] > 0]
    if len(gen) >= 2:
        n = [r["table"]["lightSets"] for r in gen]
        lines.append(f"\nlog-log slope against the number of sets (generated level): light-sets stage time "
                     f"{_f(slope(n, [r['stage_s'].get('light sets') for r in gen]))}, stored set bytes "
                     f"{_f(slope(n, [r['set_bytes'] for r in gen]))}, set receivers "
                     f"{_f(slope(n, [r['set_receivers'] for r in gen]))}, peak RSS "
                     f"{_f(slope(n, [r['max_rss'] for r in gen]))}")
    return "\n".join(lines)


def estate_rows(r):
    p = PAPER_ESTATE
    lines = ["| | texels | LLG probes | GLG probes | sets | MB without sets | MB with sets "
             "| bake without sets | bake with sets | peak RSS |", "|" + "---|" * 10,
             f"| paper ESTATE | 2.6M | 51k | 230k | 132 | 28 | 77 | {p['bake_without']} | {p['bake_with']} | - |"]
    if "failed" not in r:
        t = r["table"]
        lines.append(f"| this bake | {r['texels']:,} | {t['llgProbes']:,} | {t['glgProbes']:,} | {t['lightSets']} | "
                     f"{t['bytesWithoutSets'] / 1e6:.1f} | {t['bytesWithSets'] / 1e6:.1f} | "
                     f"{t['secondsWithoutSets'] / 60:.1f} min | {t['secondsWithSets'] / 60:.1f} min | "
                     f"{r['max_rss'] / 2**30:.1f} GiB |")
        lines.append("\nper stage: " + ", ".join(f"{k} {v:.1f} s (peak RSS {r['peak_rss'].get(k, 0) / 2**30:.2f} GiB)"
                                                 for k, v in r["stage_s"].items()))
    else:
        ev = r["events"]
        lines.append(f"| this bake (killed: {r['failed'][:40]}) | {ev.get('transport', {}).get('total', 0):,.0f} "
                     f"| 0 | ~{r.get('glg_estimate', 0):,} (estimate) | {ev.get('light sets', {}).get('total', 0):g} "
                     "| see below | | | | |")
        lines.append("\nhow far it got, per stage: " + ", ".join(
            f"{k}: {v['seconds']:.1f} s, {v['done']:g}/{v['total']:g}, "
            f"peak RSS {v['rss'] / 2**30:.2f} GiB" for k, v in ev.items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--quality", default="draft")
    ap.add_argument("--texel-rooms", default="4x4")
    ap.add_argument("--texel-tpm", default="3,4.243,6,8.485", help="texel densities (texels/m)")
    ap.add_argument("--set-rooms", default="6x6")
    ap.add_argument("--sets", default="0,8,32,132", help="set counts (0 = all lights static: the reference)")
    ap.add_argument("--estate-rooms", default="12x12")
    ap.add_argument("--estate-tpm", type=float, default=10.9)
    ap.add_argument("--estate-samples", type=int, default=16)
    ap.add_argument("--estate-sets", type=int, default=132)
    ap.add_argument("--estate-llg", type=float, default=0.6,
                    help="local-grid spacing (m) around the ESTATE props (levelgen --local-grids); 0 = none")
    ap.add_argument("--timeout", type=float, default=2400.0, help="ESTATE bake timeout (s)")
    ap.add_argument("--skip-estate", action="store_true")
    ap.add_argument("--only", default=None, help="comma list of parts: texels,sets,estate")
    ap.add_argument("--json", default=None, help="write all results to this JSON file (updated after each bake)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tpm", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--samples", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--log", default=os.devnull, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(run_child(a.child, a.quality, a.tpm, a.samples, a.log)))
        return 0

    from uberbake.levelgen import generate_level

    if a.quick:
        a.texel_rooms, a.texel_tpm, a.set_rooms, a.sets, a.skip_estate = "2x2", "3,4.243,6", "3x3", "0,8,32", True
    parts = set((a.only or "texels,sets,estate").split(","))
    if a.skip_estate:
        parts.discard("estate")
    tmp = tempfile.mkdtemp(prefix="ubscale_level_")
    res = dict(texels=[], sets=[], estate=None, machine=f"{platform.machine()}, {os.cpu_count()} CPUs, "
               f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB; python "
               f"{platform.python_version()}; {time.strftime('%Y-%m-%d')}", levels={})

    def save():
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=1)

    def level(name, rooms, **kw):
        path = os.path.join(tmp, f"{name}.usdc")
        s = generate_level(path, rooms=rooms, doors=0, **kw)
        res["levels"][name] = dict(rooms=rooms, **{k: v for k, v in kw.items()}, summary=s)
        return path

    if "texels" in parts:
        p = level("texels", a.texel_rooms, light_sets=4)
        for tpm in (float(v) for v in a.texel_tpm.split(",")):
            res["texels"].append(child(p, f"texels tpm={tpm:g}", a.quality, tpm=tpm, logdir=tmp))
            save()
    if "sets" in parts:
        r = child(SAMPLE_LEVEL, "stages/level/level.usda", a.quality, logdir=tmp)
        res["sets"].append(r)
        save()
        for n in (int(v) for v in a.sets.split(",")):
            p = level(f"sets{n}", a.set_rooms, light_sets=n, lights_per_room=4)
            r = child(p, f"levelgen -r {a.set_rooms} -l 4 -s {n}", a.quality, logdir=tmp)
            r["generated"] = True
            res["sets"].append(r)
            save()
    if "estate" in parts:
        p = level("estate", a.estate_rooms, light_sets=a.estate_sets,
                  lights_per_room=max(2, math.ceil(a.estate_sets / math.prod(
                      int(v) for v in a.estate_rooms.split("x")))),
                  local_grid_spacing=a.estate_llg or None)
        res["estate"] = child(p, "estate", a.quality, tpm=a.estate_tpm, samples=a.estate_samples,
                              timeout=a.timeout, logdir=tmp)
        from uberbake.probes.global_grid import estimate_global_probes
        from uberbake.usd_io.read import read_stage

        sc = read_stage(p)   # GLG count of a bake killed before it could report it
        res["estate"]["glg_estimate"] = int(sum(estimate_global_probes(sc, v) for v in sc.probe_volumes
                                                if v.kind == "global"))
        save()

    print(f"machine: {res['machine']}; quality {a.quality}\n")
    if res["texels"]:
        print(f"## Texel sweep (levelgen -r {a.texel_rooms} -s 4 -d 0)\n\n{texel_table(res['texels'])}\n")
    if res["sets"]:
        print(f"## Set sweep\n\n{set_table(res['sets'])}\n")
    if res["estate"]:
        llg = f" --local-grids {a.estate_llg:g}" if a.estate_llg else ""
        print(f"## ESTATE-size (levelgen -r {a.estate_rooms} -s {a.estate_sets} -d 0{llg}, {a.quality}, "
              f"{a.estate_tpm:g} texels/m, {a.estate_samples} gather samples)\n\n{estate_rows(res['estate'])}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
