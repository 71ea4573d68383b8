"""Plain result records of a bake (no USD): what the writer and the reports consume."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LightmapPages:
    """Encoded, dilated lightmap pages.

    channels : list over pages of dict channel name -> (H, W) float32 image
        (names as in docs/encoding.md, e.g. 'A.R', 'En.G', 'D.X' or 'L00.R'...).
    encoding : 'ahd' | 'sh'.
    """

    channels: list
    encoding: str


@dataclass
class BakeReport:
    """What a bake did: counts, timings, the files it wrote."""

    stage_path: str
    out_path: str
    lit_path: str | None
    image_paths: list
    n_texels: int
    n_valid_texels: int
    n_pages: int
    page_sizes: list
    utilisation: list
    rays_traced: int
    bounces_done: int
    per_bounce_energy: list
    settings: dict
    times: dict = field(default_factory=dict)
    diagnostics: tuple = ()
    stats: dict = field(default_factory=dict)
    contributions: list = field(default_factory=list)

    def summary(self, times: dict | None = None) -> str:
        t = times or self.times
        lines = [
            f"baked {self.stage_path} -> {self.out_path}",
            f"  texels      {self.n_texels:,} ({self.n_valid_texels:,} valid) on {self.n_pages} page(s) "
            f"{', '.join(f'{w}x{h}' for w, h in self.page_sizes)}; utilisation "
            f"{', '.join(f'{u * 100:.0f}%' for u in self.utilisation)}",
            f"  rays        {self.rays_traced:,}",
            f"  bounces     {self.bounces_done} (energy added per bounce: "
            f"{', '.join(f'{e:.3g}' for e in self.per_bounce_energy)})",
        ]
        for c in self.contributions:
            pv = getattr(c, "probes", None)
            probes = "" if pv is None else f"; probes {pv.n_llg:,} LLG + {pv.n_glg:,} GLG stored"
            lines.append(f"  {c.kind:<10}  {c.path}: {c.n_receivers:,} receivers stored "
                         f"({c.dropped_fraction * 100:.2f}% of its energy dropped){probes}, {c.seconds:.2f}s")
        if "relative_error_estimate" in self.stats:
            lines.append(f"  est. error  {self.stats['relative_error_estimate'] * 100:.2f}% nRMSE "
                         "(1 sigma, sampling noise only)")
        if t:
            total = sum(t.values())
            lines.append("  time        " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()) + f"; total {total:.2f}s")
        return "\n".join(lines)


def finite_or_raise(name: str, a: np.ndarray) -> np.ndarray:
    """Guard: no NaN/Inf may reach an output."""
    if not np.isfinite(a).all():
        from uberbake.errors import UberBakeError

        raise UberBakeError(f"internal error: non-finite values in {name}")
    return a
