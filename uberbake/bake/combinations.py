"""Group receivers by the exact combination of dynamic light sets that affect them.

DESIGN.md section 6. A *receiver* is a lightmap texel or a probe; set ``j`` is
stored sparsely over the receivers where it matters (``set_receivers[j]``).
Receivers that share exactly the same sets form a *combination*; each
combination gets a contiguous run of receivers and, for each of its sets, one
contiguous block of values for those receivers. The run time then recombines a
combination with a fixed-length loop over its sets: no variable-length
per-texel lists, and memory stays linear in (sets x affected receivers).

Receivers affected by no set belong to no combination (their output is the
base bake, copied once).

Value layout of :func:`pack_values` (rows of ``C`` float32 channels)::

    combination 0: set k0 of c0: its receivers in order   (n_0 rows)
                   set k1 of c0: its receivers in order   (n_0 rows)
                   ...
    combination 1: ...

so combination ``c`` occupies rows ``value_offsets[c]:value_offsets[c+1]`` and
slot ``s`` (its s-th set, ascending set id) the rows
``value_offsets[c] + s * n_c + [0, n_c)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["Combinations", "cluster_receivers", "masks_from_receivers", "pack_values"]


@dataclass(frozen=True)
class Combinations:
    """Receivers grouped by their exact set membership.

    Attributes
    ----------
    sets : list of tuple of int
        ``sets[c]`` the set ids of combination ``c``, ascending (never empty).
    receivers : (n_affected,) int32
        Receiver indices, each combination's contiguous and ascending:
        combination ``c`` owns ``receivers[offsets[c]:offsets[c+1]]``.
    offsets : (n_comb + 1,) int64
        Run boundaries in ``receivers``.
    n_receivers : int
        Receivers of the level (affected or not).
    n_sets : int
        Number of sets the masks described (some may have no receivers).
    combination_of : (n_receivers,) int32
        Combination of each receiver, -1 where no set affects it.
    """

    sets: list[tuple[int, ...]]
    receivers: np.ndarray
    offsets: np.ndarray
    n_receivers: int
    n_sets: int
    combination_of: np.ndarray = field(repr=False)

    @property
    def n_combinations(self) -> int:
        return len(self.sets)

    @property
    def counts(self) -> np.ndarray:
        """(n_comb,) int64 receivers per combination."""
        return np.diff(self.offsets)

    @property
    def set_counts(self) -> np.ndarray:
        """(n_comb,) int64 sets per combination."""
        return np.array([len(s) for s in self.sets], dtype=np.int64)

    @property
    def set_offsets(self) -> np.ndarray:
        """(n_comb + 1,) int64 boundaries of each combination in :attr:`set_index`."""
        return np.concatenate([[0], np.cumsum(self.set_counts)]).astype(np.int64)

    @property
    def set_index(self) -> np.ndarray:
        """(sum of set counts,) int32: the set ids of all combinations, concatenated."""
        if not self.sets:
            return np.zeros(0, np.int32)
        return np.fromiter((j for s in self.sets for j in s), dtype=np.int32)

    @property
    def value_offsets(self) -> np.ndarray:
        """(n_comb + 1,) int64 first row of each combination in :func:`pack_values`' output."""
        return np.concatenate([[0], np.cumsum(self.counts * self.set_counts)]).astype(np.int64)

    @property
    def n_value_rows(self) -> int:
        """Rows of the packed values: sum over sets of their receivers."""
        return int(self.value_offsets[-1])


def _set_receiver_lists(set_masks, n_receivers: int | None) -> tuple[list[np.ndarray], int]:
    """Normalise the accepted mask forms to per-set ascending receiver index arrays."""
    import scipy.sparse as sp

    if sp.issparse(set_masks):
        m = sp.csr_array(set_masks)
        if n_receivers is not None and m.shape[1] != n_receivers:
            raise ValueError(f"masks have {m.shape[1]} receivers, expected {n_receivers}")
        m.eliminate_zeros()
        m.sort_indices()
        lists = [m.indices[m.indptr[j]:m.indptr[j + 1]].astype(np.int64) for j in range(m.shape[0])]
        return lists, int(m.shape[1])
    rows = list(set_masks)  # a 2-D array iterates over its set rows
    if not rows:
        if n_receivers is None:
            raise ValueError("no set masks given: pass n_receivers")
        return [], int(n_receivers)
    n = int(np.asarray(rows[0]).shape[0]) if n_receivers is None else int(n_receivers)
    lists = []
    for j, row in enumerate(rows):
        row = np.asarray(row)
        if row.shape != (n,):
            raise ValueError(f"set mask {j} has shape {row.shape}, expected ({n},)")
        lists.append(np.flatnonzero(row.astype(bool)))
    return lists, n


def masks_from_receivers(set_receivers: Sequence[np.ndarray], n_receivers: int):
    """Boolean (n_sets, n_receivers) scipy.sparse CSR array from per-set receiver indices.

    Parameters
    ----------
    set_receivers : list of (n_j,) int
        Receivers where set ``j`` is stored (duplicates are an error).
    n_receivers : int
    """
    import scipy.sparse as sp

    n_sets = len(set_receivers)
    lens = np.array([len(r) for r in set_receivers], dtype=np.int64)
    indptr = np.concatenate([[0], np.cumsum(lens)])
    indices = (np.concatenate([np.asarray(r, np.int64) for r in set_receivers])
               if n_sets else np.zeros(0, np.int64))
    if indices.size and (indices.min() < 0 or indices.max() >= n_receivers):
        raise ValueError("set receiver index out of range")
    for j, r in enumerate(set_receivers):
        if np.unique(np.asarray(r)).size != len(r):
            raise ValueError(f"set {j} lists a receiver twice")
    m = sp.csr_array((np.ones(indices.size, bool), indices, indptr), shape=(n_sets, n_receivers))
    m.sort_indices()
    return m


def cluster_receivers(set_masks, *, n_receivers: int | None = None) -> Combinations:
    """Group receivers by the exact combination of sets that affect them.

    Parameters
    ----------
    set_masks : list of (n_receivers,) bool, or (n_sets, n_receivers) bool ndarray,
        or (n_sets, n_receivers) scipy.sparse matrix/array (nonzero = affected)
        Which receivers each set affects. Any number of sets (256+ works).
    n_receivers : int, optional
        Required when ``set_masks`` is an empty list; checked otherwise.

    Returns
    -------
    Combinations
        Combination order is deterministic (sorted by membership bit pattern);
        receivers within a combination ascend.

    Notes
    -----
    Each receiver's membership is packed into ``ceil(n_sets / 8)`` bytes (set j
    is bit ``7 - j % 8`` of byte ``j // 8``), the rows are lexicographically
    sorted (a stable sort, so receivers stay ascending inside a group) and equal
    neighbours form a combination. Cost: O(n_receivers * n_sets / 8) memory,
    one sort; the only Python loop is over sets.
    """
    lists, n = _set_receiver_lists(set_masks, n_receivers)
    n_sets = len(lists)
    if n_sets == 0 or n == 0:
        return Combinations([], np.zeros(0, np.int32), np.zeros(1, np.int64), n, n_sets,
                            np.full(n, -1, np.int32))
    n_bytes = (n_sets + 7) // 8
    n_words = (n_bytes + 7) // 8
    packed = np.zeros((n, n_words * 8), dtype=np.uint8)
    for j, rec in enumerate(lists):
        if rec.size and (rec[0] < 0 or rec[-1] >= n):
            raise ValueError(f"set {j} has a receiver index out of range")
        packed[rec, j >> 3] |= np.uint8(0x80 >> (j & 7))
    affected = np.flatnonzero(packed.any(axis=1))
    if affected.size == 0:
        return Combinations([], np.zeros(0, np.int32), np.zeros(1, np.int64), n, n_sets,
                            np.full(n, -1, np.int32))
    # Big-endian uint64 words keep the byte order lexicographic.
    words = packed[affected].view(">u8").astype(np.uint64)          # (n_aff, n_words)
    order = np.lexsort(words.T[::-1]) if n_words > 1 else np.argsort(words[:, 0], kind="stable")
    sorted_words = words[order]
    new_group = np.ones(affected.size, dtype=bool)
    new_group[1:] = np.any(sorted_words[1:] != sorted_words[:-1], axis=1)
    starts = np.flatnonzero(new_group)
    offsets = np.concatenate([starts, [affected.size]]).astype(np.int64)
    receivers = affected[order].astype(np.int32)
    group_of_sorted = np.cumsum(new_group) - 1
    combination_of = np.full(n, -1, np.int32)
    combination_of[receivers] = group_of_sorted.astype(np.int32)
    bits = np.unpackbits(packed[receivers[starts]], axis=1)[:, :n_sets]  # (n_comb, n_sets)
    comb_idx, set_idx = np.nonzero(bits)
    bounds = np.searchsorted(comb_idx, np.arange(starts.size + 1))
    set_idx = set_idx.tolist()
    sets = [tuple(set_idx[bounds[c]:bounds[c + 1]]) for c in range(starts.size)]
    return Combinations(sets, receivers, offsets, n, n_sets, combination_of)


def pack_values(combos: Combinations, set_values: Sequence[np.ndarray],
                set_receivers: Sequence[np.ndarray]) -> np.ndarray:
    """Lay the sparse per-set values out in combination order (see the module docstring).

    Parameters
    ----------
    combos : Combinations
        From :func:`cluster_receivers` over the same sets.
    set_values : list of (n_j, C) float
        Values of set ``j`` at its receivers (e.g. L1 SH RGB, C = 12).
    set_receivers : list of (n_j,) int
        The receivers of those rows; must be exactly the receivers the set's mask
        marked (any order, no duplicates).

    Returns
    -------
    (combos.n_value_rows, C) float32
        ``n_value_rows == sum_j n_j``: memory is sum over sets of their receivers
        x C x 4 bytes.
    """
    if len(set_values) != combos.n_sets or len(set_receivers) != combos.n_sets:
        raise ValueError(f"expected {combos.n_sets} sets of values and receivers, got "
                         f"{len(set_values)} and {len(set_receivers)}")
    arrays = [np.asarray(v, dtype=np.float32) for v in set_values]
    arrays = [a.reshape(len(a), -1) if a.ndim == 1 else a for a in arrays]
    n_channels = {a.shape[1] for a in arrays if a.shape[0]}
    if len(n_channels) > 1:
        raise ValueError(f"sets have different channel counts {sorted(n_channels)}")
    c_count = n_channels.pop() if n_channels else (arrays[0].shape[1] if arrays else 0)
    out = np.zeros((combos.n_value_rows, c_count), dtype=np.float32)
    if combos.n_combinations == 0:
        if any(len(r) for r in set_receivers):
            raise ValueError("set receivers given but the combinations are empty")
        return out
    counts = combos.counts
    voff = combos.value_offsets
    # rank of every affected receiver inside its combination
    rank = np.empty(combos.n_receivers, np.int64)
    comb_sorted = np.repeat(np.arange(combos.n_combinations), counts)
    rank[combos.receivers] = np.arange(combos.receivers.size) - combos.offsets[comb_sorted]
    # slot of set j in combination c = number of its sets below j
    set_offsets = combos.set_offsets
    set_index = combos.set_index
    filled = 0
    stamp = np.zeros(combos.n_value_rows, dtype=np.int64)
    for j, (vals, rec) in enumerate(zip(arrays, set_receivers)):
        rec = np.asarray(rec, dtype=np.int64)
        if vals.shape[0] != rec.shape[0]:
            raise ValueError(f"set {j}: {vals.shape[0]} value rows for {rec.shape[0]} receivers")
        if rec.size == 0:
            continue
        if rec.min() < 0 or rec.max() >= combos.n_receivers:
            raise ValueError(f"set {j} has a receiver index out of range")
        comb = combos.combination_of[rec].astype(np.int64)
        if np.any(comb < 0):
            raise ValueError(f"set {j} has values at receivers its mask did not mark")
        # position of j in each combination's (ascending) set list
        seg_lo = set_offsets[comb]
        seg_hi = set_offsets[comb + 1]
        # vectorised search of j inside set_index[seg_lo:seg_hi]
        slot = _search_segments(set_index, seg_lo, seg_hi, j)
        if np.any(slot < 0):
            raise ValueError(f"set {j} has values at receivers whose combination lacks it")
        rows = voff[comb] + slot * counts[comb] + rank[rec]
        stamp[rows] = np.arange(rows.size)
        if not np.array_equal(stamp[rows], np.arange(rows.size)):
            raise ValueError(f"set {j} lists a receiver twice")
        out[rows] = vals
        filled += rec.size
    if filled != combos.n_value_rows:
        raise ValueError(f"values cover {filled} of {combos.n_value_rows} (set, receiver) pairs: "
                         "set_receivers must match the masks exactly, without duplicates")
    return out


def _search_segments(table: np.ndarray, lo: np.ndarray, hi: np.ndarray, value: int) -> np.ndarray:
    """Index (relative to ``lo``) of ``value`` in each ascending segment ``table[lo:hi]``, else -1."""
    lo = lo.copy()
    a, b = lo.copy(), hi.copy()
    # binary search, vectorised over segments (log2(max set count) steps)
    while True:
        active = a < b
        if not active.any():
            break
        mid = (a + b) // 2
        go_right = active & (table[np.minimum(mid, table.size - 1)] < value)
        a = np.where(go_right, mid + 1, a)
        b = np.where(active & ~go_right, mid, b)
    found = (a < hi) & (table[np.minimum(a, table.size - 1)] == value)
    return np.where(found, a - lo, -1)
