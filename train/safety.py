"""The learned safety critic: a second head that estimates the discounted probability of a
collision, and the greedy rule that drives with it (SQRL, Srinivasan et al. 2020; Recovery RL,
Thananjeyan et al. 2021).

A network with a critic (``SmallQNetwork(critic=True)``, the "small_safe" network) returns
``f32[..., 2 * A]``: the task head's Q-values ``[..., :A]`` and the critic's logits
``[..., A:]``. ``sigmoid(logit)`` estimates, for each action,

    p(s, a) = E[gamma_c ** (k - 1) * collided at decision k]  (k = decisions until the episode
                                                              ends; 0 when it ends otherwise)

under the greedy rule below, bounded in [0, 1] by construction. The rule
(:func:`constrained_greedy`) takes the task head's best among the actions the critic rates at
most ``threshold``; when none is, the critic's safest. With ``threshold >= 1`` every action
qualifies and the rule is the plain argmax of the Q-values.

The critic learns from the same replay as the task head, by the Double DQN pattern: its target
(:func:`critic_targets`) is 1 on a collision, 0 on any other termination, else ``gamma_c`` times
the *target* critic's estimate at the action the *online* network's rule picks in the next
state; the task head bootstraps at that same action, so both evaluate the policy that drives.
It is still the network that drives, on the grid and speed alone: nothing privileged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def split_outputs(outputs, n_actions: int):
    """(q f32[..., A], p_collision f32[..., A] or None): a network's outputs f32[..., A] (no
    critic) or f32[..., 2A] (task Q-values, then the critic's logits) split into the Q-values
    and the critic's collision probabilities."""
    width = outputs.shape[-1]
    if width == n_actions:
        return outputs, None
    if width != 2 * n_actions:
        raise ValueError(f"outputs: expected {n_actions} or {2 * n_actions} values per state "
                         f"(got {width})")
    return outputs[..., :n_actions], jax.nn.sigmoid(outputs[..., n_actions:])


def constrained_greedy(q, p_collision, threshold):
    """i32[...]: argmax of `q` f32[..., A] among the actions with ``p_collision <= threshold``;
    where no action qualifies, argmin of `p_collision` f32[..., A]. ``p_collision=None`` (no
    critic) or ``threshold >= 1``: the plain argmax of `q`."""
    if p_collision is None:
        return jnp.argmax(q, axis=-1).astype(jnp.int32)
    allowed = p_collision <= threshold
    best_allowed = jnp.argmax(jnp.where(allowed, q, -jnp.inf), axis=-1)
    safest = jnp.argmin(p_collision, axis=-1)
    return jnp.where(jnp.any(allowed, axis=-1), best_allowed, safest).astype(jnp.int32)


def decide(outputs, n_actions: int, threshold) -> jax.Array:
    """i32[...]: the greedy action of a network's outputs (:func:`split_outputs`) by
    :func:`constrained_greedy`."""
    q, p = split_outputs(outputs, n_actions)
    return constrained_greedy(q, p, threshold)


def critic_targets(p_next_target, a_next, collided, terminated, gamma_c):
    """f32[B]: the critic's target: 1 where the transition collided, 0 where it ended
    otherwise (terminated), else ``gamma_c * p_next_target[a_next]`` (truncation bootstraps).

    p_next_target f32[B, A]: the target critic's probabilities in the next state; a_next
    i32[B]: the online rule's action there; collided, terminated bool[B]."""
    p_next = jnp.take_along_axis(p_next_target, a_next[:, None], axis=-1)[:, 0]
    bootstrap = jnp.where(terminated, 0.0, gamma_c * p_next)
    return jnp.where(collided, 1.0, bootstrap).astype(jnp.float32)


def critic_loss(logit_taken, targets, weights):
    """(loss f32[], error f32[B]): the importance-weighted mean binary cross-entropy of the
    critic's logits f32[B] at the taken actions against `targets` f32[B] in [0, 1], and the
    probability errors ``sigmoid(logit) - target`` (for the priorities)."""
    targets = jax.lax.stop_gradient(targets)
    per = optax.sigmoid_binary_cross_entropy(logit_taken, targets)
    return jnp.mean(weights * per), jax.nn.sigmoid(logit_taken) - targets
