"""Q-networks: the im2col convolution and pooling equal XLA's; output shapes."""

import functools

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


@pytest.mark.parametrize("name", ["paper", "light", "small", "small_safe"])
def test_q_network_shapes_and_batch_independence(name):
    net = make_network(name)
    grid = jax.random.uniform(jax.random.key(0), (5, 3, 40, 30))
    obs = Observation(grid=grid, speed=jnp.linspace(0, 10, 5))
    p = jax.jit(net.init)(jax.random.key(1), jax.tree.map(lambda x: x[0], obs))
    apply = jax.jit(net.apply)
    q = apply(p, obs)
    # the safety critic's 4 logits follow the 4 Q-values
    assert q.shape == (5, 8 if name == "small_safe" else 4) and q.dtype == jnp.float32
    q2 = apply(p, jax.tree.map(lambda x: x[2], obs))
    np.testing.assert_allclose(np.asarray(q2), np.asarray(q[2]), rtol=1e-5, atol=1e-6)
    # The ego speed is an input: changing it changes the Q-values.
    q3 = apply(p, obs.replace(speed=obs.speed + 3.0))
    assert not np.allclose(np.asarray(q3), np.asarray(q))


def test_unknown_network_names_field():
    with pytest.raises(ValueError, match="network"):
        make_network("resnet")


def _small_and_params(n_layers=8, seed=1, name="small"):
    net = make_network(name)

    @jax.jit  # one program (eager, every initializer and op compiles on its own)
    def init(key):
        obs = Observation(grid=jnp.zeros((n_layers, 40, 30)), speed=jnp.zeros(()))
        p = net.init(key, obs)
        # non-zero biases too, so that every term of the fused sum is exercised
        noise = jax.random.key(seed + 1)
        return jax.tree.map(lambda x: x + 0.05 * jax.random.normal(noise, x.shape), p)

    return net, init(jax.random.key(seed))


def test_small_patch_layer_equals_a_numpy_convolution():
    """The patch layer is a 4 x 4 stride-4 convolution of the scaled grid padded by one zero
    column each side: NumPy, patch by patch, gives the same pre-activations."""
    from train.networks import PATCH, layer_scale

    net, p = _small_and_params(7)
    grid = np.asarray(jax.random.uniform(jax.random.key(0), (7, 40, 30)), np.float32)
    kernel = np.asarray(p["params"]["patch_kernel"]).reshape(7, PATCH, PATCH, -1)
    bias = np.asarray(p["params"]["patch_bias"])
    padded = np.pad(grid * np.asarray(layer_scale(7))[:, None, None], ((0, 0), (0, 0), (1, 1)))
    want = np.zeros((10, 8, kernel.shape[-1]), np.float32)
    for i in range(10):
        for j in range(8):
            window = padded[:, 4 * i: 4 * i + 4, 4 * j: 4 * j + 4]
            want[i, j] = np.einsum("lpq,lpqf->f", window, kernel) + bias
    captured = {}

    def grab(next_fun, args, kwargs, context):
        if context.method_name == "__call__" and context.module.name == "head":
            captured["patches"] = args[0]
        return next_fun(*args, **kwargs)

    @jax.jit  # the forward pass in one program; it returns the captured head input
    def patches(p, grid):
        with nn.intercept_methods(grab):
            net.apply(p, Observation(grid=grid, speed=jnp.zeros(())))
        return captured["patches"]

    np.testing.assert_allclose(np.asarray(patches(p, grid))[0], want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["small", "small_safe"])
def test_small_q_from_cells_equals_the_network_on_the_grid(name):
    """In rule-driven 3-way episodes (cars among pedestrians, some on the ego footprint's
    rows), Q-values (and the critic's logits) from the pedestrians directly equal the
    network on the built grid."""
    import crowdsim
    from crowdsim.observation import (
        ObsConfig,
        background,
        footprint_mask,
        observe,
        observe_cells,
        observe_pages,
    )
    from train.networks import small_q_from_cells, small_q_from_pages

    config = ObsConfig(subcell=True, velocity=True, path=True)
    env, params = crowdsim.make("intersection-3way", obs=config)
    keys = jax.random.split(jax.random.key(7), 64)
    _, st = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    @jax.jit
    def drive(st):
        """180 random non-braking frames in one scan (no observation is built on the way)."""
        def frame(st, i):
            action = jax.random.randint(jax.random.fold_in(jax.random.key(8), i), (64,), 1, 4)
            return v_step(keys, st, action, params)[1], None

        return jax.lax.scan(frame, st, jnp.arange(180))[0]

    st = drive(st)
    vp = params.sim.vehicle
    fp = footprint_mask(config, vp.length_m, vp.width_m)
    net, p = _small_and_params(name=name)
    route = params.route

    @jax.jit
    def grids_of(cars, peds):
        return jax.vmap(lambda c, q: observe(c, q, config, fp, route))(cars, peds)

    grids = grids_of(st.car, st.peds)
    assert int(jnp.sum(grids.grid[:, 1] != 0)) > 30  # pedestrians in view
    assert int(jnp.min(jnp.sum(grids.grid[:, -1], axis=(1, 2)))) >= 20  # the path ahead
    apply = jax.jit(net.apply)
    dense = np.asarray(apply(p, grids))

    @functools.partial(jax.jit, static_argnames="page_size")
    def fused(cars, peds, page_size):
        """All slots on one page (page_size 0), or the pedestrians in view `page_size` at a
        time; also each ego's page count."""
        def one(car, ped):
            if not page_size:
                cell, values, path_cell = observe_cells(car, ped, config, route)
                return small_q_from_cells(net, p, cell, values, car.speed,
                                          background(config, fp), config.n_rows,
                                          config.n_cols, path_cell), jnp.int32(1)
            n_pages, page, path_cell = observe_pages(car, ped, config, route, page_size)
            return small_q_from_pages(net, p, n_pages, page, car.speed, background(config, fp),
                                      config.n_rows, config.n_cols, path_cell), n_pages
        return jax.vmap(one)(cars, peds)

    empty = st.peds.replace(active=jnp.zeros_like(st.peds.active))
    e_dense = np.asarray(apply(p, grids_of(st.car, empty)))
    assert not np.allclose(e_dense, dense)
    for page_size in (0, 4, 32):
        got, n_pages = fused(st.car, st.peds, page_size)
        np.testing.assert_allclose(np.asarray(got), dense, rtol=1e-5, atol=1e-5)
        if page_size == 4:
            assert int(jnp.max(n_pages)) >= 3  # several pages were summed
        # With nobody about, each is the background's Q-values (and differ from the above).
        np.testing.assert_allclose(np.asarray(fused(st.car, empty, page_size)[0]), e_dense,
                                   rtol=1e-5, atol=1e-5)
