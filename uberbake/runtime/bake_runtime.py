"""The run time of one bake layer: open it, set light-set weights, recombine on the GPU.

``BakeRuntime`` opens a bake the way a pipeline does (``read_bake.load_bake``:
the lit composition [bake, level] plus the light-set payload ``OUT_sets.usdc``),
uploads the stored base SH and the stored combination tables to a
:class:`~uberbake.runtime.host.Combiner` *as written by the bake* (no
re-clustering), and recombines ``L = L_B + sum_j w_j S_j`` per texel in L1
(or L2) SH when weights change. ``pages()`` then encodes the combined SH per
texel (AHD or SH, the bake's encoding), scatters it into the atlas pages and
dilates them, exactly as the numpy path ``uberbake.query.Bake.pages_for``:
the two agree to float rounding (tests/test_bake_runtime.py). See
docs/runtime.md ("Bake layers at run time").
"""
from __future__ import annotations

import numpy as np

from uberbake.errors import BakeInputError, UberBakeError

__all__ = ["BakeRuntime", "scatter_pages", "DILATE_ITERATIONS"]

from uberbake.bake.texels import DILATE_ITERATIONS, scatter_pages  # noqa: E402,F401  (re-exported)


class BakeRuntime:
    """GPU recombination of a bake layer's dynamic light sets and doors.

    Parameters
    ----------
    bake_path : str
        Bake layer written by ``uberbake bake`` (with light sets or doors).
    ctx : moderngl.Context, optional
        Default: ``uberbake.runtime.create_context()`` (released by :meth:`release`);
        a context passed in is not released.
    data : uberbake.usd_io.read_bake.BakeData, optional
        The bake already loaded by ``load_bake(bake_path)`` (saves reading it twice).
    local_size, page_bytes : see :class:`~uberbake.runtime.host.Combiner`.

    Raises
    ------
    StageOpenError
        The bake or its light-set layer cannot be read or is inconsistent.
    BakeInputError
        The bake has no dynamic light sets or doors (nothing to recombine).
    RuntimeContextError
        No OpenGL 4.3 compute context.

    The initial state is every set at its default weight (doors: default opening), the
    state a level loads in; the constructor recombines it (``initial_report``), so the
    first :meth:`update` after construction without a weight change dispatches nothing.
    """

    def __init__(self, bake_path: str, *, ctx=None, data=None, local_size: int = 64,
                 page_bytes: int | None = None):
        from uberbake.runtime.host import Combiner
        from uberbake.usd_io.read_bake import load_bake, read_combinations, sets_layer_path

        self.data = load_bake(bake_path) if data is None else data
        path = sets_layer_path(self.data)
        if path is None or self.data.sets is None:
            raise BakeInputError("this bake has no dynamic light sets or doors to recombine "
                                 "(its EXR pages are the only state)", file=bake_path)
        self.stored = read_combinations(path)
        st, sets = self.stored, self.data.sets
        if st.base.shape[0] != sets.page.shape[0]:
            raise BakeInputError(f"light-set layer has {st.base.shape[0]} texels, its layout "
                                 f"{sets.page.shape[0]}", file=path)
        self.sets = st.sets
        self.encoding = self.data.encoding
        self.n_texels, self.n_channels = st.base.shape
        self.channel_names = list(self.data.pages[0].keys()) if self.data.pages else []
        self.page_shapes = [next(iter(pg.values())).shape for pg in self.data.pages]
        self._defaults = np.array([s.default_weight for s in self.sets], np.float64).reshape(-1, 3)
        colour = np.tile(np.arange(3), self.n_channels // 3)
        self.combiner = Combiner(st.base, st.combos, st.packed, len(self.sets), colour, ctx=ctx,
                                 local_size=local_size, page_bytes=page_bytes,
                                 initial_weights=self._defaults)
        self.ctx = self.combiner.ctx
        self.initial_report = self.combiner.update()
        # probes are their own receiver families (docs/bake-layer.md, /ProbeSets): LLG rows are
        # SH (coefficient, RGB) then gradients (coefficient, RGB, axis); GLG rows SH only
        from uberbake.usd_io.read_bake import read_probe_combinations

        self.probe_combiners = {}
        for fam in ("llg", "glg"):
            t = read_probe_combinations(path, fam)
            if t is None or t.base.shape[0] == 0:
                continue
            colour = np.concatenate([np.tile(np.arange(3), 4), np.repeat(np.tile(np.arange(3), 4), 3)]) \
                if fam == "llg" else np.tile(np.arange(3), 4)
            pc = Combiner(t.base, t.combos, t.packed, len(self.sets), colour[:t.channels], ctx=self.ctx,
                          local_size=local_size, page_bytes=page_bytes, initial_weights=self._defaults)
            pc.update()
            self.probe_combiners[fam] = pc
        self._pending = False

    # -- names and weights ----------------------------------------------------------------------

    @property
    def names(self) -> list[tuple[str, str]]:
        """(prim path, name) of each set and door, by set id."""
        return [(s.path, s.name) for s in self.sets]

    @property
    def combos(self):
        """The stored :class:`~uberbake.bake.combinations.Combinations`."""
        return self.stored.combos

    def set_id(self, name_or_path: str) -> int:
        """Set id of a set or door named by its prim path, or by its name where unique.

        Raises UberBakeError naming the known sets (as ``query.check_weight_names``).
        """
        from uberbake.query import check_weight_names

        check_weight_names(self.sets, {name_or_path: None}, self.data.bake_path)
        for s in self.sets:
            if s.path == name_or_path:
                return s.index
        return next(s.index for s in self.sets if s.name == name_or_path)

    def set_weight(self, name_or_path: str, w) -> None:
        """Weight of one set or door: a float (grey) or (3,) RGB, finite and >= 0 (0 = off).

        Takes effect at the next :meth:`update`.
        """
        j = self.set_id(name_or_path)
        arr = np.asarray(w, np.float64).reshape(-1) if np.ndim(w) else np.full(3, float(w))
        if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise UberBakeError(f"bad weight {w!r} for {self.sets[j].path}: expected a float or 3 floats, "
                                "finite and >= 0", file=self.data.bake_path)
        before = self.combiner.weights[j].copy()
        self.combiner.set_weight(j, arr)
        for pc in getattr(self, "probe_combiners", {}).values():
            pc.set_weight(j, arr)
        self._pending |= not np.array_equal(before, self.combiner.weights[j])

    def set_weights(self, weights: dict | None, *, reset: bool = False) -> None:
        """Several weights at once ({name or path: w}); ``reset``: sets not named go back to
        their default weight (``weights=None, reset=True`` is the load state)."""
        weights = dict(weights or {})
        from uberbake.query import check_weight_names

        check_weight_names(self.sets, weights, self.data.bake_path)
        if reset:
            for s in self.sets:
                self.set_weight(s.path, s.default_weight)
        for k, w in weights.items():
            self.set_weight(k, w)

    @property
    def weights(self) -> dict:
        """{set path: (3,) float32 current weight}."""
        w = self.combiner.weights
        return {s.path: w[s.index] for s in self.sets}

    # -- update and read back --------------------------------------------------------------------

    def update(self):
        """Recombine what the weight changes since the last update touched.

        Returns the combiner's :class:`~uberbake.runtime.host.UpdateReport`
        (``dispatched_combinations``: ids into ``combos.sets``); no change, no dispatch.
        """
        self._pending = False
        for pc in self.probe_combiners.values():
            pc.update()
        return self.combiner.update()

    def probe_values(self, family: str) -> np.ndarray | None:
        """Combined probe rows of ``family`` read back from the GPU, or None (no such probes).

        'llg': (n_llg, 48) float32, SH (4 x RGB) then gradients (4 x RGB x xyz) per probe,
        local grids in storage order; 'glg': (n_glg, 12) float32 SH. Reshape with
        ``[:, :12].reshape(-1, 4, 3)`` / ``[:, 12:].reshape(-1, 4, 3, 3)``. Pending weight
        changes are applied first.
        """
        if self._pending:
            self.update()
        pc = self.probe_combiners.get(family)
        return None if pc is None else pc.read_output().reshape(pc.n_receivers, pc.n_channels)

    def texel_sh(self) -> np.ndarray:
        """(n_texels, n_coeffs, 3) float32 combined radiance SH per texel, read back from the GPU.

        Pending weight changes are applied first (:meth:`update`).
        """
        if self._pending:
            self.update()
        return self.combiner.read_output().reshape(self.n_texels, self.n_channels // 3, 3)

    def pages(self) -> list:
        """Lightmap pages of the current state: list of dict channel -> (H, W) float32.

        The combined SH is encoded per texel with the bake's encoding at the texel normal,
        scattered into the pages and dilated, as ``query.Bake.pages_for`` does; channel
        names and order are those of the bake's EXR pages.
        """
        from uberbake.encode import encode_texels

        sets = self.data.sets
        sh = self.texel_sh().astype(np.float64)
        names, values = encode_texels(self.encoding, sh, sets.normal.astype(np.float64))
        values = np.where(np.isfinite(values), values, np.float32(0.0))
        return scatter_pages(names, values, sets.page, sets.x, sets.y, sets.valid, self.page_shapes,
                             channel_order=self.channel_names or None)

    def release(self) -> None:
        """Free the GL objects (and the context if this runtime created it)."""
        for pc in getattr(self, "probe_combiners", {}).values():
            pc.release()
        self.probe_combiners = {}
        if getattr(self, "combiner", None) is not None:
            self.combiner.release()
            self.combiner = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
