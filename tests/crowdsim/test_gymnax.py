"""The env is a gymnax Environment: gymnax's own wrappers run on it, and its spaces are true."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments import environment as gymnax_env
from gymnax.environments import spaces
from gymnax.wrappers import FlattenObservationWrapper, GymnaxToGymWrapper, LogWrapper

import crowdsim
from crowdsim.observation import ObsConfig
from crowdsim.wrappers import ArrayObservationWrapper, flatten_observation

ENV, PARAMS = crowdsim.make("intersection-3way")


def test_the_env_and_its_spaces_are_gymnax_classes():
    assert isinstance(ENV, gymnax_env.Environment)
    assert isinstance(ENV.action_space(PARAMS), spaces.Discrete)
    obs_space = ENV.observation_space(PARAMS)
    assert isinstance(obs_space, spaces.Dict)
    assert all(isinstance(s, spaces.Box) for s in obs_space.spaces.values())


def _random_rollout(env, params, n_envs, n_steps, key):
    """Observations f[n_steps + 1, n_envs, ...] of a vmapped scan of env.step under random
    actions biased to full throttle (so the car moves), and the infos of every step."""
    k_reset, k_loop = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_envs), params)

    def body(carry, k):
        obs, state = carry
        k_act, k_step = jax.random.split(k)
        action = jnp.where(jax.random.uniform(k_act, (n_envs,)) < 0.7, 3,
                           jax.random.randint(k_act, (n_envs,), 0, 4))
        obs, state, reward, te, tr, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_step, n_envs), state, action, params)
        return (obs, state), (obs, reward, te | tr, info)

    _, out = jax.lax.scan(body, (obs, state), jax.random.split(k_loop, n_steps))
    first = jax.tree.map(lambda x: x[None], obs)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, out[0]), out[1:]


@pytest.mark.parametrize("obs_config", [ObsConfig(),
                                        ObsConfig(subcell=True, velocity=True, path=True)],
                         ids=["paper-3-layers", "offsets-velocities-and-path"])
def test_every_observation_lies_in_the_observation_space(obs_config):
    params = PARAMS.replace(obs=obs_config)
    space = ENV.observation_space(params)
    assert space.shape == obs_config.shape
    rollout = jax.jit(lambda k: _random_rollout(ENV, params, 8, 240, k))
    obs, (_, _, info) = rollout(jax.random.key(3))
    # The checks jitted and read in NumPy: a few programs rather than one per jnp op.
    contains = jax.jit(jax.vmap(space.contains))
    in_space = jax.jit(jax.vmap(jax.vmap(space.contains)))
    assert np.all(np.asarray(in_space(obs))), "an observation lies outside the env's own space"
    assert float(np.max(np.asarray(obs.speed))) > 3.0  # the car did move
    final = info["final_observation"]
    assert np.all(np.asarray(in_space(final)))
    grid = np.asarray(obs.grid)
    assert grid[:, :, 1].max() > 3.0  # relative speeds well above 1 were seen
    if obs_config.velocity:  # walking speeds reach 1.8 m/s: the layers exceed +-0.5
        first = 3 + 2 * obs_config.subcell
        assert np.abs(grid[:, :, first:first + 2]).max() > 0.5
    if obs_config.path:  # the path ahead is always in view
        assert grid[:, :, -1].sum(axis=(-2, -1)).min() > 0
    # and the bounds are tight where they should be: outside them is outside the space
    bad = jax.tree.map(lambda x: np.asarray(x)[0].copy(), obs)  # the first step's observations
    bad.grid[0, 1] += 400.0
    assert not bool(contains(bad)[0])


def test_log_wrapper_in_a_vmapped_scan_reports_the_env_returns():
    env = LogWrapper(ENV)
    params = PARAMS.replace(max_steps_in_episode=jnp.int32(60))
    _, (reward, done, info) = jax.jit(lambda k: _random_rollout(env, params, 4, 150, k))(
        jax.random.key(0))
    done, info = np.asarray(done), jax.tree.map(np.asarray, info)
    assert done.any()
    # at every end of episode the wrapper's return is the env's own episode return
    np.testing.assert_allclose(info["returned_episode_returns"][done],
                               info["episode_return"][done], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(info["returned_episode_lengths"][done],
                                  info["episode_length"][done])
    assert np.asarray(reward).dtype == np.float32


def test_flatten_observation_wrapper_runs_on_array_observations():
    env = FlattenObservationWrapper(ArrayObservationWrapper(ENV))
    space = env.observation_space(PARAMS)
    assert isinstance(space, spaces.Box) and space.shape == (3 * 40 * 30 + 1,)
    key = jax.random.key(5)
    obs, state = env.reset(key, PARAMS)
    ref, _ = ENV.reset(key, PARAMS)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(flatten_observation(ref)))
    assert obs.shape == space.shape and bool(space.contains(obs))
    obs2, _, _, _, _, info = env.step(jax.random.key(6), state, 3, PARAMS)
    assert obs2.shape == info["final_observation"].shape == space.shape
    # the speed is the last entry
    assert float(obs2[-1]) == pytest.approx(0.2)


def test_gymnax_to_gym_wrapper_converts_the_spaces_and_steps():
    env = GymnaxToGymWrapper(ENV, PARAMS, seed=0)
    assert isinstance(env.action_space, gymnasium.spaces.Discrete) and env.action_space.n == 4
    obs_space = env.observation_space
    assert isinstance(obs_space, gymnasium.spaces.Dict)
    assert obs_space["grid"].shape == (3, 40, 30) and obs_space["speed"].shape == ()
    obs, _ = env.reset(seed=1)
    assert obs.grid.shape == (3, 40, 30)
    obs, reward, terminated, truncated, info = env.step(3)
    assert float(obs.speed) == pytest.approx(0.2) and not bool(terminated | truncated)
