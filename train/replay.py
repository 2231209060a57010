"""Proportional prioritized experience replay in pure JAX (usable inside ``jit``/``scan``).

A fixed-capacity ring buffer of transitions (any pytree; each leaf gets a leading axis of
``capacity``) and a sum tree over their priorities (Schaul et al. 2016, proportional variant):

- priorities ``p_i = (|delta_i| + eps) ** alpha`` are kept in the tree's leaves;
  ``P(i) = p_i / sum_k p_k``;
- new items enter at the largest ``|delta| + eps`` seen so far (1.0 before any update);
- a batch is drawn by stratified sampling: the total mass is cut into ``batch_size`` equal
  strata and one item is drawn from each, with probability proportional to its priority;
- importance weights ``w_i = (N * P(i)) ** -beta``, normalised by the batch maximum.

Float drift: the tree is never updated by adding deltas. After leaves change, every inner node on
the touched paths is recomputed as ``left + right`` of its current children, level by level, so
the tree always equals (bit for bit) a rebuild from its leaves; :func:`rebuild` is that rebuild
and the tests check the equality. Sampling descends only into children with a positive sum, so
an empty or zero-priority slot is never drawn while any item has a positive priority.

Layout: ``nodes f32[2 * L]`` with ``L`` the capacity rounded up to a power of two; node 1 is the
root, node ``n`` has children ``2n`` and ``2n + 1``, leaf ``i`` is node ``L + i`` (node 0 and
the leaves past the capacity are unused and stay 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def _leaf_count(capacity: int) -> int:
    return 1 << max(0, (capacity - 1).bit_length())


def tree_init(capacity: int) -> jax.Array:
    """An all-zero sum tree for `capacity` leaves: f32[2 * L], L = capacity rounded up to 2^k."""
    return jnp.zeros(2 * _leaf_count(capacity), jnp.float32)


def tree_total(nodes: jax.Array) -> jax.Array:
    """f32[]: the sum of all leaves (the root)."""
    return nodes[1]


def tree_leaves(nodes: jax.Array, capacity: int) -> jax.Array:
    """f32[capacity]: the leaf priorities."""
    n_leaves = nodes.shape[0] // 2
    return nodes[n_leaves: n_leaves + capacity]


def rebuild(nodes: jax.Array) -> jax.Array:
    """The tree recomputed from its leaves (each inner node = left child + right child)."""
    n_leaves = nodes.shape[0] // 2
    level = nodes[n_leaves:]
    levels = [level]
    while level.shape[0] > 1:
        level = level[0::2] + level[1::2]
        levels.append(level)
    # nodes[2^d : 2^(d+1)] holds depth d; levels[-1] is the root (depth 0).
    return jnp.concatenate([jnp.zeros(1, nodes.dtype)] + levels[::-1])


def last_occurrence(indices: jax.Array) -> jax.Array:
    """bool[B]: entry b is the last in the batch with its index (so duplicates: last one wins)."""
    b = indices.shape[0]
    same = indices[:, None] == indices[None, :]
    later = jnp.arange(b)[None, :] > jnp.arange(b)[:, None]
    return ~jnp.any(same & later, axis=1)


def tree_set(nodes: jax.Array, indices: jax.Array, values: jax.Array) -> jax.Array:
    """Set leaves ``indices`` (i32[B]) to ``values`` (f32[B]) and recompute their ancestors.

    Where an index repeats, the value of its last occurrence is kept.
    """
    n_leaves = nodes.shape[0] // 2
    keep = last_occurrence(indices)
    # Entries that are not kept are sent out of bounds and dropped by the scatter.
    pos = jnp.where(keep, indices + n_leaves, nodes.shape[0])
    nodes = nodes.at[pos].set(values.astype(nodes.dtype), mode="drop")
    node = indices + n_leaves
    for _ in range(n_leaves.bit_length() - 1):
        node = node // 2
        # Duplicated parents all write the same value, so the scatter is well defined.
        nodes = nodes.at[node].set(nodes[2 * node] + nodes[2 * node + 1])
    return nodes


def tree_find(nodes: jax.Array, mass: jax.Array) -> jax.Array:
    """i32[B]: for each ``mass`` (f32[B] in [0, total)), the leaf whose prefix range holds it.

    Descends only into children with a positive sum, so a zero-priority leaf is never returned
    while the total is positive (rounding can otherwise walk past the last positive leaf).
    """
    n_leaves = nodes.shape[0] // 2

    def level(_, carry):
        node, mass = carry
        left = nodes[2 * node]
        right = nodes[2 * node + 1]
        go_right = ((mass >= left) & (right > 0)) | (left <= 0)
        return 2 * node + go_right.astype(jnp.int32), jnp.where(go_right, mass - left, mass)

    # A loop, not unrolled: its result is materialised, so XLA cannot fuse the descent into
    # the consumers of what the indices gather (it did: the descent was recomputed for every
    # element of a sampled batch of grids, 8,400 per item; the shipped update took 50-60 ms
    # instead of 6 on a 2-core CPU).
    node, _ = jax.lax.fori_loop(0, n_leaves.bit_length() - 1, level,
                                (jnp.ones(mass.shape, jnp.int32), mass))
    return node - n_leaves


@struct.dataclass
class ReplayState:
    """The buffer: storage, sum tree, ring position."""

    storage: Any  # pytree; every leaf has leading axis [capacity]
    nodes: jax.Array  # f32[2L]: the sum tree of p_i = (|delta| + eps)^alpha
    max_priority: jax.Array  # f32[]: largest |delta| + eps seen (new items get it ^ alpha)
    position: jax.Array  # i32[]: next slot to write (ring)
    size: jax.Array  # i32[]: slots holding an item, <= capacity


@struct.dataclass
class Sample:
    """A sampled batch."""

    items: Any  # pytree; every leaf has leading axis [B]
    indices: jax.Array  # i32[B]: their slots (for :meth:`PrioritizedReplay.update`)
    probabilities: jax.Array  # f32[B]: P(i)
    weights: jax.Array  # f32[B]: importance weights (N P(i))^-beta / max over the batch


@dataclass(frozen=True)
class PrioritizedReplay:
    """Proportional PER with a ring buffer of `capacity` items (the paper: 10,000, alpha 0.6).

    ``add`` takes batches of ``add_batch_size`` items at once (one per vectorized env); shapes are
    static, so this is fixed when the buffer is made.
    """

    capacity: int = 10_000
    alpha: float = 0.6
    eps: float = 1e-6  # added to |delta| so that no item gets priority 0

    def __post_init__(self):
        if not (isinstance(self.capacity, int) and self.capacity >= 1):
            raise ValueError(f"capacity: must be a positive integer (got {self.capacity!r})")
        if not self.alpha >= 0:
            raise ValueError(f"alpha: must be >= 0 (got {self.alpha!r})")
        if not self.eps > 0:
            raise ValueError(f"eps: must be > 0 (got {self.eps!r})")

    def init(self, example_item) -> ReplayState:
        """An empty buffer for items shaped like `example_item` (one item, no batch axis)."""
        storage = jax.tree.map(
            lambda x: jnp.zeros((self.capacity,) + jnp.shape(x), jnp.asarray(x).dtype),
            example_item,
        )
        return ReplayState(
            storage=storage,
            nodes=tree_init(self.capacity),
            max_priority=jnp.asarray(1.0, jnp.float32),
            position=jnp.asarray(0, jnp.int32),
            size=jnp.asarray(0, jnp.int32),
        )

    def add(self, state: ReplayState, items) -> ReplayState:
        """Append a batch of items (leading axis [B], B <= capacity), overwriting the oldest."""
        b = jax.tree.leaves(items)[0].shape[0]
        if b > self.capacity:
            raise ValueError(f"add: batch of {b} items exceeds capacity {self.capacity}")
        idx = (state.position + jnp.arange(b, dtype=jnp.int32)) % self.capacity
        storage = jax.tree.map(
            lambda s, x: s.at[idx].set(x.astype(s.dtype)), state.storage, items
        )
        prio = jnp.full((b,), state.max_priority**self.alpha, jnp.float32)
        return state.replace(
            storage=storage,
            nodes=tree_set(state.nodes, idx, prio),
            position=(state.position + b) % self.capacity,
            size=jnp.minimum(state.size + b, self.capacity),
        )

    def sample(self, state: ReplayState, key, batch_size: int, beta) -> Sample:
        """Stratified proportional sample of `batch_size` items; the buffer must not be empty."""
        total = tree_total(state.nodes)
        u = jax.random.uniform(key, (batch_size,), jnp.float32)
        mass = (jnp.arange(batch_size, dtype=jnp.float32) + u) * (total / batch_size)
        # Keep every mass strictly below the total despite rounding.
        mass = jnp.minimum(mass, jnp.nextafter(total, jnp.float32(0)))
        idx = tree_find(state.nodes, mass)
        n_leaves = state.nodes.shape[0] // 2
        prob = state.nodes[idx + n_leaves] / total
        n = state.size.astype(jnp.float32)
        # (N P)^-beta / max (N P)^-beta = (P / min P)^-beta; the log form avoids overflow.
        log_w = -beta * jnp.log(n * prob)
        weights = jnp.exp(log_w - jnp.max(log_w))
        items = jax.tree.map(lambda s: s[idx], state.storage)
        return Sample(items=items, indices=idx, probabilities=prob, weights=weights)

    def update(self, state: ReplayState, indices, abs_td) -> ReplayState:
        """Set the priorities of slots ``indices`` (i32[B]) from ``|delta|`` (f32[B]).

        Repeated indices: the last occurrence wins.
        """
        p = jnp.abs(abs_td).astype(jnp.float32) + jnp.float32(self.eps)
        return state.replace(
            nodes=tree_set(state.nodes, indices, p**self.alpha),
            max_priority=jnp.maximum(state.max_priority, jnp.max(p)),
        )


def item_bytes(example_item) -> int:
    """Bytes one stored item takes (its leaves, no batch axis), e.g. one transition."""
    def nbytes(x):  # arrays, NumPy scalars and jax.ShapeDtypeStruct alike
        x = x if hasattr(x, "dtype") else np.asarray(x)
        return int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize

    return sum(nbytes(x) for x in jax.tree.leaves(example_item))


def replay_bytes(capacity: int, bytes_per_item: int) -> int:
    """Bytes of a :class:`ReplayState` of `capacity` items of `bytes_per_item` each: the
    storage and the sum tree (f32[2 L], L the capacity rounded up to a power of two)."""
    return capacity * bytes_per_item + 2 * _leaf_count(capacity) * 4 + 12  # + 3 scalars


def max_capacity(bytes_per_item: int, budget_bytes: int) -> int:
    """The largest capacity whose :func:`replay_bytes` fit in `budget_bytes` (0 if none)."""
    lo, hi = 0, budget_bytes // max(bytes_per_item, 1) + 1  # replay_bytes(hi) > budget
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if replay_bytes(mid, bytes_per_item) <= budget_bytes else (lo, mid)
    return lo
