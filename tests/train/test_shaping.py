"""Training-side reward changes: scaled r1/r4 in the env params, goal bonus, step cost."""

import jax.numpy as jnp
import numpy as np
from flax import struct

from train.shaping import ShapedEnv


@struct.dataclass
class _Reward:
    r4: float = 0.25


@struct.dataclass
class _Params:
    reward: _Reward = _Reward()


class _FixedEnv:
    """Returns a given reward and goal/collision flags (batched), to test the wrapper alone."""

    def __init__(self, reward, goal, collision):
        self.out = (jnp.asarray(reward, jnp.float32), jnp.asarray(goal), jnp.asarray(collision))

    default_params = _Params()

    def step(self, key, state, action, params=None):
        r, g, c = self.out
        return None, state, r, g | c, jnp.zeros_like(g), {"goal": g, "collision": c}


def test_shaping_hand_computed():
    reward = [0.25, 0.004, -0.25, -5.0, 0.01]
    goal = np.array([False, False, False, False, True])
    coll = np.array([False, False, False, True, False])
    env = ShapedEnv(_FixedEnv(reward, goal, coll), goal_bonus=1.0, step_penalty=0.01)
    r = np.asarray(env.step(None, None, None)[2])
    np.testing.assert_allclose(r, [0.24, -0.006, -0.26, -5.01, 1.0], rtol=1e-6)
    same = ShapedEnv(_FixedEnv(reward, goal, coll))  # defaults: the env's reward unchanged
    np.testing.assert_array_equal(np.asarray(same.step(None, None, None)[2]),
                                  np.asarray(reward, np.float32))


def test_shape_params_scales_r1_and_r4_only():
    import crowdsim
    from train.shaping import shape_params

    _, params = crowdsim.make("intersection-3way")
    new = shape_params(params, slowdown_scale=0.0, progress_scale=10.0)
    assert float(new.reward.r4) == 0.0 and np.isclose(float(new.reward.r1), 0.05)
    for f in ("r2", "r3", "r5", "r6", "r7", "d1", "v1"):
        assert getattr(new.reward, f) == getattr(params.reward, f)
