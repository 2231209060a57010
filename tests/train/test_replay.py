"""Prioritized replay against a NumPy float64 reference: tree sums, sampling law, weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from train.replay import (
    PrioritizedReplay,
    last_occurrence,
    rebuild,
    tree_find,
    tree_init,
    tree_leaves,
    tree_set,
    tree_total,
)

set_jit = jax.jit(tree_set)
find_jit = jax.jit(tree_find)
rebuild_jit = jax.jit(rebuild)


def ref_set(leaves, indices, values):
    """NumPy float64 reference: sequential writes (so the last duplicate wins)."""
    leaves = leaves.copy()
    for i, v in zip(indices, values):
        leaves[i] = v
    return leaves


def ref_prefix_subtree_sums(leaves, n_leaves):
    """float64 sums of every aligned block of 2^k leaves, as the tree should hold them."""
    padded = np.zeros(n_leaves)
    padded[: len(leaves)] = leaves
    out = {}
    size = 1
    while size <= n_leaves:
        out[size] = padded.reshape(-1, size).sum(axis=1)
        size *= 2
    return out


@settings(max_examples=40, deadline=None)
@given(
    capacity=st.integers(1, 37),
    ops=st.lists(
        st.lists(st.tuples(st.integers(0, 36), st.floats(0.0, 100.0)), min_size=1, max_size=6),
        min_size=1,
        max_size=6,
    ),
)
def test_tree_matches_float64_reference_and_rebuild(capacity, ops):
    nodes = tree_init(capacity)
    n_leaves = nodes.shape[0] // 2
    leaves = np.zeros(capacity)
    for batch in ops:
        # A fixed batch size per call (pad with repeats of the first op) keeps shapes static.
        batch = (batch * 6)[:6]
        idx = np.array([i % capacity for i, _ in batch], np.int32)
        val = np.array([v for _, v in batch], np.float32)
        nodes = set_jit(nodes, idx, val)
        leaves = ref_set(leaves, idx, val.astype(np.float64))
    got = np.asarray(nodes)
    # The incremental tree is bit-for-bit the full rebuild from its leaves (no drift).
    np.testing.assert_array_equal(got, np.asarray(rebuild_jit(nodes)))
    np.testing.assert_array_equal(np.asarray(tree_leaves(nodes, capacity)), leaves)
    sums = ref_prefix_subtree_sums(leaves, n_leaves)
    for size, ref in sums.items():
        level = got[n_leaves // size: 2 * n_leaves // size]
        np.testing.assert_allclose(level, ref, rtol=1e-6, atol=1e-5)


def test_duplicate_indices_last_wins():
    nodes = tree_init(8)
    idx = jnp.array([3, 5, 3, 3, 5, 1], jnp.int32)
    val = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], jnp.float32)
    nodes = set_jit(nodes, idx, val)
    leaves = np.asarray(tree_leaves(nodes, 8))
    np.testing.assert_array_equal(leaves, [0, 6, 0, 4, 0, 5, 0, 0])
    assert float(tree_total(nodes)) == 15.0
    np.testing.assert_array_equal(
        np.asarray(jax.jit(last_occurrence)(idx)), [False, False, False, True, True, True]
    )


@settings(max_examples=30, deadline=None)
@given(
    values=st.lists(st.sampled_from([0.0, 0.0, 1e-30, 1e-7, 0.3, 1.0, 7.0, 1e6]),
                    min_size=1, max_size=40),
    masses=st.lists(st.floats(0.0, 1.0), min_size=8, max_size=8),
)
def test_find_never_returns_zero_priority_leaf(values, masses):
    values = np.array(values, np.float32)
    if not (values > 0).any():
        values[-1] = 1.0
    cap = len(values)
    # Set all leaves in one batch of 40 (the largest size drawn; padded by repeating the last
    # leaf and value, which writes the same value again) so that set_jit sees few shapes.
    idx = np.minimum(np.arange(40, dtype=np.int32), cap - 1)
    nodes = set_jit(tree_init(cap), idx, values[idx])
    total = float(tree_total(nodes))
    # Include the worst case: a mass at (or rounding up to) the total.
    mass = np.array(masses + [1.0, 1.0 - 1e-9], np.float32) * np.float32(total)
    idx = np.asarray(find_jit(nodes, mass))
    assert (idx >= 0).all() and (idx < cap).all()
    assert (values[idx] > 0).all()


def test_find_matches_cumsum_reference():
    rng = np.random.default_rng(0)
    values = rng.uniform(0.1, 2.0, 13).astype(np.float32)
    nodes = set_jit(tree_init(13), np.arange(13, dtype=np.int32), values)
    cdf = np.cumsum(values.astype(np.float64))
    mass = rng.uniform(0, cdf[-1], 500)
    # Away from the bin edges (float32 rounding), the leaf is the one whose prefix range holds it.
    ok = np.min(np.abs(mass[:, None] - cdf[None, :]), axis=1) > 1e-4
    expect = np.searchsorted(cdf, mass, side="right")
    got = np.asarray(find_jit(nodes, mass.astype(np.float32)))
    np.testing.assert_array_equal(got[ok], expect[ok])


def _item(i):
    return {"x": jnp.full((2,), i, jnp.float32), "a": jnp.asarray(i, jnp.int32)}


# An empty buffer and batches of items, each built by one compiled program (eager, each op
# would compile on its own).
empty_jit = jax.jit(lambda buf: buf.init(_item(0)), static_argnums=0)
items_jit = jax.jit(jax.vmap(_item))


def test_add_wraps_around_and_new_items_get_max_priority():
    buf = PrioritizedReplay(capacity=5, alpha=0.5, eps=0.01)
    state = empty_jit(buf)
    add = jax.jit(buf.add)
    state = add(state, items_jit(np.arange(3, dtype=np.int32)))
    assert int(state.size) == 3 and int(state.position) == 3
    td = np.array([2.99, 0.0], np.float32)
    state = jax.jit(buf.update)(state, np.array([0, 1], np.int32), td)
    # max |delta| + eps = 3.0; new items enter at 3.0 ** 0.5.
    state = add(state, items_jit(np.arange(3, 6, dtype=np.int32)))
    assert int(state.size) == 5 and int(state.position) == 1
    np.testing.assert_array_equal(np.asarray(state.storage["a"]), [5, 1, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(state.storage["x"][:, 0]), [5, 1, 2, 3, 4])
    leaves = np.asarray(tree_leaves(state.nodes, 5), np.float64)
    s3 = np.sqrt(3.0)
    np.testing.assert_allclose(leaves, [s3, np.sqrt(0.01), 1.0, s3, s3], rtol=1e-6)
    np.testing.assert_allclose(float(state.max_priority), 3.0, rtol=1e-6)


def test_sampling_frequencies_match_priorities_chi_square():
    cap, batch, n_draws = 24, 16, 2000
    buf = PrioritizedReplay(capacity=32, alpha=0.6, eps=1e-6)
    rng = np.random.default_rng(1)
    td = rng.uniform(0.0, 3.0, cap).astype(np.float32)
    td[5] = 0.0  # the smallest priority: eps ** alpha
    p = (np.abs(td).astype(np.float64) + 1e-6) ** 0.6
    prob = p / p.sum()

    @jax.jit  # the buffer set-up and the draws in one compiled program
    def draws(td, key):
        state = buf.init(_item(0))
        state = buf.add(state, jax.vmap(_item)(jnp.arange(cap)))
        state = buf.update(state, jnp.arange(cap), td)
        s = jax.vmap(lambda k: buf.sample(state, k, batch, 0.5))(jax.random.split(key, n_draws))
        return s.indices, s.items["a"], s.probabilities

    idx, a, probs = (np.asarray(x) for x in draws(td, jax.random.key(7)))
    assert (idx < cap).all()  # empty slots are never drawn
    np.testing.assert_array_equal(a, idx)  # items come from their slots
    np.testing.assert_allclose(probs, prob[idx], rtol=1e-5)
    counts = np.bincount(idx.ravel(), minlength=cap)
    expected = prob * idx.size
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    # 23 degrees of freedom: the 99.9% quantile is 49.7; stratification only lowers the spread.
    assert chi2 < 49.7, chi2
    assert counts[5] < 0.001 * idx.size + 10  # the eps-priority item is rare ...


def test_importance_weights_match_reference():
    buf = PrioritizedReplay(capacity=8, alpha=1.0, eps=1e-6)
    td = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], np.float32) - 1e-6
    beta = 0.4

    @jax.jit  # the buffer set-up and the sample in one compiled program
    def sample(td, key):
        state = buf.init(_item(0))
        state = buf.add(state, jax.vmap(_item)(jnp.arange(6)))
        state = buf.update(state, jnp.arange(6), td)
        return buf.sample(state, key, 12, beta)

    s = sample(td, jax.random.key(3))
    p = np.arange(1, 7, dtype=np.float64)
    prob = p / p.sum()
    idx = np.asarray(s.indices)
    w = (6 * prob[idx]) ** -beta
    w /= w.max()
    np.testing.assert_allclose(np.asarray(s.weights), w, rtol=1e-5)
    assert np.isclose(np.asarray(s.weights).max(), 1.0)
    # Stratified: each of the 12 strata covers 21/12 = 1.75 units of mass, so an item of mass
    # >= 3.5 holds a whole stratum and is drawn at least once (slots 3, 4, 5).
    assert {3, 4, 5} <= set(idx.tolist())


def test_same_key_same_sample():
    buf = PrioritizedReplay(capacity=16)
    state = jax.jit(buf.add)(empty_jit(buf), items_jit(np.arange(10, dtype=np.int32)))
    sample = jax.jit(buf.sample, static_argnums=2)
    a = sample(state, jax.random.key(5), 4, 0.4)
    b = sample(state, jax.random.key(5), 4, 0.4)
    np.testing.assert_array_equal(np.asarray(a.indices), np.asarray(b.indices))


@pytest.mark.parametrize(
    "kwargs, field",
    [({"capacity": 0}, "capacity"), ({"alpha": -1.0}, "alpha"), ({"eps": 0.0}, "eps")],
)
def test_bad_config_names_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PrioritizedReplay(**kwargs)
