"""A tiny gymnax-style env for trainer tests: match the lit cell.

Observation: ``Observation(grid f32[3, 4, 4], speed f32[])``; layer 0 has a single 1 at row 0,
column t, the target action t in {0..3}; the speed input is 0. Reward 1 for action t, else 0.
A wrong action terminates the episode; after ``horizon`` steps it is truncated. Random actions
return about 1/3 per episode; the optimum is ``horizon``.
"""

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim.observation import Observation


@struct.dataclass
class ToyState:
    target: jax.Array  # i32[]: the rewarded action
    time: jax.Array  # i32[]: steps in this episode
    ret: jax.Array  # f32[]: return so far


@struct.dataclass
class ToyParams:
    horizon: int = struct.field(pytree_node=False, default=8)


class MatchEnv:
    num_actions = 4

    @property
    def default_params(self):
        return ToyParams()

    def _obs(self, state):
        grid = jnp.zeros((3, 4, 4), jnp.float32).at[0, 0, state.target].set(1.0)
        return Observation(grid=grid, speed=jnp.zeros((), jnp.float32))

    def reset(self, key, params=None):
        state = ToyState(target=jax.random.randint(key, (), 0, 4, jnp.int32),
                         time=jnp.asarray(0, jnp.int32), ret=jnp.asarray(0.0, jnp.float32))
        return self._obs(state), state

    def step(self, key, state, action, params=None):
        params = params or self.default_params
        k_next, k_reset = jax.random.split(key)
        hit = action == state.target
        reward = hit.astype(jnp.float32)
        time = state.time + 1
        terminated = ~hit
        truncated = (time >= params.horizon) & ~terminated
        nxt = ToyState(target=jax.random.randint(k_next, (), 0, 4, jnp.int32), time=time,
                       ret=state.ret + reward)
        done = terminated | truncated
        final_obs = self._obs(nxt)
        _, fresh = self.reset(k_reset, params)
        new = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, nxt)
        info = {"final_observation": final_obs, "done": done, "episode_return": nxt.ret,
                "success": truncated, "collision": terminated}
        return self._obs(new), new, reward, terminated, truncated, info
