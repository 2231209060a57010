"""Loss functions: the dollar cost of an accident at one second of a traversal.

A loss is any callable ``loss(q) -> dollars`` on f32[...] pedestrian counts near the car (the
paper's Q_i), elementwise and jit-able. The paper's loss is :class:`LifeLoss` (Eq. 2); other
losses plug into :func:`eval.risk.per_run_risk` the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp


@dataclass(frozen=True)
class LifeLoss:
    """L_i = Q_i * W1: W1 dollars per pedestrian around the car (paper Eq. 2, W1 = $10M)."""

    w1_dollars: float = 10_000_000.0

    def __call__(self, q):
        return jnp.asarray(q, jnp.float32) * jnp.float32(self.w1_dollars)


@dataclass(frozen=True)
class LifeAndPropertyLoss:
    """Loss of life plus a fixed property damage per accident: Q_i * W1 + W2 (dollars)."""

    w1_dollars: float = 10_000_000.0
    property_dollars: float = 50_000.0

    def __call__(self, q):
        q = jnp.asarray(q, jnp.float32)
        return q * jnp.float32(self.w1_dollars) + jnp.float32(self.property_dollars)
