"""GLSL run-time combiner (uberbake.runtime) against its numpy reference, on headless EGL."""
import re

import numpy as np
import pytest

from uberbake import runtime_glsl
from uberbake.bake.combinations import cluster_receivers, pack_values
from uberbake.errors import RuntimeContextError
from uberbake.runtime import (SET_WEIGHT_DTYPE, TILE_DTYPE, Combiner, create_context, glsl,
                              plan_tiles, tile_values)

AHD_LIKE = np.array([0, 1, 2, 0, 1, 2, -1, -1, -1])
SH_RGB = np.tile([0, 1, 2], 4)  # (n_coeffs, 3) flattened, colour last (encode.sh)


# --- layouts without a GPU ---------------------------------------------------------------------

_STD430 = {"uint": (4, 4, "<u4", ()), "int": (4, 4, "<i4", ()), "float": (4, 4, "<f4", ()),
           "vec2": (8, 8, "<f4", (2,)), "vec3": (12, 16, "<f4", (3,)), "vec4": (16, 16, "<f4", (4,)),
           "uvec4": (16, 16, "<u4", (4,))}


def std430_structs(source):
    """{struct name: (members [(name, offset, format, shape)], size)} by the std430 rules."""
    out = {}
    for name, body in re.findall(r"struct\s+(\w+)\s*\{(.*?)\};", source, re.S):
        offset, align_max, members = 0, 4, []
        for typ, member in re.findall(r"^\s*(\w+)\s+(\w+)\s*;", body, re.M):
            size, align, fmt, shape = _STD430[typ]
            offset = -(-offset // align) * align
            members.append((member, offset, fmt, shape))
            offset += size
            align_max = max(align_max, align)
        out[name] = (members, -(-offset // align_max) * align_max)
    return out


def test_dtypes_match_glsl_std430():
    structs = std430_structs(runtime_glsl.load("layout.glsl"))
    assert set(structs) == {"Tile", "SetWeight"}
    for name, dtype in (("Tile", TILE_DTYPE), ("SetWeight", SET_WEIGHT_DTYPE)):
        members, size = structs[name]
        assert dtype.itemsize == size, name
        assert list(dtype.names) == [m[0] for m in members], name
        for member, offset, fmt, shape in members:
            field_dtype, field_offset = dtype.fields[member][:2]
            assert field_offset == offset, (name, member)
            assert field_dtype.base == np.dtype(fmt) and field_dtype.shape == shape, (name, member)


def test_plan_pages_hold_whole_tiles():
    rng = np.random.default_rng(7)
    combos, packed, _, _ = random_level(rng, 2500, 12, 6)
    plan = plan_tiles(combos, 6, local_size=16, max_block_bytes=2048)
    t = plan.tiles
    assert np.all((t["receiver_count"] >= 1) & (t["receiver_count"] <= 16))
    assert plan.n_out_pages == -(-2500 // (2048 // 24))
    # a tile never straddles an output page
    pr = plan.out_page_receivers
    first = combos.receivers[t["receiver_offset"]] // pr
    last = combos.receivers[t["receiver_offset"] + t["receiver_count"] - 1] // pr
    assert np.array_equal(first, last) and np.array_equal(first, t["out_page"])
    pages = tile_values(packed, combos, plan)
    assert all(p.nbytes <= 2048 for p in pages)
    assert sum(p.size for p in pages) == packed.size
    end = t["value_offset"] + t["set_count"] * t["receiver_count"] * 6
    assert np.all(end <= plan.value_page_floats[t["value_page"]])


# --- GPU ----------------------------------------------------------------------------------------



def random_level(rng, n, n_sets, n_ch, p=0.15, empty_sets=()):
    """Random set layout: coherent runs plus scattered receivers; some sets may be empty."""
    m = rng.random((n_sets, n)) < p * 0.2
    for j in range(n_sets):
        a = rng.integers(0, n)
        m[j, a:a + rng.integers(1, max(2, int(p * n)))] = True
    for j in empty_sets:
        m[j] = False
    combos = cluster_receivers(m)
    recs = [np.flatnonzero(r) for r in m]
    vals = [rng.uniform(0.0, 2.0, (len(r), n_ch)).astype(np.float32) for r in recs]
    return combos, pack_values(combos, vals, recs), m, vals


def make(ctx, rng, n, n_sets, colour, **kw):
    combos, packed, m, _ = random_level(rng, n, n_sets, len(colour),
                                        empty_sets=kw.pop("empty_sets", ()))
    base = rng.uniform(0.0, 1.0, (n, len(colour))).astype(np.float32)
    return Combiner(base, combos, packed, n_sets, colour, ctx=ctx, **kw), base, m


def assert_matches(cb):
    out, ref = cb.read_output(), cb.numpy_reference()
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-7)


def test_layout_probe_shader(ctx):
    """The driver's struct layout equals the numpy dtypes (values land in the right fields)."""
    prog = glsl.compute_shader(ctx, "layout_probe.comp.glsl")
    tiles = ctx.buffer(b"\xff" * (3 * TILE_DTYPE.itemsize))
    weights = ctx.buffer(b"\xff" * (3 * SET_WEIGHT_DTYPE.itemsize))
    tiles.bind_to_storage_buffer(0)
    weights.bind_to_storage_buffer(1)
    prog.run(1)
    ctx.finish()
    t = np.frombuffer(tiles.read(), TILE_DTYPE)
    w = np.frombuffer(weights.read(), SET_WEIGHT_DTYPE)
    for i in range(3):
        b = 100 * (i + 1)
        assert [int(t[i][name]) for name in TILE_DTYPE.names] == [b + k for k in range(1, 9)]
        assert w[i]["rgb"].tolist() == [b + 1, b + 2, b + 3] and w[i]["pad"] == b + 4
    for obj in (prog, tiles, weights):
        obj.release()


@pytest.mark.parametrize("seed,n,n_sets,colour,page_bytes,local_size", [
    (0, 3000, 10, SH_RGB, None, 64),
    (1, 2000, 7, AHD_LIKE, 4096, 16),     # many value/base/output pages
    (2, 1500, 40, SH_RGB, 8192, 32),
])
def test_gpu_equals_numpy(ctx, seed, n, n_sets, colour, page_bytes, local_size):
    rng = np.random.default_rng(seed)
    cb, base, _ = make(ctx, rng, n, n_sets, colour, page_bytes=page_bytes, local_size=local_size)
    if page_bytes:
        assert cb.plan.n_value_pages > 1 and cb.plan.n_out_pages > 1
    np.testing.assert_array_equal(cb.read_output(), base)  # static pass
    for _ in range(3):
        for j in rng.choice(n_sets, size=max(1, n_sets // 3), replace=False):
            w = rng.uniform(0, 3, 3) if rng.random() < 0.5 else rng.uniform(0, 3)
            cb.set_weight(int(j), w)
        cb.update()
        assert_matches(cb)
    # channels marked -1 are never combined
    np.testing.assert_array_equal(cb.read_output()[:, colour < 0], base[:, colour < 0])
    cb.release()


def test_no_sets(ctx):
    base = np.random.default_rng(0).random((100, 4)).astype(np.float32)
    combos = cluster_receivers([], n_receivers=100)
    cb = Combiner(base, combos, np.zeros((0, 4), np.float32), 0, [0, 1, 2, -1], ctx=ctx)
    rep = cb.update()
    assert rep.dispatches == 0 and rep.receivers_written == 0
    np.testing.assert_array_equal(cb.read_output(), base)
    cb.release()


def test_one_set_everywhere_rgb_weights(ctx):
    n = 777
    base = np.full((n, 4), 0.5, np.float32)
    combos = cluster_receivers(np.ones((1, n), bool))
    packed = pack_values(combos, [np.ones((n, 4), np.float32)], [np.arange(n)])
    cb = Combiner(base, combos, packed, 1, [0, 1, 2, -1], ctx=ctx)
    cb.set_weight(0, (1.0, 2.0, 3.0))
    rep = cb.update()
    assert rep.dispatched_combinations == [0] and rep.receivers_written == n
    np.testing.assert_array_equal(cb.read_output(), np.tile([1.5, 2.5, 3.5, 0.5], (n, 1)))
    cb.set_weight(0, 1e6)  # large weights stay finite and exact
    cb.update()
    out = cb.read_output()
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, np.tile(np.float32([1e6 + 0.5] * 3 + [0.5]), (n, 1)))
    cb.release()


def test_256_sets_and_empty_set(ctx):
    rng = np.random.default_rng(5)
    cb, _, m = make(ctx, rng, 4000, 260, SH_RGB, empty_sets=(3, 257), local_size=32)
    assert max(max(s) for s in cb.combos.sets) >= 256
    cb.set_weight(3, 1.0)  # initial update is full anyway
    cb.update()
    for j in range(260):
        cb.set_weight(j, rng.uniform(0, 1, 3))
    cb.update()
    assert_matches(cb)
    cb.set_weight(257, 0.7)  # a set with no receivers touches nothing
    rep = cb.update()
    assert rep.dispatches == 0 and rep.dispatched_combinations == []
    cb.set_weight(200, 1e6)
    cb.update()
    assert_matches(cb)
    cb.release()


def test_untouched_combinations_are_not_written(ctx):
    rng = np.random.default_rng(11)
    cb, base, m = make(ctx, rng, 3000, 12, AHD_LIKE, page_bytes=16384)
    for j in range(12):
        cb.set_weight(j, 0.5)
    first = cb.update()
    assert len(first.dispatched_combinations) == cb.combos.n_combinations  # first: everything
    assert_matches(cb)
    # poison the whole output (affected and unaffected receivers) directly on the GPU
    for page in cb.output_pages:
        page.buffer.write(np.full(page.n_receivers * cb.n_channels, np.nan, np.float32).tobytes())
    changed = 4
    cb.set_weight(changed, (0.1, 0.2, 0.3))
    rep = cb.update()
    touched = np.zeros(cb.n_receivers, bool)
    expected = [c for c, sets in enumerate(cb.combos.sets) if changed in sets]
    assert rep.dispatched_combinations == expected
    for c in expected:
        touched[cb.combos.receivers[cb.combos.offsets[c]:cb.combos.offsets[c + 1]]] = True
    assert np.array_equal(touched, m[changed])
    assert rep.receivers_written == touched.sum()
    out, ref = cb.read_output(), cb.numpy_reference()
    assert np.all(np.isnan(out[~touched]))  # untouched (and set-less) receivers keep the poison
    np.testing.assert_allclose(out[touched], ref[touched], rtol=1e-6, atol=1e-7)
    # no change: nothing dispatched; setting an equal weight is no change
    cb.set_weight(changed, (0.1, 0.2, 0.3))
    rep = cb.update()
    assert rep.dispatches == 0 and rep.tiles == 0 and rep.receivers_written == 0
    cb.release()


def test_disabled_sets_are_skipped(ctx):
    """With every value poisoned on the GPU, weight-0 sets must leave the base untouched."""
    rng = np.random.default_rng(12)
    cb, base, m = make(ctx, rng, 1500, 6, SH_RGB)
    cb.set_weight(0, 1.0)
    cb.update()
    for buf in cb.value_buffers:
        buf.write(np.full(buf.size // 4, np.nan, np.float32).tobytes())
    cb.set_weight(0, 0.0)  # all sets now off: the combinations of set 0 are recomputed
    rep = cb.update()
    assert rep.receivers_written == m[0].sum()
    np.testing.assert_array_equal(cb.read_output(), base)  # 0 * NaN would have been NaN
    cb.set_weight(2, 1.0)
    cb.update()
    out = cb.read_output()
    assert np.all(np.isnan(out[m[2]])) and np.array_equal(out[~m[2]], base[~m[2]])
    cb.release()


def test_input_validation(ctx):
    rng = np.random.default_rng(13)
    combos, packed, _, _ = random_level(rng, 200, 3, 4)
    base = np.zeros((200, 4), np.float32)
    with pytest.raises(ValueError):
        Combiner(base[:, :3], combos, packed, 3, [0, 1, 2], ctx=ctx)
    with pytest.raises(ValueError):
        Combiner(base, combos, packed, 3, [0, 1, 2, 3], ctx=ctx)
    bad = packed.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError):
        Combiner(base, combos, bad, 3, [0, 1, 2, -1], ctx=ctx)
    cb = Combiner(base, combos, packed, 3, [0, 1, 2, -1], ctx=ctx)
    with pytest.raises(ValueError):
        cb.set_weight(0, np.nan)
    with pytest.raises(IndexError):
        cb.set_weight(3, 1.0)
    cb.release()


def test_all_shaders_build(ctx):
    """Every variant the host uses compiles (glsl.GLSLError names file and line otherwise)."""
    for colour in (SH_RGB, AHD_LIKE, np.array([-1])):
        defines = {"C_CHANNELS": len(colour), "LOCAL_SIZE": 32,
                   "CHANNEL_COLOUR": "int[](" + ",".join(map(str, colour)) + ")"}
        glsl.compute_shader(ctx, "combine.comp.glsl", defines).release()
    glsl.compute_shader(ctx, "copy.comp.glsl", {"C_CHANNELS": 3, "LOCAL_SIZE": 8}).release()


def test_create_context_error(monkeypatch):
    import moderngl

    def fail(**kw):
        raise Exception("no display")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(RuntimeContextError, match="OpenGL 4.3"):
        create_context()
