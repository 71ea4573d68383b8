"""The baker models only what a scene requires: passes, data and sizes follow the stage and settings."""
from __future__ import annotations

import os

import numpy as np

from conftest import STAGES
from uberbake.bake.pipeline import bake_scene, bake_stage
from uberbake.describe import describe_scene
from uberbake.settings import BakeSettings, resolve_settings
from uberbake.usd_io.read import read_stage


def _runs(scene, settings):
    return {p["pass"]: p["runs"] for p in describe_scene(scene, settings)["plan"]["passes"]}


def test_plain_stage_runs_only_the_lightmap_pass(tmp_path):
    scene = read_stage(str(STAGES / "cornell_box.usda"))
    runs = _runs(scene, resolve_settings(scene.settings, "draft"))
    assert runs == {"lightmap": True, "light sets": False, "doors": False, "local grids": False,
                    "global grid": False}
    rep = bake_stage(str(STAGES / "cornell_box.usda"), str(tmp_path / "b.usda"), quality="draft")
    assert rep.contributions == [] and "probes" not in rep.stats
    names = sorted(os.listdir(tmp_path))
    assert names == ["b.usda", "lightmaps"], names       # no sets, probes or asset layers


def test_level_runs_every_pass_it_asks_for(tmp_path):
    scene = read_stage(str(STAGES / "level" / "level.usda"))
    assert all(_runs(scene, resolve_settings(scene.settings, "draft")).values())
    plan = {p["pass"]: p for p in describe_scene(scene, resolve_settings(scene.settings, "draft"))["plan"]["passes"]}
    rep = bake_stage(str(STAGES / "level" / "level.usda"), str(tmp_path / "b.usda"), quality="draft")
    # the plan's probe counts are the estimators' (docs/probes.md), close to what is built
    for kind, key in (("local grids", "llg_probes"), ("global grid", "glg_probes")):
        assert 0.6 < rep.stats[key] / plan[kind]["receivers"] < 1.6, (kind, rep.stats[key], plan[kind])
    kinds = [c.kind for c in rep.contributions]
    assert kinds.count("lightSet") == sum(s.dynamic for s in scene.light_sets)
    assert kinds.count("door") == len(scene.doors)
    assert rep.stats["glg_probes"] > 0 and rep.stats["llg_probes"] > 0
    assert (tmp_path / "b_sets.usdc").exists()


def test_texel_count_follows_density_and_sh_order_follows_settings(tmp_path):
    scene = read_stage(str(STAGES / "cornell_box.usda"))
    a = bake_scene(scene, BakeSettings.from_preset("draft", texels_per_metre=4.0))
    b = bake_scene(scene, BakeSettings.from_preset("draft", texels_per_metre=8.0))
    assert 3.4 < b["texels"].n / a["texels"].n < 4.6         # area-based: x2 density -> ~x4 texels
    assert a["sh"].shape[1] == 4
    c = bake_scene(scene, BakeSettings.from_preset("draft", texels_per_metre=4.0, sh_order=2, encoding="sh"))
    assert c["texels"].n == a["texels"].n and c["sh"].shape[1] == 9
    assert set(c["pages"].channels[0]) == {f"SH{k}.{ch}" for k in range(9) for ch in "RGB"}
    # the L2 bake agrees with the L1 bake along the normal (same E_n)
    np.testing.assert_allclose(c["E"], a["E"], rtol=0.05, atol=1e-3 * a["E"].max())
