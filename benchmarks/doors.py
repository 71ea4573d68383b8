"""Door bake benchmark: guided vs unguided bounce gathering, error against a reference vs time.

    python benchmarks/doors.py [--scene two_rooms|test|both] [--ref 1024] [--counts 8,16,32,64,128]

For each scene the closed base is baked once (draft settings), then the door's
direct part is fixed (same seed, so identical in every run) and the one-bounce
component is baked with n gather rays per receiver, guided and unguided. The
error is the relative RMS of the bounce component's luminance over the receivers
(RMS(E - E_ref) / mean(E_ref)), against a guided bake with --ref rays (an
unguided bake at --ref rays is reported as a cross-check: both are unbiased).
Time is the bounce stage (gather rays, plus photon shooting for the guided bake).
The speed-up at equal error uses err ~ c / sqrt(t): speed-up = (c_unguided / c_guided)^2.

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


def run(name, counts, n_ref, seed=3):
    from uberbake.bake.doors import bake_door, prepare_base, swung_leaf
    from uberbake.settings import BakeSettings

    scene = _scene(name)
    st0 = BakeSettings.from_preset("draft", max_bounces=0)
    st1 = dataclasses.replace(st0, max_bounces=1)
    t = time.perf_counter()
    base = prepare_base(scene, st0, rng=np.random.default_rng(0))
    n = base.texels.n
    print(f"\n== {name}: {n} texels, base {time.perf_counter() - t:.2f} s", flush=True)
    kw = dict(base=base, n_direct=64)
    d0 = bake_door(scene, 0, settings=st0, rng=np.random.default_rng(seed), **kw)
    direct = _full(d0, n)

    def bounce(guided, k):
        c = bake_door(scene, 0, settings=st1, rng=np.random.default_rng(seed), guided=guided, n_gather=k, **kw)
        tt = c.stats["t_bounce"] + (c.stats["t_photons"] if guided else 0.0)
        return _full(c, n) - direct, tt, c

    ref_g, t_ref, cref = bounce(True, n_ref)
    ref_u, _, _ = bounce(False, n_ref)
    ref = 0.5 * (ref_g + ref_u)
    # sides of the opening's plane: "lit" = where most door-direct light lands, "far" = the other side
    from uberbake.bake.doors import door_sampling_box
    lo, hi = door_sampling_box(scene, scene.doors[0])
    ax = int(np.argmin(hi - lo))
    c0 = 0.5 * (lo[ax] + hi[ax])
    x = base.texels.position[:, ax] - c0
    lit_sign = np.sign((direct * np.sign(x)).sum())
    keep = ref > 1e-4 * ref.max()
    groups = {"all": keep, "lit side": keep & (np.sign(x) == lit_sign), "far side": keep & (np.sign(x) == -lit_sign)}

    def err(v, m):
        return float(np.sqrt(np.mean((v[m] - ref[m]) ** 2)) / max(np.mean(ref[m]), 1e-300)) if m.any() else 0.0
    print(f"direct part: {d0.stats['n_direct_receivers']} receivers, {d0.stats['rays_direct']} rays, "
          f"{d0.stats['t_direct']:.2f} s; bounce receivers {cref.stats['n_bounce_receivers']}, "
          f"photons landed {cref.stats['n_photons_landed']}, clusters {cref.stats['n_clusters']}")
    print(f"reference: mean of guided and unguided at {n_ref} rays; they differ by "
          + ", ".join(f"{g} {err(ref_g - ref_u + ref, m):.4f}" for g, m in groups.items())
          + f" (relative RMS); bounce energy guided {ref_g[keep].sum():.4g} unguided {ref_u[keep].sum():.4g}; "
          + ", ".join(f"{g}: {int(m.sum())} receivers, {ref[m].sum():.4g}" for g, m in groups.items()))
    print(f"{'rays':>6} {'mode':>9} {'t (s)':>7} " + " ".join(f"{g:>10}" for g in groups))
    c = {True: {g: [] for g in groups}, False: {g: [] for g in groups}}
    for k in counts:
        for guided in (True, False):
            v, tt, _ = bounce(guided, k)
            es = {g: err(v, m) for g, m in groups.items()}
            for g in groups:
                c[guided][g].append(es[g] * np.sqrt(tt))
            print(f"{k:>6} {'guided' if guided else 'unguided':>9} {tt:>7.2f} "
                  + " ".join(f"{es[g]:>10.4f}" for g in groups), flush=True)
    sp = {}
    for g in groups:
        sp[g] = (np.median(c[False][g]) / max(np.median(c[True][g]), 1e-300)) ** 2
    print("speed-up at equal error (err ~ c/sqrt(t), median c): "
          + ", ".join(f"{g} {v:.2f}x" for g, v in sp.items()))

    # leak of the assumption: the leaf swung open, as an absorber in the open state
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
    return sp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="both", choices=("two_rooms", "test", "both"))
    ap.add_argument("--ref", type=int, default=1024, help="reference gather rays (default 1024)")
    ap.add_argument("--counts", default="8,16,32,64,128", help="gather ray counts (default 8,16,32,64,128)")
    a = ap.parse_args(argv)
    counts = [int(x) for x in a.counts.split(",")]
    for s in (("two_rooms", "test") if a.scene == "both" else (a.scene,)):
        run(s, counts, a.ref)
    return 0


if __name__ == "__main__":
    sys.exit(main())
