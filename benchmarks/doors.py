"""Door bake benchmark: the WHOLE guided door bake against an honest unguided one, error vs time.

    python benchmarks/doors.py [--scene two_rooms|test|both] [--ref 4096] [--counts 16,32,64,128,256]
                               [--seeds 3,4,5] [--no-leak] [--guide-source photons|radiance|both]
                               [--plot docs/images]

For each scene the closed base is baked once (draft settings). The door's
contribution S_door (component 1, direct through the door, plus component 2, one
bounce of it) is baked with k rays per receiver for both components
(n_direct = n_gather = k), guided and unguided:

* guided: component 1 samples the door's box (spherical rectangles), the bounce's
  gather rays are steered by the guide clusters (shadow photons by default);
* unguided (what a plain baker does): the transport's defensive hemisphere mixture
  for every ray of both components, a ray counting when its closed-state hit is
  the leaf, then carrying what the open state sees; no photons.

Both share the receiver selection rule and the base lights' open-minus-closed
term (shadow-ray NEE in both). The error is the relative RMS of S_door's
luminance over the receivers (RMS(E - E_ref) / mean(E_ref)), RMS over the seeds,
for all receivers and per side of the opening's plane ("lit" = where most of the
reference S_door lands). The reference is a guided bake at --ref rays; a
unguided bake at --ref rays checks it (their difference against the noise the
curves predict). Time = the whole door bake (``stats['t_total']``: set-up, both
components, photons), best over the seeds (shared box: +-30%). Speed-up at equal
error: for each unguided point, the guided time to reach its error, by log-log
interpolation of the guided curve (extrapolated with err ~ 1/sqrt(t), marked *).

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


def run(name, counts, n_ref, seeds=(3, 4, 5), leak=True, guide_source="radiance", plot=None):
    from uberbake.bake.doors import bake_door, door_sampling_box, prepare_base
    from uberbake.settings import BakeSettings

    scene = _scene(name)
    st0 = BakeSettings.from_preset("draft", max_bounces=0)
    st1 = dataclasses.replace(st0, max_bounces=1)
    t = time.perf_counter()
    base = prepare_base(scene, st0, rng=np.random.default_rng(0))
    n = base.texels.n
    print(f"\n== {name}: {n} texels, base {time.perf_counter() - t:.2f} s", flush=True)

    def door(guided, k, sd):
        c = bake_door(scene, 0, base=base, settings=st1, rng=np.random.default_rng(sd), guided=guided,
                      n_direct=k, n_gather=k, guide_source=guide_source)
        return _full(c, n), c.stats

    sd0 = seeds[0]
    ref, sref = door(True, n_ref, sd0)
    chk, schk = door(False, n_ref, sd0 + 1000)
    lo, hi = door_sampling_box(scene, scene.doors[0])
    ax = int(np.argmin(hi - lo))
    x = base.texels.position[:, ax] - 0.5 * (lo[ax] + hi[ax])
    lit_sign = np.sign((ref * np.sign(x)).sum())
    keep = ref > 1e-4 * ref.max()
    groups = {"all": keep, "lit side": keep & (np.sign(x) == lit_sign), "far side": keep & (np.sign(x) == -lit_sign)}

    def err(v, m):
        return float(np.sqrt(np.mean((v[m] - ref[m]) ** 2)) / max(np.mean(ref[m]), 1e-300)) if m.any() else 0.0
    print(f"receivers: direct {sref['n_direct_receivers']}, bounce {sref['n_bounce_receivers']}; "
          + ", ".join(f"{g} {int(m.sum())}" for g, m in groups.items())
          + f"; reference: guided at {n_ref} rays ({sref['t_total']:.1f} s), energy direct "
          f"{sref['energy_direct']:.4g} bounce {sref['energy_bounce']:.4g}; unguided check at {n_ref} rays: "
          f"energy direct {schk['energy_direct']:.4g} bounce {schk['energy_bounce']:.4g}")
    print(f"seeds {list(seeds)}; error = RMS over seeds of the relative RMS error of S_door (components 1 + 2); "
          "t = whole door bake, best over seeds (shared box)")
    print(f"{'rays':>6} {'mode':>9} {'t':>7} " + " ".join(f"{g:>10}" for g in groups))
    curve = {m: dict(k=[], t=[], **{g: [] for g in groups}) for m in ("guided", "unguided")}
    for k in counts:
        for guided in (True, False):
            es = {g: [] for g in groups}
            ts = []
            for sd in seeds:
                v, s = door(guided, k, sd)
                for g, m in groups.items():
                    es[g].append(err(v, m))
                ts.append(s["t_total"])
            c = curve["guided" if guided else "unguided"]
            c["k"].append(k); c["t"].append(float(np.min(ts)))
            for g in groups:
                c[g].append(float(np.sqrt(np.mean(np.square(es[g])))))
            print(f"{k:>6} {'guided' if guided else 'unguided':>9} {c['t'][-1]:>7.3f} "
                  + " ".join(f"{c[g][-1]:>10.4f}" for g in groups), flush=True)
    # the reference against the unguided check: their difference vs the noise the curves predict
    for g, m in groups.items():
        got = err(chk, m)
        pred = [np.hypot(curve["unguided"][g][-1], curve["guided"][g][-1]) * np.sqrt(counts[-1] / n_ref)]
        # the reference's own noise, predicted from the guided curve's last point (err ~ 1/sqrt(k)):
        # the measured errors include it, so errors near it flatten both curves
        ref_noise = curve["guided"][g][-1] * np.sqrt(counts[-1] / n_ref)
        print(f"reference check ({g}): rel RMS(unguided {n_ref} - guided {n_ref}) = {got:.4f}, "
              f"predicted noise {pred[0]:.4f}; reference noise ~{ref_noise:.4f}")
    sp = {}
    for g in groups:
        vals = []
        for i in range(len(counts)):
            tg, ext = _interp_time(curve["guided"]["t"], curve["guided"][g], curve["unguided"][g][i])
            vals.append((curve["unguided"]["t"][i] / tg, ext))
        sp[g] = vals
    print("speed-up at equal error (whole door bake), at the unguided error of each ray count "
          "(* = guided curve extrapolated):")
    for g in groups:
        print(f"  {g:>9}: " + "  ".join(f"{k}: {v:.2f}x{'*' if e else ''}" for k, (v, e) in zip(counts, sp[g])))
    if plot:
        _plot(name, curve, groups, counts, sp, plot)
    if leak:
        kw = dict(base=base, n_direct=64)
        _leak(scene, base, st0, kw, n, seeds[0])
    return curve, sp


def _plot(name, curve, groups, counts, sp, folder):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axs = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.6), constrained_layout=True)
    for ax, g in zip(np.atleast_1d(axs), groups):
        for mode, style in (("guided", "o-"), ("unguided", "s--")):
            c = curve[mode]
            ax.loglog(c["t"], c[g], style, label=mode)
            for k, tt, e in zip(c["k"], c["t"], c[g]):
                ax.annotate(str(k), (tt, e), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.set_title(f"{name}: {g}  (speed-up {min(v for v, _ in sp[g]):.1f}-{max(v for v, _ in sp[g]):.1f}x)",
                     fontsize=9)
        ax.set_xlabel("whole door bake time (s)")
        ax.set_ylabel("relative RMS error of S_door")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"doors_{name}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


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
    ap.add_argument("--ref", type=int, default=4096, help="reference rays per receiver (default 4096)")
    ap.add_argument("--counts", default="16,32,64,128,256", help="ray counts (default 16,32,64,128,256)")
    ap.add_argument("--seeds", default="3,4,5", help="seeds (default 3,4,5)")
    ap.add_argument("--no-leak", action="store_true", help="skip the leak measurement")
    ap.add_argument("--guide-source", default="radiance", choices=("photons", "radiance", "both"),
                    help="bake_door's guide_source for the guided bounce")
    ap.add_argument("--plot", default=None, help="folder for doors_<scene>.png (e.g. docs/images)")
    a = ap.parse_args(argv)
    counts = [int(x) for x in a.counts.split(",")]
    seeds = tuple(int(x) for x in a.seeds.split(","))
    for s in (("two_rooms", "test") if a.scene == "both" else (a.scene,)):
        run(s, counts, a.ref, seeds, leak=not a.no_leak, guide_source=a.guide_source, plot=a.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
