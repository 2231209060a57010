"""Double DQN with proportional prioritized replay, jitted end to end on the vectorized env.

:func:`make_train` builds, from a :class:`~train.config.TrainConfig` and a gymnax-style env,

- ``init(key) -> TrainState``: networks, optimiser, empty replay, ``num_envs`` fresh episodes;
- ``run_chunk(state) -> (state, ChunkMetrics)``: ``iterations_per_chunk`` iterations as one
  ``lax.scan``; an iteration steps every env once (epsilon-greedy: an exploratory action is the
  creeping guide's with probability ``guide_prob``, else uniform), adds the ``num_envs``
  transitions to the replay, then (once it holds ``learning_starts`` of them) does
  ``updates_per_iteration`` prioritized Double DQN updates and the target syncs they call for;
- ``train(key) -> (TrainState, ChunkMetrics[num_chunks])``: the whole run, one scan over chunks.

All three are pure and jit/vmap-able: ``jax.vmap(train)(keys)`` trains several agents at once.
Given the state, a chunk is deterministic, so a run cut into chunks on the host (with
checkpoints between them) ends where the uninterrupted run ends.

Transitions keep ``info["final_observation"]`` as the next observation (the env auto-resets) and
``terminated`` apart from ``truncated``: the target bootstraps on truncation, not on termination.
With ``n_step > 1`` the replay still stores one-step transitions, each also with its truncation
and the iteration that stored it; an update reads each sampled transition's next
``n_step - 1`` of the same env from the ring (:func:`n_step_window`) and bootstraps after the
last one its episode and the buffer allow.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from train.config import TrainConfig
from train.networks import make_network
from train.replay import PrioritizedReplay, ReplayState


@struct.dataclass
class Transition:
    """One env transition as stored (grids possibly float16)."""

    # observation pytree, e.g. Observation(grid f16[3, 40, 30], speed f32[]), or with
    # replay_obs "compact" a train.compact.CompactObservation (values f16[Lp, K])
    obs: Any
    action: jax.Array  # i32[]
    reward: jax.Array  # f32[]
    next_obs: Any  # observation after the step (the terminal one if the episode ended)
    terminated: jax.Array  # bool[]: no bootstrap (collision / goal); truncation bootstraps
    collided: jax.Array  # bool[]: the step ended in a collision (the safety critic's target)
    # Kept only with n_step > 1 (None otherwise, see window_fields): bool[], the episode was
    # cut at its time limit here; i32[], the trainer's iteration that stored it (adjacency)
    truncated: Any = None
    iteration: Any = None
    # Kept only with teacher_weight > 0 (None otherwise, see teacher_fields): i32[], the
    # teacher's action for `obs`'s state (train.teacher), -1 where it gives none
    teacher_action: Any = None


@struct.dataclass
class Learner:
    """What the gradient updates change."""

    params: Any  # online network parameters (pytree of f32)
    target_params: Any  # target network parameters (same structure)
    opt_state: Any  # optax state
    updates: jax.Array  # i32[]: gradient updates done
    # the moving average of the online parameters (TrainConfig.average_decay; the online
    # parameters themselves when it is 0)
    average_params: Any


@struct.dataclass
class TrainState:
    """The whole training state: enough to continue a run bit for bit."""

    learner: Learner
    replay: ReplayState
    env_state: Any  # env state pytree, leading axis [num_envs]
    obs: Any  # current observations, leading axis [num_envs]
    key: jax.Array  # PRNG key
    iteration: jax.Array  # i32[]: iterations done (each = num_envs env steps)
    episode_return: jax.Array  # f32[num_envs]: discounted-free return of the running episodes
    # f32[]: the Lagrange multiplier of the collision constraint, in units of the best return
    # (TrainConfig.collision_rate_target; 0 and unchanged without one; dual_ascent_step)
    collision_multiplier: jax.Array


@struct.dataclass
class ChunkMetrics:
    """Per-chunk reductions (scalars; a stacked axis per chunk and per seed when batched)."""

    env_steps: jax.Array  # i32[]: transitions collected so far (end of chunk)
    updates: jax.Array  # i32[]: gradient updates so far
    episodes: jax.Array  # i32[]: episodes that ended in the chunk
    return_sum: jax.Array  # f32[]: sum of their returns
    successes: jax.Array  # i32[]: of them, with info["success"] (where the env reports it)
    collisions: jax.Array  # i32[]: of them, with info["collision"]
    town_episodes: jax.Array  # i32[]: of them, in a town world (mixed-world training)
    town_collisions: jax.Array  # i32[]: of those, with info["collision"]
    loss_sum: jax.Array  # f32[]: sum of the update losses in the chunk
    q_sum: jax.Array  # f32[]: sum of the batch-mean Q(s, a) of the updates
    n_updates: jax.Array  # i32[]: updates in the chunk
    epsilon: jax.Array  # f32[]: at the end of the chunk
    beta: jax.Array  # f32[]: at the end of the chunk
    # i32[]: transitions stored in the chunk whose observation or next observation dropped
    # pedestrians (more than compact_slots wrote cells; replay_obs "compact" only, else 0)
    overflowed: jax.Array
    collision_multiplier: jax.Array  # f32[]: the Lagrange multiplier after the chunk


def double_dqn_targets(q_next_online, q_next_target, reward, terminated, gamma, double=True,
                       a_star=None, rescale=False):
    """f32[B]: ``r + gamma (1 - terminated) Q_target(s', argmax_a Q_online(s', a))``.

    q_next_online, q_next_target f32[B, A]; reward f32[B]; terminated bool[B]. `a_star`
    i32[B]: the online network's action in s' when its rule is not the plain argmax (the
    safety critic's, :func:`train.safety.constrained_greedy`). With ``double=False``: the DQN
    target ``max_a Q_target(s', a)``. With ``rescale``: the Q-values are in the space of
    :func:`value_rescale`, and the target is ``h(r + gamma (1 - terminated) h^-1(Q_target))``.
    """
    if double:
        if a_star is None:
            a_star = jnp.argmax(q_next_online, axis=-1)
        q_next = jnp.take_along_axis(q_next_target, a_star[:, None], axis=-1)[:, 0]
    else:
        q_next = jnp.max(q_next_target, axis=-1)
    if rescale:
        q_next = value_unrescale(q_next)
    target = reward + gamma * (1.0 - terminated.astype(jnp.float32)) * q_next
    return value_rescale(target) if rescale else target


RESCALE_EPS = 1e-3  # the linear term of the value rescaling (R2D2's epsilon)


def value_rescale(x, eps: float = RESCALE_EPS):
    """h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x: the invertible value rescaling of R2D2
    (Kapturowski et al. 2019, after Pohlen et al. 2018), elementwise. It compresses large
    returns (h(-445) = -20.6) so that a Huber loss of delta 1 can carry them."""
    return jnp.sign(x) * (jnp.sqrt(jnp.abs(x) + 1.0) - 1.0) + eps * x


def value_unrescale(y, eps: float = RESCALE_EPS):
    """The inverse of :func:`value_rescale`, elementwise."""
    root = (jnp.sqrt(1.0 + 4.0 * eps * (jnp.abs(y) + 1.0 + eps)) - 1.0) / (2.0 * eps)
    return jnp.sign(y) * (root**2 - 1.0)


def window_fields(config: TrainConfig, truncated, iteration) -> dict:
    """The :class:`Transition` fields multi-step targets read: ``truncated`` (bool[...]) and
    ``iteration`` (i32[...], broadcast to its shape) with ``config.n_step > 1``, none with the
    one-step target (its replay stores no more than it reads)."""
    if config.n_step == 1:
        return {}
    return {"truncated": truncated,
            "iteration": jnp.full(jnp.shape(truncated), iteration, jnp.int32)}


def teacher_fields(config: TrainConfig, teacher_action) -> dict:
    """The :class:`Transition` field the large-margin loss reads: ``teacher_action``
    (i32[...]) with ``config.teacher_weight > 0``, none without a teacher."""
    return {"teacher_action": teacher_action} if config.teacher_weight > 0 else {}


def priced_reward(reward, collided, collision_price):
    """f32[...]: `reward` with `collision_price` (reward units, f32[]) more charged where
    `collided` (bool[...])."""
    return reward - collision_price * collided.astype(jnp.float32)


def dual_ascent_step(multiplier, collisions, episodes, config: TrainConfig):
    """f32[]: the collision multiplier after one chunk: ``multiplier + lagrange_lr x (rate -
    collision_rate_target)``, rate = `collisions` / `episodes` (i32[]: the chunk's episodes
    that ended in a collision, and all that ended), kept in [0, ``lagrange_max``]; unchanged
    when no episode ended or without a rate target. The gradient step on the dual of
    "collision rate at most the target" (projected onto lambda >= 0)."""
    if config.collision_rate_target <= 0:
        return multiplier
    rate = collisions.astype(jnp.float32) / jnp.maximum(episodes, 1).astype(jnp.float32)
    moved = jnp.clip(multiplier + config.lagrange_lr * (rate - config.collision_rate_target),
                     0.0, config.lagrange_max)
    return jnp.where(episodes > 0, moved, multiplier).astype(jnp.float32)


def n_step_window(storage, indices, n_step: int, n_envs: int, gamma: float,
                  collision_price=0.0):
    """Multi-step returns from a ring of one-step transitions stored ``n_envs`` per iteration.

    storage: the replay's :class:`Transition` storage (leading axis [capacity], with
    ``truncated`` and ``iteration``); indices i32[B]: sampled slots. The transition an env
    stored one iteration later sits ``n_envs`` slots further on (modulo the capacity, a
    multiple of ``n_envs``). Step k of the window is used while steps 0..k-1 did not end the
    episode (terminated or truncated) and slot k holds the iteration after step k-1's (not yet
    written, or overwritten: not used). Returns (reward f32[B]: sum over the m used steps of
    gamma^k r_k, each r_k charged `collision_price` (f32[]) more on a collision, discount
    f32[B]: gamma^m, last i32[B]: the slot of step m - 1, whose ``next_obs`` and
    ``terminated`` the target bootstraps from).
    """
    capacity = storage.reward.shape[0]
    k = jnp.arange(n_step, dtype=jnp.int32)
    slots = (indices[None, :] + n_envs * k[:, None]) % capacity  # i32[n, B]
    next_of_previous = storage.iteration[slots] == storage.iteration[indices][None] + k[:, None]
    ended = storage.terminated[slots] | storage.truncated[slots]
    open_before = jnp.concatenate([jnp.ones_like(ended[:1]), ~ended[:-1]], axis=0)
    used = jnp.cumprod(next_of_previous & open_before, axis=0).astype(bool)  # bool[n, B]
    m = jnp.sum(used, axis=0, dtype=jnp.int32)  # >= 1: step 0 is the sampled one
    powers = jnp.float32(gamma) ** k.astype(jnp.float32)
    r_k = priced_reward(storage.reward[slots], storage.collided[slots], collision_price)
    reward = jnp.sum(jnp.where(used, powers[:, None] * r_k, 0.0), axis=0)
    last = jnp.take_along_axis(slots, (m - 1)[None], axis=0)[0]
    return reward, jnp.float32(gamma) ** m.astype(jnp.float32), last


def td_loss(q_taken, targets, weights, kind: str = "huber"):
    """(loss f32[], td f32[B]): importance-weighted mean of Huber(delta = 1) or squared errors."""
    td = q_taken - jax.lax.stop_gradient(targets)
    per = optax.huber_loss(td, delta=1.0) if kind == "huber" else 0.5 * td**2
    return jnp.mean(weights * per), td


def linear_schedule(start, end, steps, t):
    """f32[]: start -> end linearly over `steps` (then end); `t` in the same units."""
    if steps == 0:
        return jnp.asarray(end, jnp.float32)
    frac = jnp.clip(jnp.asarray(t, jnp.float32) / steps, 0.0, 1.0)
    return jnp.float32(start) + frac * jnp.float32(end - start)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """The optax optimiser of `config` (RMSprop 2.5e-4 by default), with gradient clipping."""
    lr = config.learning_rate
    if config.optimizer == "rmsprop":
        opt = optax.rmsprop(lr, decay=config.rmsprop_decay, eps=config.optimizer_eps)
    else:
        opt = optax.adam(lr, eps=config.optimizer_eps)
    if config.max_grad_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), opt)
    return opt


def _store(obs, dtype):
    """The observation with its float grids (a compact one: its values) cast to the storage
    dtype."""
    from train.compact import CompactObservation, stored

    if isinstance(obs, CompactObservation):
        return stored(obs, dtype)
    return jax.tree.map(
        lambda x: x.astype(dtype) if (x.ndim >= 3 and jnp.issubdtype(x.dtype, jnp.floating))
        else x,
        obs,
    )


class Trainer(NamedTuple):
    """The functions :func:`make_train` returns (all pure; jit/vmap them)."""

    init: Callable  # key -> TrainState
    run_chunk: Callable  # TrainState -> (TrainState, ChunkMetrics)
    train: Callable  # key -> (TrainState, ChunkMetrics[num_chunks])
    # (Learner, ReplayState, key, beta, collision_price=0) -> (Learner, ReplayState,
    # (loss, mean Q))
    update: Callable
    act: Callable  # (params, obs[B], key, epsilon) -> i32[B]
    network: Any  # the flax module
    replay: PrioritizedReplay
    # obs (any leading axes) -> the grid Observation the network sees (identity with
    # replay_obs "grid"; train.compact.grid_of with "compact")
    to_grid: Callable = lambda obs: obs


def _next_target(target_params, params, updates, config: TrainConfig):
    """The target network after update number `updates` (i32[]): Polyak-averaged,
    ``target + target_tau * (online - target)``, when ``config.target_tau > 0``; else the
    online network on every ``target_update_every``-th update and unchanged otherwise."""
    if config.target_tau > 0:
        tau = config.target_tau
        return jax.tree.map(lambda t, p: t + tau * (p - t), target_params, params)
    sync = (updates % config.target_update_every) == 0
    return jax.tree.map(lambda t, p: jnp.where(sync, p, t), target_params, params)


def next_average(average_params, params, config: TrainConfig):
    """The weight average after an update to `params`: ``average + (1 - average_decay) x
    (params - average)`` when ``config.average_decay > 0``, else `params` itself."""
    if config.average_decay <= 0:
        return params
    rate = 1.0 - config.average_decay
    return jax.tree.map(lambda a, p: a + rate * (p - a), average_params, params)


def make_update(config: TrainConfig, network, optimizer, replay: PrioritizedReplay,
                to_grid: Callable = lambda obs: obs):
    """One prioritized Double DQN update on a sampled batch, and the target sync it calls for.

    ``update(learner, replay_state, key, beta, collision_price=0) -> (learner, replay_state,
    (loss f32[], q f32[]))``. `to_grid` turns stored observations (batched) into what the
    network takes. With ``config.collision_rate_target > 0`` `collision_price` (f32[], reward
    units) is charged on every sampled collision on top of its stored reward (the constrained
    objective's multiplier); without one the stored rewards are used as they are.
    A network with a safety critic (:mod:`train.safety`) adds the critic's cross-entropy
    (unweighted) to the loss, both heads bootstrap at the action of the online network's
    constrained rule, and a transition's priority is its TD error plus the critic's error.
    With ``config.teacher_weight > 0`` the loss adds that weight x DQfD's large-margin term
    towards each transition's stored teacher action (:mod:`train.teacher`; priorities stay
    the TD errors).
    """
    from train.safety import constrained_greedy, critic_loss, critic_targets, split_outputs
    from train.teacher import large_margin_loss

    n = network.n_actions
    with_critic = bool(getattr(network, "critic", False))
    constrained = config.collision_rate_target > 0  # else no collision is repriced

    def taken(values, action):
        return jnp.take_along_axis(values, action[:, None], axis=-1)[:, 0]

    def loss_fn(params, target_params, batch, weights, gamma):
        out = network.apply(params, batch.obs)
        out_next_online = jax.lax.stop_gradient(network.apply(params, batch.next_obs))
        out_next_target = network.apply(target_params, batch.next_obs)
        q_taken = taken(out[:, :n], batch.action)
        q_next_online, p_next_online = split_outputs(out_next_online, n)
        q_next_target, p_next_target = split_outputs(out_next_target, n)
        a_next = (constrained_greedy(q_next_online, p_next_online, config.critic_threshold)
                  if with_critic else None)
        targets = double_dqn_targets(q_next_online, q_next_target, batch.reward,
                                     batch.terminated, gamma, config.double, a_next,
                                     config.value_rescale)
        loss, td = td_loss(q_taken, targets, weights, config.loss)
        priority = jnp.abs(td)
        if with_critic:
            c_targets = critic_targets(p_next_target, a_next, batch.collided, batch.terminated,
                                       config.critic_gamma)
            # Not importance-weighted: a collision is a few dozen of the replay's transitions,
            # and the weights would undo the oversampling that lets the critic see them.
            c_loss, c_err = critic_loss(taken(out[:, n:], batch.action), c_targets,
                                        jnp.ones_like(weights))
            loss, priority = loss + c_loss, priority + jnp.abs(c_err)
        if config.teacher_weight > 0:
            loss = loss + config.teacher_weight * large_margin_loss(
                out[:, :n], batch.teacher_action, config.teacher_margin, weights,
                config.teacher_faster_margin_scale)
        return loss, (priority, jnp.mean(q_taken))

    def update(learner: Learner, rstate: ReplayState, key, beta, collision_price=0.0):
        sample = replay.sample(rstate, key, config.batch_size, beta)
        items, gamma = sample.items, config.gamma
        if constrained and config.n_step == 1:
            items = items.replace(reward=priced_reward(items.reward, items.collided,
                                                       collision_price))
        if config.n_step > 1:
            reward, gamma, last = n_step_window(rstate.storage, sample.indices, config.n_step,
                                                config.num_envs, config.gamma,
                                                collision_price if constrained else 0.0)
            items = items.replace(
                reward=reward, terminated=rstate.storage.terminated[last],
                next_obs=jax.tree.map(lambda x: x[last], rstate.storage.next_obs))
        batch = items.replace(obs=to_grid(items.obs), next_obs=to_grid(items.next_obs))
        weights = sample.weights if config.prioritized else jnp.ones_like(sample.weights)
        (loss, (priority, q_mean)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            learner.params, learner.target_params, batch, weights, gamma)
        upd, opt_state = optimizer.update(grads, learner.opt_state, learner.params)
        params = optax.apply_updates(learner.params, upd)
        if config.prioritized:
            rstate = replay.update(rstate, sample.indices, priority)
        updates = learner.updates + 1
        target = _next_target(learner.target_params, params, updates, config)
        learner = Learner(params=params, target_params=target, opt_state=opt_state,
                          updates=updates,
                          average_params=next_average(learner.average_params, params, config))
        return learner, rstate, (loss, q_mean)

    return update


def make_env(config: TrainConfig, env=None, env_params=None):
    """(env, env_params) the learner sees: `env` (default ``crowdsim.make(config.scenario)``,
    its grid with the sub-cell, velocity and path layers of ``config.obs_subcell``,
    ``config.obs_velocity`` and ``config.obs_path``) with the training-side reward and
    decision interval of `config` (:class:`train.shaping.TrainingEnv`; the env as it is for
    the env's reward at one frame per decision). With ``config.town_fraction > 0`` the env is
    a :class:`train.worlds.MixedWorldEnv` and its params a :class:`train.worlds.WorldPool` of
    `env_params` and town stretches."""
    if env is None:
        import crowdsim
        from crowdsim.observation import ObsConfig

        obs = ObsConfig(subcell=config.obs_subcell, velocity=config.obs_velocity,
                        path=config.obs_path)
        env, default = crowdsim.make(config.scenario, obs=obs)
        env_params = default if env_params is None else env_params
    elif env_params is None:
        env_params = env.default_params
    mixed = config.town_fraction > 0
    if mixed:
        from train.worlds import world_pool

        env_params = world_pool(env_params, town_fraction=config.town_fraction,
                                n_town=config.town_pool, stretch_m=config.town_stretch_m,
                                seed=config.seed)
    if config.reward != "env" or config.action_repeat > 1 or mixed:
        from train.shaping import ProgressReward, TrainingEnv

        env = TrainingEnv(env, config.action_repeat, config.reward,
                          ProgressReward(config.progress_per_m, config.time_cost,
                                         config.finish_bonus, config.near_penalty_scale,
                                         config.collision_scale),
                          safe_reward_of(config, env_params) if config.reward == "safe" else None)
    if mixed:
        from train.worlds import MixedWorldEnv

        env = MixedWorldEnv(env)
    return env, env_params


def safe_reward_of(config: TrainConfig, env_params):
    """The :class:`train.shaping.SafeReward` of `config` on `env_params` (one scenario, or
    several stacked): a collision costs ``config.collision_margin`` x the best return of an
    episode on the longest of their paths."""
    import numpy as np

    from train.shaping import SafeReward, best_return

    sr = SafeReward(progress_per_m=config.progress_per_m, time_cost=config.time_cost,
                    goal_bonus=config.finish_bonus, near_scale=config.near_penalty_scale)
    longest = float(np.max(np.asarray(env_params.scene.route.length_m)))
    # The reward parameters of stacked scenarios are one set (their first).
    rp = jax.tree.map(lambda x: float(np.asarray(x).reshape(-1)[0]), env_params.reward)
    best = best_return(sr, longest, env_params.sim.vehicle.max_speed, rp)
    return sr.replace(collision_cost=config.collision_margin * best)


def in_its_world(env, of_state: Callable) -> Callable:
    """``of_state(env_state, env_params)`` for the states of `env`: in a mixed-world env
    (:class:`train.worlds.MixedWorldEnv`) called with the world of the state's episode."""
    if hasattr(env, "world_params"):
        return lambda st, p: of_state(st.inner, env.world_params(st, p))
    return of_state


def guide_params(config: TrainConfig):
    """The creeping guide's :class:`train.guide.GuideParams` that `config` trains with."""
    from train.guide import GuideParams

    return GuideParams(gap_m=config.guide_gap_m, predict_s=config.guide_predict_s,
                       yield_kerb=config.guide_yield_kerb)


def make_guide(config: TrainConfig, env=None):
    """``guide(env_state, env_params) -> i32[]``: the creeping guide's action (:mod:`train.guide`)
    in one env state (of `env`: in a mixed-world env, in the world of the state's episode)."""
    from train.guide import env_guide

    g_params = guide_params(config)
    return in_its_world(env, lambda st, p: env_guide(st, p, g_params))


def guide_needed(config: TrainConfig) -> bool:
    """Whether a training iteration computes the creeping guide's actions: for exploration
    (``guide_prob > 0``) or for the teacher's labels where they read them."""
    from train.teacher import needs_guide

    return config.guide_prob > 0 or (config.teacher_weight > 0 and needs_guide(
        config.teacher_in_town, config.teacher_at_intersections))


def make_labeller(config: TrainConfig, env=None) -> Callable | None:
    """``labels(env_states, env_params, guide, town) -> i32[B]``: the teacher's label of each
    of a batch of states of `env` (:func:`train.teacher.teacher_labels`; `guide` i32[B], the
    creeping guide's actions on them, or None where no teacher reads it; `town` bool[B], the
    env's episode is a town traversal); None without a teacher (``teacher_weight`` 0)."""
    if config.teacher_weight == 0:
        return None
    from train.lookahead import plan_hold
    from train.teacher import env_lookahead, env_teacher, needs_lookahead, teacher_labels

    v_rule = jax.vmap(in_its_world(env, env_teacher), in_axes=(0, None))
    looks = needs_lookahead(config.teacher_in_town, config.teacher_at_intersections)
    v_look = jax.vmap(in_its_world(
        env, lambda st, p: env_lookahead(
            st, p, plan_hold(config.action_repeat, config.lookahead_reaction_frames),
            config.lookahead_clear_on_road_only)),
        in_axes=(0, None))

    def labels(env_states, env_params, guide, town):
        look = v_look(env_states, env_params) if looks else None
        return teacher_labels(town, v_rule(env_states, env_params), guide,
                              config.teacher_in_town, config.teacher_at_intersections, look)

    return labels


def make_train(config: TrainConfig, env=None, env_params=None) -> Trainer:
    """The jitted-able trainer of `config` on `env` (default: ``crowdsim.make(config.scenario)``).

    `env` follows gymnax 1.0 (``reset``, ``step`` with auto-reset and ``final_observation``,
    ``num_actions``); its observations are pytrees with ``grid`` and ``speed``. With
    ``config.replay_obs = "compact"`` (a crowdsim env) the trainer acts on and stores
    :class:`train.compact.CompactObservation` s instead, and the network sees their grids.
    """
    env, env_params = make_env(config, env, env_params)
    env, to_grid = _observations(config, env, env_params)
    n_envs = config.num_envs
    network = make_network(config.network, env.num_actions)
    optimizer = make_optimizer(config)
    # Uniform replay is the alpha = 0 case of the same buffer (all priorities equal).
    replay = PrioritizedReplay(capacity=config.buffer_size,
                               alpha=config.per_alpha if config.prioritized else 0.0,
                               eps=config.per_eps)
    store_dtype = jnp.dtype(config.obs_dtype)
    update = make_update(config, network, optimizer, replay, to_grid)
    total_iters = config.total_iterations
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    use_guide = config.guide_prob > 0
    labeller = make_labeller(config, env)
    # the guide's actions: for exploration, and for the teacher's labels where they read them
    needs_guide = guide_needed(config)
    if needs_guide:
        v_guide = jax.vmap(make_guide(config, env), in_axes=(0, None))
    # The collision multiplier's unit in reward units: the best return of any episode under
    # the "safe" reward, one reward unit under the others.
    multiplier_unit = 0.0
    if config.collision_rate_target > 0:
        multiplier_unit = (safe_reward_of(config, env_params).collision_cost
                           / config.collision_margin if config.reward == "safe" else 1.0)

    def act(params, obs, key, epsilon, guide=None):
        """Actions i32[B] for a batch of observations: with probability epsilon an exploratory
        one, otherwise the network's greedy one. `guide` i32[B]: the actions an exploratory
        step takes with probability ``config.guide_prob`` (the creeping guide's), else a
        uniformly random one."""
        greedy = greedy_actions(network, params, to_grid(obs), config.critic_threshold)
        return epsilon_greedy(greedy, key, epsilon, env.num_actions, guide, config.guide_prob)

    def init(key) -> TrainState:
        k_net, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = v_reset(jax.random.split(k_env, n_envs), env_params)
        one_obs = jax.tree.map(lambda x: x[0], obs)
        params = network.init(k_net, to_grid(one_obs))
        example = Transition(obs=_store(one_obs, store_dtype), action=jnp.zeros((), jnp.int32),
                             reward=jnp.zeros((), jnp.float32),
                             next_obs=_store(one_obs, store_dtype),
                             terminated=jnp.zeros((), bool), collided=jnp.zeros((), bool),
                             **window_fields(config, jnp.zeros((), bool), 0),
                             **teacher_fields(config, jnp.zeros((), jnp.int32)))
        learner = Learner(params=params, target_params=params,
                          opt_state=optimizer.init(params), updates=jnp.asarray(0, jnp.int32),
                          average_params=params)
        return TrainState(learner=learner, replay=replay.init(example), env_state=env_state,
                          obs=obs, key=k_run, iteration=jnp.asarray(0, jnp.int32),
                          episode_return=jnp.zeros(n_envs, jnp.float32),
                          collision_multiplier=jnp.zeros((), jnp.float32))

    def iteration(state: TrainState, _):
        key, k_act, k_step, k_upd = jax.random.split(state.key, 4)
        env_steps = state.iteration * n_envs
        epsilon = linear_schedule(config.eps_start, config.eps_end, config.eps_decay_steps,
                                  env_steps)
        beta = linear_schedule(config.beta_start, config.beta_end, total_iters, state.iteration)
        guide = v_guide(state.env_state, env_params) if needs_guide else None
        action = act(state.learner.params, state.obs, k_act, epsilon,
                     guide if use_guide else None)
        obs, env_state, reward, terminated, truncated, info = v_step(
            jax.random.split(k_step, n_envs), state.env_state, action, env_params
        )
        hit = terminated & info.get("collision", jnp.zeros_like(terminated))
        teacher = None
        if labeller is not None:  # info["town"]: the step's episode was a town traversal
            teacher = labeller(state.env_state, env_params, guide,
                               info.get("town", jnp.zeros(n_envs, bool)))
        trans = Transition(obs=_store(state.obs, store_dtype), action=action,
                           reward=reward.astype(jnp.float32),
                           next_obs=_store(info["final_observation"], store_dtype),
                           terminated=terminated, collided=hit,
                           **window_fields(config, truncated, state.iteration),
                           **teacher_fields(config, teacher))
        rstate = replay.add(state.replay, trans)
        overflowed = jnp.sum(_overflowed(trans.obs) | _overflowed(trans.next_obs),
                             dtype=jnp.int32)
        done = terminated | truncated
        ep_ret = state.episode_return + reward
        zero_i = jnp.zeros(n_envs, bool)

        # The updates always run and are discarded until the buffer is ready: a lax.cond here
        # made XLA copy the whole replay storage at every iteration (and under vmap over seeds
        # a cond is a select anyway); the waste is the first learning_starts / num_envs
        # iterations only. Only the tree and the learner go through the scan carry; the
        # storage is read from the closure.
        storage = rstate.storage
        price = state.collision_multiplier * multiplier_unit

        def one(c, k):
            lrn, nodes, maxp = c
            rs = rstate.replace(nodes=nodes, max_priority=maxp)
            lrn, rs, (loss, q) = update(lrn, rs, k, beta, price)
            return (lrn, rs.nodes, rs.max_priority), (loss, q)

        (learner, nodes, maxp), (loss, q) = jax.lax.scan(
            one, (state.learner, rstate.nodes, rstate.max_priority),
            jax.random.split(k_upd, config.updates_per_iteration),
        )
        ready = rstate.size >= max(config.learning_starts, 1)

        def pick(new, old):
            return jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)

        learner = pick(learner, state.learner)
        rstate = ReplayState(storage=storage, nodes=pick(nodes, rstate.nodes),
                             max_priority=pick(maxp, rstate.max_priority),
                             position=rstate.position, size=rstate.size)
        loss_sum = jnp.where(ready, jnp.sum(loss), 0.0)
        q_sum = jnp.where(ready, jnp.sum(q), 0.0)
        n_upd = jnp.where(ready, config.updates_per_iteration, 0).astype(jnp.int32)
        stats = {
            "episodes": jnp.sum(done.astype(jnp.int32)),
            "return_sum": jnp.sum(jnp.where(done, ep_ret, 0.0)),
            "successes": jnp.sum(done & info.get("success", zero_i)),
            "collisions": jnp.sum(done & info.get("collision", zero_i)),
            "town_episodes": jnp.sum(done & info.get("town", zero_i)),
            "town_collisions": jnp.sum(done & info.get("town", zero_i)
                                       & info.get("collision", zero_i)),
            "loss_sum": loss_sum,
            "q_sum": q_sum,
            "n_updates": n_upd,
            "epsilon": epsilon,
            "beta": beta,
            "overflowed": overflowed,
        }
        new = TrainState(learner=learner, replay=rstate, env_state=env_state, obs=obs, key=key,
                         iteration=state.iteration + 1,
                         episode_return=jnp.where(done, 0.0, ep_ret),
                         collision_multiplier=state.collision_multiplier)
        return new, stats

    def run_chunk(state: TrainState):
        state, s = jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)
        multiplier = dual_ascent_step(state.collision_multiplier, jnp.sum(s["collisions"]),
                                      jnp.sum(s["episodes"]), config)
        state = state.replace(collision_multiplier=multiplier)
        metrics = ChunkMetrics(
            env_steps=state.iteration * n_envs,
            updates=state.learner.updates,
            episodes=jnp.sum(s["episodes"]),
            return_sum=jnp.sum(s["return_sum"]),
            successes=jnp.sum(s["successes"].astype(jnp.int32)),
            collisions=jnp.sum(s["collisions"].astype(jnp.int32)),
            town_episodes=jnp.sum(s["town_episodes"].astype(jnp.int32)),
            town_collisions=jnp.sum(s["town_collisions"].astype(jnp.int32)),
            loss_sum=jnp.sum(s["loss_sum"]),
            q_sum=jnp.sum(s["q_sum"]),
            n_updates=jnp.sum(s["n_updates"]),
            epsilon=s["epsilon"][-1],
            beta=s["beta"][-1],
            overflowed=jnp.sum(s["overflowed"]),
            collision_multiplier=multiplier,
        )
        return state, metrics

    def train(key):
        state = init(key)
        return jax.lax.scan(lambda st, _: run_chunk(st), state, None, length=config.num_chunks)

    return Trainer(init=init, run_chunk=run_chunk, train=train, update=update, act=act,
                   network=network, replay=replay, to_grid=to_grid)


def _observations(config: TrainConfig, env, env_params):
    """(env, to_grid): the env whose observations the trainer acts on and stores, and the
    function that gives the network's grid :class:`~crowdsim.observation.Observation` of them
    (any leading axes): `env` and the identity with ``replay_obs = "grid"``; with "compact",
    `env` observing :class:`train.compact.CompactObservation` s of ``compact_slots`` slots
    and :func:`train.compact.grid_of`. Reads only the static ``sim`` and ``obs`` of
    `env_params` (one grid and vehicle for stacked scenarios too)."""
    if config.replay_obs == "grid":
        return env, lambda obs: obs
    from crowdsim.observation import footprint_mask
    from train.compact import compact_env, grid_of

    obs_config, vp = env_params.obs, env_params.sim.vehicle
    footprint = footprint_mask(obs_config, vp.length_m, vp.width_m)
    return (compact_env(env, config.compact_slots),
            lambda obs: grid_of(obs, obs_config, footprint))


def _overflowed(obs) -> jax.Array:
    """bool[B]: which of a batch of observations dropped pedestrians (compact ones only)."""
    overflow = getattr(obs, "overflow", None)
    if overflow is None:
        return jnp.zeros(jax.tree.leaves(obs)[0].shape[:1], bool)
    return overflow > 0


def epsilon_greedy(greedy, key, epsilon, n_actions: int, guide=None, guide_prob: float = 0.0):
    """i32[B]: the `greedy` actions (i32[B]), each replaced with probability `epsilon` by an
    exploratory one: `guide`'s (i32[B], when given) with probability `guide_prob`, else one
    drawn uniformly from the `n_actions`."""
    k_u, k_a, k_g = jax.random.split(key, 3)
    b = greedy.shape[0]
    explore = jax.random.uniform(k_u, (b,)) < epsilon
    rand = jax.random.randint(k_a, (b,), 0, n_actions, jnp.int32)
    if guide is not None:
        rand = jnp.where(jax.random.uniform(k_g, (b,)) < guide_prob, guide, rand)
    return jnp.where(explore, rand, greedy)


def greedy_actions(network, params, obs, threshold=1.0) -> jax.Array:
    """i32[B]: the greedy actions for a batch of observations: argmax_a Q(obs, a), or with a
    safety critic the best among the actions it rates at most `threshold`
    (:func:`train.safety.decide`)."""
    from train.safety import decide

    return decide(network.apply(params, obs), network.n_actions, threshold)

