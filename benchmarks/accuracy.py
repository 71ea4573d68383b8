"""Speed/accuracy trade of the lightmap baker: bake time against irradiance error.

For each sample stage (Cornell box, two rooms, the sample level) this computes a
converged **reference** once (cached), then bakes every quality preset and a sweep
of sample counts and reports bake time, RMSE, 95th-percentile and maximum relative
error of the stored irradiance against the reference.

What is compared, and why
-------------------------
* **Per texel, at a fixed texel density per stage.** The atlas (and so the texel
  list) depends only on ``texels_per_metre``, so with the density fixed every bake
  of a stage has the same texels, and the reference can be compared texel by texel
  (the benchmark checks this with a hash of the texel positions). Only
  ``gather_samples``, ``light_samples`` and ``max_bounces`` vary. Per-texel noise
  depends on the samples *per texel*, not on the density, so the errors carry over to
  any density; the times scale with the texel count (roughly linearly). The density
  a preset picks is a separate resolution cost (aliasing of shadow edges), not
  measured here.
* **The quantity:** luminance (Rec. 709) of the irradiance along the texel normal
  that the lightmap stores, ``E`` of ``bake_scene``, in the **default state** of the
  dynamic light sets: ``E_base + sum_j w_j * E_j`` with ``w_j`` each set's default
  weight (doors at their default opening), the sets' sparse values added at their
  receivers. The base alone is reported too (``base`` columns of the JSON).
* **Relative error rule:** ``|Y - Y_ref| / max(Y_ref, 0.01 * median(Y_ref))``
  over the valid texels, so that texels the reference puts (near) black do not
  blow up the ratio. ``nRMSE`` = RMSE / mean(Y_ref).
* **The reference** is the mean of ``K`` independent bakes (different seeds) at very
  high sample counts and bounce limit (memory grows with gather rays, so one
  gigantic bake is not an option; the mean of K bakes of N rays has the noise of one
  bake of K*N rays). Its own noise is estimated from the spread of the K bakes; the
  ``RMSE`` columns are corrected for it (``MSE - var(reference)``, unbiased because
  the reference and the bake under test are independent), and the noise floor is
  listed. p95 and max are not corrected: near the floor they are upper bounds.
* **Time** is the wall time of ``bake_scene`` (unwrap, rasterise, trace, direct,
  bounces, light sets, encode; the stage is read once, outside the timing), serial,
  on whatever machine runs it; bakes under 2 s are timed as the best of 3 (the same
  seed gives the same result). Cached unwraps make the first bake no slower than
  the others (a warm-up bake runs first).

Cache: ``benchmarks/_cache/accuracy-ref-<stage>-<sha>.npz``, keyed by a content hash
of (the stage's input hash, the reference settings and seeds, the fixed density, the
uberbake sources). Any change to the baker recomputes the reference; ``--reuse-stale``
keeps a reference whose only difference is the source hash.

Usage:
  python benchmarks/accuracy.py [--quick] [--write-docs] [--stages cornell_box two_rooms level]
                                [--reuse-stale] [--from-json FILE]
``--quick``: the Cornell box at a low density, a small reference and five bakes
(under a minute); exits 1 if the error does not fall as samples rise.
``--from-json FILE``: no bakes; tables/plot again from a saved run.
``--write-docs``: writes docs/images/accuracy.png and the tables into
docs/accuracy.md between the ACCURACY markers (full mode only). A JSON dump of every
number goes to benchmarks/_cache/accuracy-results.json.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CACHE = os.path.join(HERE, "_cache")
DOC = os.path.join(ROOT, "docs", "accuracy.md")
PLOT = os.path.join(ROOT, "docs", "images", "accuracy.png")
BEGIN, END = "<!-- ACCURACY:BEGIN -->", "<!-- ACCURACY:END -->"
LUMA = np.array([0.2126, 0.7152, 0.0722])
REL_FLOOR = 0.01            # relative error denominator floor: 1% of the median reference
REPEAT_BELOW = 2.0          # bakes under this many seconds are timed as the best of 3
DOMINANCE_MARGIN = 0.10     # a point must be >10% better on one axis to dominate (timing noise)

# Per stage: the fixed texel density of the comparison, the reference (K bakes at these
# settings, seeds REF_SEED0 + k), and the top of the sweep. The light-set stages cost
# ~10x the Cornell box per texel (each set solves its bounces through the full operator),
# so there the reference is smaller and 'ultra' is left out: a reference 4x beyond
# ultra's 4096 gather rays would take most of an hour on 2 cores (see docs/accuracy.md).
STAGES = {
    "cornell_box": dict(path="stages/cornell_box.usda", density=4.0, k=4, max_gather=1024,
                        presets=("draft", "medium", "high", "ultra"),
                        reference=dict(gather_samples=2048, light_samples=1024, max_bounces=64,
                                       bounce_tolerance=1e-7)),
    "two_rooms": dict(path="stages/two_rooms.usda", density=2.0, k=2, max_gather=512,
                      presets=("draft", "medium", "high"),
                      reference=dict(gather_samples=2048, light_samples=512, max_bounces=64,
                                     bounce_tolerance=1e-5)),
    "level": dict(path="stages/level/level.usda", density=1.5, k=2, max_gather=512,
                  presets=("draft", "medium", "high"),
                  reference=dict(gather_samples=1024, light_samples=512, max_bounces=64,
                                 bounce_tolerance=1e-5)),
}
REF_SEED0 = 1000
# The presets before this benchmark moved them (gather, light, bounces): kept in the sweep
# so the table shows why they moved (docs/accuracy.md).
PREVIOUS_PRESETS = {"draft-old": (64, 16, 2), "medium-old": (256, 64, 4), "high-old": (1024, 128, 8)}
QUICK = dict(path="stages/cornell_box.usda", density=2.0, k=2, max_gather=256, presets=("draft", "medium"),
             reference=dict(gather_samples=1024, light_samples=512, max_bounces=32, bounce_tolerance=1e-6))


def sweep_configs(presets=("draft", "medium", "high", "ultra"), max_gather: int = 1024,
                  quick: bool = False) -> list[dict]:
    """The bakes to measure: (name, series, quality, gather_samples, light_samples, max_bounces) records."""
    from uberbake.settings import PRESETS

    out = []
    for q in presets:
        p = PRESETS[q]
        out.append(dict(name=q, series="preset", quality=q, gather_samples=p["gather_samples"],
                        light_samples=p["light_samples"], max_bounces=p["max_bounces"]))
    gathers = (16, 64, 256) if quick else (16, 32, 64, 128, 256, 512, 1024)
    for g in (g for g in gathers if g <= max_gather):
        out.append(dict(name=f"g{g}", series="gather sweep", quality="medium", gather_samples=g,
                        light_samples=max(4, g // 4), max_bounces=8))
    if not quick:
        for nm, (g, ls, b) in PREVIOUS_PRESETS.items():
            out.append(dict(name=nm, series="previous preset", quality="medium", gather_samples=g,
                            light_samples=ls, max_bounces=b))
        for b in (1, 2, 3, 6, 16, 32):
            out.append(dict(name=f"b{b}", series="bounce sweep", quality="medium", gather_samples=256,
                            light_samples=64, max_bounces=b))
        for ls in (16, 256):
            out.append(dict(name=f"l{ls}", series="light sweep", quality="medium", gather_samples=256,
                            light_samples=ls, max_bounces=4))
    return out


# -- one bake ---------------------------------------------------------------------------------
def _texel_key(texels) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(texels.position, np.float64).tobytes())
    h.update(np.ascontiguousarray(texels.valid).tobytes())
    return h.hexdigest()[:16]


def bake_irradiance(scene, settings, *, repeat_below: float = 0.0, max_repeats: int = 3) -> dict:
    """Bake ``scene`` and reduce the result to what the comparison needs.

    repeat_below : bakes faster than this many seconds are repeated (same seed, same
        result) up to ``max_repeats`` times and the fastest time is kept (timing noise
        on a shared machine only ever adds time).
    Returns dict: E_base (n, 3) float64, E_default (n, 3) float64 (base + every
    contribution at its default weight), valid (n,) bool, texel_key str, seconds
    float (wall time of bake_scene, min over repeats), cpu_seconds float (process CPU
    time of that bake), rays int, n_texels int.
    """
    from uberbake.bake.lightsets import resolve_weight
    from uberbake.bake.pipeline import bake_scene

    seconds = cpu = float("inf")
    for i in range(max(1, max_repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        r = bake_scene(scene, settings)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if dt < seconds:
            seconds, cpu = dt, dc
        if seconds >= repeat_below or i + 1 >= max_repeats:
            break
        del r
    E_base = np.asarray(r["E"], np.float64)
    E_def = E_base.copy()
    for c in r["contributions"]:
        w = resolve_weight(c, None)
        if np.any(w) and len(c.receivers):
            np.add.at(E_def, np.asarray(c.receivers, np.int64), np.asarray(c.E, np.float64) * w[None, :])
    tex = r["texels"]
    out = dict(E_base=E_base, E_default=E_def, valid=np.asarray(tex.valid, bool), texel_key=_texel_key(tex),
               seconds=seconds, cpu_seconds=cpu, rays=int(r["rays_traced"]), n_texels=int(tex.n))
    del r
    return out


# -- the reference ----------------------------------------------------------------------------
def _source_hash() -> str:
    h = hashlib.sha256()
    for p in sorted(glob.glob(os.path.join(ROOT, "uberbake", "**", "*.py"), recursive=True)):
        h.update(os.path.relpath(p, ROOT).encode())
        with open(p, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def reference_key(scene, density: float, ref: dict, k: int) -> tuple[str, str]:
    """(key without sources, source hash) of a reference."""
    spec = json.dumps(dict(input=scene.input_hash, density=density, ref=ref, k=k, seed0=REF_SEED0),
                      sort_keys=True)
    return hashlib.sha256(spec.encode()).hexdigest()[:16], _source_hash()


def load_or_bake_reference(name: str, scene, density: float, ref: dict, k: int, *, cache_dir: str = CACHE,
                           reuse_stale: bool = False, log=print) -> dict:
    """The reference of one stage: mean and spread of ``k`` bakes at ``ref`` settings (cached).

    Returns dict: E_default, E_base (n, 3) float64 means; var_default, var_base (n,)
    float64 variance of the *mean's* luminance (sample variance / k); valid, texel_key,
    seconds (total bake time of the k bakes), rays, from_cache.
    """
    from uberbake.settings import BakeSettings

    key, src = reference_key(scene, density, ref, k)
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"accuracy-ref-{name}-{key}-{src}.npz")
    candidates = [path] + (sorted(glob.glob(os.path.join(cache_dir, f"accuracy-ref-{name}-{key}-*.npz")),
                                  key=os.path.getmtime, reverse=True) if reuse_stale else [])
    for p in candidates:
        if os.path.exists(p):
            with np.load(p, allow_pickle=False) as z:
                d = {f: z[f] for f in z.files}
            d["texel_key"] = str(d["texel_key"])
            d["seconds"] = float(d["seconds"])
            d["rays"] = int(d["rays"])
            d["from_cache"] = os.path.basename(p)
            return d
    runs = []
    for i in range(k):
        s = BakeSettings.from_preset("ultra", texels_per_metre=density, seed=REF_SEED0 + i, **ref)
        t = time.perf_counter()
        runs.append(bake_irradiance(scene, s))
        log(f"  reference {name} {i + 1}/{k}: {time.perf_counter() - t:.1f} s")
        if runs[-1]["texel_key"] != runs[0]["texel_key"]:
            raise RuntimeError(f"{name}: the reference bakes disagree on the texels (non-deterministic atlas?)")
    d = dict(valid=runs[0]["valid"], texel_key=np.array(runs[0]["texel_key"]),
             seconds=np.array(sum(r["seconds"] for r in runs)), rays=np.array(sum(r["rays"] for r in runs)))
    for which in ("default", "base"):
        stack = np.stack([r[f"E_{which}"] for r in runs])          # (k, n, 3)
        d[f"E_{which}"] = stack.mean(axis=0)
        lum = stack @ LUMA                                          # (k, n)
        d[f"var_{which}"] = lum.var(axis=0, ddof=1) / k if k > 1 else np.zeros(lum.shape[1])
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **d)
    os.replace(tmp, path)
    d["texel_key"] = str(d["texel_key"])
    d["seconds"] = float(d["seconds"])
    d["rays"] = int(d["rays"])
    d["from_cache"] = None
    return d


# -- errors -----------------------------------------------------------------------------------
def irradiance_errors(E: np.ndarray, E_ref: np.ndarray, valid: np.ndarray, ref_var: np.ndarray | None = None
                      ) -> dict:
    """Luminance errors of ``E`` against ``E_ref`` over the ``valid`` texels.

    E, E_ref : (n, 3) float irradiance. valid : (n,) bool. ref_var : (n,) float variance of
    the reference's luminance (its own noise), subtracted from the MSE when given.
    Returns dict of floats: rmse (noise-corrected), rmse_raw, nrmse (rmse / mean Y_ref),
    p95_rel, max_rel, median_rel, ref_floor_nrmse (the reference's own nRMSE), mean_ref.
    """
    v = np.asarray(valid, bool)
    y = np.asarray(E, np.float64)[v] @ LUMA
    yr = np.asarray(E_ref, np.float64)[v] @ LUMA
    if y.size == 0:
        raise ValueError("no valid texels to compare")
    mse = float(np.mean((y - yr) ** 2))
    floor_var = float(np.mean(np.asarray(ref_var)[v])) if ref_var is not None else 0.0
    mean_ref = float(np.mean(yr))
    denom_floor = REL_FLOOR * float(np.median(yr))
    denom = np.maximum(yr, denom_floor)
    denom = np.where(denom > 0, denom, 1.0)      # an all-black reference: absolute error
    rel = np.abs(y - yr) / denom
    rmse = float(np.sqrt(max(mse - floor_var, 0.0)))
    scale = mean_ref if mean_ref > 0 else 1.0
    return dict(rmse=rmse, rmse_raw=float(np.sqrt(mse)), nrmse=rmse / scale, p95_rel=float(np.percentile(rel, 95)),
                max_rel=float(rel.max()), median_rel=float(np.median(rel)),
                ref_floor_nrmse=float(np.sqrt(floor_var)) / scale, mean_ref=mean_ref)


def pareto_frontier(times, errors, margin: float = DOMINANCE_MARGIN) -> np.ndarray:
    """(m,) bool: points no other point dominates.

    Q dominates P when t_Q <= t_P and e_Q <= e_P and Q is better than P by more than
    ``margin`` (relative) on at least one of the two (so timing noise alone does not
    push a point off the frontier).
    """
    t = np.asarray(times, np.float64)
    e = np.asarray(errors, np.float64)
    on = np.ones(t.size, bool)
    for p in range(t.size):
        better = (t <= t[p]) & (e <= e[p]) & ((t < (1 - margin) * t[p]) | (e < (1 - margin) * e[p]))
        better[p] = False
        on[p] = not better.any()
    return on


def mark_frontier(rows: list[dict]) -> None:
    """Set ``frontier`` on each row (in place).

    Rows with the same (gather, light, bounces) are the same computation with the
    same seed (identical errors), so they are one point, timed by the fastest of
    them: otherwise timing noise on a shared machine would put one copy on the
    frontier and the other off it.
    """
    key = lambda r: (r["gather_samples"], r["light_samples"], r["max_bounces"])  # noqa: E731
    best = {}
    for r in rows:
        best[key(r)] = min(best.get(key(r), float("inf")), r["seconds"])
    on = pareto_frontier([best[key(r)] for r in rows], [r["nrmse"] for r in rows])
    for r, f in zip(rows, on):
        r["frontier"] = bool(f)


def loglog_slope(x, y) -> float:
    """Least-squares slope of log y against log x (NaN when fewer than 2 usable points)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    ok = (x > 0) & (y > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


# -- the run ----------------------------------------------------------------------------------
def run_stage(name: str, path: str, density: float, configs: list[dict], ref: dict, k: int, *,
              reuse_stale: bool = False, log=print) -> dict:
    from uberbake.settings import BakeSettings
    from uberbake.usd_io.read import read_stage

    scene = read_stage(os.path.join(ROOT, path))
    log(f"{name}: texels at {density:g}/m; reference {ref} x{k}")
    # warm-up (fills the unwrap cache so the first timed bake does not pay for xatlas)
    warm = bake_irradiance(scene, BakeSettings.from_preset("draft", texels_per_metre=density, gather_samples=4,
                                                           light_samples=1, max_bounces=1))
    reference = load_or_bake_reference(name, scene, density, ref, k, reuse_stale=reuse_stale, log=log)
    if reference["texel_key"] != warm["texel_key"]:
        raise RuntimeError(f"{name}: the texels differ from the cached reference's; delete {CACHE} and rerun")
    rows = []
    for c in configs:
        s = BakeSettings.from_preset(c["quality"], texels_per_metre=density, gather_samples=c["gather_samples"],
                                     light_samples=c["light_samples"], max_bounces=c["max_bounces"])
        b = bake_irradiance(scene, s, repeat_below=REPEAT_BELOW)
        if b["texel_key"] != reference["texel_key"]:
            raise RuntimeError(f"{name}/{c['name']}: texels differ from the reference's")
        err = irradiance_errors(b["E_default"], reference["E_default"], reference["valid"], reference["var_default"])
        err_base = irradiance_errors(b["E_base"], reference["E_base"], reference["valid"], reference["var_base"])
        rows.append(dict(c, seconds=b["seconds"], cpu_seconds=b["cpu_seconds"], rays=b["rays"], **err,
                         base={kk: err_base[kk] for kk in ("nrmse", "p95_rel", "max_rel")}))
        log(f"  {c['name']:>7}: {b['seconds']:6.2f} s  nRMSE {err['nrmse']:.4f}  p95 {err['p95_rel']:.4f}  "
            f"max {err['max_rel']:.3f}")
    mark_frontier(rows)
    g = [r for r in rows if r["series"] == "gather sweep"]
    return dict(name=name, path=path, density=density, n_texels=warm["n_texels"],
                n_valid=int(reference["valid"].sum()), reference=dict(settings=ref, k=k,
                seconds=reference["seconds"], rays=reference["rays"], from_cache=reference["from_cache"],
                floor_nrmse=rows[0]["ref_floor_nrmse"] if rows else float("nan")),
                slope_samples=loglog_slope([r["gather_samples"] for r in g], [r["nrmse"] for r in g]),
                slope_rays=loglog_slope([r["rays"] for r in g], [r["nrmse"] for r in g]),
                slope_time=loglog_slope([r["seconds"] for r in g], [r["nrmse"] for r in g]),
                rows=rows)


def plot(results: list[dict], out_path: str) -> None:
    try:
        import matplotlib
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit("accuracy.py: matplotlib is needed for the plot: pip install matplotlib "
                         "(or the project's 'bench' extra), or run without --write-docs") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results), 4.6), squeeze=False)
    styles = {"gather sweep": ("o-", "C0"), "bounce sweep": ("s", "C2"), "light sweep": ("^", "C4"),
              "previous preset": ("X", "C7")}
    for ax, res in zip(axes[0], results):
        rows = res["rows"]
        for series, (fmt, col) in styles.items():
            pts = [r for r in rows if r["series"] == series]
            if pts:
                ax.plot([r["seconds"] for r in pts], [r["nrmse"] for r in pts], fmt, color=col, ms=5,
                        label=series, alpha=0.8)
                for r in pts:
                    ax.annotate(r["name"], (r["seconds"], r["nrmse"]), fontsize=6, color=col,
                                xytext=(3, -8), textcoords="offset points")
        front = sorted((r for r in rows if r["frontier"]), key=lambda r: r["seconds"])
        if front:
            ax.step([r["seconds"] for r in front], [r["nrmse"] for r in front], "k--", where="post", lw=0.8,
                    label="frontier")
        for r in rows:
            if r["series"] == "preset":
                ax.plot(r["seconds"], r["nrmse"], "*", color="C3", ms=13, mec="k", mew=0.6)
                ax.annotate(r["name"], (r["seconds"], r["nrmse"]), fontsize=8, weight="bold",
                            xytext=(5, 4), textcoords="offset points")
        fl = res["reference"]["floor_nrmse"]
        if fl > 0:
            ax.axhline(fl, color="0.5", ls=":", lw=0.8, label="reference noise")
        ax.set_xscale("log")
        ax.set_yscale("log")
        from matplotlib.ticker import NullFormatter
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("bake time (s)")
        ax.set_ylabel("nRMSE of irradiance (luminance)")
        ax.set_title(f"{res['name']} ({res['n_texels']} texels, {res['density']:g}/m)", fontsize=10)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(out_path), exist_ok=True)
    tmp = out_path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out_path)


def tables(results: list[dict]) -> str:
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {platform.machine()} / {os.cpu_count()} cores "
             f"(shared), serial, Python {platform.python_version()}.", ""]
    for res in results:
        ref = res["reference"]
        lines += [f"### {res['name']} (`{res['path']}`, {res['density']:g} texels/m, {res['n_texels']} texels, "
                  f"{res['n_valid']} valid)", "",
                  f"Reference: {ref['k']} bakes at {ref['settings']['gather_samples']} gather / "
                  f"{ref['settings']['light_samples']} light samples, up to {ref['settings']['max_bounces']} "
                  f"bounces; {ref['rays'] / 1e6:.0f} M rays, {ref['seconds']:.0f} s "
                  f"(cost of the one-time bake); its own noise: nRMSE {ref['floor_nrmse']:.4f}. "
                  f"Gather-sweep log-log slope of nRMSE: {res['slope_samples']:.2f} in samples per texel, "
                  f"{res['slope_rays']:.2f} in rays traced, {res['slope_time']:.2f} in time.", "",
                  "| config | gather | light | bounces | rays (M) | time (s) | RMSE | nRMSE | p95 rel | max rel "
                  "| base nRMSE | frontier |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|"]
        for r in res["rows"]:
            nm = f"**{r['name']}**" if r["series"] == "preset" else r["name"]
            lines.append(f"| {nm} | {r['gather_samples']} | {r['light_samples']} | {r['max_bounces']} | "
                         f"{r['rays'] / 1e6:.1f} | {r['seconds']:.2f} | {r['rmse']:.4g} | {r['nrmse']:.4f} | "
                         f"{r['p95_rel']:.4f} | {r['max_rel']:.3f} | {r['base']['nrmse']:.4f} | "
                         f"{'yes' if r['frontier'] else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def write_docs(results: list[dict]) -> None:
    plot(results, PLOT)
    body = tables(results)
    text = open(DOC).read() if os.path.exists(DOC) else f"# Accuracy\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    a, rest = text.split(BEGIN, 1)
    _, b = rest.split(END, 1)
    tmp = DOC + ".tmp"
    with open(tmp, "w") as f:
        f.write(f"{a}{BEGIN}\n{body}\n{END}{b}")
    os.replace(tmp, DOC)


def quick_check(res: dict) -> list[str]:
    """Failures of the --quick run: the error must fall as samples rise."""
    by = {r["name"]: r for r in res["rows"]}
    bad = []
    for lo, hi in (("draft", "medium"), ("g16", "g64"), ("g64", "g256")):
        if not by[lo]["nrmse"] > by[hi]["nrmse"]:
            bad.append(f"nRMSE({lo}) = {by[lo]['nrmse']:.4f} is not above nRMSE({hi}) = {by[hi]['nrmse']:.4f}")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="accuracy.py", description="Bake time against irradiance error.")
    ap.add_argument("--quick", action="store_true", help="Cornell box only, small reference (< 1 min)")
    ap.add_argument("--write-docs", action="store_true", help="write docs/accuracy.md tables and the PNG plot")
    ap.add_argument("--stages", nargs="+", choices=list(STAGES), default=list(STAGES),
                    help="stages to measure (default: all)")
    ap.add_argument("--reuse-stale", action="store_true",
                    help="accept a cached reference baked by other uberbake sources")
    ap.add_argument("--json", default=os.path.join(CACHE, "accuracy-results.json"), help="where to dump numbers")
    ap.add_argument("--from-json", metavar="JSON", help="skip the bakes: re-derive frontier, tables and plot "
                    "from a previous run's JSON")
    args = ap.parse_args(argv)
    if args.write_docs and args.quick:
        ap.error("--write-docs needs the full run (drop --quick)")
    if args.write_docs:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("accuracy.py: matplotlib is needed for --write-docs: pip install matplotlib "
                  "(the project's 'bench' extra)", file=sys.stderr)
            return 2

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    results = []
    if args.from_json:
        with open(args.from_json) as f:
            results = json.load(f)
        for res in results:
            mark_frontier(res["rows"])
        print(tables(results))
        if args.write_docs:
            write_docs(results)
            log(f"wrote {DOC} and {PLOT}")
        return 0
    todo = [("cornell_box", QUICK, True)] if args.quick else [(n, STAGES[n], False) for n in args.stages]
    for name, st, quick in todo:
        configs = sweep_configs(st["presets"], st["max_gather"], quick=quick)
        results.append(run_stage(name, st["path"], st["density"], configs, st["reference"], st["k"],
                                 reuse_stale=args.reuse_stale, log=log))
    print(tables(results))
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    if args.write_docs:
        write_docs(results)
        log(f"wrote {DOC} and {PLOT}")
    log(f"total {time.perf_counter() - t0:.0f} s")
    if args.quick:
        bad = quick_check(results[0])
        for b in bad:
            print(f"accuracy.py: {b}", file=sys.stderr)
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
