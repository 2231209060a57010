"""Training-side changes to the env's reward, and the decision interval (action repeat).

The default training reward is :class:`ProgressReward` ("progress", ``TrainConfig.reward``),
played through :class:`TrainingEnv` (one decision every ``action_repeat`` frames); the env's
own reward (the published reading of :mod:`crowdsim.reward`) is ``reward="env"``. Evaluation
always uses the env's own success/collision figures, never a training reward.

Why a training reward: under :mod:`crowdsim.reward`'s reading of the chart

- r4 = +0.25 is paid at every step that slows down from above v1 = 1.5 m/s within d1 = 7 m of
  a pedestrian, while free driving earns about 0.004 per step, so a policy that hovers near
  pedestrians just above 1.5 m/s, alternating accelerating and slowing, collects r4 over and
  over and never needs to reach the goal;
- standing still earns exactly 0 while every approach to a pedestrian costs r6/r7, and nothing
  charges for time, so a learner settles on braking for the whole episode;
- the progress reward r1 (0.005 per metre) is paid only with nobody within d1 = 7 m, which in
  the crowded intersections is almost never, so scaling it does not make crossing pay.

:class:`ProgressReward` ("progress") pays progress everywhere, a bonus for finishing, a cost per
frame, and r4 only once per slow-down; its proximity penalties r6/r7 are scaled by
``near_scale``. Two defects remain in it: r4 is paid again at every brake that follows a
non-brake decision (alternating brake and throttle beside a walker farms it), and a collision
(-5) costs less than a crossing earns (about 10 in progress plus 5 for finishing), so a
collision near the goal still has a positive return.

:class:`SafeReward` ("safe") removes both by construction:

- the slow-down bonus is potential-based shaping (Ng, Harada and Russell 1999):
  ``Phi = -slow_per_mps * max(v - v1, 0)`` while someone is within d4 (0 otherwise), and the
  frame pays ``Phi(now) - Phi(before)``. Over any stretch the bonus sums to
  ``Phi(end) - Phi(start)``: braking beside a walker pays exactly what speeding up beside
  them cost, so no sequence of brakes and throttles earns more than driving steadily to the
  same final speed;
- a collision costs ``collision_margin`` times the best return any training episode can
  reach (:func:`best_return`: all the progress of the longest path, the finishing bonus and
  the largest possible shaping gain; the free-driving term never outweighs the time cost),
  so every collision is worse than any crossing, at any point of any episode.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


class _EnvWrapper:
    """Forwards everything it does not define to the wrapped env (``self._env``)."""

    def __getattr__(self, name):
        if name == "_env":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self._env, name)

    @property
    def default_params(self):
        return self._env.default_params


# ---------------------------------------------------------------------------------------------
# The training reading of the chart ("progress") and the decision interval (action repeat)
# ---------------------------------------------------------------------------------------------

REWARDS = ("env", "progress", "safe")


@struct.dataclass
class ProgressReward:
    """The training reward "progress" (per frame; metres, m/s, reward units).

    Evaluated after every frame, top to bottom, first match wins for the first three lines,
    then the terms of line 4 are added (d, v, v_prev as in :mod:`crowdsim.reward`)::

        1. collision                          -> collision_scale * r5 (r5 = -5.0, terminal)
        2. v > v2 (10 m/s)                    -> r3 = -0.25
        3. otherwise  progress_per_m * metres advanced along the path  (everywhere, also
                      near pedestrians: the published reading pays it only when d > d1,
                      which in the crowded intersections is almost never)
                    - time_cost               (standing still is not free)
                    + goal_bonus when the path is completed (finishing pays)
                    + the near/free term:
           d > d1 (7 m)                       -> r2 * v / v2 (free driving)
           d <= d3 (1 m) and v > 0            -> near_scale * r6 (r6 = -1.5)
           d <= d4 (2 m), v < v_prev, v_prev > v1 and the previous frame did not slow
                                              -> r4 = +0.25 once per slow-down (cannot be
                                                 farmed by alternating throttle and brake)
           d <= d4 and v > v1                 -> near_scale * r7 (r7 = -0.25)
           otherwise                          -> 0
    """

    # Defaults: TrainConfig's (the shipped recipe).
    progress_per_m: float = 0.1  # the 101 m path is worth about 10
    time_cost: float = 0.006  # per frame: 4.05 over a whole 45 s episode
    goal_bonus: float = 5.0
    near_scale: float = 0.1  # multiplies r6 and r7 (per-frame proximity penalties)
    collision_scale: float = 1.0  # multiplies r5 (collision)


def progress_reward(prev_speed, prev_slowing, speed, progress_m, d_left, d_right, collided,
                    goal, rp, pr: ProgressReward):
    """(reward f32[], slowing bool[]) of one frame under :class:`ProgressReward`.

    prev_speed, speed m/s; prev_slowing bool: the previous frame slowed down; progress_m metres
    advanced this frame; d_left, d_right m (capped at d2); rp: the env's ``RewardParams``.
    """
    d = jnp.minimum(d_left, d_right)
    slowing = speed < prev_speed
    near = jnp.where(
        (d <= rp.d3) & (speed > 0.0), pr.near_scale * rp.r6,
        jnp.where((d <= rp.d4) & slowing & (prev_speed > rp.v1) & ~prev_slowing, rp.r4,
                  jnp.where((d <= rp.d4) & (speed > rp.v1), pr.near_scale * rp.r7, 0.0)))
    near = jnp.where(d > rp.d1, rp.r2 * speed / rp.v2, near)
    base = (pr.progress_per_m * progress_m - pr.time_cost
            + jnp.where(goal, pr.goal_bonus, 0.0) + near)
    reward = jnp.where(collided, pr.collision_scale * rp.r5,
                       jnp.where(speed > rp.v2, rp.r3, base))
    return reward.astype(jnp.float32), slowing


@struct.dataclass
class SafeReward:
    """The training reward "safe" (per frame; metres, m/s, reward units).

    With d, v as in :mod:`crowdsim.reward` and Phi the slow-down potential (module doc)::

        1. collision                        -> -collision_cost (terminal; collision_cost >
                                               any episode's return, see best_return)
        2. v > v2 (10 m/s)                  -> r3 = -0.25
        3. otherwise  progress_per_m * metres advanced - time_cost
                    + goal_bonus when the path is completed
                    + Phi(now) - Phi(before)   (Phi = -slow_per_mps * max(v - v1, 0) within d4)
                    + the near/free term:
           d > d1 (7 m)                     -> r2 * v / v2 (free driving)
           d <= d3 (1 m) and v > 0          -> near_scale * r6
           d <= d4 (2 m) and v > v1         -> near_scale * r7
           otherwise                        -> 0
    """

    progress_per_m: float = 0.1
    time_cost: float = 0.006
    goal_bonus: float = 5.0
    near_scale: float = 0.1
    # r4 / v1: braking from 3 m/s to walking pace beside a walker pays r4 = 0.25 as before.
    slow_per_mps: float = 0.25 / 1.5
    collision_cost: float = 40.0  # positive; make_env sets it from best_return


def best_return(sr: SafeReward, path_length_m: float, max_speed: float, rp) -> float:
    """An upper bound of the return of any episode under `sr` on a path of `path_length_m`
    metres, for a car of top speed `max_speed` m/s (rp: the env's ``RewardParams``).

    Progress sums to at most the path length, the goal bonus is paid once, the potential
    shaping sums to ``Phi(end) - Phi(start) <= slow_per_mps * (max_speed - v1)``, and a frame's
    free-driving term ``r2 * v / v2 <= r2`` adds nothing net of the time cost while
    ``r2 <= time_cost`` (otherwise the bound is refused: it would grow with episode length).
    The speeding and proximity terms are penalties.
    """
    if rp.r2 > sr.time_cost:
        raise ValueError(f"time_cost: must be >= r2 = {rp.r2} for a bounded return under the "
                         f"'safe' reward (got {sr.time_cost!r})")
    return (sr.progress_per_m * path_length_m + max(sr.goal_bonus, 0.0)
            + sr.slow_per_mps * max(max_speed - rp.v1, 0.0))


def slow_down_potential(speed, d, rp, sr: SafeReward):
    """f32[]: Phi of a frame, ``-slow_per_mps * max(v - v1, 0)`` if someone is within d4."""
    return jnp.where(d <= rp.d4, -sr.slow_per_mps * jnp.maximum(speed - rp.v1, 0.0), 0.0)


def safe_reward(prev_potential, speed, progress_m, d_left, d_right, collided, goal, rp,
                sr: SafeReward):
    """(reward f32[], potential f32[]) of one frame under :class:`SafeReward`.

    prev_potential: Phi of the previous frame (0 at the start of an episode); speed m/s;
    progress_m metres advanced this frame; d_left, d_right m (capped at d2).
    """
    d = jnp.minimum(d_left, d_right)
    potential = slow_down_potential(speed, d, rp, sr)
    near = jnp.where(
        (d <= rp.d3) & (speed > 0.0), sr.near_scale * rp.r6,
        jnp.where((d <= rp.d4) & (speed > rp.v1), sr.near_scale * rp.r7, 0.0))
    near = jnp.where(d > rp.d1, rp.r2 * speed / rp.v2, near)
    base = (sr.progress_per_m * progress_m - sr.time_cost
            + jnp.where(goal, sr.goal_bonus, 0.0) + near + potential - prev_potential)
    reward = jnp.where(collided, -sr.collision_cost, jnp.where(speed > rp.v2, rp.r3, base))
    return reward.astype(jnp.float32), potential.astype(jnp.float32)


@struct.dataclass
class TrainingState:
    """The wrapped env's state: the env's own, whether its last frame slowed down ("progress")
    and the slow-down potential of its last frame ("safe")."""

    inner: Any  # crowdsim.env.EnvState
    slowing: jax.Array  # bool[]
    potential: jax.Array  # f32[]


class TrainingEnv(_EnvWrapper):
    """An intersection env seen by the learner: one decision every ``action_repeat`` frames.

    The simulator still runs at its own 15 FPS; the chosen action is held for
    ``action_repeat`` frames (fewer if the episode ends first) and the rewards of those frames
    are summed. ``reward``: "env" (the env's reward, the published reading), "progress"
    (:class:`ProgressReward`, parameters `progress`) or "safe" (:class:`SafeReward`, parameters
    `safe`). ``info`` is the env's, of the last frame played (the terminal one when the
    episode ended). gymnax interface with auto-reset and ``info["final_observation"]``;
    observations of the intermediate frames are never built. `observe(inner_state, params)`
    builds the observations (default: the env's ``get_obs``, the grid).
    """

    def __init__(self, env, action_repeat: int = 1, reward: str = "progress",
                 progress: ProgressReward | None = None, safe: SafeReward | None = None,
                 observe=None):
        if not (isinstance(action_repeat, int) and action_repeat >= 1):
            raise ValueError(f"action_repeat: must be a positive integer (got {action_repeat!r})")
        if reward not in REWARDS:
            raise ValueError(f"reward: must be one of {list(REWARDS)} (got {reward!r})")
        if not hasattr(env, "_transition"):
            raise ValueError("env: TrainingEnv needs a crowdsim intersection env "
                             f"(got {type(env).__name__})")
        self._env = env
        self.action_repeat = action_repeat
        self.reward = reward
        self.progress = ProgressReward() if progress is None else progress
        self.safe = SafeReward() if safe is None else safe
        self.observe = env.get_obs if observe is None else observe

    def _identity(self):
        return (self._env, self.action_repeat, self.reward, self.progress, self.safe,
                self.observe)

    def __eq__(self, other):  # equal wrappers of one env: a compiled evaluation is reused
        return isinstance(other, TrainingEnv) and self._identity() == other._identity()

    def __hash__(self):
        return hash(self._identity())

    @property
    def num_actions(self) -> int:
        return self._env.num_actions

    def reset(self, key, params=None):
        params = self.default_params if params is None else params
        inner = self._env._initial_state(key, params)  # the env's reset, without its grid
        return self.observe(inner, params), TrainingState(
            inner=inner, slowing=jnp.asarray(False), potential=jnp.asarray(0.0, jnp.float32))

    def _frame(self, state: TrainingState, action, params):
        """One frame: (state, reward, terminated, truncated, info)."""
        from crowdsim.pedestrians import carriageways, on_carriageway
        from crowdsim.reward import bumper_distances

        env = self._env
        _, inner, r_env, term, trunc, info = env._transition(None, state.inner, action, params)
        slowing, potential = inner.car.speed < state.inner.car.speed, state.potential
        if self.reward == "env":
            reward = r_env
        else:
            vp = params.sim.vehicle
            # Only pedestrians on the carriageway count as near: one waiting on the kerb for
            # the car to pass (crowdsim.pedestrians) is out of its way.
            roads = carriageways(inner.peds, params.scene)
            on_road = inner.peds.active & on_carriageway(inner.peds.pos, roads)
            d_left, d_right = bumper_distances(inner.car.pos, inner.car.yaw, inner.peds.pos,
                                               on_road, vp.length_m, vp.width_m,
                                               params.reward.d2)
            progress_m = inner.car.progress_m - state.inner.car.progress_m
            goal = info["goal"] & ~info["collision"]
            if self.reward == "progress":
                reward, slowing = progress_reward(
                    state.inner.car.speed, state.slowing, inner.car.speed, progress_m, d_left,
                    d_right, info["collision"], goal, params.reward, self.progress)
            else:
                reward, potential = safe_reward(
                    state.potential, inner.car.speed, progress_m, d_left, d_right,
                    info["collision"], goal, params.reward, self.safe)
        new = TrainingState(inner=inner, slowing=slowing, potential=potential)
        return new, reward, term, trunc, info

    def step(self, key, state: TrainingState, action, params=None):
        """``action_repeat`` frames with the same action, then auto-reset if the episode ended."""
        params = self.default_params if params is None else params
        state, reward, term, trunc, info, final_obs = self.play(state, action, params)
        done = term | trunc
        obs_re, state_re = self.reset(key, params)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_re, state)
        obs = jax.tree.map(lambda a, b: jnp.where(done, a, b), obs_re, final_obs)
        info = dict(info)
        info["final_observation"] = final_obs
        return obs, state, reward, term, trunc, info

    def play(self, state: TrainingState, action, params):
        """One decision without the auto-reset: ``action_repeat`` frames (fewer if the episode
        ends) -> (state, reward f32[], terminated, truncated, info, observation of the state)."""
        state, reward, term, trunc, info = self._frame(state, action, params)
        done = term | trunc
        for _ in range(self.action_repeat - 1):
            s2, r2, te2, tr2, in2 = self._frame(state, action, params)

            def keep(new, old, done=done):
                return jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)

            state, info = keep(s2, state), keep(in2, info)
            reward = reward + jnp.where(done, 0.0, r2)
            term, trunc = keep(te2, term), keep(tr2, trunc)
            done = term | trunc
        return state, reward.astype(jnp.float32), term, trunc, info, self.observe(state.inner,
                                                                                   params)

    def step_env(self, key, state, action, params=None):
        """As :meth:`step` (used by evaluation only through its ``info``)."""
        return self.step(key, state, action, params)
