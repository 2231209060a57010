"""Ancestral (forward) sampling of a network's variables."""

from __future__ import annotations

import numpy as np

from .network import Network


def forward_sample(net: Network, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """`n` joint samples of every variable, parents first: name -> i32[n] state indices.

    Every sampled row has positive probability under `net`, so it is valid hard evidence.
    """
    out: dict[str, np.ndarray] = {}
    for v in net.topological_order:
        cpt = np.asarray(net.cpts[v])
        idx = tuple(out[p] for p in net.parents[v])
        probs = cpt[idx] if idx else np.broadcast_to(cpt, (n, cpt.shape[-1]))
        cum = np.cumsum(probs, axis=-1)
        u = rng.random(n)[:, None] * cum[:, -1:]
        out[v] = np.minimum((u >= cum).sum(axis=-1), cpt.shape[-1] - 1).astype(np.int32)
    return out
