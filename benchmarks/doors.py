"""Door bake benchmark: guided vs unguided bounce gathering, error against a reference vs time.

    python benchmarks/doors.py [--scene two_rooms|test|both] [--ref 2048] [--counts 16,32,64,128,256]
                               [--seeds 3,4,5] [--no-leak] [--guide-fraction F] [--cluster-share S]

For each scene the closed base is baked once (draft settings). For each seed the
door's direct part is baked alone (same seed, so identical to the direct part of
that seed's full bakes), and the one-bounce component (full bake minus it) is
baked with n gather rays per receiver, guided and unguided. The error is the
relative RMS of the bounce component's luminance over the receivers
(RMS(E - E_ref) / mean(E_ref)), RMS over the seeds, against the mean of a guided
and an unguided bake at --ref rays (both unbiased; half their difference is
printed as the reference's own error). Two times, best over the seeds: t_all =
the whole door bake (direct part, photons, bounce: both modes shoot the photons,
the unguided one for its bounce-receiver bound), t_b = the bounce stage (guided:
photons + gather; unguided: gather only). Speed-up at equal error: for each
unguided point, the guided time to reach that error by log-log interpolation of
the guided curve (extrapolated with err ~ 1/sqrt(t) outside it, marked *).

Also measures the leak of the "open state ignores the leaf" assumption: the door
set baked again with the leaf swung 90 degrees about a hinge (both ways) as an
absorber; leak = energy that the swung leaf would have blocked / energy of S_door.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

LUMA = np.array([0.2126, 0.7152, 0.0722])


def _scene(name):
    if name == "two_rooms":
        from uberbake.usd_io.read import read_stage
        return read_stage(os.path.join(HERE, "..", "stages", "two_rooms.usda"))
    import test_doors
    return test_doors.two_rooms(light_in_a=False)


def _full(c, n):
    E = np.zeros((n, 3))
    E[c.receivers] = c.E
    return E @ LUMA


def _interp_time(t, e, target):
    """Time at which the curve (t (n,), e (n,) decreasing) reaches error ``target``:
    log-log interpolation; outside the measured range, err ~ c / sqrt(t) from the
    nearest end. Returns (time, extrapolated)."""
    lt, le = np.log(np.asarray(t, float)), np.log(np.maximum(np.asarray(e, float), 1e-300))
    lg = np.log(max(target, 1e-300))
    for i in range(len(lt) - 1):
        a, b = le[i], le[i + 1]
        if (a - lg) * (b - lg) <= 0 and a != b:
            f = (lg - a) / (b - a)
            return float(np.exp(lt[i] + f * (lt[i + 1] - lt[i]))), False
    j = 0 if lg > le[0] else len(lt) - 1
    return float(np.exp(lt[j] + 2.0 * (le[j] - lg))), True


def run(name, counts, n_ref, seeds=(3, 4, 5), leak=True, guide_fraction=None, cluster_share=None):
    from uberbake.bake.doors import bake_door, door_sampling_box, prepare_base
    from uberbake.settings import BakeSettings

    scene = _scene(name)
    st0 = BakeSettings.from_preset("draft", max_bounces=0)
    st1 = dataclasses.replace(st0, max_bounces=1)
    t = time.perf_counter()
    base = prepare_base(scene, st0, rng=np.random.default_rng(0))
    n = base.texels.n
    print(f"\n== {name}: {n} texels, base {time.perf_counter() - t:.2f} s", flush=True)
    kw = dict(base=base, n_direct=64)
    gkw = {}
    if guide_fraction is not None:
        gkw["guide_fraction"] = guide_fraction
    if cluster_share is not None:
        gkw["cluster_share"] = cluster_share
    direct = {}
    for sd in seeds:
        d0 = bake_door(scene, 0, settings=st0, rng=np.random.default_rng(sd), **kw)
        direct[sd] = _full(d0, n)

    def bounce(guided, k, sd):
        c = bake_door(scene, 0, settings=st1, rng=np.random.default_rng(sd), guided=guided, n_gather=k,
                      **kw, **(gkw if guided else {}))
        return _full(c, n) - direct[sd], c.stats

    sd0 = seeds[0]
    ref_g, sref = bounce(True, n_ref, sd0)
    ref_u, _ = bounce(False, n_ref, sd0)
    ref = 0.5 * (ref_g + ref_u)
    # sides of the opening's plane: "lit" = where most door-direct light lands, "far" = the other side
    lo, hi = door_sampling_box(scene, scene.doors[0])
    ax = int(np.argmin(hi - lo))
    x = base.texels.position[:, ax] - 0.5 * (lo[ax] + hi[ax])
    lit_sign = np.sign((direct[sd0] * np.sign(x)).sum())
    keep = ref > 1e-4 * ref.max()
    groups = {"all": keep, "lit side": keep & (np.sign(x) == lit_sign), "far side": keep & (np.sign(x) == -lit_sign)}

    def err(v, m):
        return float(np.sqrt(np.mean((v[m] - ref[m]) ** 2)) / max(np.mean(ref[m]), 1e-300)) if m.any() else 0.0
    print(f"bounce receivers {sref['n_bounce_receivers']}, photons landed {sref['n_photons_landed']}, "
          f"clusters {sref['n_clusters']}, photon time {sref['t_photons']:.2f} s, direct part "
          f"{sref['t_direct'] + sref['t_lights']:.2f} s")
    print(f"reference: mean of guided and unguided at {n_ref} rays (seed {sd0}); its own error, estimated as "
          "half their difference: " + ", ".join(f"{g} {0.5 * err(ref_g - ref_u + ref, m):.4f}" for g, m in groups.items())
          + f"; bounce energy guided {ref_g[keep].sum():.4g} unguided {ref_u[keep].sum():.4g}; "
          + ", ".join(f"{g}: {int(m.sum())} receivers" for g, m in groups.items()))
    print(f"seeds {list(seeds)}; error = RMS over seeds of the relative RMS error; times are the best over seeds (shared box); "
          "t_all = whole door bake "
          "(direct + photons + bounce), t_b = bounce stage (guided: photons + gather; unguided: gather only)")
    print(f"{'rays':>6} {'mode':>9} {'t_all':>7} {'t_b':>7} " + " ".join(f"{g:>10}" for g in groups))
    curve = {m: dict(k=[], t_all=[], t_b=[], **{g: [] for g in groups}) for m in ("guided", "unguided")}
    for k in counts:
        for guided in (True, False):
            es = {g: [] for g in groups}
            ta, tb = [], []
            for sd in seeds:
                v, s = bounce(guided, k, sd)
                for g, m in groups.items():
                    es[g].append(err(v, m))
                ta.append(s["t_total"])
                tb.append(s["t_bounce"] + (s["t_photons"] if guided else 0.0))
            c = curve["guided" if guided else "unguided"]
            c["k"].append(k); c["t_all"].append(float(np.min(ta))); c["t_b"].append(float(np.min(tb)))
            for g in groups:
                c[g].append(float(np.sqrt(np.mean(np.square(es[g])))))
            print(f"{k:>6} {'guided' if guided else 'unguided':>9} {c['t_all'][-1]:>7.3f} {c['t_b'][-1]:>7.3f} "
                  + " ".join(f"{c[g][-1]:>10.4f}" for g in groups), flush=True)

    # speed-up at equal error: for each unguided point, the guided time to reach its error
    sp = {}
    for tk in ("t_all", "t_b"):
        for g in groups:
            vals = []
            for i in range(len(counts)):
                tg, ext = _interp_time(curve["guided"][tk], curve["guided"][g], curve["unguided"][g][i])
                vals.append((curve["unguided"][tk][i] / tg, ext))
            sp[(tk, g)] = vals
    for tk, label in (("t_all", "whole door bake"), ("t_b", "bounce stage")):
        print(f"speed-up at equal error ({label}), at the unguided error of each ray count "
              "(* = guided curve extrapolated):")
        for g in groups:
            print(f"  {g:>9}: " + "  ".join(f"{k}: {v:.2f}x{'*' if e else ''}"
                                             for k, (v, e) in zip(counts, sp[(tk, g)])))
    if leak:
        _leak(scene, base, st0, kw, n, seeds[0])
    return curve, sp


def _leak(scene, base, st0, kw, n, seed):
    """The leak of the assumption: the leaf swung open, as an absorber in the open state."""
    from uberbake.bake.doors import bake_door, swung_leaf

    st2 = dataclasses.replace(st0, max_bounces=2)
    a = bake_door(scene, 0, settings=st2, rng=np.random.default_rng(seed), n_gather=64, **kw)
    Ea = _full(a, n)
    door = scene.doors[0]
    for deg in (90.0, -90.0):
        for hinge in ("min", "max"):
            b = bake_door(scene, 0, settings=st2, rng=np.random.default_rng(seed), n_gather=64,
                          extra_blockers=swung_leaf(scene, door, deg, hinge), **kw)
            Eb = _full(b, n)
            dl = 1.0 - b.stats["energy_direct"] / max(a.stats["energy_direct"], 1e-300)
            tot = 1.0 - Eb.sum() / max(Ea.sum(), 1e-300)
            m = Ea > 1e-3 * Ea.max()
            worst = float(np.max((Ea[m] - Eb[m]) / Ea[m]))
            print(f"leak, leaf swung {deg:+.0f} deg about the {hinge} edge: direct {dl:.1%}, total {tot:.1%} "
                  f"of S_door energy; worst receiver {worst:.0%}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="both", choices=("two_rooms", "test", "both"))
    ap.add_argument("--ref", type=int, default=2048, help="reference gather rays (default 2048)")
    ap.add_argument("--counts", default="16,32,64,128,256", help="gather ray counts (default 16,32,64,128,256)")
    ap.add_argument("--seeds", default="3,4,5", help="seeds (default 3,4,5)")
    ap.add_argument("--no-leak", action="store_true", help="skip the leak measurement")
    ap.add_argument("--guide-fraction", type=float, default=None, help="override bake_door's guide_fraction")
    ap.add_argument("--cluster-share", type=float, default=None, help="override bake_door's cluster_share")
    a = ap.parse_args(argv)
    counts = [int(x) for x in a.counts.split(",")]
    seeds = tuple(int(x) for x in a.seeds.split(","))
    for s in (("two_rooms", "test") if a.scene == "both" else (a.scene,)):
        run(s, counts, a.ref, seeds, leak=not a.no_leak, guide_fraction=a.guide_fraction,
            cluster_share=a.cluster_share)
    return 0


if __name__ == "__main__":
    sys.exit(main())
