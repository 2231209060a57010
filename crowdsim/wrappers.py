"""gymnax wrappers of the controller's env that gymnax itself does not have.

:class:`ArrayObservationWrapper` turns the :class:`~crowdsim.observation.Observation` pytree into
one flat f32 vector, so that code written for array observations (gymnax's
``FlattenObservationWrapper`` and ``LogWrapper``, PureJaxRL-style agents) runs on the env;
``crowdsim.make(name, flat_obs=True)`` returns the env so wrapped::

    from gymnax.wrappers import FlattenObservationWrapper, LogWrapper
    env, params = crowdsim.make("intersection-3way", flat_obs=True)   # obs f32[3 * 40 * 30 + 1]
    env = LogWrapper(FlattenObservationWrapper(env))

:func:`unflatten_observation` gives the :class:`Observation` back (for the Q-networks of
:mod:`train`, which read the grid and the speed apart).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from gymnax.environments import spaces
from gymnax.wrappers.purerl import GymnaxWrapper

from crowdsim.observation import ObsConfig, Observation


def flatten_observation(obs: Observation) -> jax.Array:
    """f32[..., L * rows * cols + 1]: the grid in C order, then the ego speed (m/s)."""
    batch = obs.speed.shape
    grid = obs.grid.reshape(batch + (-1,))
    return jnp.concatenate([grid, obs.speed[..., None]], axis=-1)


def unflatten_observation(flat: jax.Array, obs: ObsConfig) -> Observation:
    """The :class:`Observation` (grid f32[..., L, rows, cols], speed f32[...]) of a flat one.

    flat: f32[..., L * rows * cols + 1] of :func:`flatten_observation` for the grid of ``obs``
    (``params.obs``); the exact inverse of :func:`flatten_observation`.
    """
    size = math.prod(obs.shape)
    if flat.shape[-1:] != (size + 1,):
        raise ValueError(
            f"flat: expected a last axis of {size + 1} (a {obs.shape} grid, then the speed), "
            f"got shape {flat.shape}"
        )
    batch = flat.shape[:-1]
    return Observation(grid=flat[..., :size].reshape(batch + obs.shape), speed=flat[..., size])


class ArrayObservationWrapper(GymnaxWrapper):
    """The env with observations f32[L * rows * cols + 1] (:func:`flatten_observation`).

    ``observation_space`` is a gymnax ``Box`` with the env's own bounds, flattened the same way
    (the grid's from :func:`crowdsim.env.grid_bounds`, then the speed's, [0, max_speed] m/s);
    ``reset``, ``step`` (with ``info["final_observation"]``), ``reset_env``, ``step_env`` and
    ``get_obs`` give flat observations. Everything else (``default_params``, ``action_space``,
    ``num_actions``, ``name``, ...) is the wrapped env's. Jit, vmap and scan it as the env.
    """

    def __getattr__(self, name):
        # gymnax's proxy recurses without end when `_env` is not set yet, as in the object that
        # copy.deepcopy builds (GymnaxToGymWrapper deep-copies its env).
        if name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)

    def observation_space(self, params=None) -> spaces.Box:
        space = self._env.observation_space(params)
        grid, speed = space.spaces["grid"], space.spaces["speed"]
        low = jnp.append(jnp.ravel(grid.low), jnp.float32(speed.low))
        high = jnp.append(jnp.ravel(grid.high), jnp.float32(speed.high))
        return spaces.Box(low, high, low.shape, jnp.float32)

    @functools.partial(jax.jit, static_argnames=("self",))
    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        return flatten_observation(obs), state

    @functools.partial(jax.jit, static_argnames=("self",))
    def step(self, key, state, action, params=None):
        obs, state, reward, terminated, truncated, info = self._env.step(
            key, state, action, params)
        if "final_observation" in info:
            info = {**info, "final_observation": flatten_observation(info["final_observation"])}
        return flatten_observation(obs), state, reward, terminated, truncated, info

    def reset_env(self, key, params):
        obs, state = self._env.reset_env(key, params)
        return flatten_observation(obs), state

    def step_env(self, key, state, action, params):
        obs, state, reward, terminated, info = self._env.step_env(key, state, action, params)
        return flatten_observation(obs), state, reward, terminated, info

    def get_obs(self, state, params):
        return flatten_observation(self._env.get_obs(state, params))
