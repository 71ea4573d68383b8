"""Bake settings and quality presets.

Precedence: command-line options > the stage's UberBakeSettings prim > preset.
Texel density is in texels per **metre**, turned into texels per stage unit with
``metersPerUnit`` so that the same preset gives the same texel size on a stage
authored in centimetres or in metres.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

PRESETS = {
    # gather rays per receiver, light samples per light per receiver, max bounces, texels per metre
    # max_bounces draft/medium 2/4 -> 8, high 8 -> 16: truncation bias dominated their error and
    # put them off the time/error frontier; bounces are cheap (docs/accuracy.md)
    "draft": dict(gather_samples=64, light_samples=16, max_bounces=8, texels_per_metre=4.0),
    "medium": dict(gather_samples=256, light_samples=64, max_bounces=8, texels_per_metre=8.0),
    "high": dict(gather_samples=1024, light_samples=128, max_bounces=16, texels_per_metre=16.0),
    "ultra": dict(gather_samples=4096, light_samples=512, max_bounces=16, texels_per_metre=32.0),
}
DEFAULT_QUALITY = "medium"


@dataclass(frozen=True)
class BakeSettings:
    quality: str = DEFAULT_QUALITY
    gather_samples: int = 256
    light_samples: int = 64
    max_bounces: int = 8
    bounce_tolerance: float = 1e-4     # stop when a bounce adds less than this fraction
    texels_per_metre: float = 8.0
    seed: int = 0
    sh_order: int = 1
    encoding: str = "ahd"              # 'ahd' | 'sh'
    max_page_size: int = 2048
    padding: int = 2
    memory_budget_bytes: int = 16 * 1024**3
    image_dir: str = "lightmaps"

    @classmethod
    def from_preset(cls, quality: str = DEFAULT_QUALITY, **overrides) -> "BakeSettings":
        if quality not in PRESETS:
            raise ValueError(f"unknown quality preset {quality!r} (choose from {', '.join(PRESETS)})")
        base = cls(quality=quality, **PRESETS[quality])
        return replace(base, **{k: v for k, v in overrides.items() if v is not None})

    def texels_per_unit(self, meters_per_unit: float) -> float:
        return self.texels_per_metre * meters_per_unit


def resolve_settings(stage_settings, quality: str | None = None, **cli) -> BakeSettings:
    """Combine CLI options (``cli``, None = not given), the stage's settings and the preset."""
    s = stage_settings
    q = quality or (s.quality if s is not None and s.quality else DEFAULT_QUALITY)
    from_stage = {}
    if s is not None:
        if s.samples:
            from_stage["gather_samples"] = s.samples
        if s.max_bounces is not None and s.max_bounces >= 0:
            from_stage["max_bounces"] = s.max_bounces
        if s.seed is not None:
            from_stage["seed"] = s.seed
        if s.sh_order:
            from_stage["sh_order"] = s.sh_order
        if s.texels_per_unit:
            from_stage["texels_per_metre"] = s.texels_per_unit  # authored per metre
        if s.encoding:
            from_stage["encoding"] = s.encoding
        if s.image_dir:
            from_stage["image_dir"] = s.image_dir
    from_stage = {k: v for k, v in from_stage.items() if v is not None}
    merged = {**from_stage, **{k: v for k, v in cli.items() if v is not None}}
    return BakeSettings.from_preset(q, **merged)
