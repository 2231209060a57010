"""The shipped controller: it loads, acts greedily on a batch, and copies whole."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.controller import DEFAULT_CONTROLLER, copy_controller, load_controller


@functools.partial(jax.jit, static_argnums=(0, 1))  # one program, not one per op
def _batch(n_layers, n=16):
    from crowdsim.observation import Observation

    keys = jax.random.split(jax.random.key(3), 2)
    return Observation(grid=(jax.random.uniform(keys[0], (n, n_layers, 40, 30)) < 0.02).astype(
        jnp.float32), speed=jax.random.uniform(keys[1], (n,), maxval=8.0))


def test_the_shipped_controller_acts_greedily_on_a_batch():
    ctrl = load_controller()
    obs = _batch(ctrl.grid_config.n_layers)
    q = np.asarray(jax.jit(ctrl.q_values)(obs))
    assert q.shape == (16, 4) and np.all(np.isfinite(q))
    np.testing.assert_array_equal(np.asarray(jax.jit(ctrl.act)(obs)), np.argmax(q, axis=-1))
    # Its policy form (what the evaluations call, under jit) takes the same actions.
    policy = ctrl.policy()
    actions = jax.jit(lambda pol, obs: pol(None, obs, None, None))(policy, obs)
    np.testing.assert_array_equal(np.asarray(actions), np.argmax(q, axis=-1))


def test_a_copied_controller_is_the_same_controller(tmp_path):
    dst = tmp_path / "copy.msgpack"
    copy_controller(DEFAULT_CONTROLLER, dst)
    a, b = load_controller(), load_controller(dst)
    assert a.meta == b.meta and a.network_name == b.network_name
    jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
    with pytest.raises(FileNotFoundError, match="no weights"):
        copy_controller(tmp_path / "missing.msgpack", dst)
