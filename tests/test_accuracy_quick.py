"""CI-sized checks of benchmarks/accuracy.py: error metrics, frontier, and error falling with samples."""
from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def acc():
    spec = importlib.util.spec_from_file_location("accuracy_bench", os.path.join(ROOT, "benchmarks", "accuracy.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_relative_error_floor_and_noise_correction(acc):
    # luminance of grey (v, v, v) is v: reference 10 everywhere but one black texel
    ref = np.full((5, 3), 10.0)
    ref[4] = 0.0
    E = ref + np.array([1.0, -1.0, 0.0, 2.0, 0.05])[:, None]
    e = acc.irradiance_errors(E, ref, np.ones(5, bool))
    floor = acc.REL_FLOOR * 10.0                     # 1% of the median reference (10)
    assert e["max_rel"] == pytest.approx(max(0.2, 0.05 / floor))
    assert np.isfinite(e["max_rel"])
    assert e["rmse"] == pytest.approx(np.sqrt((1 + 1 + 0 + 4 + 0.0025) / 5))
    assert e["nrmse"] == pytest.approx(e["rmse"] / 8.0)
    # a known reference variance is taken out of the MSE, never below zero
    e2 = acc.irradiance_errors(E, ref, np.ones(5, bool), ref_var=np.full(5, 0.5))
    assert e2["rmse"] == pytest.approx(np.sqrt((6.0025 / 5) - 0.5))
    e3 = acc.irradiance_errors(E, ref, np.ones(5, bool), ref_var=np.full(5, 100.0))
    assert e3["rmse"] == 0.0
    # invalid texels are ignored
    e4 = acc.irradiance_errors(E, ref, np.array([True, True, True, False, False]))
    assert e4["max_rel"] == pytest.approx(0.1)


def test_pareto_frontier_and_slope(acc):
    t = [1.0, 2.0, 4.0, 2.1, 1.05]
    e = [0.1, 0.05, 0.02, 0.2, 0.098]
    on = acc.pareto_frontier(t, e)
    # (2.1, 0.2) is dominated by (2.0, 0.05); (1.05, 0.098) is within the 10% margin of (1.0, 0.1)
    assert on.tolist() == [True, True, True, False, True]
    n = np.array([16, 64, 256, 1024])
    assert acc.loglog_slope(n, 3.0 * n ** -0.5) == pytest.approx(-0.5)
    assert np.isnan(acc.loglog_slope([1.0], [1.0]))


def _cornell(acc):
    from uberbake.usd_io.read import read_stage

    return read_stage(os.path.join(ROOT, "stages", "cornell_box.usda"))


def test_error_falls_with_samples_cornell(acc, tmp_path):
    """Cornell box at 4 texels/m: a 1024-ray reference, then draft > medium and g16 > g64 > g256.

    (Not 2 texels/m: there a few texels straddling the blocks' bases vary ~2x between
    seeds even at 1024 rays and dominate the RMSE; see docs/accuracy.md.)
    """
    from uberbake.settings import BakeSettings

    scene = _cornell(acc)
    density = 4.0
    ref_spec = dict(gather_samples=1024, light_samples=512, max_bounces=32, bounce_tolerance=1e-6)
    ref = acc.load_or_bake_reference("cornell_test", scene, density, ref_spec, 1, cache_dir=str(tmp_path),
                                     log=lambda *_: None)
    assert ref["from_cache"] is None
    again = acc.load_or_bake_reference("cornell_test", scene, density, ref_spec, 1, cache_dir=str(tmp_path),
                                       log=lambda *_: None)
    assert again["from_cache"] is not None and np.array_equal(again["E_default"], ref["E_default"])
    assert np.all(np.isfinite(ref["E_default"])) and ref["E_default"].max() > 0

    def err(**kw):
        b = acc.bake_irradiance(scene, BakeSettings.from_preset(kw.pop("quality", "medium"),
                                                                texels_per_metre=density, **kw))
        assert b["texel_key"] == ref["texel_key"]      # same density -> same texels
        return acc.irradiance_errors(b["E_default"], ref["E_default"], ref["valid"])["nrmse"]

    draft, medium = err(quality="draft"), err(quality="medium")
    assert draft > 1.5 * medium, (draft, medium)
    g = [err(gather_samples=n, light_samples=n // 4, max_bounces=8) for n in (16, 64, 256)]
    # stratified MC: each 4x in rays should cut the error by ~2x or more; demand 1.4x
    assert g[0] > 1.4 * g[1] and g[1] > 1.4 * g[2], g
    assert g[2] < 0.05, g


@pytest.mark.slow
def test_quick_mode_runs(acc, tmp_path):
    """The benchmark's own --quick mode (Cornell box, ~20-60 s on 2 cores) passes its check."""
    rc = acc.main(["--quick", "--json", str(tmp_path / "r.json")])
    assert rc == 0
    assert (tmp_path / "r.json").exists()
