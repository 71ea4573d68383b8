"""GPU buffer layouts of the run-time combiner, and the (pure numpy) plan that fills them.

The std430 structs live in ``runtime_glsl/layout.glsl``; each has a numpy
structured-dtype twin here with explicit offsets and item size, and
``tests/test_runtime.py`` checks both agree (by parsing the GLSL with std430
rules and by a probe shader that writes known values into every member).

Work is cut into **tiles**: a tile is a run of at most ``local_size``
receivers of one combination that lie in one output page; one work group
recombines one tile. A tile's set values form one contiguous block
(tile-major layout)::

    block of tile t (set_count * receiver_count * C float32):
        slot 0: receiver 0 channels 0..C-1, receiver 1 ..., receiver n-1
        slot 1: ...

Value pages are contiguous runs of whole tiles, each at most the device's
``GL_MAX_SHADER_STORAGE_BLOCK_SIZE``; base and output are split into pages of
``out_page_receivers`` receivers by receiver index, so every tile reads one
value page and one base page and writes one output page.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bake.combinations import Combinations

__all__ = ["TILE_DTYPE", "SET_WEIGHT_DTYPE", "BINDINGS", "TilePlan", "plan_tiles", "tile_values"]

#: ``struct Tile`` of layout.glsl (std430, 32 bytes).
TILE_DTYPE = np.dtype({
    "names": ["receiver_offset", "receiver_count", "set_offset", "set_count",
              "value_offset", "value_page", "out_page", "combination"],
    "formats": ["<u4"] * 8,
    "offsets": [0, 4, 8, 12, 16, 20, 24, 28],
    "itemsize": 32,
})

#: ``struct SetWeight`` of layout.glsl (std430: vec3 aligned to 16, then a float in its tail).
SET_WEIGHT_DTYPE = np.dtype({
    "names": ["rgb", "pad"],
    "formats": [("<f4", (3,)), "<f4"],
    "offsets": [0, 12],
    "itemsize": 16,
})

#: Shader storage binding points of combine.comp.glsl / copy.comp.glsl.
BINDINGS = {
    "tiles": 0, "receivers": 1, "set_index": 2, "weights": 3, "work": 4,
    "values": 5, "base": 6, "output": 7,
}


@dataclass(frozen=True)
class TilePlan:
    """Where every tile and page lives.

    Attributes
    ----------
    tiles : (n_tiles,) TILE_DTYPE
        In combination order; combination ``c`` owns ``tiles[tile_offsets[c]:tile_offsets[c+1]]``.
    tile_offsets : (n_comb + 1,) int64
    value_page_tiles : (n_value_pages + 1,) int64
        Tile boundaries of the value pages.
    value_page_floats : (n_value_pages,) int64
        Floats held by each value page.
    tile_rows : (n_tiles + 1,) int64
        First row (of C floats) of each tile's block in the concatenated pages.
    out_page_receivers : int
        Receivers per base/output page.
    n_out_pages : int
    n_channels : int
    local_size : int
    """

    tiles: np.ndarray
    tile_offsets: np.ndarray
    value_page_tiles: np.ndarray
    value_page_floats: np.ndarray
    tile_rows: np.ndarray
    out_page_receivers: int
    n_out_pages: int
    n_channels: int
    local_size: int

    @property
    def n_tiles(self) -> int:
        return int(self.tiles.size)

    @property
    def n_value_pages(self) -> int:
        return int(self.value_page_floats.size)


def plan_tiles(combos: Combinations, n_channels: int, *, local_size: int,
               max_block_bytes: int) -> TilePlan:
    """Cut the combinations into tiles and pages that fit ``max_block_bytes``.

    Parameters
    ----------
    combos : Combinations
    n_channels : int
        Float channels per receiver (C).
    local_size : int
        Work-group size = maximum receivers per tile.
    max_block_bytes : int
        Largest SSBO range a shader may bind (query GL_MAX_SHADER_STORAGE_BLOCK_SIZE).
    """
    c_ch = int(n_channels)
    if c_ch < 1:
        raise ValueError("n_channels must be >= 1")
    page_floats = int(max_block_bytes) // 4
    out_page_receivers = page_floats // c_ch
    if out_page_receivers < 1:
        raise ValueError(f"max_block_bytes {max_block_bytes} cannot hold one receiver of {c_ch} channels")
    n_out_pages = max(1, -(-combos.n_receivers // out_page_receivers))
    n_comb = combos.n_combinations
    if n_comb == 0:
        return TilePlan(np.zeros(0, TILE_DTYPE), np.zeros(1, np.int64), np.zeros(1, np.int64),
                        np.zeros(0, np.int64), np.zeros(1, np.int64), out_page_receivers,
                        n_out_pages, c_ch, int(local_size))
    counts = combos.counts
    set_counts = combos.set_counts
    per_tile = np.minimum(int(local_size), page_floats // (set_counts * c_ch))
    if np.any(per_tile < 1):
        worst = int(set_counts.max())
        raise ValueError(f"a combination of {worst} sets x {c_ch} channels does not fit one "
                         f"storage block of {max_block_bytes} bytes")
    n_aff = combos.receivers.size
    k = np.arange(n_aff, dtype=np.int64)
    comb = np.repeat(np.arange(n_comb, dtype=np.int64), counts)
    rank = k - combos.offsets[comb]
    out_page = combos.receivers.astype(np.int64) // out_page_receivers
    seg_flag = rank == 0
    seg_flag[1:] |= out_page[1:] != out_page[:-1]
    seg_start = np.maximum.accumulate(np.where(seg_flag, k, 0))
    tile_flag = ((k - seg_start) % per_tile[comb]) == 0
    starts = np.flatnonzero(tile_flag)
    tile_counts = np.diff(np.append(starts, n_aff))
    tile_comb = comb[starts]
    n_tiles = starts.size
    block_rows = set_counts[tile_comb] * tile_counts
    tile_rows = np.concatenate([[0], np.cumsum(block_rows)]).astype(np.int64)
    # greedy value pages of whole tiles: the Python loop is per page, not per tile
    cum_floats = tile_rows * c_ch
    bounds = [0]
    while bounds[-1] < n_tiles:
        s = bounds[-1]
        e = int(np.searchsorted(cum_floats, cum_floats[s] + page_floats, side="right")) - 1
        bounds.append(max(e, s + 1))
    page_tiles = np.asarray(bounds, dtype=np.int64)
    page_floats_arr = cum_floats[page_tiles[1:]] - cum_floats[page_tiles[:-1]]
    tile_page = np.repeat(np.arange(page_tiles.size - 1), np.diff(page_tiles))
    tiles = np.zeros(n_tiles, TILE_DTYPE)
    tiles["receiver_offset"] = starts
    tiles["receiver_count"] = tile_counts
    tiles["set_offset"] = combos.set_offsets[:-1][tile_comb]
    tiles["set_count"] = set_counts[tile_comb]
    tiles["value_offset"] = cum_floats[:-1] - cum_floats[page_tiles[:-1]][tile_page]
    tiles["value_page"] = tile_page
    tiles["out_page"] = out_page[starts]
    tiles["combination"] = tile_comb
    tile_offsets = np.searchsorted(tile_comb, np.arange(n_comb + 1)).astype(np.int64)
    return TilePlan(tiles, tile_offsets, page_tiles, page_floats_arr.astype(np.int64), tile_rows,
                    out_page_receivers, n_out_pages, c_ch, int(local_size))


def tile_values(packed: np.ndarray, combos: Combinations, plan: TilePlan) -> list[np.ndarray]:
    """Reorder :func:`~uberbake.bake.combinations.pack_values` output into tile-major value pages.

    Parameters
    ----------
    packed : (combos.n_value_rows, C) float32
    combos : Combinations
    plan : TilePlan

    Returns
    -------
    list of (value_page_floats[p],) float32, one per value page.
    """
    packed = np.ascontiguousarray(packed, dtype=np.float32)
    n_rows = combos.n_value_rows
    if packed.shape != (n_rows, plan.n_channels):
        raise ValueError(f"packed values have shape {packed.shape}, expected {(n_rows, plan.n_channels)}")
    if n_rows == 0:
        return []
    counts = combos.counts
    voff = combos.value_offsets
    row = np.arange(n_rows, dtype=np.int64)
    comb = np.repeat(np.arange(combos.n_combinations, dtype=np.int64), counts * combos.set_counts)
    within = row - voff[comb]
    slot = within // counts[comb]
    rank = within - slot * counts[comb]
    aff = combos.offsets[comb] + rank                        # index into combos.receivers
    tile_of_aff = np.repeat(np.arange(plan.n_tiles, dtype=np.int64), plan.tiles["receiver_count"])
    t = tile_of_aff[aff]
    pos = aff - plan.tiles["receiver_offset"][t].astype(np.int64)
    dest = plan.tile_rows[t] + slot * plan.tiles["receiver_count"][t].astype(np.int64) + pos
    tiled = np.empty_like(packed)
    tiled[dest] = packed
    flat = tiled.reshape(-1)
    cuts = plan.tile_rows[plan.value_page_tiles] * plan.n_channels
    return [flat[cuts[p]:cuts[p + 1]] for p in range(plan.n_value_pages)]
