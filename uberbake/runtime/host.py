"""GL host of the run-time combiner: uploads the combinations, dispatches only what changed.

DESIGN.md section 6; the shaders are ``runtime_glsl/combine.comp.glsl`` and
``copy.comp.glsl``, the buffer layouts ``uberbake.runtime.layout``; see
docs/runtime.md.

Per receiver r with C float channels and per-channel colour index k(c)::

    out[r, c] = base[r, c] + sum over the sets j of r's combination with w_j != 0
                               of w_j[k(c)] * S_j[r, c]          (k(c) in {0, 1, 2})
    out[r, c] = base[r, c]                                      (k(c) == -1)

The combination is linear, so it must be applied to linear quantities (L1 SH
irradiance, or A/E_n of AHD); a direction-like channel (AHD's d) is not
combinable and is passed through from the base (colour index -1): store
linear SH for the dynamic sets and encode after combining where an encoding
is needed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bake.combinations import Combinations
from ..errors import RuntimeContextError
from . import glsl
from .layout import BINDINGS, SET_WEIGHT_DTYPE, TilePlan, plan_tiles, tile_values

__all__ = ["Combiner", "UpdateReport", "OutputPage", "create_context"]


def create_context():
    """A headless OpenGL >= 4.3 (compute shader) moderngl context (EGL first).

    Raises
    ------
    RuntimeContextError
        moderngl is missing, no EGL/OpenGL driver can be opened, or the driver
        lacks OpenGL 4.3 compute shaders.
    """
    try:
        return glsl.create_context(430)
    except RuntimeContextError as exc:
        raise RuntimeContextError(
            f"{exc.detail}. The light-set runtime needs a headless OpenGL 4.3 context with "
            "compute shaders; Mesa's llvmpipe through EGL works without a GPU "
            "(packages libegl1 and libgl1-mesa-dri)") from exc


@dataclass(frozen=True)
class UpdateReport:
    """What one :meth:`Combiner.update` did.

    dispatched_combinations : ascending ids of the combinations recomputed
    receivers_written : receivers whose output was written
    dispatches : compute dispatches issued
    tiles : work groups launched
    """

    dispatched_combinations: list[int]
    receivers_written: int
    dispatches: int
    tiles: int


@dataclass(frozen=True)
class OutputPage:
    """One output storage buffer: receivers ``first_receiver .. first_receiver + n_receivers - 1``,
    C float32 each, row-major (what shading samples, or what an engine binds)."""

    first_receiver: int
    n_receivers: int
    buffer: object  # moderngl.Buffer


class Combiner:
    """GPU recombination of dynamic light sets over a level's receivers.

    Parameters
    ----------
    base : (n_receivers, C) float
        The base bake (all sets off), linear channels.
    combos : Combinations
        From :func:`uberbake.bake.combinations.cluster_receivers`.
    packed_values : (combos.n_value_rows, C) float
        From :func:`uberbake.bake.combinations.pack_values`.
    n_sets : int
        Number of set ids (>= combos.n_sets; weights are indexed by set id).
    channel_colour : (C,) int
        0, 1, 2: channel weighted by the r, g, b weight; -1: kept from the base.
    ctx : moderngl.Context, optional
        Default: :func:`create_context`. A context passed in is not released.
    local_size : int
        Work-group size and tile length (default 64).
    page_bytes : int, optional
        Size cap of one value, base or output page; default (and upper bound)
        the device's GL_MAX_SHADER_STORAGE_BLOCK_SIZE. Smaller values force
        paging (tests). The tile, receiver and set tables must each fit one
        device block.
    initial_weights : (n_sets, 3) or (n_sets,) float, optional
        Default: all zero (the base bake).

    Start-up runs the static copy pass (output = base everywhere); the first
    :meth:`update` recomputes every combination, later ones only the
    combinations that contain a set whose weight changed.
    """

    def __init__(self, base, combos: Combinations, packed_values, n_sets: int, channel_colour, *,
                 ctx=None, local_size: int = 64, page_bytes: int | None = None,
                 initial_weights=None):
        base = np.ascontiguousarray(base, dtype=np.float32)
        if base.ndim != 2:
            raise ValueError(f"base must be (n_receivers, C), got shape {base.shape}")
        n_receivers, n_channels = base.shape
        if n_receivers != combos.n_receivers:
            raise ValueError(f"base has {n_receivers} receivers, combinations {combos.n_receivers}")
        if n_channels < 1:
            raise ValueError("base needs at least one channel")
        colour = np.asarray(channel_colour, dtype=np.int64).reshape(-1)
        if colour.shape != (n_channels,) or np.any((colour < -1) | (colour > 2)):
            raise ValueError(f"channel_colour must be {n_channels} values in -1..2, got {colour}")
        n_sets = int(n_sets)
        if n_sets < combos.n_sets:
            raise ValueError(f"n_sets {n_sets} < sets of the combinations {combos.n_sets}")
        packed = np.ascontiguousarray(packed_values, dtype=np.float32)
        if packed.shape != (combos.n_value_rows, n_channels):
            raise ValueError(f"packed values have shape {packed.shape}, expected "
                             f"{(combos.n_value_rows, n_channels)}")
        if not (np.isfinite(base).all() and np.isfinite(packed).all()):
            raise ValueError("base and set values must be finite")
        if n_receivers == 0:
            raise ValueError("no receivers")

        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        self.max_block_bytes = int(self.ctx.info["GL_MAX_SHADER_STORAGE_BLOCK_SIZE"])
        self.page_bytes = (self.max_block_bytes if page_bytes is None
                           else min(int(page_bytes), self.max_block_bytes))
        self.max_groups_x = int(self.ctx.info["GL_MAX_COMPUTE_WORK_GROUP_COUNT"][0])
        max_local = int(self.ctx.info["GL_MAX_COMPUTE_WORK_GROUP_INVOCATIONS"])
        if not 1 <= local_size <= max_local:
            raise ValueError(f"local_size must be 1..{max_local}")
        self.n_receivers, self.n_channels, self.n_sets = n_receivers, n_channels, n_sets
        self.channel_colour = colour.astype(np.int32)
        self.combos = combos
        self._packed = packed
        self.plan: TilePlan = plan_tiles(combos, n_channels, local_size=local_size,
                                         max_block_bytes=self.page_bytes)
        self._weights = np.zeros((n_sets, 3), np.float32)
        if initial_weights is not None:
            self._weights[:] = self._check_weights(initial_weights, (n_sets,))
        self._dirty = np.zeros(n_sets, bool)
        self._all_dirty = True
        # set -> combinations containing it (CSR)
        set_index = combos.set_index.astype(np.int64)
        comb_of_entry = np.repeat(np.arange(combos.n_combinations), combos.set_counts)
        order = np.argsort(set_index, kind="stable")
        self._set_comb = comb_of_entry[order]
        self._set_comb_offsets = np.searchsorted(set_index[order], np.arange(n_sets + 1))
        self._upload(base, set_index)
        self._programs(local_size)
        self.static_pass()
        self.ctx.finish()

    # -- set-up ---------------------------------------------------------------------------------

    def _buffer(self, data: np.ndarray | None, nbytes: int | None = None, name: str = ""):
        """A storage buffer (never empty: GL buffers need >= 1 byte), checked against the block size."""
        if data is not None:
            data = np.ascontiguousarray(data)
            nbytes = data.nbytes
        if nbytes > self.max_block_bytes:
            raise ValueError(f"{name} needs {nbytes} bytes in one storage block; the device allows "
                             f"{self.max_block_bytes} (GL_MAX_SHADER_STORAGE_BLOCK_SIZE)")
        if data is not None and data.nbytes:
            return self.ctx.buffer(data.tobytes())
        return self.ctx.buffer(reserve=max(int(nbytes), 16))

    def _upload(self, base: np.ndarray, set_index: np.ndarray) -> None:
        plan = self.plan
        self._tiles_buf = self._buffer(plan.tiles, name="tile table")
        self._receivers_buf = self._buffer(self.combos.receivers.astype(np.uint32), name="receiver table")
        self._set_index_buf = self._buffer(set_index.astype(np.uint32), name="set index table")
        self._weights_buf = self._buffer(None, SET_WEIGHT_DTYPE.itemsize * max(self.n_sets, 1),
                                         name="weights")
        self._work_buf = self._buffer(None, 4 * max(plan.n_tiles, 1), name="work list")
        self.value_buffers = [self._buffer(page, name=f"value page {p}")
                            for p, page in enumerate(tile_values(self._packed, self.combos, plan))]
        pr = plan.out_page_receivers
        self._base_bufs, self.output_pages = [], []
        for p in range(plan.n_out_pages):
            first = p * pr
            n = min(pr, self.n_receivers - first)
            self._base_bufs.append(self._buffer(base[first:first + n], name=f"base page {p}"))
            self.output_pages.append(OutputPage(first, n, self._buffer(None, n * self.n_channels * 4,
                                                                       name=f"output page {p}")))

    def _programs(self, local_size: int) -> None:
        colours = ",".join(str(int(k)) for k in self.channel_colour)
        defines = {"C_CHANNELS": self.n_channels, "LOCAL_SIZE": local_size,
                   "CHANNEL_COLOUR": f"int[]({colours})"}
        # glsl.GLSLError (file and line of each driver message) if they do not build
        self._combine = glsl.compute_shader(self.ctx, "combine.comp.glsl", defines)
        self._copy = glsl.compute_shader(self.ctx, "copy.comp.glsl",
                                         {"C_CHANNELS": self.n_channels, "LOCAL_SIZE": local_size})
        self._local_size = local_size

    # -- weights --------------------------------------------------------------------------------

    @staticmethod
    def _check_weights(w, lead: tuple[int, ...]) -> np.ndarray:
        w = np.asarray(w, dtype=np.float64)
        if w.shape == lead:
            w = np.repeat(w[..., None], 3, axis=-1)
        if w.shape != lead + (3,):
            raise ValueError(f"weights must have shape {lead} or {lead + (3,)}, got {w.shape}")
        if not np.isfinite(w).all():
            raise ValueError("weights must be finite")
        return w.astype(np.float32)

    @property
    def weights(self) -> np.ndarray:
        """(n_sets, 3) float32 current weights (a copy)."""
        return self._weights.copy()

    def set_weight(self, set_id: int, w) -> None:
        """Set the RGB weight of set ``set_id`` (a float means grey). 0 disables the set.

        Takes effect at the next :meth:`update`; a weight equal to the current one changes nothing.
        """
        if not 0 <= int(set_id) < self.n_sets:
            raise IndexError(f"set id {set_id} out of range 0..{self.n_sets - 1}")
        w = self._check_weights(w, ())
        if not np.array_equal(w, self._weights[set_id]):
            self._weights[set_id] = w
            self._dirty[set_id] = True

    def invalidate(self) -> None:
        """Make the next :meth:`update` recompute every combination (e.g. after the
        output buffers were overwritten, or to time a full recombination)."""
        self._all_dirty = True

    # -- passes ---------------------------------------------------------------------------------

    def _dispatch_chunks(self, program, n_groups: int, offset_name: str | None, base_offset: int = 0):
        done = 0
        while done < n_groups:
            g = min(self.max_groups_x, n_groups - done)
            if offset_name is not None:
                program[offset_name].value = base_offset + done
            program.run(g, 1, 1)
            done += g

    def static_pass(self) -> None:
        """Copy base into every output page (all receivers): the static path."""
        b = BINDINGS
        for base_buf, page in zip(self._base_bufs, self.output_pages):
            base_buf.bind_to_storage_buffer(b["base"])
            page.buffer.bind_to_storage_buffer(b["output"])
            self._copy["n_receivers"].value = page.n_receivers
            groups = min(self.max_groups_x, -(-page.n_receivers // self._local_size))
            self._copy.run(groups, 1, 1)
        self.ctx.memory_barrier()

    def update(self) -> UpdateReport:
        """Recombine the combinations touched by weight changes since the last update.

        The first update recombines every combination. Combinations none of whose
        sets changed are not dispatched; their outputs are not written.
        """
        plan = self.plan
        if self._all_dirty:
            combs = np.arange(self.combos.n_combinations, dtype=np.int64)
        else:
            changed = np.flatnonzero(self._dirty)
            if changed.size:
                lo, hi = self._set_comb_offsets[changed], self._set_comb_offsets[changed + 1]
                combs = np.unique(self._set_comb[_ranges(lo, hi)])
            else:
                combs = np.zeros(0, np.int64)
        self._all_dirty = False
        self._dirty[:] = False
        if combs.size == 0:
            return UpdateReport([], 0, 0, 0)
        tiles = _ranges(plan.tile_offsets[combs], plan.tile_offsets[combs + 1])
        key = (plan.tiles["value_page"][tiles].astype(np.int64) * plan.n_out_pages
               + plan.tiles["out_page"][tiles])
        order = np.argsort(key, kind="stable")
        tiles, key = tiles[order], key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        ends = np.r_[starts[1:], tiles.size]
        self._work_buf.write(tiles.astype(np.uint32).tobytes())
        w = np.zeros(max(self.n_sets, 1), SET_WEIGHT_DTYPE)
        w["rgb"][:self.n_sets] = self._weights
        self._weights_buf.write(w.tobytes())
        b = BINDINGS
        self._tiles_buf.bind_to_storage_buffer(b["tiles"])
        self._receivers_buf.bind_to_storage_buffer(b["receivers"])
        self._set_index_buf.bind_to_storage_buffer(b["set_index"])
        self._weights_buf.bind_to_storage_buffer(b["weights"])
        self._work_buf.bind_to_storage_buffer(b["work"])
        dispatches = 0
        for s, e in zip(starts, ends):
            vp, op = divmod(int(key[s]), plan.n_out_pages)
            self.value_buffers[vp].bind_to_storage_buffer(b["values"])
            self._base_bufs[op].bind_to_storage_buffer(b["base"])
            self.output_pages[op].buffer.bind_to_storage_buffer(b["output"])
            self._combine["page_first_receiver"].value = self.output_pages[op].first_receiver
            n = int(e - s)
            dispatches += -(-n // self.max_groups_x)
            self._dispatch_chunks(self._combine, n, "work_offset", int(s))
        self.ctx.memory_barrier()
        written = int(plan.tiles["receiver_count"][tiles].sum())
        return UpdateReport([int(c) for c in combs], written, dispatches, int(tiles.size))

    # -- read back and reference ----------------------------------------------------------------

    def read_output(self) -> np.ndarray:
        """(n_receivers, C) float32: the current output (waits for the GPU)."""
        self.ctx.finish()
        out = np.empty((self.n_receivers, self.n_channels), np.float32)
        for page in self.output_pages:
            out[page.first_receiver:page.first_receiver + page.n_receivers] = np.frombuffer(
                page.buffer.read(), np.float32).reshape(page.n_receivers, self.n_channels)
        return out

    def numpy_reference(self, weights=None, base=None) -> np.ndarray:
        """(n_receivers, C) float32: the same maths in numpy, float32, same accumulation order.

        Parameters
        ----------
        weights : (n_sets, 3) or (n_sets,) float, optional
            Default: the current weights.
        base : (n_receivers, C) float, optional
            Default: read back from the GPU base pages.
        """
        w = self._weights if weights is None else self._check_weights(weights, (self.n_sets,))
        if base is None:
            base = np.concatenate([np.frombuffer(bb.read(), np.float32) for bb in self._base_bufs])
        out = np.array(base, dtype=np.float32).reshape(self.n_receivers, self.n_channels)
        combos = self.combos
        if combos.n_combinations == 0:
            return out
        counts, set_counts = combos.counts, combos.set_counts
        n_rows = combos.n_value_rows
        comb = np.repeat(np.arange(combos.n_combinations), counts * set_counts)
        within = np.arange(n_rows) - combos.value_offsets[comb]
        slot = within // counts[comb]
        receiver = combos.receivers[combos.offsets[comb] + within - slot * counts[comb]]
        set_id = combos.set_index[combos.set_offsets[comb] + slot]
        enabled = np.any(w != 0, axis=1)
        cols = np.flatnonzero(self.channel_colour >= 0)
        wc = w[:, self.channel_colour[cols]]                       # (n_sets, n_weighted) float32
        for s in range(int(set_counts.max())):                     # ascending set order per receiver
            rows = np.flatnonzero((slot == s) & enabled[set_id])
            if rows.size == 0:
                continue
            r = receiver[rows]
            term = wc[set_id[rows]] * self._packed[rows][:, cols]  # float32 product
            out[np.ix_(r, cols)] = out[np.ix_(r, cols)] + term     # float32 sum
        return out

    def release(self) -> None:
        """Free the GL objects (and the context if this combiner created it)."""
        bufs = [self._tiles_buf, self._receivers_buf, self._set_index_buf, self._weights_buf,
                self._work_buf, *self.value_buffers, *self._base_bufs,
                *(p.buffer for p in self.output_pages)]
        for obj in bufs + [self._combine, self._copy]:
            obj.release()
        if self._own_ctx:
            self.ctx.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(lo[i], hi[i])`` for all i, vectorised. (n,) int64."""
    lo = np.asarray(lo, np.int64)
    lens = np.asarray(hi, np.int64) - lo
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens)
    return starts + np.arange(total)
