"""The error the baker reports is calibrated (uberbake/bake/error.py, docs/error-estimate.md).

Each bake estimates a standard error per texel from the spread of its own samples.
Against a closed form, or a converged reference on the same texels, the true error
must lie within 2 estimated standard errors for at least 90% of the texels, and the
estimate must not be absurdly conservative (at most 99.9% within 2 se, and the ratio
mean(err^2) / mean(se^2) and mean((err/se)^2) in [0.5, 2]). Against a noisy reference the reference's own
estimated variance is added (se^2 = se_bake^2 + se_ref^2).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

import bake_stages as bs
from uberbake.bake.error import (LUMA, bounce_tail, contrast_plan, estimate_texel_error, pool_variance,
                                 strata_contrasts, strata_variance, texel_variance)
from uberbake.settings import BakeSettings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- the bake, with its pieces --------------------------------------------------------------
def bake_with_error(scene, settings, pool=True):
    """``pipeline.bake_scene``'s base bake (no light sets, doors or probes), keeping the pieces.

    Same calls and seeds as the pipeline with ``direct_light`` unculled (checked in
    ``test_pieces_match_bake_scene``). Returns dict E, var (n,3), var_lum (n,) (pooled
    unless ``pool`` is False), se, summary, texels, res, transport, L_out.
    """
    from uberbake.bake.direct import direct_light, sky_radiance
    from uberbake.bake.pipeline import _shadow_tracers
    from uberbake.bake.texels import rasterize_texels
    from uberbake.bake.transport import build_transport, solve_bounces
    from uberbake.bake.unwrap import build_atlas
    from uberbake.raytrace import RayTracer

    gather_rng, light_rng = [np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(2)]
    atlas = build_atlas(scene, settings)
    casters = np.array([m.casts_shadows for m in scene.meshes], bool)
    tracer = RayTracer(scene.tri_vertices, include=casters[scene.tri_mesh], diagonal=scene.diagonal)
    texels = rasterize_texels(scene, atlas, tracer=tracer)
    receiver_mesh = scene.tri_mesh[texels.tri]
    domes = [i for i, lt in enumerate(scene.lights) if lt.kind == "dome"]
    baked = [i for i, lt in enumerate(scene.lights) if lt.kind != "dome" and lt.direct == "baked"]
    runtime = [i for i, lt in enumerate(scene.lights) if lt.kind != "dome" and lt.direct != "baked"]
    dome_lights = [scene.lights[i] for i in domes]
    sky = (lambda d: sky_radiance(dome_lights, d)) if dome_lights else None
    dome_runtime = bool(domes) and all(scene.lights[i].direct != "baked" for i in domes)
    transport = build_transport(tracer, scene, atlas, texels, texels.position, texels.normal, texels.geo_normal,
                                n_rays=settings.gather_samples, rng=gather_rng, sky=sky, sh_order=settings.sh_order)
    shadow_tracers = _shadow_tracers(scene, tracer, range(len(scene.lights)))
    E_baked, E_rt, E_var = (np.zeros((texels.n, 3)) for _ in range(3))
    for ids, acc, is_baked in ((baked, E_baked, True), (runtime, E_rt, False)):
        if not ids:
            continue
        d = direct_light(scene.lights, ids, tracer, texels.position, texels.normal, receiver_mesh,
                         n_samples=settings.light_samples, rng=light_rng, shadow_tracers=shadow_tracers,
                         sh_order=settings.sh_order, geo_normals=texels.geo_normal, include_dome=False)
        acc += d.E
        if is_baked:
            E_var += d.E_var
    not_stored = E_rt + (transport.sky_E if dome_runtime else 0.0)
    res = solve_bounces(transport, texels.albedo, E_baked + E_rt, max_bounces=settings.max_bounces,
                        tolerance=settings.bounce_tolerance)
    E = np.maximum(res.E_total - not_stored, 0.0)
    var, var_lum = texel_variance(transport, res.L_out, E_var, include_sky=not dome_runtime)
    if pool:
        var, var_lum = pool_variance(var, texels), pool_variance(var_lum, texels)
    se, summary = estimate_texel_error(transport, res.L_out, E_var, E=E, texels=texels, pool_radius=int(pool),
                                       include_sky=not dome_runtime, per_bounce_energy=res.per_bounce_energy)
    return dict(E=E, var=var, var_lum=var_lum, se=se, summary=summary, texels=texels, res=res,
                transport=transport, L_out=res.L_out)


def calibration(err, var, valid=None):
    """Figures of err (m,) against estimated variances var (m,): fraction within 2 se, ratios."""
    v = np.ones(err.shape, bool) if valid is None else valid
    err, var = err[v], var[v]
    se = np.sqrt(var)
    z2 = err ** 2 / np.maximum(var, 1e-300)
    return dict(within2=float(np.mean(np.abs(err) <= 2 * se)), ms_ratio=float(np.mean(err ** 2) / np.mean(var)),
                mean_z2=float(np.mean(z2)), median_z2=float(np.median(z2)), n=int(err.size))


def assert_calibrated(c, what):
    assert 0.90 <= c["within2"] <= 0.999, (what, c)
    assert 0.5 <= c["ms_ratio"] <= 2.0 and 0.5 <= c["mean_z2"] <= 2.0, (what, c)


def disk_exact(texels, light, r, h):
    """E = pi L F, F = 1/2 [1 - (h^2 + q^2 - r^2) / sqrt((h^2 + q^2 + r^2)^2 - 4 q^2 r^2)] for a
    point at lateral distance q from the axis of a parallel disk (radius r, height h) facing it."""
    L = np.asarray(light.radiance, float) * float(light.diffuse)
    p = np.asarray(texels.position, float)
    q2 = p[:, 0] ** 2 + p[:, 2] ** 2
    hh = (h - p[:, 1]) ** 2
    F = 0.5 * (1.0 - (hh + q2 - r * r) / np.sqrt((hh + q2 + r * r) ** 2 - 4.0 * q2 * r * r))
    return np.pi * F[:, None] * L[None, :]


def sky_court(folder, *, name="court.usda"):
    """A grey floor (4 x 4) with two grey boxes on it under a constant dome (sky through gather misses)."""
    from uberbake.usd_io import shapes

    stage, path = bs.new_stage(folder, name)
    grey = shapes.add_preview_material(stage, "/World/Looks/Grey", (0.6, 0.5, 0.4))
    shapes.add_quad(stage, "/World/Floor", [(-2, 0, 2), (2, 0, 2), (2, 0, -2), (-2, 0, -2)], material=grey)
    shapes.add_box_mesh(stage, "/World/A", (-1.0, 0.0, -1.0), (0.0, 1.5, 0.2), material=grey)
    shapes.add_box_mesh(stage, "/World/B", (0.4, 0.0, 0.3), (1.2, 0.6, 1.1), material=grey)
    shapes.add_light(stage, "/World/Sky", "dome", intensity=1.0, color=(0.8, 0.9, 1.0))
    stage.Save()
    return path


# -- the estimator --------------------------------------------------------------------------
@pytest.mark.parametrize("k", [2, 3, 5, 12, 16, 17, 64])
def test_contrasts_match_their_plan_and_cancel_trends(k):
    """The strided contrasts equal the documented index plan; a grid's cancel any additive trend."""
    rng = np.random.default_rng(k)
    x = rng.random((7, k, 3))
    idx, signs, norm = contrast_plan(k)
    assert np.allclose(strata_contrasts(x), (x[:, idx] * signs[None, None, :, None]).sum(2))
    assert len(np.unique(idx)) == idx.size                      # disjoint blocks
    j = np.arange(k)
    from uberbake.sampling import _grid_shape
    shape = _grid_shape(k)
    if shape is not None and min(shape) >= 2:
        a, b = shape
        trend = (np.sin(j // b) + 3.0 * np.cos(j % b))[None, :, None]   # f(ix) + g(iy)
        assert np.abs(strata_contrasts(np.broadcast_to(trend, (1, k, 1)))).max() < 1e-12


@pytest.mark.parametrize("k", [16, 64, 17])
def test_strata_variance_is_calibrated_for_iid_and_stratified(k):
    """Unbiased for iid samples; within [0.8, 1.6] of the true variance of a jittered-grid mean of
    a smooth integrand, where the plain sample variance is several times too large."""
    from uberbake.sampling import stratified_2d

    rng = np.random.default_rng(1)
    m = 4000
    iid = rng.normal(2.0, 3.0, (m, k, 1))
    est = strata_variance(iid).mean()
    assert est == pytest.approx(9.0 / k, rel=4 * np.sqrt(2.0 / (m * max(k // 4, 1))))
    u = stratified_2d(m, k, rng)
    f = (np.exp(u[..., 0]) * (1.0 + np.sin(3.0 * u[..., 1])))[..., None]      # smooth
    true = f.mean(1).var(axis=0, ddof=1)[0]
    ratio = strata_variance(f).mean() / true
    plain = (f.var(1, ddof=1) / k).mean() / true
    if k == 17:                 # no near-square grid: a Latin hypercube, estimated like iid (conservative)
        assert ratio >= 1.0 and ratio == pytest.approx(plain, rel=0.2), (ratio, plain)
    else:
        assert 0.8 <= ratio <= 1.6 and plain > 3.0, (ratio, plain)


def test_one_sample_is_a_full_error_and_delta_lights_none():
    from uberbake.bake.direct import direct_light
    from uberbake.raytrace import RayTracer
    from uberbake.scene import Light

    x = np.array([[[2.0, 0.0, 1.0]]])
    assert np.array_equal(strata_variance(x), x[:, 0] ** 2)
    m = np.eye(4)
    sun = Light(path="/sun", kind="distant", world_from_light=m, radiance=np.ones(3), angle=0.0)
    d = direct_light([sun], [0], RayTracer(np.zeros((0, 3, 3))), np.zeros((4, 3)), np.tile([0.0, 0.0, 1.0], (4, 1)),
                     np.zeros(4, int), n_samples=16, rng=np.random.default_rng(0))
    assert d.E[:, 0] == pytest.approx(1.0) and np.array_equal(d.E_var, np.zeros((4, 3)))


def test_bounce_tail_geometric():
    e = [1.0, 0.5, 0.25]
    assert bounce_tail(e) == pytest.approx(0.25 / 1.75)          # 0.25 + 0.125 + ... = 0.25 left
    assert bounce_tail([1.0]) == 0.0 and bounce_tail([1.0, 2.0]) == 0.0


def test_emission_contrasts_are_the_per_ray_ones(tmp_path):
    """In a closed emissive furnace every ray sees Le, so the stored contrasts are those of N w0 Le."""
    from uberbake.usd_io.read import read_stage

    scene = read_stage(bs.furnace(tmp_path, rho=0.5, Le=1.0))
    b = bake_with_error(scene, BakeSettings.from_preset("draft", texels_per_metre=2.0, gather_samples=16))
    t = b["transport"]
    assert t.sky_contrast is None and t.emission_contrast.shape == (t.n_receivers, 4, 3)
    x = t.n_rays * t.ray_w[:, 0, :, None].astype(np.float64) * np.ones(3)
    assert np.allclose(t.emission_contrast, strata_contrasts(x), rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(b["se"])) and b["se"].min() > 0


def test_pieces_match_bake_scene():
    """The test's bake is the pipeline's bake, and the summary's figures are sane.

    Identical bits while the pipeline calls ``direct_light`` as here; a statistically
    equal bake when it culls lights per receiver (another rng stream). Once the pipeline
    stores ``se`` it must agree with the pieces' estimate.
    """
    from uberbake.bake.pipeline import bake_scene
    from uberbake.usd_io.read import read_stage

    scene = read_stage(os.path.join(ROOT, "stages", "cornell_box.usda"))
    s = BakeSettings.from_preset("draft", texels_per_metre=2.0)
    ref = bake_scene(scene, s)
    b = bake_with_error(scene, s)
    d = (ref["E"] - b["E"]) @ LUMA
    assert np.mean(d ** 2) <= 3.0 * np.mean(b["var_lum"]), (np.mean(d ** 2), np.mean(b["var_lum"]))
    if "se" in ref:                                       # once the pipeline stores it
        assert ref["se"].shape == b["se"].shape and np.all(np.isfinite(ref["se"]))
        assert 0.7 <= np.mean(ref["se"] ** 2) / np.mean(b["se"] ** 2) <= 1.4
        assert ref["stats"]["relative_error_estimate"] == pytest.approx(
            b["summary"]["relative_error_estimate"], rel=0.2)
    sm = b["summary"]
    assert 0.01 < sm["relative_error_estimate"] < 0.2 and 0.0 < sm["direct_variance_share"] < 1.0
    assert all(np.isfinite(v) for v in sm.values())


# -- calibration: closed forms and converged references on the same texels -------------------
def test_disk_light_closed_form_calibrated(tmp_path):
    """Black floor under a disk light: E has a closed form at every texel (direct only)."""
    from uberbake.usd_io.read import read_stage

    r, h = 0.5, 1.0
    scene = read_stage(bs.floor_with_light(tmp_path, "disk", radius=r, height=h, intensity=1.0))
    for ls in (4, 16):
        b = bake_with_error(scene, BakeSettings.from_preset("draft", texels_per_metre=8.0, light_samples=ls))
        err = (b["E"] - disk_exact(b["texels"], scene.lights[0], r, h)) @ LUMA
        assert_calibrated(calibration(err, b["var_lum"], b["texels"].valid), f"disk, {ls} light samples")
    # without pooling the per-texel estimate has ~N/4 degrees of freedom: still unbiased on average
    b = bake_with_error(scene, BakeSettings.from_preset("draft", texels_per_metre=8.0, light_samples=16), pool=False)
    err = (b["E"] - disk_exact(b["texels"], scene.lights[0], r, h)) @ LUMA
    c = calibration(err, b["var_lum"], b["texels"].valid)
    assert 0.5 <= c["ms_ratio"] <= 2.0 and c["within2"] > 0.8, c


def _against_reference(scene, density, ref_gather, runs):
    spec = dict(texels_per_metre=density, max_bounces=64, bounce_tolerance=1e-7)
    ref = bake_with_error(scene, BakeSettings.from_preset("draft", gather_samples=ref_gather, light_samples=256,
                                                          seed=123, **spec))
    out = []
    for g, ls in runs:
        b = bake_with_error(scene, BakeSettings.from_preset("draft", gather_samples=g, light_samples=ls, **spec))
        assert b["texels"].n == ref["texels"].n and np.array_equal(b["texels"].position, ref["texels"].position)
        err = (b["E"] - ref["E"]) @ LUMA
        c = calibration(err, b["var_lum"] + ref["var_lum"], b["texels"].valid)
        assert_calibrated(c, (scene.stage_path, g, ls))
        # the bake-wide figure predicts the measured nRMSE (reference noise taken out)
        v = b["texels"].valid
        y_ref = ref["E"][v] @ LUMA
        nrmse = np.sqrt(max(np.mean(err[v] ** 2) - np.mean(ref["var_lum"][v]), 0.0)) / y_ref.mean()
        assert 0.7 <= b["summary"]["relative_error_estimate"] / nrmse <= 1.4, (b["summary"], nrmse)
        out.append((c, b["summary"]["relative_error_estimate"], nrmse))
    return out


def test_furnace_calibrated(tmp_path):
    """Emission + reflection through the gather rays (no lights), against a 1024-ray bake."""
    from uberbake.usd_io.read import read_stage

    _against_reference(read_stage(bs.furnace(tmp_path, rho=0.5, Le=1.0)), 4.0, 1024, [(16, 4), (64, 16)])


def test_cornell_calibrated():
    """Direct rect light + 64 bounces of gather, against a 1024-ray / 256-sample bake."""
    from uberbake.usd_io.read import read_stage

    _against_reference(read_stage(os.path.join(ROOT, "stages", "cornell_box.usda")), 2.0, 1024, [(64, 16)])


def test_sky_calibrated(tmp_path):
    """Dome light through escaping gather rays and its bounces, against a 1024-ray bake."""
    from uberbake.usd_io.read import read_stage

    _against_reference(read_stage(sky_court(tmp_path)), 4.0, 1024, [(64, 16)])
