"""Clustering of receivers by their exact combination of light sets (uberbake.bake.combinations)."""
import numpy as np
import pytest
import scipy.sparse as sp

from uberbake.bake.combinations import (Combinations, cluster_receivers, masks_from_receivers,
                                        pack_values)


def random_masks(rng, n_sets, n_receivers, p=0.2):
    """Masks with spatially coherent sets (runs) plus scattered receivers, like a level."""
    m = rng.random((n_sets, n_receivers)) < p * 0.25
    for j in range(n_sets):
        a = rng.integers(0, n_receivers)
        m[j, a:a + rng.integers(1, max(2, int(p * n_receivers)))] = True
    return m


def check_clustering(c: Combinations, m: np.ndarray):
    n_sets, n = m.shape
    assert c.n_receivers == n and c.n_sets == n_sets
    affected = np.flatnonzero(m.any(axis=0))
    # every affected receiver exactly once, unaffected ones nowhere
    assert np.array_equal(np.sort(c.receivers), affected)
    assert c.offsets[0] == 0 and c.offsets[-1] == affected.size
    assert np.all(np.diff(c.offsets) > 0)
    assert np.all(c.combination_of[m.any(axis=0) == 0] == -1)
    # each receiver's combination is its true membership; runs are contiguous and ascending
    comb_sorted = np.repeat(np.arange(c.n_combinations), c.counts)
    assert np.array_equal(c.combination_of[c.receivers], comb_sorted)
    membership = np.zeros((c.n_combinations, n_sets), bool)
    for k, sets in enumerate(c.sets):
        assert len(sets) > 0 and list(sets) == sorted(set(sets))
        membership[k, list(sets)] = True
    assert np.array_equal(membership[comb_sorted], m[:, c.receivers].T)
    for k in range(c.n_combinations):
        run = c.receivers[c.offsets[k]:c.offsets[k + 1]]
        assert np.all(np.diff(run) > 0)
    # combinations are distinct
    assert len(set(c.sets)) == c.n_combinations


@pytest.mark.parametrize("seed,n_sets,n", [(0, 5, 2000), (1, 40, 5000), (2, 300, 6000)])
def test_clustering_matches_membership(seed, n_sets, n):
    rng = np.random.default_rng(seed)
    m = random_masks(rng, n_sets, n)
    c = cluster_receivers(m)
    check_clustering(c, m)
    if n_sets == 300:
        assert max(max(s) for s in c.sets) > 255  # bits beyond the first 32 bytes are used


def test_mask_forms_agree():
    rng = np.random.default_rng(3)
    m = random_masks(rng, 17, 800)
    a = cluster_receivers(m)
    b = cluster_receivers(list(m))
    d = cluster_receivers(sp.csr_matrix(m))
    e = cluster_receivers(masks_from_receivers([np.flatnonzero(r) for r in m], 800))
    for x in (b, d, e):
        assert x.sets == a.sets
        assert np.array_equal(x.receivers, a.receivers)
        assert np.array_equal(x.offsets, a.offsets)
    assert a.receivers.dtype == np.int32 and a.offsets.dtype == np.int64


def test_edge_cases():
    empty = cluster_receivers([], n_receivers=10)
    assert empty.n_combinations == 0 and empty.receivers.size == 0
    assert np.array_equal(empty.offsets, [0]) and np.all(empty.combination_of == -1)
    with pytest.raises(ValueError):
        cluster_receivers([])
    # one set over everything -> one combination; an empty set appears in none
    m = np.zeros((3, 50), bool)
    m[1] = True
    c = cluster_receivers(m)
    assert c.sets == [(1,)] and np.array_equal(c.receivers, np.arange(50))
    vals = [np.zeros((0, 2)), np.ones((50, 2)), np.zeros((0, 2))]
    recs = [np.zeros(0, int), np.arange(50), np.zeros(0, int)]
    assert pack_values(c, vals, recs).shape == (50, 2)
    with pytest.raises(ValueError):
        cluster_receivers(np.ones((2, 5), bool), n_receivers=6)


@pytest.mark.parametrize("seed,n_sets", [(4, 9), (5, 300)])
def test_pack_values_layout_and_memory(seed, n_sets):
    rng = np.random.default_rng(seed)
    n, n_ch = 3000, 5
    m = random_masks(rng, n_sets, n, p=0.05)
    c = cluster_receivers(m)
    recs = [rng.permutation(np.flatnonzero(r)) for r in m]  # any order is accepted
    vals = [rng.random((len(r), n_ch)).astype(np.float32) for r in recs]
    packed = pack_values(c, vals, recs)
    assert packed.dtype == np.float32
    # memory is linear in (sets x their receivers)
    assert packed.nbytes == sum(len(r) for r in recs) * n_ch * 4
    assert c.n_value_rows == m.sum()
    # the documented layout: combination, then slot, then receiver order
    dense = np.full((n_sets, n, n_ch), np.nan, np.float32)
    for j in range(n_sets):
        dense[j, recs[j]] = vals[j]
    voff = c.value_offsets
    for k in range(c.n_combinations):
        run = c.receivers[c.offsets[k]:c.offsets[k + 1]]
        for s, j in enumerate(c.sets[k]):
            block = packed[voff[k] + s * run.size: voff[k] + (s + 1) * run.size]
            assert np.array_equal(block, dense[j, run])


def test_pack_values_rejects_mismatched_receivers():
    m = np.zeros((2, 10), bool)
    m[0, :5] = True
    m[1, 3:8] = True
    c = cluster_receivers(m)
    good = [np.arange(5), np.arange(3, 8)]
    vals = [np.ones((5, 1)), np.ones((5, 1))]
    pack_values(c, vals, good)
    with pytest.raises(ValueError):  # receiver 9 is in no combination
        pack_values(c, vals, [np.array([0, 1, 2, 3, 9]), good[1]])
    with pytest.raises(ValueError):  # receiver 0 is not in set 1's combinations
        pack_values(c, vals, [good[0], np.array([0, 4, 5, 6, 7])])
    with pytest.raises(ValueError):  # a duplicate (and so a missing receiver)
        pack_values(c, vals, [np.array([0, 1, 2, 3, 3]), good[1]])
    with pytest.raises(ValueError):
        pack_values(c, vals[:1], good[:1])
