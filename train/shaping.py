"""Optional training-side changes to the env's reward (off by default: the published reward).

Why: under :mod:`crowdsim.reward`'s reading of the chart, r4 = +0.25 is paid at every step that
slows down from above v1 = 1.5 m/s within d1 = 7 m of a pedestrian, while free driving earns
about 0.004 per step. A policy that hovers near pedestrians just above 1.5 m/s and alternates
accelerating and slowing collects r4 over and over and never needs to reach the goal (the
first paper-config run did exactly that: 0% success, 100% time-outs). These knobs let a run
scale r4, add a goal bonus and a cost per step; evaluation always uses the env's own
figures, not the reward.

The second run (r4 off, goal bonus 1) learned the opposite: standing still earns exactly 0 while
every approach to a pedestrian costs r6/r7, so the greedy policy braked for the whole episode
(0% success, 100% time-outs). Nothing in the published reward charges for time, so
``step_penalty`` adds a cost per step.

``ShapedEnv(env, slowdown_scale, goal_bonus, step_penalty)`` has the env's gymnax interface;
the reward of a step becomes ``r`` with r4 replaced by ``slowdown_scale * r4`` (the r4 branch is
recognised by its exact value, which no other branch of the chart produces), plus
``goal_bonus`` when ``info["goal"]`` (the path was completed without collision), minus
``step_penalty``.
"""

from __future__ import annotations

import jax.numpy as jnp


class ShapedEnv:
    """The env with its reward changed as described in the module docstring."""

    def __init__(self, env, slowdown_scale: float = 1.0, goal_bonus: float = 0.0,
                 step_penalty: float = 0.0):
        self._env = env
        self.slowdown_scale = float(slowdown_scale)
        self.goal_bonus = float(goal_bonus)
        self.step_penalty = float(step_penalty)

    def __getattr__(self, name):
        return getattr(self._env, name)

    @property
    def default_params(self):
        return self._env.default_params

    def reset(self, key, params=None):
        return self._env.reset(key, params)

    def step(self, key, state, action, params=None):
        params = self._env.default_params if params is None else params
        obs, state, reward, terminated, truncated, info = self._env.step(key, state, action,
                                                                         params)
        r4 = jnp.float32(params.reward.r4)
        reward = jnp.where(reward == r4, jnp.float32(self.slowdown_scale) * r4, reward)
        goal = info["goal"] & ~info["collision"]
        reward = reward + jnp.where(goal, jnp.float32(self.goal_bonus), 0.0)
        reward = reward - jnp.float32(self.step_penalty)
        return obs, state, reward, terminated, truncated, info
