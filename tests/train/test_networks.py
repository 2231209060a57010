"""Q-networks: the im2col convolution and pooling equal XLA's; output shapes."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowdsim.observation import Observation
from train.networks import Conv, avg_pool, make_network


@pytest.mark.parametrize("stride", [1, 2, 3])
@pytest.mark.parametrize("hw", [(40, 30), (5, 4), (7, 9)])
def test_conv_equals_flax_conv(stride, hw):
    x = jax.random.normal(jax.random.key(0), (2, *hw, 3))
    ours = Conv(5, 3, stride)
    p = jax.jit(ours.init)(jax.random.key(1), x)
    ref = nn.Conv(5, (3, 3), strides=(stride, stride), padding="SAME")
    got = jax.jit(ours.apply)(p, x)
    want = jax.jit(ref.apply)({"params": p["params"]}, x)  # same parameter names and layout
    assert got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k, stride, hw", [(5, 3, (40, 30)), (5, 3, (5, 4)), (3, 2, (7, 9))])
def test_avg_pool_equals_flax(k, stride, hw):
    x = jax.random.normal(jax.random.key(0), (2, *hw, 4))
    want = jax.jit(lambda x: nn.avg_pool(x, (k, k), strides=(stride, stride),
                                         padding="SAME"))(x)
    got = jax.jit(lambda x: avg_pool(x, k, stride))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", ["paper", "light"])
def test_q_network_shapes_and_batch_independence(name):
    net = make_network(name)
    grid = jax.random.uniform(jax.random.key(0), (5, 3, 40, 30))
    obs = Observation(grid=grid, speed=jnp.linspace(0, 10, 5))
    p = jax.jit(net.init)(jax.random.key(1), jax.tree.map(lambda x: x[0], obs))
    apply = jax.jit(net.apply)
    q = apply(p, obs)
    assert q.shape == (5, 4) and q.dtype == jnp.float32
    q2 = apply(p, jax.tree.map(lambda x: x[2], obs))
    np.testing.assert_allclose(np.asarray(q2), np.asarray(q[2]), rtol=1e-5, atol=1e-6)
    # The ego speed is an input: changing it changes the Q-values.
    q3 = apply(p, obs.replace(speed=obs.speed + 3.0))
    assert not np.allclose(np.asarray(q3), np.asarray(q))


def test_unknown_network_names_field():
    with pytest.raises(ValueError, match="network"):
        make_network("resnet")
