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

The third run (plus a step cost of 0.01) still stood still: with gamma 0.99 and truncation
bootstrapped, standing forever is worth -1 while crossing the crowd costs as much in time plus
the near-pedestrian penalties, and the progress reward (r1 = 0.005 per metre) is too small to
matter. So r1 can be scaled too.

:func:`shape_params` scales r4 and r1 in the env params (``RewardParams`` fields);
``ShapedEnv(env, goal_bonus, step_penalty)`` has the env's gymnax interface and adds
``goal_bonus`` when ``info["goal"]`` (the path was completed without collision) and subtracts
``step_penalty`` at every step.
"""

from __future__ import annotations

import jax.numpy as jnp


def shape_params(env_params, slowdown_scale: float = 1.0, progress_scale: float = 1.0):
    """The env params with r4 (slowing near a pedestrian) and r1 (per metre of progress, free
    driving) of ``env_params.reward`` multiplied by the given scales."""
    rp = env_params.reward
    return env_params.replace(reward=rp.replace(r4=rp.r4 * slowdown_scale,
                                                r1=rp.r1 * progress_scale))


class ShapedEnv:
    """The env with its reward changed as described in the module docstring."""

    def __init__(self, env, goal_bonus: float = 0.0, step_penalty: float = 0.0):
        self._env = env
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
        goal = info["goal"] & ~info["collision"]
        reward = reward + jnp.where(goal, jnp.float32(self.goal_bonus), 0.0)
        reward = reward - jnp.float32(self.step_penalty)
        return obs, state, reward, terminated, truncated, info
