"""gymnax wrappers of the controller's env that gymnax itself does not have.

:class:`ArrayObservationWrapper` turns the :class:`~crowdsim.observation.Observation` pytree into
one flat f32 vector, so that code written for array observations (gymnax's
``FlattenObservationWrapper``, PureJaxRL-style agents) runs on the env::

    from gymnax.wrappers import FlattenObservationWrapper, LogWrapper
    env, params = crowdsim.make("intersection-3way")
    env = LogWrapper(FlattenObservationWrapper(ArrayObservationWrapper(env)))
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from gymnax.environments import spaces
from gymnax.wrappers.purerl import GymnaxWrapper

from crowdsim.observation import Observation


def flatten_observation(obs: Observation) -> jax.Array:
    """f32[..., L * rows * cols + 1]: the grid in C order, then the ego speed (m/s)."""
    batch = obs.speed.shape
    grid = obs.grid.reshape(batch + (-1,))
    return jnp.concatenate([grid, obs.speed[..., None]], axis=-1)


class ArrayObservationWrapper(GymnaxWrapper):
    """The env with observations f32[L * rows * cols + 1] (:func:`flatten_observation`).

    ``observation_space`` is a gymnax ``Box`` with the env's own bounds, flattened the same way;
    ``info["final_observation"]`` is flattened too. Everything else is the wrapped env's.
    """

    def observation_space(self, params=None) -> spaces.Box:
        space = self._env.observation_space(params)
        grid, speed = space.spaces["grid"], space.spaces["speed"]
        low = jnp.append(jnp.ravel(grid.low), jnp.float32(speed.low))
        high = jnp.append(jnp.ravel(grid.high), jnp.float32(speed.high))
        return spaces.Box(low, high, low.shape, jnp.float32)

    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        return flatten_observation(obs), state

    def step(self, key, state, action, params=None):
        obs, state, reward, terminated, truncated, info = self._env.step(
            key, state, action, params)
        info = {**info, "final_observation": flatten_observation(info["final_observation"])}
        return flatten_observation(obs), state, reward, terminated, truncated, info
